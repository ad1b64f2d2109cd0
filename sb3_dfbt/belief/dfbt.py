"""DFBT: the Directly Forecasting Belief Transformer (Wu et al., ICML 2025).

Token i carries the observed state s_k, the action a_{k+i}, the reward r_{k+i} and a position
embedding; causal self-attention lets output i see tokens 0..i, i.e. exactly a_k..a_{k+i}.
Output i decodes to ŝ_{k+i+1}. One pass gives every horizon, so there is no rollout and no
compounding error, and one model serves every delay up to its horizon.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from sb3_dfbt.belief.base import BeliefModel
from sb3_dfbt.belief.layers import CausalBlock, masked_mean

#: The paper's size (Wu et al., appendix): pass as ``DFBT(obs_dim, act_dim, horizon, **PAPER_CONFIG)``.
PAPER_CONFIG: dict[str, Any] = dict(d_model=256, n_layers=10, n_heads=4, dropout=0.1, action_kernel=1)


class DFBT(BeliefModel):
    # CPU-sized defaults, chosen by a calibration on HalfCheetah-v5 (see benchmarks/README.md).
    default_config = dict(
        d_model=64,
        n_layers=2,
        n_heads=4,
        ff_mult=4,
        dropout=0.0,
        use_rewards=True,
        head="mse",  # "mse" or "gaussian" (the paper's likelihood form)
        predict_delta=True,  # forecast s_{k+i+1} - s_k: the change, not the state
        # Token i also sees the action_kernel - 1 actions (and rewards) before a_{k+i}, through a
        # causal convolution: local dynamics come for free and attention is left the long range.
        action_kernel=16,
        # Width of a hidden layer that encodes s_k before it joins every token (0: linear).
        state_hidden=0,
    )

    # Every prefix of a causal window is a training example; random lengths give the short
    # horizons many more of them for the same compute.
    random_lengths = True
    default_lr = 2e-3

    def __init__(self, obs_dim: int, act_dim: int, horizon: int, **config: Any):
        super().__init__(obs_dim, act_dim, horizon, **config)
        c = self.config
        if c["head"] not in ("mse", "gaussian"):
            raise ValueError(f"head={c['head']!r}: use 'mse' or 'gaussian'")
        d = c["d_model"]
        h = int(c["state_hidden"])
        self.state_in = nn.Linear(obs_dim, d) if h == 0 else nn.Sequential(nn.Linear(obs_dim, h), nn.GELU(), nn.Linear(h, d))
        self.kernel = int(c["action_kernel"])
        if self.kernel < 1:
            raise ValueError(f"action_kernel={self.kernel} must be >= 1")
        self.window_in = nn.Conv1d(act_dim + int(c["use_rewards"]), d, self.kernel, bias=False)
        self.position = nn.Parameter(torch.randn(horizon, d) * 0.02)
        self.drop = nn.Dropout(c["dropout"])
        self.blocks = nn.ModuleList(CausalBlock(d, c["n_heads"], c["dropout"], c["ff_mult"]) for _ in range(c["n_layers"]))
        self.ln_out = nn.LayerNorm(d)
        self.head = nn.Linear(d, obs_dim * (2 if c["head"] == "gaussian" else 1))
        nn.init.zeros_(self.head.weight)  # start at "the state does not change"
        nn.init.zeros_(self.head.bias)

    def _heads(self, s: torch.Tensor, a: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        L = a.shape[1]
        # token_i = W_s s_k + sum_{j<K} W_j [a_{k+i-j}, r_{k+i-j}] + p_i   (rows before the window are 0)
        inputs = torch.cat([a, r[..., None]], dim=-1) if self.config["use_rewards"] else a
        inputs = F.pad(inputs.transpose(1, 2), (self.kernel - 1, 0))  # left padding keeps it causal
        x = self.state_in(s)[:, None] + self.window_in(inputs).transpose(1, 2) + self.position[:L]
        x = self.drop(x)
        for block in self.blocks:
            x = block(x)
        out = self.head(self.ln_out(x))
        mean, log_std = (out, None) if self.config["head"] == "mse" else out.chunk(2, dim=-1)
        if self.config["predict_delta"]:
            mean = s[:, None] + mean
        return mean, log_std

    def _forecast_normalized(self, s, a, r, mask):
        return self._heads(s, a, r)[0]

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        s, a, r = self.normalize_inputs(batch["observation"], batch["actions"], batch["rewards"])
        target = self.normalize_states(batch["targets"])
        mean, log_std = self._heads(s, a, r)
        if log_std is None:
            per_row = ((mean - target) ** 2).mean(-1)
        else:
            log_std = log_std.clamp(-5.0, 2.0)
            per_row = (0.5 * ((mean - target) / log_std.exp()) ** 2 + log_std).mean(-1)  # Gaussian NLL
        return masked_mean(per_row, batch["mask"])

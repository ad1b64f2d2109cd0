"""DFBT: the Directly Forecasting Belief Transformer (Wu et al., ICML 2025).

Token i carries the observed state s_k, the action a_{k+i}, the reward r_{k+i} and a position
embedding; causal self-attention lets output i see tokens 0..i, i.e. exactly a_k..a_{k+i}.
Output i decodes to ŝ_{k+i+1}. One pass gives every horizon, so there is no rollout and no
compounding error, and one model serves every delay up to its horizon.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from sb3_dfbt.belief.base import BeliefModel
from sb3_dfbt.belief.layers import CausalBlock, masked_mean

#: The paper's size (Wu et al., appendix): pass as ``DFBT(obs_dim, act_dim, horizon, **PAPER_CONFIG)``.
PAPER_CONFIG: dict[str, Any] = dict(d_model=256, n_layers=10, n_heads=4, dropout=0.1)


class DFBT(BeliefModel):
    default_config = dict(
        d_model=128,
        n_layers=3,
        n_heads=4,
        ff_mult=4,
        dropout=0.0,
        use_rewards=True,
        head="mse",  # "mse" or "gaussian" (the paper's likelihood form)
        predict_delta=True,  # forecast s_{k+i+1} - s_k: the change, not the state
    )

    def __init__(self, obs_dim: int, act_dim: int, horizon: int, **config: Any):
        super().__init__(obs_dim, act_dim, horizon, **config)
        c = self.config
        if c["head"] not in ("mse", "gaussian"):
            raise ValueError(f"head={c['head']!r}: use 'mse' or 'gaussian'")
        d = c["d_model"]
        self.state_in = nn.Linear(obs_dim, d)
        self.action_in = nn.Linear(act_dim, d, bias=False)
        self.reward_in = nn.Linear(1, d, bias=False) if c["use_rewards"] else None
        self.position = nn.Parameter(torch.randn(horizon, d) * 0.02)
        self.drop = nn.Dropout(c["dropout"])
        self.blocks = nn.ModuleList(CausalBlock(d, c["n_heads"], c["dropout"], c["ff_mult"]) for _ in range(c["n_layers"]))
        self.ln_out = nn.LayerNorm(d)
        self.head = nn.Linear(d, obs_dim * (2 if c["head"] == "gaussian" else 1))
        nn.init.zeros_(self.head.weight)  # start at "the state does not change"
        nn.init.zeros_(self.head.bias)

    def _heads(self, s: torch.Tensor, a: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        L = a.shape[1]
        # token_i = W_s s_k + W_a a_{k+i} + W_r r_{k+i} + p_i   (s_k's projection is shared by all tokens)
        x = self.state_in(s)[:, None] + self.action_in(a) + self.position[:L]
        if self.reward_in is not None:
            x = x + self.reward_in(r[..., None])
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

"""DFBT: the Directly Forecasting Belief Transformer (Wu et al., ICML 2025).

Token i carries the observed state s_k, the action a_{k+i}, the reward r_{k+i} and a position
embedding; causal self-attention lets output i see tokens 0..i, i.e. exactly a_k..a_{k+i}.
Output i decodes to ŝ_{k+i+1}. One pass gives every horizon, so there is no rollout and no
compounding error, and one model serves every delay up to its horizon.
"""

from __future__ import annotations

from typing import Any

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_dfbt.belief.base import BeliefModel, ConfigKey, checkpointable
from sb3_dfbt.belief.layers import CausalBlock, masked_mean

#: The paper's size (Wu et al., appendix): pass as ``DFBT(obs_dim, act_dim, horizon, **PAPER_CONFIG)``.
PAPER_CONFIG: dict[str, Any] = dict(d_model=256, n_layers=10, n_heads=4, dropout=0.1, action_kernel=1)


@checkpointable
class DFBT(BeliefModel):
    """``DFBT(obs_dim, act_dim, horizon, **config)``: forecasts every ŝ_{k+1..k+L} of a window in one pass.

    The config keys are listed below. The defaults are CPU-sized (a calibration on
    HalfCheetah-v5, see benchmarks/README.md); :data:`PAPER_CONFIG` is the paper's size.

    Example:
        >>> import torch as th
        >>> from sb3_dfbt.belief import DFBT
        >>> belief = DFBT(obs_dim=3, act_dim=1, horizon=8, d_model=16, n_layers=1)
        >>> s, a, r, m = th.zeros(2, 3), th.zeros(2, 5, 1), th.zeros(2, 5), th.ones(2, 5)
        >>> belief.forecast(s, a, r, m).shape  # ŝ_{k+1}, ..., ŝ_{k+5} for both windows
        torch.Size([2, 5, 3])
    """

    config_spec = {
        "d_model": ConfigKey(64, "width of every token and layer", 1, 8192),
        "n_layers": ConfigKey(2, "causal transformer blocks", 1, 64),
        "n_heads": ConfigKey(4, "attention heads (must divide d_model)", 1, 256),
        "ff_mult": ConfigKey(4, "feed-forward width as a multiple of d_model", 1, 16),
        "dropout": ConfigKey(0.0, "attention, residual and hidden dropout", 0.0, 0.9),
        "use_rewards": ConfigKey(True, "tokens carry the window's rewards as well as its actions"),
        "head": ConfigKey("mse", "'mse', or 'gaussian' (the paper's likelihood form)", choices=("mse", "gaussian")),
        "predict_delta": ConfigKey(True, "forecast the change s_{k+i+1} - s_k, not the state"),
        # Token i also sees the action_kernel - 1 actions (and rewards) before a_{k+i}, through a
        # causal convolution: local dynamics come for free and attention is left the long range.
        "action_kernel": ConfigKey(16, "causal convolution length over the window's actions", 1, 1024),
        "state_hidden": ConfigKey(0, "hidden width of the s_k encoder (0: one linear layer)", 0, 8192),
    }

    # Every prefix of a causal window is a training example; random lengths give the short
    # horizons many more of them for the same compute.
    random_lengths = True
    default_lr = 2e-3

    def __init__(self, obs_dim: int, act_dim: int, horizon: int, **config: Any):
        super().__init__(obs_dim, act_dim, horizon, **config)
        c = self.config
        d = c["d_model"]
        h = int(c["state_hidden"])
        self.state_in = (
            nn.Linear(obs_dim, d) if h == 0 else nn.Sequential(nn.Linear(obs_dim, h), nn.GELU(), nn.Linear(h, d))
        )
        self.kernel = int(c["action_kernel"])
        self.window_in = nn.Conv1d(act_dim + int(c["use_rewards"]), d, self.kernel, bias=False)
        self.position = nn.Parameter(th.randn(horizon, d) * 0.02)
        self.drop = nn.Dropout(c["dropout"])
        self.blocks = nn.ModuleList(
            CausalBlock(d, c["n_heads"], c["dropout"], c["ff_mult"]) for _ in range(c["n_layers"])
        )
        self.ln_out = nn.LayerNorm(d)
        self.head = nn.Linear(d, obs_dim * (2 if c["head"] == "gaussian" else 1))
        nn.init.zeros_(self.head.weight)  # start at "the state does not change"
        nn.init.zeros_(self.head.bias)

    @property
    def reads_rewards(self) -> bool:
        return bool(self.config["use_rewards"])

    def _heads(self, s: th.Tensor, a: th.Tensor, r: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
        L = a.shape[1]
        # token_i = W_s s_k + sum_{j<K} W_j [a_{k+i-j}, r_{k+i-j}] + p_i   (rows before the window are 0)
        inputs = th.cat([a, r[..., None]], dim=-1) if self.config["use_rewards"] else a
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

    def _forecast_normalized(self, s: th.Tensor, a: th.Tensor, r: th.Tensor, mask: th.Tensor) -> th.Tensor:
        return self._heads(s, a, r)[0]

    def loss(self, batch: dict[str, th.Tensor]) -> th.Tensor:
        s, a, r = self.normalize_inputs(batch["observation"], batch["actions"], batch["rewards"])
        target = self.normalize_states(batch["targets"])
        mean, log_std = self._heads(s, a, r)
        if log_std is None:
            per_row = ((mean - target) ** 2).mean(-1)
        else:
            log_std = log_std.clamp(-5.0, 2.0)
            per_row = (0.5 * ((mean - target) / log_std.exp()) ** 2 + log_std).mean(-1)  # Gaussian NLL
        return masked_mean(per_row, batch["mask"])

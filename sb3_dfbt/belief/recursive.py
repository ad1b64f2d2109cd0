"""Recursive baselines: one-step models rolled out Δ times, each step feeding on the last.

Our own re-implementations of the comparisons in the DFBT paper, trained the way their
papers train them and rolled out step by step at inference, so errors compound:

- :class:`RecursiveMLP` (DATS-like): a one-step dynamics MLP, ŝ_{j+1} = ŝ_j + f(ŝ_j, a_j).
- :class:`RecurrentBelief` (D-Dreamer-like): a recurrent state-space model; trained with
  the posterior on observed states plus a KL to the prior, rolled out with the prior.
- :class:`AutoregressiveTransformer` (D-SAC-like): a causal transformer over (s_j, a_j)
  tokens trained one step ahead with teacher forcing, rolled out on its own predictions.

None of them reads rewards: that is how these methods work, and it is why DFBT is reported
with and without reward tokens.
"""

from __future__ import annotations

from typing import Any

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_dfbt.belief.base import BeliefModel, ConfigKey, checkpointable
from sb3_dfbt.belief.layers import CausalBlock, masked_mean, mlp


@checkpointable
class RecursiveMLP(BeliefModel):
    """DATS-like one-step MLP, ŝ_{j+1} = ŝ_j + f(ŝ_j, a_j), rolled out over the window.

    Example:
        >>> import torch as th
        >>> from sb3_dfbt.belief import RecursiveMLP
        >>> belief = RecursiveMLP(obs_dim=3, act_dim=1, horizon=8, hidden=32)
        >>> belief.forecast(th.zeros(1, 3), th.zeros(1, 4, 1), th.zeros(1, 4), th.ones(1, 4)).shape
        torch.Size([1, 4, 3])
    """

    config_spec = {
        "hidden": ConfigKey(256, "width of each hidden layer", 1, 8192),
        "n_layers": ConfigKey(3, "hidden layers", 1, 64),
    }
    train_length = 8  # one-step training: a window is just several transitions in a row

    def __init__(self, obs_dim: int, act_dim: int, horizon: int, **config: Any):
        super().__init__(obs_dim, act_dim, horizon, **config)
        c = self.config
        self.net = mlp([obs_dim + act_dim] + [c["hidden"]] * c["n_layers"] + [obs_dim])
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)  # start at "the state does not change"
        nn.init.zeros_(last.bias)

    def step(self, s: th.Tensor, a: th.Tensor) -> th.Tensor:
        return s + self.net(th.cat([s, a], dim=-1))  # ŝ_{j+1} = ŝ_j + f(ŝ_j, a_j)

    def _forecast_normalized(self, s: th.Tensor, a: th.Tensor, r: th.Tensor, mask: th.Tensor) -> th.Tensor:
        out = []
        for i in range(a.shape[1]):
            s = self.step(s, a[:, i])
            out.append(s)
        return th.stack(out, dim=1)

    def loss(self, batch: dict[str, th.Tensor]) -> th.Tensor:
        states = self.normalize_states(batch["states"])
        a = (batch["actions"] - self.act_mean) / self.act_std
        pred = self.step(states[:, :-1], a)  # every (s_j, a_j) -> s_{j+1} pair of the window
        return masked_mean(((pred - states[:, 1:]) ** 2).mean(-1), batch["mask"])


@checkpointable
class RecurrentBelief(BeliefModel):
    """D-Dreamer-like recurrent state-space model, rolled out open loop with its prior.

    Example:
        >>> import torch as th
        >>> from sb3_dfbt.belief import RecurrentBelief
        >>> belief = RecurrentBelief(obs_dim=3, act_dim=1, horizon=8, deter=16, stoch=4, hidden=16)
        >>> belief.forecast(th.zeros(1, 3), th.zeros(1, 4, 1), th.zeros(1, 4), th.ones(1, 4)).shape
        torch.Size([1, 4, 3])
    """

    config_spec = {
        "deter": ConfigKey(128, "deterministic (GRU) state size", 1, 8192),
        "stoch": ConfigKey(16, "stochastic latent size", 1, 8192),
        "hidden": ConfigKey(128, "width of the MLPs around the GRU", 1, 8192),
        "kl_scale": ConfigKey(1.0, "weight of the posterior-prior KL in the loss", 0.0, 1e3),
        "free_nats": ConfigKey(0.1, "KL below this is not penalised", 0.0, 1e3),
    }
    train_length = 32  # Dreamer trains on sequences of tens of steps

    def __init__(self, obs_dim: int, act_dim: int, horizon: int, **config: Any):
        super().__init__(obs_dim, act_dim, horizon, **config)
        c = self.config
        H, Z, D = c["hidden"], c["stoch"], c["deter"]
        self.embed = mlp([obs_dim, H, H], nn.ELU)
        self.img_in = nn.Sequential(nn.Linear(Z + act_dim, H), nn.ELU())
        self.gru = nn.GRUCell(H, D)
        self.prior_net = mlp([D, H, 2 * Z], nn.ELU)
        self.post_net = mlp([D + H, H, 2 * Z], nn.ELU)
        self.decoder = mlp([D + Z, H, H, obs_dim], nn.ELU)

    @staticmethod
    def _gaussian(params: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, std = params.chunk(2, dim=-1)
        return mean, F.softplus(std) + 0.1

    def _posterior(self, h: th.Tensor, s: th.Tensor):
        return self._gaussian(self.post_net(th.cat([h, self.embed(s)], dim=-1)))

    def _decode(self, h: th.Tensor, z: th.Tensor) -> th.Tensor:
        return self.decoder(th.cat([h, z], dim=-1))

    def _forecast_normalized(self, s: th.Tensor, a: th.Tensor, r: th.Tensor, mask: th.Tensor) -> th.Tensor:
        h = s.new_zeros(s.shape[0], self.config["deter"])
        z, _ = self._posterior(h, s)  # the observed state is the last one the model can condition on
        out = []
        for i in range(a.shape[1]):
            h = self.gru(self.img_in(th.cat([z, a[:, i]], dim=-1)), h)
            z, _ = self._gaussian(self.prior_net(h))  # open loop: the prior's mean
            out.append(self._decode(h, z))
        return th.stack(out, dim=1)

    def loss(self, batch: dict[str, th.Tensor]) -> th.Tensor:
        states = self.normalize_states(batch["states"])
        a = (batch["actions"] - self.act_mean) / self.act_std
        mask = batch["mask"]
        h = states.new_zeros(states.shape[0], self.config["deter"])
        mean, std = self._posterior(h, states[:, 0])
        z = mean + std * th.randn_like(std)
        recon = [((self._decode(h, z) - states[:, 0]) ** 2).mean(-1)]
        kls = []
        for i in range(a.shape[1]):
            h = self.gru(self.img_in(th.cat([z, a[:, i]], dim=-1)), h)
            prior = th.distributions.Normal(*self._gaussian(self.prior_net(h)))
            post_mean, post_std = self._posterior(h, states[:, i + 1])
            z = post_mean + post_std * th.randn_like(post_std)
            recon.append(((self._decode(h, z) - states[:, i + 1]) ** 2).mean(-1))
            kl = th.distributions.kl_divergence(th.distributions.Normal(post_mean, post_std), prior).sum(-1)
            kls.append(kl.clamp_min(self.config["free_nats"]))
        full_mask = th.cat([th.ones_like(mask[:, :1]), mask], dim=1)
        return masked_mean(th.stack(recon, 1), full_mask) + self.config["kl_scale"] * masked_mean(
            th.stack(kls, 1), mask
        )


@checkpointable
class AutoregressiveTransformer(BeliefModel):
    """D-SAC-like causal transformer over (s_j, a_j) tokens, rolled out on its own predictions.

    The same size and learning rate as DFBT's defaults, so the two transformers compare fairly.

    Example:
        >>> import torch as th
        >>> from sb3_dfbt.belief import AutoregressiveTransformer
        >>> belief = AutoregressiveTransformer(obs_dim=3, act_dim=1, horizon=8, d_model=16, n_layers=1)
        >>> belief.forecast(th.zeros(1, 3), th.zeros(1, 4, 1), th.zeros(1, 4), th.ones(1, 4)).shape
        torch.Size([1, 4, 3])
    """

    config_spec = {
        "d_model": ConfigKey(64, "width of every token and layer", 1, 8192),
        "n_layers": ConfigKey(2, "causal transformer blocks", 1, 64),
        "n_heads": ConfigKey(4, "attention heads (must divide d_model)", 1, 256),
        "ff_mult": ConfigKey(4, "feed-forward width as a multiple of d_model", 1, 16),
        "dropout": ConfigKey(0.0, "attention, residual and hidden dropout", 0.0, 0.9),
    }
    default_lr = 2e-3

    def __init__(self, obs_dim: int, act_dim: int, horizon: int, **config: Any):
        super().__init__(obs_dim, act_dim, horizon, **config)
        c = self.config
        d = c["d_model"]
        self.state_in = nn.Linear(obs_dim, d)
        self.action_in = nn.Linear(act_dim, d, bias=False)
        self.position = nn.Parameter(th.randn(horizon, d) * 0.02)
        self.blocks = nn.ModuleList(
            CausalBlock(d, c["n_heads"], c["dropout"], c["ff_mult"]) for _ in range(c["n_layers"])
        )
        self.ln_out = nn.LayerNorm(d)
        self.head = nn.Linear(d, obs_dim)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def _next_states(self, states: th.Tensor, a: th.Tensor) -> th.Tensor:
        """Token j = (s_j, a_j); output j is ŝ_{j+1} = s_j + g(tokens 0..j)."""
        x = self.state_in(states) + self.action_in(a) + self.position[: a.shape[1]]
        for block in self.blocks:
            x = block(x)
        return states + self.head(self.ln_out(x))

    def _forecast_normalized(self, s: th.Tensor, a: th.Tensor, r: th.Tensor, mask: th.Tensor) -> th.Tensor:
        states = s[:, None]
        for j in range(a.shape[1]):  # each step feeds the model its own previous predictions
            nxt = self._next_states(states, a[:, : j + 1])[:, -1:]
            states = th.cat([states, nxt], dim=1)
        return states[:, 1:]

    def loss(self, batch: dict[str, th.Tensor]) -> th.Tensor:
        states = self.normalize_states(batch["states"])
        a = (batch["actions"] - self.act_mean) / self.act_std
        pred = self._next_states(states[:, :-1], a)  # teacher forcing: true states as inputs
        return masked_mean(((pred - states[:, 1:]) ** 2).mean(-1), batch["mask"])

"""The belief interface every model implements (see DESIGN.md, "Belief models").

A belief reads the delayed observation x_t (the observed state s_k and the window of actions
and rewards since) and forecasts s_{k+1}, ..., s_{k+L}. Models work in normalised units:
states, actions and rewards are standardised with the dataset's statistics, which live in
buffers so that they travel with the weights in every checkpoint.
"""

from __future__ import annotations

import os
from typing import Any, ClassVar

import torch
from torch import nn

from sb3_dfbt.data.windows import NormStats


class BeliefModel(nn.Module):
    """Base class: ``Model(obs_dim, act_dim, horizon, **config)`` and ``forecast(...)``."""

    default_config: ClassVar[dict[str, Any]] = {}
    #: Window length the model trains on; None means its full horizon.
    train_length: ClassVar[int | None] = None
    #: Train on windows of random length (constant tokens per batch) rather than full ones.
    random_lengths: ClassVar[bool] = False
    #: Peak learning rate ``train_belief`` uses unless told otherwise.
    default_lr: ClassVar[float] = 1e-3

    def __init__(self, obs_dim: int, act_dim: int, horizon: int, **config: Any):
        super().__init__()
        unknown = sorted(set(config) - set(self.default_config))
        if unknown:
            raise TypeError(
                f"{type(self).__name__} got unknown config {unknown}; it accepts {sorted(self.default_config)}"
            )
        for name, value in (("obs_dim", obs_dim), ("act_dim", act_dim), ("horizon", horizon)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}={value!r} must be an int >= 1")
        self.obs_dim, self.act_dim, self.horizon = obs_dim, act_dim, horizon
        self.config: dict[str, Any] = {**self.default_config, **config}
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("act_mean", torch.zeros(act_dim))
        self.register_buffer("act_std", torch.ones(act_dim))
        self.register_buffer("rew_mean", torch.zeros(()))
        self.register_buffer("rew_std", torch.ones(()))

    # -- normalisation ------------------------------------------------------------------------
    def set_normalization(self, stats: NormStats) -> None:
        for name in ("obs_mean", "obs_std", "act_mean", "act_std", "rew_mean", "rew_std"):
            getattr(self, name).copy_(torch.as_tensor(getattr(stats, name), dtype=torch.float32))

    def normalize_inputs(
        self, observation: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return (
            (observation - self.obs_mean) / self.obs_std,
            (actions - self.act_mean) / self.act_std,
            (rewards - self.rew_mean) / self.rew_std,
        )

    def normalize_states(self, states: torch.Tensor) -> torch.Tensor:
        return (states - self.obs_mean) / self.obs_std

    # -- the public interface -----------------------------------------------------------------
    def forecast(
        self, observation: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """Forecasts (B, L, obs_dim): row i is ŝ_{k+i+1}, for windows of any length L <= horizon."""
        B, L = actions.shape[:2]
        if observation.shape != (B, self.obs_dim) or actions.shape[2:] != (self.act_dim,):
            raise ValueError(
                f"{type(self).__name__} expects observation (B, {self.obs_dim}) and actions (B, L, {self.act_dim}); "
                f"got {tuple(observation.shape)} and {tuple(actions.shape)}"
            )
        if rewards.shape != (B, L) or mask.shape != (B, L):
            raise ValueError(f"rewards and mask must be (B, L) = ({B}, {L}); got {tuple(rewards.shape)}, {tuple(mask.shape)}")
        if L > self.horizon:
            raise ValueError(f"window length {L} exceeds this belief's horizon {self.horizon}; train one with a larger horizon")
        if L == 0:
            return observation.new_zeros(B, 0, self.obs_dim)
        s, a, r = self.normalize_inputs(observation, actions, rewards)
        return self._forecast_normalized(s, a, r, mask) * self.obs_std + self.obs_mean

    def _forecast_normalized(self, s: torch.Tensor, a: torch.Tensor, r: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The model's own training objective on a batch of windows (normalised units)."""
        raise NotImplementedError

    def forecast_mse(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Mean squared forecast error over valid rows, in normalised units: the common yardstick."""
        from sb3_dfbt.belief.layers import masked_mean

        pred = self.forecast(batch["observation"], batch["actions"], batch["rewards"], batch["mask"])
        err = ((self.normalize_states(pred) - self.normalize_states(batch["targets"])) ** 2).mean(-1)
        return masked_mean(err, batch["mask"])

    def save(self, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> None:
        """Write a checkpoint (config, weights, normalisation, versions) atomically."""
        from sb3_dfbt.belief.checkpoint import save_belief

        save_belief(self, path, metadata)

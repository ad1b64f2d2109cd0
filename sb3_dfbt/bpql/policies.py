"""BPQL's policy: SAC's actor on the flattened augmented state, the critic on the observed state."""

from __future__ import annotations

from typing import Any

from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.sac.policies import ContinuousCritic, SACPolicy


class BPQLPolicy(SACPolicy):
    """:class:`~stable_baselines3.sac.policies.SACPolicy` whose critic reads ``critic_observation_space``.

    The actor sees what the agent has (the augmented state x_t); the critic is delay-free and
    sees the observed state s, a slice of x_t.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        critic_observation_space: spaces.Box | None = None,
        **kwargs: Any,
    ):
        if critic_observation_space is None:
            raise ValueError("BPQLPolicy needs critic_observation_space (BPQL passes the env's state space)")
        if kwargs.get("share_features_extractor"):
            raise ValueError("BPQLPolicy cannot share the features extractor: actor and critic read different spaces")
        self.critic_observation_space = critic_observation_space
        super().__init__(observation_space, action_space, lr_schedule, **{**kwargs, "share_features_extractor": False})

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> ContinuousCritic:
        extractor = FlattenExtractor(self.critic_observation_space)
        kwargs: dict[str, Any] = {
            **self.critic_kwargs,
            "observation_space": self.critic_observation_space,
            "features_extractor": extractor,
            "features_dim": extractor.features_dim,
        }
        return ContinuousCritic(**kwargs).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "critic_observation_space": self.critic_observation_space}


MlpPolicy = BPQLPolicy

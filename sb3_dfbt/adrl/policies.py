"""ADRL's policy: BPQL's (actor on the augmented state, critic on the state) plus an auxiliary actor on the state."""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.sac.policies import Actor

from sb3_dfbt.bpql.policies import BPQLPolicy


class ADRLPolicy(BPQLPolicy):
    """:class:`~sb3_dfbt.bpql.BPQLPolicy` with ``aux_actor``: π_aux(a | s), on the critic's (auxiliary) state.

    ``actor`` is the policy the agent acts with, π(a | x) on the augmented state; ``aux_actor``
    lives in the short-delayed auxiliary task and only feeds the critic's bootstrap.
    """

    aux_actor: Actor

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        extractor = FlattenExtractor(self.critic_observation_space)
        kwargs: dict[str, Any] = {
            **self.actor_kwargs,
            "observation_space": self.critic_observation_space,
            "features_extractor": extractor,
            "features_dim": extractor.features_dim,
        }
        self.aux_actor = Actor(**kwargs).to(self.device)
        # SB3 types optimizer_class as the bare Optimizer, which takes no lr (SACPolicy's own call ignores it too).
        self.aux_actor.optimizer = self.optimizer_class(
            self.aux_actor.parameters(),
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **self.optimizer_kwargs,
        )

    def set_training_mode(self, mode: bool) -> None:
        super().set_training_mode(mode)
        self.aux_actor.set_training_mode(mode)


MlpPolicy = ADRLPolicy

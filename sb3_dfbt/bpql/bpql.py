"""BPQL (Kim et al., NeurIPS 2023): a delay-free critic on delivered states, 1-step, with the
actor on the augmented state x_t (the delayed state and the actions since).

Every delivered state s_j gives one transition, paired with the augmented state x_{j+1} the
agent had at time j+1 (``actor_input="acted"`` of :mod:`sb3_dfbt.common.transitions`):

    Q(s_j, a_j) ← r_j + γ (1 − done) [min Q̄(s_{j+1}, a') − α log π(a'|x_{j+1})],  a' ~ π(·|x_{j+1})
    actor: minimise (1 − done) (α log π(a|x_{j+1}) − min Q(s_{j+1}, a)),  a ~ π(·|x_{j+1})

It shares this machinery with DFBT-SAC (:mod:`sb3_dfbt.common.delay_free`); only the actor's
input differs.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_dfbt.bpql.policies import BPQLPolicy
from sb3_dfbt.common.delay_free import DelayFreeCriticSAC, check_delayed_env
from sb3_dfbt.wrappers.delay import DelayedObservation, flat_observation_space, flatten_delayed_observation


class FlattenDelayedObservation(gym.ObservationWrapper):
    """Flatten a Dict :class:`DelayedObservation` like ``flatten=True`` does, keeping its infos."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        delayed = env if isinstance(env, DelayedObservation) else None
        if delayed is None or delayed.flatten:
            raise TypeError("FlattenDelayedObservation wraps a Dict DelayedObservation")
        self.observation_space = flat_observation_space(delayed.dict_observation_space)

    def observation(self, observation):
        return flatten_delayed_observation(observation)


class BPQL(DelayFreeCriticSAC):
    """BPQL: ``BPQL("MlpPolicy", DelayedObservation(env, delay))``.

    :param env: a Dict ``DelayedObservation`` (flattened here for the actor), or an env / VecEnv
        built with ``DelayedObservation(..., flatten=True)``.
    :param kwargs: everything else goes to :class:`~stable_baselines3.SAC`.

    Example:
        >>> import gymnasium as gym
        >>> from sb3_dfbt import BPQL, DelayedObservation
        >>> model = BPQL("MlpPolicy", DelayedObservation(gym.make("Pendulum-v1"), 4), learning_starts=50).learn(100)
        >>> model.predict(model.env.reset())[0].shape
        (1, 1)
    """

    policy_aliases: ClassVar[dict] = {"MlpPolicy": BPQLPolicy}
    actor_input = "acted"

    def __init__(self, policy, env, **kwargs: Any):
        n_steps = kwargs.pop("n_steps", 1)
        if type(n_steps) is not int or n_steps != 1:
            raise ValueError(f"n_steps={n_steps!r}: BPQL is a 1-step method; use DFBTSAC (or ADRL) for n-step targets")
        self._init_augmented(policy, env, n_steps=1, **kwargs)

    def _init_augmented(self, policy, env, n_steps: int, **kwargs: Any) -> None:
        """Everything but the choice of N: the flat augmented-state env and the critic's state space."""
        env = self._flat(env)
        if hasattr(env, "get_attr") and isinstance(env.observation_space, spaces.Dict):
            raise ValueError(
                "BPQL got a VecEnv of Dict DelayedObservation envs: build them with DelayedObservation(..., "
                "flatten=True) "
                "(with rl-zoo3: `env_kwargs: {flatten: true}` in the config), or pass one Dict env, which BPQL flattens"
            )
        if isinstance(env, gym.Env) or hasattr(env, "get_attr"):
            check_delayed_env(env if hasattr(env, "get_attr") else _AsVec(env), "BPQL", need_forecast=False)
            state_space = _state_space(env)
            policy_kwargs = {**(kwargs.pop("policy_kwargs", None) or {}), "critic_observation_space": state_space}
        else:
            policy_kwargs = kwargs.pop("policy_kwargs", None)  # loading: the saved policy kwargs come back
        DelayFreeCriticSAC.__init__(self, policy, env, n_steps=n_steps, policy_kwargs=policy_kwargs, **kwargs)

    def _critic_space(self) -> spaces.Box:
        return self.policy_kwargs["critic_observation_space"]

    def _critic_state(self, obs, i: int) -> np.ndarray:
        return np.asarray(obs[i][: self._critic_space().shape[0]])  # the layout starts with s_{t-d_t}

    def _actor_input(self, obs, i: int) -> np.ndarray:
        return np.asarray(obs[i])

    @staticmethod
    def _flat(env):
        if isinstance(env, gym.Env) and isinstance(env.observation_space, spaces.Dict):
            return FlattenDelayedObservation(env)
        return env

    @classmethod
    def load(cls, path, env=None, **kwargs):
        return super().load(path, env=cls._flat(env), **kwargs)

    def set_env(self, env, force_reset: bool = True) -> None:
        super().set_env(self._flat(env), force_reset)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = False):
        """Also accepts the Dict observation of ``DelayedObservation`` (flattened as the actor expects)."""
        if isinstance(observation, dict):
            observation = flatten_delayed_observation(observation)
        return super().predict(observation, state, episode_start, deterministic)


class _AsVec:
    """Just enough of the VecEnv interface to check a single env."""

    def __init__(self, env: gym.Env):
        self.env = env

    def has_attr(self, name: str) -> bool:
        try:
            self.env.get_wrapper_attr(name)
            return True
        except AttributeError:
            return False

    def get_attr(self, name: str):
        return [self.env.get_wrapper_attr(name)]


def _state_space(env) -> spaces.Box:
    getter = env.get_attr if hasattr(env, "get_attr") else _AsVec(env).get_attr
    dict_space = getter("dict_observation_space")[0]
    space = dict_space["observation"]
    if len(space.shape) != 1:
        raise TypeError(f"BPQL's critic reads flat states; the observation space has shape {space.shape}")
    return spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)

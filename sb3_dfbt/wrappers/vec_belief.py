"""Belief states for a whole VecEnv: one batched belief call per step."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from sb3_dfbt.wrappers.belief import check_belief_env, forecast_batch, resolve_belief
from sb3_dfbt.wrappers.registration import spec_base_id


def _env_ids(venv: VecEnv) -> list[str | None]:
    """The task id of each env (the base id under a delayed id; None for an env without a spec)."""
    return [spec_base_id(spec) for spec in venv.get_attr("spec")]


class VecBeliefObservation(VecEnvWrapper):
    """:class:`BeliefObservation` for a whole VecEnv: one batched belief call per step.

    Wraps a VecEnv of (Dict) :class:`DelayedObservation` envs. A causal belief's forecast i
    does not depend on later rows, so every env's window is forecast at full length in one
    batch and env i takes row d_i. Infos carry ``"forecast"`` and ``"delayed_observation"``
    as with the single-env wrapper; at an episode's end ``"terminal_observation"`` becomes
    the belief state of the last x_T.

    :param venv: a VecEnv of Dict :class:`DelayedObservation` envs.
    :param belief: a belief model, or the path of a belief checkpoint.
    :param device: torch device for the belief, ``"auto"`` picks CUDA when available.
    :param allow_env_mismatch: use a belief whose checkpoint records another env than the envs'
        (refused by default, naming both; see :class:`BeliefObservation`). Envs without a spec, or a
        belief with no recorded env id, are never refused for this.
    """

    def __init__(self, venv: VecEnv, belief: Any, device: str = "auto", *, allow_env_mismatch: bool = False) -> None:
        dict_space = venv.get_attr("dict_observation_space")[0]
        if venv.get_attr("flatten")[0] or not isinstance(venv.observation_space, gym.spaces.Dict):
            raise TypeError("VecBeliefObservation needs Dict DelayedObservation envs (flatten=False)")
        base_space = dict_space["observation"]
        act_dim, horizon = int(venv.get_attr("act_dim")[0]), int(max(venv.get_attr("window_length")))
        action_delay = max(venv.get_attr("action_delay"))
        self.belief, self.device, self.belief_path = resolve_belief(
            belief, base_space.shape[0], act_dim, horizon, device, action_delay=action_delay
        )
        for env_id in sorted({env_id for env_id in _env_ids(venv) if env_id is not None}):
            check_belief_env(self.belief, env_id, horizon, self.belief_path, allow_env_mismatch, action_delay)
        super().__init__(venv, observation_space=base_space)

    def _forecast(self, x: dict[str, np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
        states, forecasts = forecast_batch(self.belief, x, self.device)
        return states.astype(self.observation_space.dtype), forecasts

    def reset(self):
        x = self.venv.reset()
        states, forecasts = self._forecast(x)
        for i, info in enumerate(self.reset_infos):
            info["forecast"], info["delayed_observation"] = forecasts[i], {k: v[i] for k, v in x.items()}
        return states

    def step_wait(self):
        x, rewards, dones, infos = self.venv.step_wait()
        states, forecasts = self._forecast(x)
        ended = [i for i, done in enumerate(dones) if done]
        if ended:
            last = {k: np.stack([infos[i]["terminal_observation"][k] for i in ended]) for k in x}
            last_states, last_forecasts = self._forecast(last)
        for i, info in enumerate(infos):
            if dones[i]:
                j = ended.index(i)
                info["forecast"], info["delayed_observation"] = last_forecasts[j], info["terminal_observation"]
                info["terminal_observation"] = last_states[j]
            else:
                info["forecast"], info["delayed_observation"] = forecasts[i], {k: v[i] for k, v in x.items()}
        return states, rewards, dones, infos

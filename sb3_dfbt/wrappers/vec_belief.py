"""Belief states for a whole VecEnv: one batched belief call per step."""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper


class VecBeliefObservation(VecEnvWrapper):
    """:class:`BeliefObservation` for a whole VecEnv: one batched belief call per step.

    Wraps a VecEnv of (Dict) :class:`DelayedObservation` envs. A causal belief's forecast i
    does not depend on later rows, so every env's window is forecast at full length in one
    batch and env i takes row d_i. Infos carry ``"forecast"`` and ``"delayed_observation"``
    as with the single-env wrapper; at an episode's end ``"terminal_observation"`` becomes
    the belief state of the last x_T.
    """

    def __init__(self, venv, belief: Any, device: str = "auto"):
        import torch

        from sb3_dfbt.belief import load_belief
        from sb3_dfbt.belief.base import BeliefModel

        dict_space = venv.get_attr("dict_observation_space")[0]
        if venv.get_attr("flatten")[0] or not isinstance(venv.observation_space, gym.spaces.Dict):
            raise TypeError("VecBeliefObservation needs Dict DelayedObservation envs (flatten=False)")
        base_space = dict_space["observation"]
        obs_dim, act_dim, horizon = base_space.shape[0], int(venv.get_attr("act_dim")[0]), int(max(venv.get_attr("horizon")))
        self.device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device)
        self.belief_path = str(belief) if isinstance(belief, (str, os.PathLike)) else None
        if isinstance(belief, (str, os.PathLike)):
            belief = load_belief(belief, obs_dim=obs_dim, act_dim=act_dim, min_horizon=horizon, device=self.device)
        elif not isinstance(belief, BeliefModel):
            raise TypeError(f"belief must be a sb3_dfbt belief model or a checkpoint path, got {type(belief).__name__}")
        if (belief.obs_dim, belief.act_dim) != (obs_dim, act_dim) or belief.horizon < horizon:
            raise ValueError(
                f"the belief (obs_dim={belief.obs_dim}, act_dim={belief.act_dim}, horizon={belief.horizon}) does not fit the env "
                f"(obs_dim={obs_dim}, act_dim={act_dim}, max delay {horizon}): pretrain one with --horizon {horizon} on this env's data"
            )
        self.belief = belief.to(self.device).eval()
        super().__init__(venv, observation_space=base_space)

    def _forecast(self, x: dict[str, np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
        import torch

        delays = np.rint(x["delay"][:, 0]).astype(int)
        states = np.asarray(x["observation"], dtype=np.float32).copy()
        forecasts = [np.zeros((0, self.belief.obs_dim), np.float32) for _ in delays]
        L = int(delays.max(initial=0))
        if L > 0:
            with torch.inference_mode():
                t = {k: torch.as_tensor(np.asarray(x[k]), dtype=torch.float32, device=self.device) for k in ("observation", "actions", "rewards", "mask")}
                out = self.belief.forecast(t["observation"], t["actions"][:, :L], t["rewards"][:, :L], t["mask"][:, :L]).cpu().numpy()
            for i, d in enumerate(delays):
                if d > 0:
                    forecasts[i] = out[i, :d]
                    states[i] = out[i, d - 1]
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

"""What the tests share: the counter env, an exact belief for it, env builders and the buffer-row check.

The counter env's state is its step index, so every timing rule can be checked exactly: a
window row names its step, and a buffer row says which states it used.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces

from sb3_dfbt import BeliefObservation, DelayedObservation
from sb3_dfbt.belief import DFBT
from sb3_dfbt.belief.base import BeliefModel
from sb3_dfbt.data import Episode


def action_for(k: int) -> np.ndarray:
    """The action the tests take at step k: it encodes k, so a window row names its step."""
    return np.array([k, -k - 0.5], dtype=np.float32)


def reward_for(k: int) -> float:
    """The counter env's reward for the transition s_k -> s_{k+1}."""
    return 100.0 + k


class CounterEnv(gym.Env):
    """s_k = [k]; the reward of step k is ``reward_for(k)``; terminates after ``length`` steps."""

    metadata = {"render_modes": []}

    def __init__(self, length: int = 50, terminate: bool = True):
        self.length = length
        self.terminate = terminate
        self.observation_space = spaces.Box(-1.0, 1e6, (1,), np.float32)
        self.action_space = spaces.Box(-1e6, 1e6, (2,), np.float32)
        self.stepped_after_end = False

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        self.done = False
        return np.array([0.0], dtype=np.float32), {}

    def step(self, action):
        if self.done:
            self.stepped_after_end = True
        reward = reward_for(self.k)
        self.k += 1
        self.done = self.k >= self.length
        return np.array([self.k], dtype=np.float32), reward, self.done and self.terminate, False, {}


class CountingBelief(BeliefModel):
    """Knows the counter env exactly: forecast i of a window starting at s_k is k + i + 1."""

    def _forecast_normalized(self, s, a, r, mask):
        steps = th.arange(1, a.shape[1] + 1, dtype=s.dtype)
        return s[:, None, :] + steps[None, :, None]


BELIEF = dict(d_model=16, n_layers=1, n_heads=2)


def belief_env(delay=4, arrival="ordered", horizon=8, env_id="Pendulum-v1"):
    return BeliefObservation(
        DelayedObservation(gym.make(env_id), delay, arrival=arrival), DFBT(3, 1, horizon, **BELIEF)
    )


def counter_env_with_belief(delay, arrival="ordered", length=60):
    env = DelayedObservation(CounterEnv(length=length), delay, arrival=arrival)
    return BeliefObservation(env, CountingBelief(1, 2, horizon=env.horizon))


def check_rows(buf, gamma, N, length, H):
    """On the counter env s_k = k, so each row says which states it used; return the start indices."""
    size = buf.size()
    k = buf.observations[:size, 0].astype(int)
    n = (buf.next_observations[:size, 0] - buf.observations[:size, 0]).astype(int)
    assert np.all((n >= 1) & (n <= min(N, H)))
    np.testing.assert_allclose(buf.discounts[:size, 0], gamma**n, rtol=1e-6)
    expected = [sum(gamma**i * reward_for(kk + i) for i in range(nn)) for kk, nn in zip(k, n, strict=True)]
    np.testing.assert_allclose(buf.rewards[:size, 0], expected, rtol=1e-5)
    np.testing.assert_array_equal(buf.next_actor_inputs[:size, 0], k + n)  # forecast n of an exact belief / ŝ_{k+n}
    np.testing.assert_array_equal(buf.dones[:size, 0] == 1, k + n == length)  # termination only at the end
    return k


def random_episodes(n=6, length=30, seed=0, obs_dim=3, act_dim=1):
    rng = np.random.default_rng(seed)
    return [
        Episode(rng.normal(size=(length + 1, obs_dim)), rng.uniform(-1, 1, (length, act_dim)), rng.normal(size=length))
        for _ in range(n)
    ]


BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str) -> ModuleType:
    """A script of ``benchmarks/`` imported as a module (pytest puts ``benchmarks/`` on sys.path: pyproject.toml)."""
    return importlib.import_module(name)


def touch_then_sleep(path: str, seconds: float) -> None:
    """A pool task for the tests: says it has started (``path``), then works for ``seconds``."""
    import time

    Path(path).touch()
    time.sleep(seconds)

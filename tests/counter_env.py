"""A tiny env whose state is its step index, so every timing rule can be checked exactly."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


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

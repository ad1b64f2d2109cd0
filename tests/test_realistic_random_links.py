"""The real DelayedObservation feeding the real transition builder on random links: each row checked against the truth.

The hand-computed tests pin each rule on a chosen pattern; this one draws many links (every delay process, both
arrival modes, loss, action delays, N and the mixture rows, terminated and truncated ends) and checks what
must hold on any of them. The env is a counter whose reward names its step and the action applied there
(r_k = k + 10·a_k), so a row's reward sum says which steps and which applied actions it covered.
"""

from __future__ import annotations

import random

import gymnasium as gym
import numpy as np
import pytest

from sb3_dfbt import DelayedObservation
from sb3_dfbt.common.transitions import DelayedTransitionBuilder

GAMMA = 0.5
PROCESSES = (
    4,
    (1, 8),
    {"gamma": {"mean": 4, "shape": 2, "max": 12}},
    {"lognormal": {"median": 3, "sigma": 1, "max": 10}},
    {"empirical": {"probabilities": [0.1, 0.2, 0.3, 0.4]}},
    {"trace": {"latencies": [1, 5, 2, 9, 0, 3], "max": 9}},
    {"bursty": {"good": [1, 2], "bad": [4, 10], "p_good_to_bad": 0.2, "p_bad_to_good": 0.3, "loss_bad": 0.5}},
)


class AppliedCounter(gym.Env):
    """s_k = [k]; r_k = k + 10·a_k (the action as applied); ends after ``length`` steps, terminated or truncated."""

    observation_space = gym.spaces.Box(-1.0, 1e6, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, length: int, terminate: bool):
        self.length, self.terminate = length, terminate

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        reward = self.k + 10.0 * float(action[0])
        self.k += 1
        end = self.k >= self.length
        return np.array([self.k], np.float32), reward, end and self.terminate, end and not self.terminate, {}


def one_episode(case: int) -> None:
    rng = random.Random(case)
    process, arrival = rng.choice(PROCESSES), rng.choice(["ordered", "independent"])
    loss, kappa, length = rng.choice([0.0, 0.1, 0.4]), rng.choice([0, 1, 3]), rng.choice([2, 5, 30, 60])
    n_max, correction, terminate = rng.choice([1, 3, 8]), rng.choice([None, "mixture"]), rng.random() < 0.5
    env = DelayedObservation(AppliedCounter(length, terminate), process, arrival=arrival, loss=loss, action_delay=kappa)
    window = env.horizon + kappa  # the belief's horizon DFBT-SAC builds with
    builder = DelayedTransitionBuilder(n_max, GAMMA, window, "acted", n_step_correction=correction)
    obs, _ = env.reset(seed=case)
    builder.start(obs["observation"], np.array([0.0]))
    chosen, applied, rewards, delivered, lost, rows = [], {}, {}, {0: 0}, set(), []
    t, terminated = 0, False
    while True:
        action = np.array([rng.uniform(-1, 1)], np.float32)
        chosen.append(float(action[0]))
        obs, reward, terminated, truncated, info = env.step(action)
        # The env applied at t the action chosen at t − κ (the zero initial action before κ).
        applied[t] = float(info["applied_action"][0])
        assert applied[t] == (chosen[t - kappa] if t >= kappa else 0.0), (case, t)
        rewards[t], t = reward, t + 1
        delivered.update({int(i): t for i in info["arrived_indices"]})
        lost.update(int(i) for i in info["lost_indices"])
        end = terminated or truncated
        if end:
            delivered.update({int(i): t for i in info["pending_indices"]})
        for row in builder.step(info["applied_action"], reward, info, np.array([float(t)]), terminated, truncated):
            j, n = row.index, row.n
            rows.append((j, n))
            assert float(row.observation[0]) == j and j in delivered and j not in lost, (case, j)
            assert row.action[0] == pytest.approx(applied[j]), (case, j)
            assert row.reward == pytest.approx(sum(GAMMA**i * rewards[j + i] for i in range(n))), (case, j, n)
            assert row.discount == pytest.approx(GAMMA**n) and 1 <= n <= n_max and j + n <= t
            assert row.done == (terminated and j + n == t), (case, j, n)
            if not (row.done and j + n in lost):  # a terminal s_T is never bootstrapped on, even when lost
                # causal: its bootstrap state had been delivered by the step that emitted it
                assert float(row.next_observation[0]) == j + n and delivered.get(j + n, t + 1) <= t, (case, j, n)
        if end:
            break
    assert set(delivered) | lost == set(range(t + 1)) and not set(delivered) & lost
    starts: dict[int, list[int]] = {}
    for j, n in rows:
        starts.setdefault(j, []).append(n)
    for j, latency in ((j, at - j) for j, at in delivered.items() if j < t):
        n = max(1, min(n_max, latency, window))  # the row's n before any fallback
        reachable = [m for m in range(1, n + 1) if j + m in delivered or (terminated and j + m == t)]
        if correction is None:  # one row per delivered state, at the largest delivered n' ≤ n, or dropped
            assert starts.get(j, [None]) == [max(reachable, default=None)], (case, j, n)
        else:  # a row for each n' ≤ n whose bootstrap state was delivered
            assert sorted(starts.get(j, [])) == reachable, (case, j, n)
    n_rows_missing = sum(
        max(1, min(n_max, at - j, window)) - len(starts.get(j, [])) for j, at in delivered.items() if j < t
    )
    assert builder.n_dropped == (n_rows_missing if correction else sum(j not in starts for j in delivered if j < t))


@pytest.mark.parametrize("block", range(4))
def test_rows_are_exact_and_causal_on_random_links(block):
    for case in range(block * 150, (block + 1) * 150):
        one_episode(case)

"""``sb3-dfbt demo``: delayed rollouts and a short A-SAC run, summarised in one table.

This is the foundation's demo: it exercises :class:`DelayedObservation` end to end (constant
and stochastic delays, both arrival modes, delivery bookkeeping) and trains plain SB3 SAC on
the flattened augmented state (A-SAC). Later stages of the pipeline (belief pretraining,
DFBT-SAC) extend it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from sb3_dfbt.evaluation import EVAL_SEED_OFFSET
from sb3_dfbt.wrappers import DelayedObservation

SETTINGS: list[tuple[str, int | tuple[int, int], str]] = [
    ("Δ=4", 4, "ordered"),
    ("Δ=8", 8, "ordered"),
    ("U(1,8) ordered", (1, 8), "ordered"),
    ("U(1,8) independent", (1, 8), "independent"),
]


@dataclass
class RolloutSummary:
    setting: str
    policy: str
    episodes: int
    mean_return: float
    std_return: float
    mean_delay: float
    max_delay: int
    regressions: int
    pending_at_end: float


def rollout(
    env: DelayedObservation, policy: Callable[[object], np.ndarray], episodes: int, seed: int, setting: str, name: str
) -> RolloutSummary:
    """Run ``episodes`` episodes with ``policy(obs) -> action`` and summarise returns and delays.

    Also checks the delivery bookkeeping: every state of an episode arrives or is pending, once.
    """
    returns, delays, pending, regressions = [], [], [], 0
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        env.action_space.seed(seed + ep)
        delivered = list(info["arrived_indices"])
        last_index, total, steps, done = info["observed_index"], 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            total, steps, done = total + float(reward), steps + 1, terminated or truncated
            delays.append(info["delay"])
            regressions += int(info["observed_index"] < last_index)
            last_index = info["observed_index"]
            delivered.extend(info["arrived_indices"])
        delivered.extend(info["pending_indices"])
        if sorted(delivered) != list(range(steps + 1)):
            raise AssertionError(f"{setting}: a state was lost or delivered twice in episode {ep}")
        pending.append(len(info["pending_indices"]))
        returns.append(total)
    return RolloutSummary(
        setting=setting,
        policy=name,
        episodes=episodes,
        mean_return=float(np.mean(returns)),
        std_return=float(np.std(returns)),
        mean_delay=float(np.mean(delays)),
        max_delay=int(np.max(delays)),
        regressions=regressions,
        pending_at_end=float(np.mean(pending)),
    )


def run_demo(
    env_id: str = "Pendulum-v1", episodes: int = 5, train_steps: int = 10_000, seed: int = 0
) -> list[RolloutSummary]:
    """Random rollouts under four delay settings, then A-SAC at Δ=4 for ``train_steps`` steps."""
    from rich.console import Console
    from rich.table import Table

    console = Console(width=None if Console().is_terminal else 120)
    rows: list[RolloutSummary] = []
    for setting, delay, arrival in SETTINGS:
        env = DelayedObservation(gym.make(env_id), delay, arrival=arrival)
        rows.append(rollout(env, lambda _obs, e=env: e.action_space.sample(), episodes, seed + EVAL_SEED_OFFSET, setting, "uniform random"))

    if train_steps > 0:
        from stable_baselines3 import SAC

        train_env = DelayedObservation(gym.make(env_id), 4, flatten=True)
        console.print(f"Training A-SAC (SAC on the flattened augmented state) on {env_id}, Δ=4, {train_steps} steps")
        start = time.perf_counter()
        model = SAC("MlpPolicy", train_env, seed=seed, learning_starts=min(1000, train_steps // 2), verbose=0)
        model.learn(train_steps, progress_bar=True)
        elapsed = time.perf_counter() - start
        eval_env = DelayedObservation(gym.make(env_id), 4, flatten=True)
        policy = lambda obs: model.predict(obs, deterministic=True)[0]  # noqa: E731
        rows.append(rollout(eval_env, policy, episodes, seed + EVAL_SEED_OFFSET, "Δ=4", f"A-SAC {train_steps} steps"))
        console.print(f"A-SAC trained in {elapsed:.0f} s ({train_steps / elapsed:.0f} steps/s)")

    table = Table(title=f"Delayed {env_id}: {episodes} evaluation episodes per row (seeds {seed + EVAL_SEED_OFFSET}+)")
    for column in ("setting", "policy", "return", "mean d_t", "max d_t", "index regressions", "pending at end"):
        table.add_column(column, justify="left" if column in ("setting", "policy") else "right")
    for r in rows:
        table.add_row(
            r.setting,
            r.policy,
            f"{r.mean_return:.1f} ± {r.std_return:.1f}",
            f"{r.mean_delay:.2f}",
            str(r.max_delay),
            str(r.regressions),
            f"{r.pending_at_end:.1f}",
        )
    console.print(table)
    return rows

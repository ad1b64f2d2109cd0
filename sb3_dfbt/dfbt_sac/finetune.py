"""Online fine-tuning of the belief on delivered trajectories (the paper's offline + fine-tune).

Every state of an episode is known once the episode has ended (delivered, or pending at the
end), so finished episodes are complete trajectories the belief can train on, with its own
objective and its pretraining statistics.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th

from sb3_dfbt.belief.base import BeliefModel
from sb3_dfbt.data.episodes import Episode
from sb3_dfbt.data.windows import WindowDataset


class EpisodeAssembler:
    """Collects one env's delivered states, actions and rewards into the finished episode's trajectories.

    ``first_state`` is s_0 as the reset delivered it (d_0 = 0). ``None`` means the assembler
    joins an episode already under way, whose earlier steps it never saw: that episode is
    skipped (:meth:`step` returns no trajectory at its end), since the agent's observation in
    the middle of an episode is a forecast, not a delivered state.

    The actions are the ones the env applied (under an action delay, ``info["applied_action"]``),
    as the belief's windows hold them. A lost state (``info["lost_indices"]``) is never filled in
    (with a forecast or anything else): the episode is split around it into the runs of
    consecutive delivered states s_a..s_b, each a trajectory of its own with actions
    a_a..a_{b−1} (so no window reads across a lost state). A run that ends at a lost state is
    truncated; only the last run, ending at a terminated episode's s_T, is terminated. Runs
    of a single state carry no transition and are left out.
    """

    def __init__(self, first_state: np.ndarray | None):
        self.states = {} if first_state is None else {0: np.array(first_state)}
        self.joined_mid_episode = first_state is None
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.lost: set[int] = set()

    def step(
        self, env_action: np.ndarray, reward: float, info: dict[str, Any], end: bool, terminated: bool
    ) -> list[Episode]:
        """Record a_t, r_t and the states delivered (or lost) at t+1; at the end, the episode's trajectories."""
        self.actions.append(np.array(env_action, dtype=np.float32))
        self.rewards.append(float(reward))
        for k, s in zip(info["arrived_indices"], info["arrived_observations"], strict=True):
            self.states[int(k)] = np.array(s)
        self.lost.update(int(k) for k in info.get("lost_indices", ()))
        if not end or self.joined_mid_episode:
            return []
        for k, s in zip(info.get("pending_indices", ()), info.get("pending_observations", ()), strict=True):
            self.states[int(k)] = np.array(s)
        T = len(self.actions)
        missing = sorted(set(range(T + 1)) - set(self.states) - self.lost)
        if missing:
            raise RuntimeError(
                f"episode ended at T={T} but states {missing[:5]} were neither delivered nor declared lost: "
                "pass every step's info (arrived, and at the end pending and lost indices) to the assembler"
            )
        return [self._run(a, b, terminated and b == T) for a, b in self._runs(T) if b > a]

    def _runs(self, T: int) -> list[tuple[int, int]]:
        """The maximal runs [a, b] of consecutive delivered indices in 0..T."""
        runs, a = [], None
        for k in range(T + 2):
            if k <= T and k not in self.lost:
                a = k if a is None else a
            elif a is not None:
                runs.append((a, k - 1))
                a = None
        return runs

    def _run(self, a: int, b: int, terminated: bool) -> Episode:
        """States s_a..s_b with a_a..a_{b−1} and r_a..r_{b−1}."""
        return Episode(
            np.stack([self.states[k] for k in range(a, b + 1)]),
            np.stack(self.actions[a:b]),
            np.array(self.rewards[a:b]),
            terminated=terminated,
            truncated=not terminated,
        )


class BeliefFinetuner:
    """Keeps the last ``max_episodes`` episodes and trains the belief on windows of them."""

    def __init__(self, belief: BeliefModel, lr: float, batch_size: int, max_episodes: int, seed: int | None):
        self.belief, self.batch_size, self.max_episodes = belief, batch_size, max_episodes
        self.episodes: list[Episode] = []
        self.optimizer = th.optim.AdamW(belief.parameters(), lr=lr, weight_decay=1e-4)
        self.rng = np.random.default_rng(seed)
        self.updates = 0

    def add(self, episode: Episode) -> None:
        self.episodes = (self.episodes + [episode])[-self.max_episodes :]

    def train(self, updates: int) -> float | None:
        if not self.episodes:
            return None
        data = WindowDataset(self.episodes, self.belief.horizon)
        L = min(self.belief.train_length or self.belief.horizon, self.belief.horizon)
        self.belief.train()
        losses = []
        for _ in range(updates):
            batch = {k: th.as_tensor(v) for k, v in data.sample(self.batch_size, self.rng, L).items()}
            loss = self.belief.loss(batch)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            th.nn.utils.clip_grad_norm_(self.belief.parameters(), 1.0)
            self.optimizer.step()
            losses.append(loss.item())
        self.belief.eval()
        self.updates += updates
        return float(np.mean(losses))

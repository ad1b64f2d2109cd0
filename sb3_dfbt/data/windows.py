"""Windows over episodes, laid out exactly like :class:`~sb3_dfbt.DelayedObservation`'s Dict.

A window starting at s_k of length L holds ``observation`` = s_k, ``actions``/``rewards``
rows a_{k+i}, r_{k+i} and ``targets`` row i = s_{k+i+1}. A window that runs past its
episode's end is cut: the rows after the end are zeros with ``mask`` 0, never states of the
next episode.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sb3_dfbt.data.episodes import Episode


@dataclass
class NormStats:
    """Per-dimension mean and std of states, actions and rewards (std floored away from 0)."""

    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray
    rew_mean: float
    rew_std: float

    @classmethod
    def from_episodes(cls, episodes: list[Episode], eps: float = 1e-6) -> NormStats:
        if not episodes:
            raise ValueError("normalisation statistics need at least one episode")
        obs = np.concatenate([e.observations for e in episodes]).astype(np.float64)
        act = np.concatenate([e.actions for e in episodes]).astype(np.float64)
        rew = np.concatenate([e.rewards for e in episodes]).astype(np.float64)

        def std(x: np.ndarray) -> np.ndarray:
            s = x.std(axis=0)
            return np.where(s < eps, 1.0, s)  # a constant dimension is left unscaled

        return cls(
            obs_mean=obs.mean(0).astype(np.float32),
            obs_std=std(obs).astype(np.float32),
            act_mean=act.mean(0).astype(np.float32) if len(act) else np.zeros(episodes[0].actions.shape[1], np.float32),
            act_std=std(act).astype(np.float32) if len(act) else np.ones(episodes[0].actions.shape[1], np.float32),
            rew_mean=float(rew.mean()) if len(rew) else 0.0,
            rew_std=float(std(rew[:, None])[0]) if len(rew) else 1.0,
        )

    def as_dict(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(self).items()}


class WindowDataset:
    """All windows of up to ``horizon`` steps over a list of episodes, sampled in batches.

    Episodes are stored end to end, each followed by ``horizon`` rows of zeros, so one gather
    builds a batch and a window can never read into the next episode.
    """

    def __init__(self, episodes: list[Episode], horizon: int):
        if horizon < 1:
            raise ValueError(f"horizon={horizon} must be >= 1")
        episodes = [e for e in episodes if len(e) > 0]
        if not episodes:
            raise ValueError("no episode with at least one transition")
        self.horizon = horizon
        self.obs_dim = episodes[0].observations.shape[1]
        self.act_dim = episodes[0].actions.shape[1]
        for e in episodes:
            if e.observations.shape[1] != self.obs_dim or e.actions.shape[1] != self.act_dim:
                raise ValueError("all episodes must share observation and action dimensions")
        rows = sum(len(e) + 1 + horizon for e in episodes)
        self.states = np.zeros((rows, self.obs_dim), np.float32)
        self.actions = np.zeros((rows, self.act_dim), np.float32)
        self.rewards = np.zeros(rows, np.float32)
        self.has_action = np.zeros(rows, bool)  # row p holds a real a_p, so s_{p+1} exists
        starts, offset = [], 0
        for e in episodes:
            T = len(e)
            self.states[offset : offset + T + 1] = e.observations
            self.actions[offset : offset + T] = e.actions
            self.rewards[offset : offset + T] = e.rewards
            self.has_action[offset : offset + T] = True
            starts.append(np.arange(offset, offset + T))
            offset += T + 1 + horizon
        self.starts = np.concatenate(starts)  # every s_k with at least one step after it
        self.num_episodes = len(episodes)

    def __len__(self) -> int:
        return len(self.starts)

    def batch(self, start_rows: np.ndarray, length: int | None = None) -> dict[str, np.ndarray]:
        """Windows at the given storage rows: the Dict of the delay wrapper plus ``targets``/``states``.

        ``states`` row i is s_{k+i} for i = 0..L (teacher forcing); ``targets`` = ``states[:, 1:]``.
        """
        L = self.horizon if length is None else length
        if not 1 <= L <= self.horizon:
            raise ValueError(f"window length {L} must be in 1..{self.horizon}")
        idx = np.asarray(start_rows)[:, None] + np.arange(L + 1)
        mask = self.has_action[idx[:, :L]]
        states = self.states[idx]  # past an episode's end this reads the zero padding
        return {
            "observation": states[:, 0],
            "actions": self.actions[idx[:, :L]],
            "rewards": self.rewards[idx[:, :L]],
            "mask": mask.astype(np.float32),
            "targets": states[:, 1:],
            "states": states,
        }

    def sample(self, batch_size: int, rng: np.random.Generator, length: int | None = None) -> dict[str, np.ndarray]:
        """A batch of windows whose starts are uniform over all transitions."""
        return self.batch(self.starts[rng.integers(0, len(self.starts), size=batch_size)], length)

    def fixed_starts(self, count: int, seed: int = 0) -> np.ndarray:
        """A reproducible subset of window starts (all of them when there are fewer than ``count``)."""
        if count >= len(self.starts):
            return self.starts.copy()
        return np.sort(np.random.default_rng(seed).choice(self.starts, size=count, replace=False))

"""Episodes: the unit of offline data. Windows are cut inside one episode, never across two."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np


@dataclass
class Episode:
    """One trajectory: ``observations`` s_0..s_T (T+1 rows), ``actions`` and ``rewards`` a_0..a_{T-1}."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool = False
    truncated: bool = False

    def __post_init__(self) -> None:
        self.observations = np.asarray(self.observations)
        self.actions = np.asarray(self.actions).reshape(len(self.actions), -1)
        self.rewards = np.asarray(self.rewards, dtype=np.float64).reshape(-1)
        if self.observations.ndim != 2:
            raise ValueError(f"observations must be (T+1, obs_dim), got shape {self.observations.shape}")
        T = len(self.actions)
        if len(self.observations) != T + 1 or len(self.rewards) != T:
            raise ValueError(
                f"an episode of {T} steps needs {T + 1} observations and {T} rewards, "
                f"got {len(self.observations)} and {len(self.rewards)}"
            )

    def __len__(self) -> int:
        return len(self.actions)


def split_episodes(
    episodes: list[Episode], val_fraction: float = 0.1, seed: int = 0
) -> tuple[list[Episode], list[Episode]]:
    """Hold out whole episodes (never a piece of one) for validation, chosen by ``seed``.

    The held-out part gets about ``val_fraction`` of the transitions, and at least one episode
    when there are two or more.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction={val_fraction} must be in [0, 1)")
    if val_fraction == 0.0 or len(episodes) < 2:
        return list(episodes), []
    order = np.random.default_rng(seed).permutation(len(episodes))
    target = val_fraction * sum(len(e) for e in episodes)
    val_ids: list[int] = []
    held = 0
    for i in order:
        if held >= target and val_ids:
            break
        val_ids.append(int(i))
        held += len(episodes[i])
    if len(val_ids) == len(episodes):
        val_ids.pop()
    chosen = set(val_ids)
    train = [e for i, e in enumerate(episodes) if i not in chosen]
    return train, [episodes[i] for i in sorted(chosen)]


def split_train_val_test(
    episodes: list[Episode], val_fraction: float = 0.1, test_fraction: float = 0.0, seed: int = 0
) -> tuple[list[Episode], list[Episode], list[Episode]]:
    """Train, validation and test sets of whole episodes, chosen by ``seed``.

    The test episodes (about ``test_fraction`` of the transitions) are held out first, so that
    neither training nor checkpoint selection (on validation) ever sees them; validation is then
    split off the rest as :func:`split_episodes` does. ``test_fraction=0`` gives exactly
    ``split_episodes(episodes, val_fraction, seed)`` and no test episodes.
    """
    rest, test = split_episodes(episodes, test_fraction, seed)
    train, val = split_episodes(rest, val_fraction, seed)
    return train, val, test


def episodes_sha256(episodes: list[Episode]) -> str:
    """A fingerprint of the episodes' content (every value and where each episode ends), in order.

    Two datasets collected again under the same id give other episodes, and a checkpoint records the
    fingerprint of the data it was pretrained on, so its held-out split is only taken from that data.

    >>> ep = Episode(np.zeros((3, 2)), np.zeros((2, 1)), np.zeros(2), terminated=True)
    >>> episodes_sha256([ep]) == episodes_sha256([Episode(np.zeros((3, 2)), np.zeros((2, 1)), np.zeros(2), True)])
    True
    >>> episodes_sha256([ep]) == episodes_sha256([Episode(np.zeros((3, 2)), np.ones((2, 1)), np.zeros(2), True)])
    False
    """
    digest = hashlib.sha256()
    for ep in episodes:
        for part in (ep.observations, ep.actions, ep.rewards):
            array = np.ascontiguousarray(part, dtype=np.float64)  # the value, not the dtype it was stored in
            digest.update(repr(array.shape).encode())
            digest.update(array.tobytes())
        digest.update(bytes([ep.terminated, ep.truncated]))
    return digest.hexdigest()

"""Pretraining a belief on a Minari dataset in one call: read, split by whole episodes, normalise, train.

What ``sb3-dfbt pretrain`` does, for scripts: the split and the statistics come from the same
seed and fractions every time, and the checkpoint records them (with the dataset), so
``evaluate_checkpoints`` can later score it on the very test episodes training never saw.
"""

from __future__ import annotations

import os
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any

import torch as th

from sb3_dfbt.belief.base import BeliefModel
from sb3_dfbt.belief.train import TrainResult, make_belief, train_belief
from sb3_dfbt.data import NormStats, WindowDataset, episodes_sha256, load_episodes, split_train_val_test
from sb3_dfbt.files import exclusive_lock


@dataclass
class Pretraining:
    """A pretraining made ready from its inputs: the belief to train, its windows and the checkpoint's metadata."""

    belief: BeliefModel
    train: WindowDataset
    val: WindowDataset | None
    seed: int
    metadata: dict[str, Any]


def recorded_path(path: str | os.PathLike) -> str:
    """``path`` as a checkpoint records it: relative to the working folder when it lies below it.

    A checkpoint is shared (committed, sent to another machine), so it should not carry the
    absolute folders of the machine that trained it. Readers resolve a relative root against their
    own working folder, as they would the same argument on the command line. A path outside the
    working folder, or a dataset id, is kept as given.

    >>> import os
    >>> recorded_path(os.path.join(os.getcwd(), "data", "minari"))
    'data/minari'
    >>> recorded_path("sb3-dfbt/pendulum-mixed-v0")
    'sb3-dfbt/pendulum-mixed-v0'
    """
    text = os.fspath(path)
    if not os.path.isabs(text):
        return text
    relative = os.path.relpath(text, os.getcwd())
    return text if relative == os.pardir or relative.startswith(os.pardir + os.sep) else relative


def prepare_pretraining(
    dataset: str | os.PathLike,
    model: str,
    horizon: int,
    *,
    root: str | os.PathLike | None = None,
    config: dict[str, Any] | None = None,
    val_fraction: float = 0.1,
    test_fraction: float = 0.0,
    seed: int = 0,
    metadata: dict[str, Any] | None = None,
) -> Pretraining:
    """Everything :func:`pretrain_on_dataset` does before training: read, split, normalise, build the belief.

    All of it depends on the inputs alone, so an error here is about them (the dataset, the model
    config, the fractions), not a failure of training.
    """
    episodes, meta = load_episodes(dataset, root=root)
    train_eps, val_eps, _test = split_train_val_test(episodes, val_fraction, test_fraction, seed)
    stats = NormStats.from_episodes(train_eps)
    obs_dim, act_dim = train_eps[0].observations.shape[1], train_eps[0].actions.shape[1]
    th.manual_seed(seed)  # the initial weights too: same data, same seed, same checkpoint
    belief = make_belief(model, obs_dim, act_dim, horizon, stats, **(config or {}))
    return Pretraining(
        belief,
        WindowDataset(train_eps, horizon),
        WindowDataset(val_eps, horizon) if val_eps else None,
        seed,
        dict(
            dataset=recorded_path(dataset),
            dataset_root=None if root is None else recorded_path(root),
            dataset_sha256=episodes_sha256(episodes),  # the same id collected again is other data
            env_id=meta["env_id"],
            val_fraction=val_fraction,
            test_fraction=test_fraction,
            split_seed=seed,
            **(metadata or {}),
        ),
    )


def run_pretraining(prepared: Pretraining, **train_kwargs: Any) -> TrainResult:
    """Train a prepared belief (``train_kwargs`` go to :func:`~sb3_dfbt.belief.train_belief`)."""
    return train_belief(
        prepared.belief, prepared.train, prepared.val, seed=prepared.seed, metadata=prepared.metadata, **train_kwargs
    )


def pretrain_on_dataset(
    dataset: str | os.PathLike,
    model: str,
    horizon: int,
    *,
    root: str | os.PathLike | None = None,
    config: dict[str, Any] | None = None,
    val_fraction: float = 0.1,
    test_fraction: float = 0.0,
    seed: int = 0,
    metadata: dict[str, Any] | None = None,
    **train_kwargs: Any,
) -> tuple[BeliefModel, TrainResult]:
    """Train belief ``model`` (``dfbt``, ``mlp``, ``rnn``, ``ar`` or a class name) of ``horizon`` on ``dataset``.

    The episodes are split with :func:`~sb3_dfbt.data.split_train_val_test` (``val_fraction``
    picks the checkpoint, ``test_fraction`` is held out from both), the belief is normalised with
    the training episodes' statistics, and its initial weights and training are seeded by
    ``seed``. ``train_kwargs`` go to :func:`~sb3_dfbt.belief.train_belief` (budget,
    ``checkpoint_path``, ``resume_path``, ...); the checkpoint's metadata holds the dataset, its
    root (relative to the working folder where it lies below it: :func:`recorded_path`) and content
    fingerprint (:func:`~sb3_dfbt.data.episodes_sha256`), the env id and the split, then ``metadata``.
    With ``checkpoint_path``, the checkpoint is locked from the start (see
    :func:`~sb3_dfbt.files.exclusive_lock`): a second run on the same file refuses, naming the first.
    """
    checkpoint = train_kwargs.get("checkpoint_path")
    with nullcontext() if checkpoint is None else exclusive_lock(checkpoint, what="belief checkpoint"):
        prepared = prepare_pretraining(
            dataset,
            model,
            horizon,
            root=root,
            config=config,
            val_fraction=val_fraction,
            test_fraction=test_fraction,
            seed=seed,
            metadata=metadata,
        )
        return prepared.belief, run_pretraining(prepared, **train_kwargs)

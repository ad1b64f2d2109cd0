"""A belief pretraining's state on disk, so that a stopped run goes on where it was.

A long pretraining (hours on a CPU) outlives the session or the machine that starts it. With
``train_belief(..., resume_path=...)`` everything the next update depends on is written there
now and then: the weights, the optimiser's moments, both random generators, the budget spent,
and the best weights on validation so far. A run started again with the same arguments reads it
and goes on; with an update budget the result is the one the uninterrupted run gives.

The file is read with ``torch.load(weights_only=True)``, like a belief checkpoint: tensors and
plain data only, never code.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch as th

from sb3_dfbt.belief.checkpoint import load_plain_data
from sb3_dfbt.files import InputError, atomic_write

FORMAT = "sb3-dfbt belief training state"
FORMAT_VERSION = 1


def resume_path_for(checkpoint: str | os.PathLike) -> Path:
    """Where a pretraining that writes ``checkpoint`` keeps its training state: ``<checkpoint>.state``."""
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.name + ".state")


@dataclass
class TrainingState:
    """What a pretraining needs to go on: counters, generators, weights, optimiser and the best so far."""

    signature: dict[str, Any]
    updates: int
    train_seconds: float
    next_eval: float
    model: dict[str, th.Tensor]
    optimizer: dict[str, Any]
    numpy_rng: dict[str, Any]
    torch_rng: th.Tensor
    best_state: dict[str, th.Tensor] | None
    best_metadata: dict[str, Any] | None
    best_val_mse: float | None
    best_update: int
    history: list[dict[str, float]] = field(default_factory=list)

    def save(self, path: Path) -> Path:
        """Write the state in one rename: a run killed while writing leaves the previous state."""
        payload = {"format": FORMAT, "format_version": FORMAT_VERSION, **self.__dict__}
        with atomic_write(path) as tmp:
            th.save(payload, tmp)
        return path

    @classmethod
    def load(cls, path: Path, signature: dict[str, Any]) -> TrainingState:
        """Read the state at ``path``, after checking it belongs to a run with this ``signature``.

        A file that is not such a state, or one of a run with other arguments, raises
        :class:`~sb3_dfbt.files.InputError` (a ``ValueError``) that says what to do.
        """
        try:
            payload = load_plain_data(path, "belief training state")
        except ValueError as exc:
            raise InputError(f"{exc}; remove it to start afresh") from None
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            raise InputError(f"{path}: not a belief training state; remove it or give another resume_path")
        if payload.get("format_version") != FORMAT_VERSION:
            raise InputError(
                f"{path}: training state format {payload.get('format_version')}, this version reads "
                f"{FORMAT_VERSION}; remove it to start afresh"
            )
        saved = payload["signature"]
        differ = [f"{k} {saved.get(k)!r} (now {signature.get(k)!r})" for k in signature if saved.get(k) != signature[k]]
        if differ:
            raise InputError(
                f"{path} holds the state of a pretraining started with other arguments: " + "; ".join(differ) + ". "
                "Start it with the arguments it was started with to go on, or remove the file to start afresh"
            )
        fields = {k: payload[k] for k in cls.__dataclass_fields__}
        return cls(**fields)

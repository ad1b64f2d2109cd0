"""Belief checkpoints: one file with config, weights, normalisation and versions.

Loading uses ``torch.load(weights_only=True)``: tensors and plain containers only, so a file
can never run code on the machine that opens it. A file is also never trusted with memory: the
belief its config describes is sized on torch's ``meta`` device against :data:`MAX_BELIEF_BYTES`
before anything is built, and its tensors must be stored densely (no stride-0 expansion standing
in for gigabytes) before they are checked or copied.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import torch as th

from sb3_dfbt.belief.base import (
    CHECKPOINT_CLASSES,
    FORMAT,
    FORMAT_VERSION,
    BeliefModel,
    check_config,
    check_dims,
    check_finite_state,
)

# The models register themselves with @checkpointable when their modules load: importing them
# here is what guarantees that every class a checkpoint may name is known before one is read.
from sb3_dfbt.belief.dfbt import DFBT  # noqa: F401
from sb3_dfbt.belief.recursive import AutoregressiveTransformer, RecurrentBelief, RecursiveMLP  # noqa: F401

#: The largest belief sb3-dfbt builds from a file, in bytes of its parameters and buffers together:
#: 2 GB, i.e. 500 M float32 numbers (the paper's DFBT has about 8 M). It is the one bound of every
#: path that builds a belief from untrusted data (:func:`load_belief`, and a saved DFBT-SAC agent's
#: belief, see :func:`check_belief_size`), checked before anything is allocated. Raise it here
#: to load a larger belief you trained yourself.
MAX_BELIEF_BYTES = 2_000_000_000


def check_belief_size(where: str, tensors: dict[str, th.Tensor], what: str) -> None:
    """Refuse ``tensors`` (a belief's state, real or on the ``meta`` device) above :data:`MAX_BELIEF_BYTES`.

    ``what`` says whose tensors they are (the stored config's belief, or the stored weights), for the message.
    """
    numel = sum(t.numel() for t in tensors.values())
    nbytes = sum(t.numel() * t.element_size() for t in tensors.values())
    if nbytes > MAX_BELIEF_BYTES:
        raise ValueError(
            f"{where}: {what} {numel:,} numbers ({nbytes / 1e9:.1f} GB), more than the "
            f"{MAX_BELIEF_BYTES / 1e9:g} GB sb3-dfbt builds from a file; the file is forged or damaged, or, if you "
            "trained this belief yourself, raise sb3_dfbt.belief.checkpoint.MAX_BELIEF_BYTES to load it"
        )


def belief_classes() -> dict[str, type[BeliefModel]]:
    """The belief classes a checkpoint may name, by class name."""
    return dict(CHECKPOINT_CLASSES)


def save_belief(model: BeliefModel, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> Path:
    """Write ``model`` to ``path`` atomically (see :meth:`BeliefModel.save`)."""
    return model.save(path, metadata)


def load_plain_data(path: Path, what: str) -> Any:
    """``torch.load(path, weights_only=True)``, with errors that say which of three things went wrong: the file
    holds objects that would run code (refused), its pickle stream is broken, or it is not a torch file at all.
    ``what`` names the kind of file expected, for the messages."""
    try:
        return th.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        refused = [ln.strip() for ln in str(exc).splitlines() if "global" in ln.lower()]
        if not refused:  # the pickle stream itself is broken: junk, not an attack
            raise ValueError(f"{path}: not a {what} (unreadable: {str(exc).splitlines()[-1]})") from None
        raise ValueError(
            f"{path}: refusing to load, the file holds objects that would run code when unpickled "
            f"(only tensors and plain data are allowed). {refused[0]}"
        ) from None
    except Exception as exc:  # zip/pickle framing errors: not a torch file at all
        raise ValueError(f"{path}: not a {what} ({type(exc).__name__}: {exc})") from None


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint's contents as plain data, after checking it is one of ours."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no belief checkpoint at {path}; make one with `sb3-dfbt pretrain`")
    payload = load_plain_data(path, "sb3-dfbt belief checkpoint")
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path}: not a sb3-dfbt belief checkpoint (no '{FORMAT}' format marker)")
    version = payload.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise ValueError(f"{path}: format_version={version!r} is not a checkpoint format version (an int >= 1)")
    if version > FORMAT_VERSION:
        raise ValueError(
            f"{path}: checkpoint format {version} is newer than this sb3-dfbt reads ({FORMAT_VERSION}); "
            "upgrade sb3-dfbt"
        )
    expected = {"model": str, "obs_dim": int, "act_dim": int, "horizon": int, "config": dict, "state_dict": dict}
    for key, kind in expected.items():
        if key not in payload:
            raise ValueError(f"{path}: not a complete belief checkpoint (no {key!r}); pretrain it again")
        if not isinstance(payload[key], kind) or isinstance(payload[key], bool):
            raise ValueError(f"{path}: {key} must be a {kind.__name__}, got {type(payload[key]).__name__}")
    if not isinstance(payload.get("metadata", {}), dict):
        raise ValueError(f"{path}: metadata must be a dict, got {type(payload['metadata']).__name__}")
    bad = [k for k, v in payload["state_dict"].items() if not isinstance(k, str) or not isinstance(v, th.Tensor)]
    if bad:
        raise ValueError(f"{path}: state_dict must map names to tensors; {bad[:3]} do not")
    return payload


def belief_skeleton(where: str, name: Any, *, obs_dim: Any, act_dim: Any, horizon: Any, config: Any) -> BeliefModel:
    """The belief these (untrusted) values describe, built on torch's ``meta`` device: shapes, no memory.

    Every value is checked for type and range first, so nothing is allocated for a forged
    config; a bad one is a ``ValueError`` that starts with ``where`` (the file it came from).
    """
    classes = belief_classes()
    if name not in classes:
        raise ValueError(f"{where}: unknown belief model {name!r}; this sb3-dfbt knows {sorted(classes)}")
    cls = classes[name]
    try:
        check_dims(name, obs_dim=obs_dim, act_dim=act_dim, horizon=horizon)
        config = check_config(cls, config)
        with th.device("meta"):
            return cls(obs_dim, act_dim, horizon, **config)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: the stored belief config is not valid: {exc}") from None


def _checked_skeleton(path: Path, payload: dict[str, Any]) -> tuple[type[BeliefModel], dict[str, Any]]:
    """The class and config to rebuild, checked against the weights without allocating any."""
    name = payload["model"]
    skeleton = belief_skeleton(
        str(path),
        name,
        obs_dim=payload["obs_dim"],
        act_dim=payload["act_dim"],
        horizon=payload["horizon"],
        config=payload["config"],
    )
    check_belief_size(str(path), skeleton.state_dict(), f"the stored config describes a {name} of")
    expected = {k: tuple(v.shape) for k, v in skeleton.state_dict().items()}
    stored = {k: tuple(v.shape) for k, v in payload["state_dict"].items()}
    if expected != stored:
        missing, extra = sorted(set(expected) - set(stored)), sorted(set(stored) - set(expected))
        wrong = [f"{k}: {stored[k]} vs {expected[k]}" for k in expected if k in stored and stored[k] != expected[k]]
        raise ValueError(
            f"{path}: weights do not match the {name} config stored with them "
            f"(missing {missing[:3]}, unexpected {extra[:3]}, wrong shapes {wrong[:3]})"
        )
    check_belief_size(str(path), payload["state_dict"], "the stored weights hold")
    check_finite_state(payload["state_dict"], str(path))  # dense layout first, then finite, a chunk at a time
    return type(skeleton), dict(skeleton.config)


def load_belief(
    path: str | os.PathLike,
    *,
    obs_dim: int | None = None,
    act_dim: int | None = None,
    min_horizon: int | None = None,
    device: str | th.device = "cpu",
) -> BeliefModel:
    """Rebuild a belief from its checkpoint, in eval mode, and check it fits the env it is for.

    ``obs_dim``/``act_dim``/``min_horizon`` (optional) are the env's; a mismatch raises a
    ``ValueError`` that names the file and both values.
    """
    payload = read_checkpoint(path)
    cls, config = _checked_skeleton(Path(path), payload)
    for key, expected in (("obs_dim", obs_dim), ("act_dim", act_dim)):
        if expected is not None and payload[key] != expected:
            raise ValueError(
                f"{path}: belief has {key}={payload[key]} but the env has {key}={expected}; pretrain one for this env"
            )
    if min_horizon is not None and payload["horizon"] < min_horizon:
        raise ValueError(
            f"{path}: belief horizon {payload['horizon']} is shorter than the env's max delay {min_horizon}; "
            f"pretrain with --horizon {min_horizon} or more"
        )
    model = cls(payload["obs_dim"], payload["act_dim"], payload["horizon"], **config)
    model.load_state_dict(payload["state_dict"])
    model.checkpoint_metadata = payload.get("metadata", {})
    return model.to(device).eval()

"""Belief checkpoints: one file with config, weights, normalisation and versions.

Loading uses ``torch.load(weights_only=True)``: tensors and plain containers only, so a file
can never run code on the machine that opens it.
"""

from __future__ import annotations

import os
import pickle
import tempfile
from pathlib import Path
from typing import Any

import torch

from sb3_dfbt.belief.base import BeliefModel

FORMAT = "sb3-dfbt-belief"
FORMAT_VERSION = 1


def belief_classes() -> dict[str, type[BeliefModel]]:
    from sb3_dfbt.belief.dfbt import DFBT
    from sb3_dfbt.belief.recursive import AutoregressiveTransformer, RecurrentBelief, RecursiveMLP

    return {cls.__name__: cls for cls in (DFBT, RecursiveMLP, RecurrentBelief, AutoregressiveTransformer)}


def _versions() -> dict[str, str]:
    import sb3_dfbt

    return {"sb3_dfbt": str(sb3_dfbt.__version__), "torch": str(torch.__version__)}


def save_belief(model: BeliefModel, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> Path:
    """Write ``model`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    name = type(model).__name__
    if name not in belief_classes():
        raise TypeError(f"{name} is not a registered belief model ({sorted(belief_classes())})")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": name,
        "obs_dim": model.obs_dim,
        "act_dim": model.act_dim,
        "horizon": model.horizon,
        "config": dict(model.config),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "versions": _versions(),
        "metadata": dict(metadata or {}),
    }
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint's contents as plain data, after checking it is one of ours."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no belief checkpoint at {path}; make one with `sb3-dfbt pretrain`")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        refused = [ln.strip() for ln in str(exc).splitlines() if "global" in ln.lower()]
        if not refused:  # the pickle stream itself is broken: junk, not an attack
            raise ValueError(f"{path}: not a sb3-dfbt belief checkpoint (unreadable: {str(exc).splitlines()[-1]})") from None
        raise ValueError(
            f"{path}: refusing to load, the file holds objects that would run code when unpickled "
            f"(only tensors and plain data are allowed). {refused[0]}"
        ) from None
    except Exception as exc:  # zip/pickle framing errors: not a torch file at all
        raise ValueError(f"{path}: not a sb3-dfbt belief checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path}: not a sb3-dfbt belief checkpoint (no '{FORMAT}' format marker)")
    if payload.get("format_version", 0) > FORMAT_VERSION:
        raise ValueError(
            f"{path}: checkpoint format {payload['format_version']} is newer than this sb3-dfbt reads "
            f"({FORMAT_VERSION}); upgrade sb3-dfbt"
        )
    return payload


def load_belief(
    path: str | os.PathLike,
    *,
    obs_dim: int | None = None,
    act_dim: int | None = None,
    min_horizon: int | None = None,
    device: str | torch.device = "cpu",
) -> BeliefModel:
    """Rebuild a belief from its checkpoint, in eval mode, and check it fits the env it is for.

    ``obs_dim``/``act_dim``/``min_horizon`` (optional) are the env's; a mismatch raises a
    ``ValueError`` that names the file and both values.
    """
    payload = read_checkpoint(path)
    classes = belief_classes()
    name = payload.get("model")
    if name not in classes:
        raise ValueError(f"{path}: unknown belief model {name!r}; this sb3-dfbt knows {sorted(classes)}")
    for key, expected in (("obs_dim", obs_dim), ("act_dim", act_dim)):
        if expected is not None and payload[key] != expected:
            raise ValueError(f"{path}: belief has {key}={payload[key]} but the env has {key}={expected}; pretrain one for this env")
    if min_horizon is not None and payload["horizon"] < min_horizon:
        raise ValueError(
            f"{path}: belief horizon {payload['horizon']} is shorter than the env's max delay {min_horizon}; "
            f"pretrain with --horizon {min_horizon} or more"
        )
    model = classes[name](payload["obs_dim"], payload["act_dim"], payload["horizon"], **payload["config"])
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not match the {name} config stored with them: {exc}") from None
    model.checkpoint_metadata = payload.get("metadata", {})
    return model.to(device).eval()

"""The beliefs the runs act on: each checkpoint's path, its pretraining, and its check against the
no-change guess, recorded beside it (``<name>.check.json``), and which recorded checkpoint a run used."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch as th
from belief_accuracy import ensure_dataset  # a sibling script: Python puts benchmarks/ on sys.path to run one
from delayed_control import BELIEF_MODELS, check_belief, pretrain  # a sibling script, as belief_accuracy

from matrix.plan import VERSIONS, Budget, Run
from sb3_dfbt.belief.checkpoint import read_checkpoint
from sb3_dfbt.evaluation.methods import NEEDS_BELIEF
from sb3_dfbt.files import atomic_write, file_sha256, write_text_atomic
from sb3_dfbt.report import machine_description, parse_utc_date, slug, utc_date

PRETRAIN_UPDATES = 20_000


def belief_path(env_id: str, kind: str, horizon: int, budget: Budget) -> Path:
    return budget.results / slug(env_id) / f"{BELIEF_MODELS[kind][0]}-h{horizon}-u{PRETRAIN_UPDATES}.pt"


def beliefs_for(run: Run, budget: Budget) -> dict[str, str]:
    if run.method not in NEEDS_BELIEF:
        return {}
    kind = NEEDS_BELIEF[run.method]
    return {kind: str(belief_path(run.env_id, kind, 32 if run.horizon <= 32 else 128, budget))}


def needed_beliefs(runs: list[Run], budget: Budget) -> list[tuple[str, str, Path]]:
    """(env id, kind, checkpoint) of every belief ``runs`` act on, each once."""
    return sorted({(r.env_id, kind, Path(path)) for r in runs for kind, path in beliefs_for(r, budget).items()})


def belief_horizon(path: Path) -> int:
    return int(path.stem.split("-h")[1].split("-")[0])


def pretrain_beliefs(runs: list[Run], budget: Budget, data_root: Path, threads: int) -> None:
    """Pretrain every belief ``runs`` need that does not exist yet (on the task's mixed dataset)."""
    for env_id, kind, path in needed_beliefs(runs, budget):
        if not path.is_file():
            pretrain(
                ensure_dataset(env_id, data_root, 0),
                data_root,
                kind,
                belief_horizon(path),
                PRETRAIN_UPDATES,
                threads,
                path,
                0,
            )


def check_record(path: Path) -> Path:
    """Where a checkpoint's check is kept: beside it, committed with it (a fresh clone has no dataset to check on)."""
    return path.with_suffix(".check.json")


def save_check(path: Path, check: dict) -> None:
    """Record ``check`` beside ``path``. The record of a checkpoint this one replaced (other bytes under the same
    name: a belief pretrained again after its file was lost) moves to ``earlier``: runs may have used it."""
    sha256 = file_sha256(path)
    old = json.loads(check_record(path).read_text()) if check_record(path).is_file() else None
    earlier = old.pop("earlier", []) if old is not None else []
    if old is not None and old["sha256"] != sha256:
        earlier = [old, *earlier]
    record = {
        **check,
        "path": path.name,  # the folder differs between machines
        "sha256": sha256,
        "split_key": list(check["split_key"]),
        "errors": {str(h): {k: float(v) for k, v in e.items()} for h, e in check["errors"].items()},
        "checked": utc_date(),
        "machine": machine_description(versions=VERSIONS),
    }
    if earlier:
        record["earlier"] = earlier
    write_text_atomic(check_record(path), json.dumps(record, indent=1) + "\n")


def parsed_check(record: dict, path: Path) -> dict:
    """A check record as ``check_belief`` returns a check (int horizons, a tuple split key), its earlier ones too."""
    return {
        **record,
        "path": str(path),
        "split_key": tuple(record["split_key"]),
        "errors": {int(h): e for h, e in record["errors"].items()},
        "earlier": [parsed_check(e, path) for e in record.get("earlier", [])],
    }


def load_check(path: Path) -> dict:
    return parsed_check(json.loads(check_record(path).read_text()), path)


def check_beliefs(runs: list[Run], budget: Budget, data_root: Path | None = None) -> dict[Path, dict]:
    """Check every belief ``runs`` need against the no-change guess (stops if one loses); for the tables.

    ``data_root`` holds the datasets where a checkpoint's recorded root is not on this machine. Each check
    is recorded beside its checkpoint (``check_record``, with the checkpoint's SHA-256). The record stands in
    for the check while the checkpoint is the same file, so a fresh clone, which has the committed
    checkpoints but not the dataset they are checked on, keeps every belief's row; it also stands in where
    the checkpoint itself is absent.
    """
    checks = {}
    for _, kind, path in needed_beliefs(runs, budget):
        if (record := recorded_check(path, belief_horizon(path), data_root)) is not None:
            checks[path] = {**record, "kind": kind}
    return checks


def recorded_check(path: Path, horizon: int, data_root: Path | None = None) -> dict | None:
    """The check of the checkpoint at ``path``: its committed record while the checkpoint is the same file (by
    SHA-256), else checked now on its dataset and recorded. The record stands in where the checkpoint is absent;
    None where there is neither."""
    record = load_check(path) if check_record(path).is_file() else None
    if path.is_file() and (record is None or record["sha256"] != file_sha256(path)):
        save_check(path, check_belief(str(path), horizon, data_root))
        record = load_check(path)  # the saved form, so a fresh check and a reused one read the same
    return record


def checkpoint_records(check: dict) -> list[dict]:
    """The records of ``check``'s name: the checked checkpoint first, then those it replaced (``earlier``)."""
    return [check, *check.get("earlier", [])]


def checkpoint_used(result: dict, kind: str, check: dict) -> dict | None:
    """The checkpoint of ``check``'s name that a run acted on: the checked one or one it replaced (``earlier``).

    By SHA-256 where the run recorded it. A run from before runs recorded it used the newest one pretrained
    before it started (the info's ``date``; a given checkpoint without one counts as older than any run): no run
    can use a file made after it began. None: no record has the run's checkpoint.
    """
    candidates = checkpoint_records(check)
    sha256 = result.get("belief_sha256", {}).get(kind)
    if sha256 is not None:
        return next((c for c in candidates if sha256 in (c["sha256"], *c.get("same_belief_sha256", []))), None)

    def made_at(c: dict) -> float:
        date = (c.get("info") or {}).get("date")
        return parse_utc_date(date) if date else float("-inf")

    return max((c for c in candidates if made_at(c) <= result["started_at"]), key=made_at, default=None)


def rewrite_dataset_root(path: Path, root: str) -> bool:
    """Record ``root`` as the dataset folder of the checkpoint at ``path``, where it records an absolute one.

    Checkpoints pretrained before roots were recorded relative to the working folder carry the absolute folder
    of the machine that trained them. Only that metadata entry changes: the weights, config, normalisation and
    versions are written back as read. The file's SHA-256 changes with it, so its check record (if any) follows
    the new bytes and keeps the old hash in ``same_belief_sha256``: runs that cite it still find their
    checkpoint (:func:`checkpoint_used`). Returns whether the file was rewritten.
    """
    if os.path.isabs(root):
        raise ValueError(f"root={root!r} must be relative (to the folder the benchmarks run from), not absolute")
    payload = read_checkpoint(path)
    recorded = payload.get("metadata", {}).get("dataset_root")
    if recorded is None or not os.path.isabs(recorded):
        return False
    before = file_sha256(path)
    payload["metadata"] = {**payload["metadata"], "dataset_root": root}
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        th.save(payload, f)
    if check_record(path).is_file():
        record = json.loads(check_record(path).read_text())
        if record["sha256"] == before:  # a record of other bytes is not this checkpoint's: it is checked again
            record["same_belief_sha256"] = [*record.get("same_belief_sha256", []), before]
            record["sha256"] = file_sha256(path)
            write_text_atomic(check_record(path), json.dumps(record, indent=1) + "\n")
    return True

"""Belief accuracy per horizon and per-step latency: the measurements behind ``eval-belief``."""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_dfbt.belief.base import BeliefModel
from sb3_dfbt.belief.checkpoint import load_belief
from sb3_dfbt.data import NormStats, WindowDataset, episodes_sha256, load_episodes, split_train_val_test
from sb3_dfbt.report import MISSING, markdown_table, new_figure, save_figure, write_csv, write_markdown

#: State-dimension groups for a per-group report (positions vs velocities in MuJoCo's layout).
DIM_GROUPS: dict[str, dict[str, slice]] = {
    "Pendulum": {"angle (cos, sin)": slice(0, 2), "angular velocity": slice(2, 3)},
    "HalfCheetah": {"positions": slice(0, 8), "velocities": slice(8, 17)},
    "Hopper": {"positions": slice(0, 5), "velocities": slice(5, 11)},
    "Walker2d": {"positions": slice(0, 8), "velocities": slice(8, 17)},
}


def dim_groups(env_id: str | None, obs_dim: int) -> dict[str, slice]:
    groups = DIM_GROUPS.get((env_id or "").split("-")[0], {})
    if groups and max(s.stop for s in groups.values()) == obs_dim:
        return groups
    return {}


@th.no_grad()
def horizon_errors(
    model: BeliefModel | None,
    data: WindowDataset,
    horizons: list[int],
    *,
    n_windows: int = 2048,
    seed: int = 0,
    batch_size: int = 256,
    groups: dict[str, slice] | None = None,
    norm_std: np.ndarray | None = None,
) -> dict[int, dict[str, Any]]:
    """L1 forecast error at each horizon h (forecast of s_{k+h}), over held-out windows.

    ``model=None`` scores the "state does not change" guess. One pass of full-horizon windows
    gives every h (forecast h does not depend on later rows). Per horizon: ``l1`` (raw units,
    mean over dims), ``l1_norm`` (each dim divided by ``norm_std``, the dataset's state std),
    ``l1_norm[<group>]`` per group, and ``n`` (windows that reach that far in their episode).
    Where ``n`` is 0 the errors are ``None``: no window measured them (an error over none is not 0).
    """
    if not horizons or min(horizons) < 1:
        raise ValueError(f"horizons={list(horizons)} must be a non-empty list of ints >= 1")
    if n_windows < 1:
        raise ValueError(f"n_windows={n_windows} must be >= 1: an error over no windows would read as 0")
    H = max(horizons)
    if H > data.horizon or (model is not None and H > model.horizon):
        raise ValueError(f"horizon {H} exceeds the data's ({data.horizon}) or the model's window")
    std = np.ones(data.obs_dim) if norm_std is None else np.asarray(norm_std)
    starts = data.fixed_starts(n_windows, seed)
    sums = {h: np.zeros(data.obs_dim) for h in horizons}
    counts = dict.fromkeys(horizons, 0)
    for i in range(0, len(starts), batch_size):
        batch = data.batch(starts[i : i + batch_size], H)
        if model is None:
            pred = np.repeat(batch["observation"][:, None], H, axis=1)
        else:
            t = {k: th.as_tensor(v) for k, v in batch.items()}
            pred = model.forecast(t["observation"], t["actions"], t["rewards"], t["mask"]).numpy()
        err = np.abs(pred - batch["targets"])
        for h in horizons:
            valid = batch["mask"][:, h - 1] > 0
            sums[h] += err[valid, h - 1].sum(0)
            counts[h] += int(valid.sum())
    out = {}
    for h in horizons:
        per_dim = sums[h] / counts[h] if counts[h] else None
        row: dict[str, Any] = {"n": counts[h]}
        row["l1"] = None if per_dim is None else float(per_dim.mean())
        row["l1_norm"] = None if per_dim is None else float((per_dim / std).mean())
        for name, sl in (groups or {}).items():
            row[f"l1_norm[{name}]"] = None if per_dim is None else float((per_dim[sl] / std[sl]).mean())
        out[h] = row
    return out


def held_out_split(metadata: dict, episodes: list) -> tuple[list, list, str]:
    """``(train, held_out, kind)`` for a checkpoint's ``metadata``, as its pretraining split ``episodes``.

    ``kind`` is ``"test"`` when the checkpoint was pretrained with a test split (``test_fraction``
    > 0: episodes neither training nor checkpoint selection saw), else ``"validation"`` (held out
    from training, but used to pick the checkpoint). Refuses ``episodes`` other than those the
    checkpoint was pretrained on, where it recorded their fingerprint (a dataset collected again).
    """
    recorded = metadata.get("dataset_sha256")
    if recorded is not None and recorded != (found := episodes_sha256(episodes)):
        raise ValueError(
            f"these episodes of {metadata.get('dataset')!r} are not the ones the checkpoint was pretrained on "
            f"(content fingerprint {found[:12]}, the checkpoint's {recorded[:12]}): the dataset was collected "
            "again, so its split is not the checkpoint's. Score the checkpoint on the data it was pretrained on, "
            "or pretrain it again on this dataset"
        )
    train, val, test = split_train_val_test(
        episodes, metadata.get("val_fraction", 0.1), metadata.get("test_fraction", 0.0), metadata.get("split_seed", 0)
    )
    return (train, test, "test") if test else (train, val, "validation")


def check_beats_no_change(
    model: BeliefModel,
    data: WindowDataset,
    horizons: list[int] | range | None = None,
    *,
    n_windows: int = 2048,
    seed: int = 0,
    name: str | None = None,
) -> dict[int, dict[str, float]]:
    """Check that ``model`` forecasts better than "the state does not change" at every horizon.

    ``data``: held-out windows (a test split of whole episodes); ``horizons``: every horizon the
    belief will serve, by default ``1..model.horizon``. Returns, per horizon, ``model`` and
    ``no_change`` (raw L1, as :func:`horizon_errors`) and ``n`` (windows scored). Raises
    ``ValueError`` naming ``name`` (e.g. the checkpoint) and every horizon where the model's L1 is
    not below the guess's, or where no held-out window reaches that far.
    """
    horizons = sorted(set(int(h) for h in (range(1, model.horizon + 1) if horizons is None else horizons)))
    if not horizons or horizons[0] < 1:
        raise ValueError(f"horizons must be >= 1, got {horizons}")
    was_training = model.training
    model.eval()
    try:
        ours = horizon_errors(model, data, horizons, n_windows=n_windows, seed=seed)
    finally:
        model.train(was_training)
    guess = horizon_errors(None, data, horizons, n_windows=n_windows, seed=seed)
    out = {h: {"model": ours[h]["l1"], "no_change": guess[h]["l1"], "n": ours[h]["n"]} for h in horizons}
    label = name or type(model).__name__
    unreached = [h for h in horizons if out[h]["n"] == 0]
    if unreached:
        raise ValueError(
            f"{label}: no held-out window reaches horizon(s) {unreached}; use longer or more test episodes"
        )
    worse = [h for h in horizons if not out[h]["model"] < out[h]["no_change"]]
    if worse:
        detail = ", ".join(f"h={h}: {out[h]['model']:.4g} vs {out[h]['no_change']:.4g}" for h in worse)
        raise ValueError(
            f"{label} does not beat the 'state does not change' guess at horizon(s) {worse} "
            f"(held-out L1, belief vs guess: {detail}); pretrain it longer or check its data"
        )
    return out


@contextmanager
def _threads(n: int):
    before = th.get_num_threads()
    th.set_num_threads(n)
    try:
        yield
    finally:
        th.set_num_threads(before)


@th.inference_mode()
def forecast_latencies_ms(
    models: Sequence[BeliefModel],
    delays: Sequence[int],
    *,
    calls: int = 300,
    warmup: int = 50,
    threads: int = 1,
) -> list[dict[int, float]]:
    """Median wall time (ms) of one batch-1 forecast, per model and per delay (window length).

    The calls are interleaved: every round times one call of each (model, delay) pair in turn, so
    a shared machine's speed drifting during the measurement shifts every row alike and the
    ratios between rows stay comparable. Timed one row after the other, two rows of the same
    network differed by up to 1.9x on a busy 2-core machine. Returns one ``{delay: ms}`` per
    model, without the delays beyond its horizon.
    """
    for m in models:
        m.eval()
    cases = [(i, d) for i, m in enumerate(models) for d in delays if d <= m.horizon]
    inputs = {}
    for i, d in cases:
        m = models[i]
        inputs[i, d] = (th.zeros(1, m.obs_dim), th.zeros(1, d, m.act_dim), th.zeros(1, d), th.ones(1, d))
    times: dict[tuple[int, int], list[float]] = {case: [] for case in cases}
    with _threads(threads):
        for call in range(warmup + calls):
            for i, d in cases:
                start = time.perf_counter()
                models[i].forecast(*inputs[i, d])
                if call >= warmup:
                    times[i, d].append(time.perf_counter() - start)
    out: list[dict[int, float]] = [{} for _ in models]
    for (i, d), ts in times.items():
        out[i][d] = 1e3 * statistics.median(ts)
    return out


@dataclass
class HeldOutScores:
    """What :func:`score_checkpoints` measured: one row per belief, and the data it was measured on."""

    rows: list[dict[str, Any]]
    dataset: str
    env_id: str | None
    split_kind: str
    episodes: int
    steps: int
    horizons: list[int]
    groups: list[str]
    latency_delays: list[int]
    #: Held-out windows scored at each horizon (0 where no episode reaches that far: its cells are None).
    windows: dict[int, int]
    #: The longest horizon any held-out window can reach: the longest held-out episode's length.
    reachable: int


def score_checkpoints(
    checkpoints: Sequence[str | os.PathLike],
    *,
    dataset: str | None = None,
    root: str | os.PathLike | None = None,
    horizons: Sequence[int] = (1, 8, 32, 64, 128),
    n_windows: int = 2048,
    latency_delays: Sequence[int] = (8, 32, 128),
    labels: Sequence[str] | None = None,
) -> HeldOutScores:
    """L1 per horizon (raw and normalised, per group of state dims) and batch-1 latency of each checkpoint.

    The held-out split is the one the first checkpoint was pretrained with (its metadata): its
    test episodes when it has a test split, else its validation episodes (see
    :func:`held_out_split`). Rows: the "state does not change" guess first, then one per checkpoint,
    each with ``windows@<h>``, the windows behind its cells at horizon h. A horizon that no held-out
    window reaches has ``None`` cells (shown as missing, never as an error of 0); a request where no
    horizon is reachable at all is refused, naming the longest reachable one.
    """
    models = [load_belief(p) for p in checkpoints]
    if not horizons or max(horizons) > max(m.horizon for m in models):
        raise ValueError(
            f"horizons {list(horizons)} exceed every checkpoint's horizon (the longest is "
            f"{max(m.horizon for m in models)})"
        )
    meta = models[0].checkpoint_metadata
    dataset = dataset or meta.get("dataset")
    if dataset is None:
        raise ValueError(f"{checkpoints[0]}: no dataset recorded in the checkpoint; pass --dataset")
    episodes, ds_meta = load_episodes(dataset, root=root if root is not None else meta.get("dataset_root"))
    train_eps, val_eps, split_kind = held_out_split(meta, episodes)
    if not val_eps:
        raise ValueError(f"{dataset}: no held-out episodes (val_fraction=0); pretrain with --val-fraction > 0")
    hs = sorted(set(int(h) for h in horizons))
    reachable = max(len(e) for e in val_eps)
    if hs[0] > reachable:
        raise ValueError(
            f"{dataset}: no held-out episode reaches horizons {hs}: the {split_kind} episodes are at most "
            f"{reachable} steps long; give horizons up to {reachable} (--horizons)"
        )
    data = WindowDataset(val_eps, max(hs))
    std = NormStats.from_episodes(train_eps).obs_std
    groups = dim_groups(ds_meta.get("env_id"), data.obs_dim)
    names = list(labels) if labels is not None else [Path(p).stem for p in checkpoints]
    entries: list[tuple[str, BeliefModel | None]] = [("state does not change", None)]
    entries += list(zip(names, models, strict=True))
    # Timed together, interleaved, so that the rows' latencies are comparable on a shared machine.
    latencies: list[dict[int, float]] = [{}] + forecast_latencies_ms(models, latency_delays)
    rows = [
        _score_row(label, model, data, horizons=hs, groups=groups, std=std, n_windows=n_windows)
        | {f"ms@{d}": ms.get(d) for d in latency_delays}
        for (label, model), ms in zip(entries, latencies, strict=True)
    ]
    return HeldOutScores(
        rows=rows,
        dataset=dataset,
        env_id=ds_meta.get("env_id"),
        split_kind=split_kind,
        episodes=len(val_eps),
        steps=sum(len(e) for e in val_eps),
        horizons=hs,
        groups=list(groups),
        latency_delays=list(latency_delays),
        windows={h: rows[0][f"windows@{h}"] for h in hs},  # the guess row: every horizon, the same windows
        reachable=reachable,
    )


def _score_row(
    label: str,
    model: BeliefModel | None,
    data: WindowDataset,
    *,
    horizons: list[int],
    groups: dict[str, slice],
    std: np.ndarray,
    n_windows: int,
) -> dict[str, Any]:
    usable = [h for h in horizons if model is None or h <= model.horizon]
    errors = horizon_errors(model, data, usable, n_windows=n_windows, groups=groups, norm_std=std)
    row: dict[str, Any] = {"belief": label, "model": "-" if model is None else type(model).__name__}
    if model is not None:
        row["updates"] = model.checkpoint_metadata.get("updates")
    for h in horizons:
        e = errors.get(h)
        row[f"windows@{h}"] = None if e is None else e["n"]
        row[f"L1@{h}"] = None if e is None else e["l1"]
        row[f"L1norm@{h}"] = None if e is None else e["l1_norm"]
        for g in groups:
            row[f"L1norm[{g}]@{h}"] = None if e is None else e[f"l1_norm[{g}]"]
    return row


def write_belief_report(scores: HeldOutScores, out_dir: str | os.PathLike) -> list[str]:
    """``belief_errors.md``, ``.csv`` and ``.png`` in ``out_dir``; returns the Markdown lines."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, hs = scores.rows, scores.horizons
    write_csv(out / "belief_errors.csv", rows, columns=list(dict.fromkeys(k for r in rows for k in r)))
    shown = ["belief", "updates"] + [f"L1@{h}" for h in hs] + [f"ms@{d}" for d in scores.latency_delays]
    md = [
        f"Held-out episodes of `{scores.dataset}` ({scores.split_kind} split"
        + ("" if scores.split_kind == "test" else ", also used to pick the checkpoint")
        + f"): {scores.episodes} episodes, {scores.steps} steps; "
        "L1 = mean absolute error over state dims, raw units; ms = batch-1 forecast latency "
        "(one thread; median of 300 calls, interleaved with the other rows' calls).",
        "",
        "Windows scored per horizon: " + ", ".join(f"h{h} {scores.windows[h]}" for h in hs) + ".",
        *_unreached_note(scores),
        "",
        *markdown_table(rows, shown),
    ]
    norm_cols = [f"L1norm@{h}" for h in hs] + [f"L1norm[{g}]@{h}" for g in scores.groups for h in hs if h >= 8]
    md += ["", "Normalised L1 (each dim divided by the training data's std):", ""]
    md += markdown_table(rows, ["belief", *norm_cols])
    write_markdown(out / "belief_errors.md", md)
    fig = new_figure((6.5, 4))
    ax = fig.subplots()
    for r in rows:
        h_ok = [h for h in hs if r[f"L1norm@{h}"] is not None]
        style = "--" if r["model"] == "-" else "-"
        ax.plot(h_ok, [r[f"L1norm@{h}"] for h in h_ok], marker="o", label=r["belief"], linestyle=style)
    ax.set_xscale("log", base=2)
    ax.set(xlabel="forecast horizon (steps)", ylabel="normalised L1 error")
    ax.set_title(f"Belief error vs horizon: {scores.env_id or scores.dataset}")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, out / "belief_errors.png")
    return md


def _unreached_note(scores: HeldOutScores) -> list[str]:
    """A sentence for the horizons no held-out window reached (their cells show as missing), if any."""
    unreached = [h for h in scores.horizons if scores.windows[h] == 0]
    if not unreached:
        return []
    note = (
        f"No held-out window scored reaches h = {', '.join(map(str, unreached))}, so those cells are {MISSING}: "
        f"nothing was measured there (the longest held-out episode has {scores.reachable} steps"
    )
    sampled_short = [h for h in unreached if h <= scores.reachable]
    if sampled_short:  # an episode is long enough, but none of the windows sampled starts early enough in it
        note += f"; more --windows would reach h = {', '.join(map(str, sampled_short))}"
    return [note + ")."]


def evaluate_checkpoints(
    checkpoints: Sequence[str | os.PathLike],
    *,
    dataset: str | None = None,
    root: str | os.PathLike | None = None,
    horizons: Sequence[int] = (1, 8, 32, 64, 128),
    n_windows: int = 2048,
    out_dir: str | os.PathLike = "belief_eval",
    latency_delays: Sequence[int] = (8, 32, 128),
    labels: Sequence[str] | None = None,
    quiet: bool = False,
) -> list[dict[str, Any]]:
    """Score belief checkpoints on the held-out episodes of their dataset; write table, CSV and plot.

    See :func:`score_checkpoints` (the rows) and :func:`write_belief_report` (the files).
    """
    scores = score_checkpoints(
        checkpoints,
        dataset=dataset,
        root=root,
        horizons=horizons,
        n_windows=n_windows,
        latency_delays=latency_delays,
        labels=labels,
    )
    md = write_belief_report(scores, out_dir)
    if not quiet:
        print("\n".join(md))
        print(f"\nwritten: {Path(out_dir) / 'belief_errors.md'}, .csv, .png")
    return scores.rows

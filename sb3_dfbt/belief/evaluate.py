"""Belief accuracy per horizon and per-step latency: the measurements behind ``eval-belief``."""

from __future__ import annotations

import csv
import io
import statistics
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from sb3_dfbt.belief.base import BeliefModel
from sb3_dfbt.belief.checkpoint import load_belief
from sb3_dfbt.data import NormStats, WindowDataset, load_episodes, split_train_val_test
from sb3_dfbt.files import save_figure_atomic, write_text_atomic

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


@torch.no_grad()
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
) -> dict[int, dict[str, float]]:
    """L1 forecast error at each horizon h (forecast of s_{k+h}), over held-out windows.

    ``model=None`` scores the "state does not change" guess. One pass of full-horizon windows
    gives every h (forecast h does not depend on later rows). Per horizon: ``l1`` (raw units,
    mean over dims), ``l1_norm`` (each dim divided by ``norm_std``, the dataset's state std),
    ``l1_norm[<group>]`` per group, and ``n`` (windows that reach that far in their episode).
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
            t = {k: torch.as_tensor(v) for k, v in batch.items()}
            pred = model.forecast(t["observation"], t["actions"], t["rewards"], t["mask"]).numpy()
        err = np.abs(pred - batch["targets"])
        for h in horizons:
            valid = batch["mask"][:, h - 1] > 0
            sums[h] += err[valid, h - 1].sum(0)
            counts[h] += int(valid.sum())
    out = {}
    for h in horizons:
        per_dim = sums[h] / max(counts[h], 1)
        row = {"l1": float(per_dim.mean()), "l1_norm": float((per_dim / std).mean()), "n": counts[h]}
        for name, sl in (groups or {}).items():
            row[f"l1_norm[{name}]"] = float((per_dim[sl] / std[sl]).mean())
        out[h] = row
    return out


def held_out_split(metadata: dict, episodes: list) -> tuple[list, list, str]:
    """``(train, held_out, kind)`` for a checkpoint's ``metadata``, as its pretraining split ``episodes``.

    ``kind`` is ``"test"`` when the checkpoint was pretrained with a test split (``test_fraction``
    > 0: episodes neither training nor checkpoint selection saw), else ``"validation"`` (held out
    from training, but used to pick the checkpoint).
    """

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
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@torch.inference_mode()
def forecast_latency_ms(
    model: BeliefModel, delay: int, *, calls: int = 300, warmup: int = 50, threads: int = 1
) -> float:
    """Median wall time (ms) of one batch-1 forecast over a window of ``delay`` steps."""
    model.eval()
    obs = torch.zeros(1, model.obs_dim)
    actions = torch.zeros(1, delay, model.act_dim)
    rewards = torch.zeros(1, delay)
    mask = torch.ones(1, delay)
    times = []
    with _threads(threads):
        for i in range(warmup + calls):
            start = time.perf_counter()
            model.forecast(obs, actions, rewards, mask)
            if i >= warmup:
                times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def evaluate_checkpoints(
    checkpoints,
    *,
    dataset=None,
    root=None,
    horizons=(1, 8, 32, 64, 128),
    n_windows: int = 2048,
    out_dir="belief_eval",
    latency_delays=(8, 32, 128),
    labels=None,
    quiet: bool = False,
) -> list[dict]:
    """Score belief checkpoints on the held-out episodes of their dataset; write table, CSV and plot.

    The held-out split is the one the first checkpoint was pretrained with (its metadata): its
    test episodes when it has a test split, else its validation episodes (see
    :func:`held_out_split`). Rows: one per checkpoint plus the "state does not change" guess.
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
    root = root if root is not None else meta.get("dataset_root")
    episodes, ds_meta = load_episodes(dataset, root=root)
    train_eps, val_eps, split_kind = held_out_split(meta, episodes)
    if not val_eps:
        raise ValueError(f"{dataset}: no held-out episodes (val_fraction=0); pretrain with --val-fraction > 0")
    horizons = sorted(set(int(h) for h in horizons))
    data = WindowDataset(val_eps, max(horizons))
    std = NormStats.from_episodes(train_eps).obs_std
    groups = dim_groups(ds_meta.get("env_id"), data.obs_dim)
    labels = list(labels) if labels is not None else [Path(p).stem for p in checkpoints]

    rows = []
    entries = [("state does not change", None)] + list(zip(labels, models, strict=True))
    for label, model in entries:
        usable = [h for h in horizons if model is None or h <= model.horizon]
        errors = horizon_errors(model, data, usable, n_windows=n_windows, groups=groups, norm_std=std)
        row = {"belief": label, "model": "-" if model is None else type(model).__name__}
        if model is not None:
            row["updates"] = model.checkpoint_metadata.get("updates")
        for h in horizons:
            e = errors.get(h)
            row[f"L1@{h}"] = None if e is None else e["l1"]
            row[f"L1norm@{h}"] = None if e is None else e["l1_norm"]
            for g in groups:
                row[f"L1norm[{g}]@{h}"] = None if e is None else e[f"l1_norm[{g}]"]
        for d in latency_delays:
            usable_delay = model is not None and d <= model.horizon
            row[f"ms@{d}"] = forecast_latency_ms(model, d) if usable_delay else None
        rows.append(row)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=keys)
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(out / "belief_errors.csv", buf.getvalue())

    def fmt(v):
        return "–" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))

    shown = ["belief", "updates"] + [f"L1@{h}" for h in horizons] + [f"ms@{d}" for d in latency_delays]
    md = [
        f"Held-out episodes of `{dataset}` ({split_kind} split"
        + ("" if split_kind == "test" else ", also used to pick the checkpoint")
        + f"): {len(val_eps)} episodes, {sum(len(e) for e in val_eps)} steps; "
        f"L1 = mean absolute error over state dims, raw units; ms = batch-1 forecast latency, one thread.",
        "",
        "| " + " | ".join(shown) + " |",
        "|" + "---|" * len(shown),
    ]
    md += ["| " + " | ".join(fmt(r.get(k)) for k in shown) + " |" for r in rows]
    norm_cols = [f"L1norm@{h}" for h in horizons] + [f"L1norm[{g}]@{h}" for g in groups for h in horizons if h >= 8]
    md += ["", "Normalised L1 (each dim divided by the training data's std):", ""]
    md += ["| belief | " + " | ".join(norm_cols) + " |", "|---|" + "---|" * len(norm_cols)]
    md += ["| " + r["belief"] + " | " + " | ".join(fmt(r.get(k)) for k in norm_cols) + " |" for r in rows]
    write_text_atomic(out / "belief_errors.md", "\n".join(md) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for r in rows:
        hs = [h for h in horizons if r[f"L1norm@{h}"] is not None]
        ax.plot(
            hs,
            [r[f"L1norm@{h}"] for h in hs],
            marker="o",
            label=r["belief"],
            linestyle="--" if r["model"] == "-" else "-",
        )
    ax.set_xscale("log", base=2)
    ax.set_xlabel("forecast horizon (steps)")
    ax.set_ylabel("normalised L1 error")
    ax.set_title(f"Belief error vs horizon: {ds_meta.get('env_id') or dataset}")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure_atomic(fig, out / "belief_errors.png")
    plt.close(fig)
    if not quiet:
        print("\n".join(md))
        print(f"\nwritten: {out / 'belief_errors.md'}, .csv, .png")
    return rows

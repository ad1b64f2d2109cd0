"""What makes DFBT learn on a CPU: design variants side by side under one short budget.

    python benchmarks/dfbt_calibration.py                  # HalfCheetah-v5, 2 minutes per variant
    python benchmarks/dfbt_calibration.py --minutes 0.5    # quick look

Each variant is trained on the same mixed dataset as ``belief_accuracy.py`` (collected
there), with the same seed and wall-clock budget, two at a time on one thread each, and
scored on the same held-out windows. The recursive MLP is the reference to beat. Writes
``results/dfbt_calibration.{md,csv,png}`` (``--results`` puts them elsewhere).
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import torch as th
from belief_accuracy import HORIZON, ensure_dataset  # a sibling script: Python puts benchmarks/ on sys.path to run one
from tqdm.auto import tqdm

from sb3_dfbt.belief import make_belief, train_belief
from sb3_dfbt.belief.evaluate import dim_groups, horizon_errors
from sb3_dfbt.data import NormStats, WindowDataset, load_episodes, split_episodes
from sb3_dfbt.report import (
    header,
    machine_description,
    markdown_table,
    new_figure,
    save_figure,
    script_command,
    write_csv,
    write_markdown,
)

HERE = Path(__file__).resolve().parent

HORIZONS = [1, 8, 32, 64, 128]
BASE = dict(d_model=64, n_layers=2)
# (label, model, config, training options): each row changes one thing from the row it builds on.
VARIANTS: list[tuple[str, str, dict, dict]] = [
    ("recursive MLP (reference)", "mlp", {}, {}),
    (
        "plain DFBT tokens (kernel 1), lr 1e-3",
        "dfbt",
        {**BASE, "action_kernel": 1},
        {"lr": 1e-3, "random_lengths": False},
    ),
    ("+ causal action kernel 8", "dfbt", {**BASE, "action_kernel": 8}, {"lr": 1e-3, "random_lengths": False}),
    ("+ kernel 16", "dfbt", {**BASE, "action_kernel": 16}, {"lr": 1e-3, "random_lengths": False}),
    (
        "kernel 16 + MLP state encoder",
        "dfbt",
        {**BASE, "action_kernel": 16, "state_hidden": 256},
        {"lr": 1e-3, "random_lengths": False},
    ),
    ("kernel 16, lr 2e-3", "dfbt", {**BASE, "action_kernel": 16}, {"lr": 2e-3, "random_lengths": False}),
    ("kernel 16, random lengths", "dfbt", {**BASE, "action_kernel": 16}, {"lr": 1e-3, "random_lengths": "uniform"}),
    (
        "kernel 16, lr 2e-3, random lengths",
        "dfbt",
        {**BASE, "action_kernel": 16},
        {"lr": 2e-3, "random_lengths": "uniform"},
    ),
    (
        "kernel 16, lr 2e-3, random lengths ∝ L",
        "dfbt",
        {**BASE, "action_kernel": 16},
        {"lr": 2e-3, "random_lengths": "proportional"},
    ),
    (
        "d_model 128, kernel 16, lr 2e-3, random lengths ∝ L",
        "dfbt",
        {"d_model": 128, "n_layers": 2, "action_kernel": 16},
        {"lr": 2e-3, "random_lengths": "proportional"},
    ),
]


def run_variant(
    dataset_id: str,
    root: str,
    label: str,
    name: str,
    config: dict,
    options: dict,
    minutes: float,
    seed: int,
    n_windows: int,
):

    th.set_num_threads(1)

    episodes, meta = load_episodes(dataset_id, root=root)
    train_eps, val_eps = split_episodes(episodes, 0.1, seed)
    stats = NormStats.from_episodes(train_eps)
    train, val = WindowDataset(train_eps, HORIZON), WindowDataset(val_eps, HORIZON)
    th.manual_seed(seed)
    model = make_belief(name, train.obs_dim, train.act_dim, HORIZON, stats, **config)
    result = train_belief(
        model, train, val, max_updates=None, time_budget_s=60 * minutes, seed=seed, progress=False, **options
    )
    errors = horizon_errors(
        model,
        val,
        HORIZONS,
        n_windows=n_windows,
        norm_std=stats.obs_std,
        groups=dim_groups(meta["env_id"], train.obs_dim),
    )
    row = {"variant": label, "updates": result.updates}
    for h in HORIZONS:
        row[f"L1@{h}"] = errors[h]["l1"]
    for h in HORIZONS:
        row[f"L1norm@{h}"] = errors[h]["l1_norm"]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--minutes", type=float, default=2.0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--windows", type=int, default=1024)
    parser.add_argument("--data-root", type=Path, default=HERE / "data" / "minari")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--results", type=Path, default=HERE / "results", help="where the table and plot go")
    args = parser.parse_args()

    dataset_id = ensure_dataset(args.env, args.data_root, args.seed)
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = [
            pool.submit(
                run_variant,
                dataset_id,
                str(args.data_root),
                label,
                name,
                config,
                options,
                args.minutes,
                args.seed,
                args.windows,
            )
            for label, name, config, options in VARIANTS
        ]
        rows = [f.result() for f in tqdm(futures, desc="variants")]

    stem = args.results / "dfbt_calibration"
    write_csv(stem.with_suffix(".csv"), rows)
    cols = [f"L1@{h}" for h in HORIZONS] + [f"L1norm@{h}" for h in HORIZONS]
    lines = header(
        f"DFBT calibration on {args.env}",
        f"dataset `{dataset_id}`, horizon {HORIZON}, {args.minutes:g} min of training per variant, {args.jobs} at "
        f"once, one thread each, seed {args.seed}",
        "L1: mean absolute error over state dims (raw units); L1norm: each dim divided by the training data's std",
        command=script_command(__file__),
        machine=machine_description(versions=["torch"]),
    )
    lines += markdown_table(rows, ["variant", "updates", *cols], align="lr" + "r" * len(cols))
    write_markdown(stem.with_suffix(".md"), lines)

    save_figure(error_figure(rows, args), stem.with_suffix(".png"))
    print("\n".join(lines))


def error_figure(rows: list[dict], args: argparse.Namespace):
    """The L1 error of each variant against the forecast horizon."""
    fig = new_figure((7.5, 4.2))
    ax = fig.subplots()
    for r in rows:
        ax.plot(
            HORIZONS,
            [r[f"L1@{h}"] for h in HORIZONS],
            marker="o",
            label=r["variant"],
            linestyle="--" if r["variant"].startswith("recursive") else "-",
        )
    ax.set_xscale("log", base=2)
    ax.set_xlabel("forecast horizon (steps)")
    ax.set_ylabel("L1 error (raw units)")
    ax.set_title(f"DFBT variants vs recursive MLP, {args.env}, {args.minutes:g} min each")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()

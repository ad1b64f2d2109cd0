"""Delayed control: DFBT-SAC against the baselines, normalised by delay-free SAC.

    python benchmarks/delayed_control.py                          # Pendulum-v1, Δ = 8 and 16, 3 seeds
    python benchmarks/delayed_control.py --steps 2000 --seeds 0   # quick look
    python benchmarks/delayed_control.py --env HalfCheetah-v5 --delays 32 1:32 --steps 20000 --jobs 1

``--delays`` takes constant delays (``32``) and uniform ranges (``1:32`` is U(1,32), ordered
arrival unless ``--arrival independent``). Every finished run is saved under ``--runs``
(one JSON each, written atomically) and reused when the same command runs again, so a long
comparison can be stopped and resumed; the tables are rebuilt from all saved runs.

Methods (same SB3 SAC settings, budget and seeds): DFBT-SAC (N=8), DFBT-SAC(1), A-SAC (SAC
on the flattened augmented state), BPQL, SAC on a recursive belief (RecursiveMLP), and
delay-free SAC, which gives the reference R_sac. The beliefs are pretrained on the task's
mixed dataset (``belief_accuracy.py`` collects it) unless ``--dfbt``/``--recursive`` name
checkpoints. Evaluation: deterministic actions in the delayed env, seeds 10000+, never the
training seeds. Writes ``results/delayed_control_<env>.{md,csv}``, learning curves
``results/delayed_control_<env>.png`` and the references ``results/references.json``.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import io
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from belief_accuracy import ensure_dataset, machine, slug  # noqa: E402

from sb3_dfbt.cli import parse_delay_arg  # noqa: E402
from sb3_dfbt.evaluation.methods import METHODS as ALL_METHODS  # noqa: E402
from sb3_dfbt.io import write_text_atomic  # noqa: E402

RESULTS = HERE / "results"
METHODS = [m for m in ALL_METHODS if m != "SAC (no delay)"]


def delay_label(delay: int | tuple[int, int] | None) -> str:
    return "none" if delay is None else str(delay) if isinstance(delay, int) else f"U({delay[0]},{delay[1]})"


def run_one(env_id: str, method: str, delay, seed: int, steps: int, eval_every: int, episodes: int, beliefs: dict[str, str],
            arrival: str, cache: Path):
    """Train one agent with a learning curve; save and return its final evaluation (runs in a worker)."""
    import torch

    from sb3_dfbt.evaluation.methods import train_and_evaluate

    torch.set_num_threads(1)
    result = train_and_evaluate(env_id, method, delay, seed, steps, beliefs=beliefs, arrival=arrival, eval_every=eval_every, episodes=episodes)
    result.update(delay=delay_label(delay), beliefs=beliefs)
    write_text_atomic(cache, json.dumps(result, indent=1))
    return result


def pretrain(env_id: str, dataset_id: str, root: Path, model: str, horizon: int, minutes: float, out: Path, seed: int) -> str:
    from sb3_dfbt.cli import main as cli

    if not out.is_file():
        cli(["pretrain", "--dataset", dataset_id, "--root", str(root), "--model", model, "--horizon", str(horizon)]
            + ["--minutes", str(minutes), "--updates", "1000000000", "--threads", "2", "--seed", str(seed), "--out", str(out)])
    return str(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--delays", type=parse_delay_arg, nargs="+", default=[8, 16], help="constant (32) or range (1:32)")
    parser.add_argument("--arrival", choices=["ordered", "independent"], default="ordered", help="arrival mode for ranges")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=METHODS, help="train only these (tables need all of them)")
    parser.add_argument("--steps", type=int, default=12_000, help="env steps per run")
    parser.add_argument("--eval-every", type=int, default=2_000)
    parser.add_argument("--episodes", type=int, default=10, help="final evaluation episodes")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--dfbt", type=Path, help="DFBT checkpoint (default: pretrain one)")
    parser.add_argument("--recursive", type=Path, help="RecursiveMLP checkpoint (default: pretrain one)")
    parser.add_argument("--pretrain-minutes", type=float, default=1.5)
    parser.add_argument("--data-root", type=Path, default=HERE / "data" / "minari")
    parser.add_argument("--runs", type=Path, default=HERE / "runs" / "delayed_control")
    parser.add_argument("--results", type=Path, default=RESULTS, help="where tables, plots and references go")
    args = parser.parse_args()
    results_dir = args.results
    results_dir.mkdir(parents=True, exist_ok=True)
    from tqdm.auto import tqdm

    from sb3_dfbt.evaluation import normalized_return, random_returns, save_references

    horizon = max(d if isinstance(d, int) else d[1] for d in args.delays)
    dataset_id = ensure_dataset(args.env, args.data_root, 0)
    runs = args.runs / slug(args.env)
    beliefs = {
        "dfbt": str(args.dfbt) if args.dfbt else pretrain(args.env, dataset_id, args.data_root, "dfbt", horizon, args.pretrain_minutes, runs / f"dfbt-h{horizon}.pt", 0),
        "recursive": str(args.recursive) if args.recursive else pretrain(args.env, dataset_id, args.data_root, "mlp", horizon, args.pretrain_minutes, runs / f"mlp-h{horizon}.pt", 0),
    }
    jobs = [(args.env, "SAC (no delay)", None, s) for s in args.seeds]
    jobs += [(args.env, m, d, s) for d in args.delays for m in args.methods for s in args.seeds]
    results, todo = [], []
    for job in jobs:
        _, method, delay, seed = job
        arrival = args.arrival if isinstance(delay, tuple) else "ordered"
        cache = runs / "agents" / f"{slug(method)}_{slug(delay_label(delay))}_{arrival}_s{seed}_{args.steps}steps.json"
        if cache.is_file():
            results.append(json.loads(cache.read_text()))
        else:
            todo.append((*job, args.steps, args.eval_every, args.episodes, beliefs, arrival, cache))
    print(f"{len(results)} runs reused from {runs / 'agents'}, {len(todo)} to train")
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(run_one, *job) for job in todo]
        for fut in tqdm(as_completed(futures), total=len(futures), desc="training agents"):
            results.append(fut.result())
    if set(args.methods) != set(METHODS):
        print(f"runs saved in {runs / 'agents'}; run again without --methods to build the tables")
        return
    labels = [delay_label(d) for d in args.delays]

    sac = [r for r in results if r["method"] == "SAC (no delay)"]
    r_sac = float(np.mean([np.mean(r["returns"]) for r in sac]))
    rand = random_returns(args.env, args.episodes)
    r_random = float(np.mean(rand))
    command = "python " + " ".join([os.path.relpath(__file__)] + sys.argv[1:])
    save_references(
        results_dir / "references.json",
        args.env,
        rand,
        [float(np.mean(r["returns"])) for r in sac],
        dict(command=command, steps=args.steps, seeds=args.seeds, episodes=args.episodes, protocol="deterministic actions, seeds 10000+",
             sac="SB3 SAC defaults", machine=machine()),
    )

    rows = []
    for d in labels:
        for m in METHODS + ["SAC (no delay)"]:
            rs = [r for r in results if r["method"] == m and (r["delay"] == d or m == "SAC (no delay)")]
            norm = [normalized_return(float(np.mean(r["returns"])), r_random, r_sac) for r in rs]
            rows.append(dict(delay=d, method=m, seeds=len(rs), return_mean=float(np.mean([np.mean(r["returns"]) for r in rs])),
                             norm_mean=float(np.mean(norm)), norm_std=float(np.std(norm)),
                             ms_per_step=1e3 * float(np.mean([r["seconds_per_step"] for r in rs]))))
    stem = results_dir / f"delayed_control_{slug(args.env)}"
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(stem.with_suffix(".csv"), buf.getvalue())

    lines = [
        f"# Delayed control on {args.env}",
        "",
        f"- command: `{command}`",
        f"- machine: {machine()}",
        f"- date: {dt.datetime.now(dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- {args.steps} env steps per run, SB3 SAC defaults for every method, seeds {args.seeds}, {args.jobs} runs at once (one thread each); "
        f"delay ranges use {args.arrival} arrival",
        f"- final score: {args.episodes} deterministic episodes on seeds 10000+; R_random = {r_random:.1f} (uniform actions), R_sac = {r_sac:.1f} (delay-free SAC, same budget and seeds)",
        f"- beliefs: DFBT `{beliefs['dfbt']}`, RecursiveMLP `{beliefs['recursive']}` "
        + ("(given with --dfbt / --recursive)" if args.dfbt or args.recursive
           else f"(horizon {horizon}, {args.pretrain_minutes:g} min of pretraining each on `{dataset_id}`)"),
        "- ms/step: training wall time per env step (gradient step included), mean over seeds",
        "",
        "| Δ | method | normalised return (mean ± std over seeds) | return | ms/step |",
        "|---|---|---|---:|---:|",
    ]
    lines += [f"| {r['delay']} | {r['method']} | {r['norm_mean']:.2f} ± {r['norm_std']:.2f} | {r['return_mean']:.1f} | {r['ms_per_step']:.1f} |" for r in rows]
    ms = {(r["delay"], r["method"]): r["ms_per_step"] for r in rows}
    lines += ["", "Wall time per env step of DFBT-SAC against plain SAC on the same delayed env (A-SAC), same run:", ""]
    lines += [f"- Δ = {d}: {ms[(d, 'DFBT-SAC')] / ms[(d, 'A-SAC')]:.2f}× ({ms[(d, 'DFBT-SAC')]:.1f} vs {ms[(d, 'A-SAC')]:.1f} ms)" for d in labels]
    write_text_atomic(stem.with_suffix(".md"), "\n".join(lines) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sb3_dfbt.io import save_figure_atomic

    fig, axes = plt.subplots(1, len(labels), figsize=(5 * len(labels), 3.8), squeeze=False)
    for ax, d in zip(axes[0], labels):
        for m in METHODS + ["SAC (no delay)"]:
            rs = [r for r in results if r["method"] == m and (r["delay"] == d or m == "SAC (no delay)")]
            xs = [x for x, _ in rs[0]["curve"]]
            ys = np.array([[y for _, y in r["curve"]] for r in rs])
            ax.plot(xs, ys.mean(0), label=m, linestyle="--" if m.startswith("SAC (no") else "-")
            ax.fill_between(xs, ys.min(0), ys.max(0), alpha=0.15)
        ax.set_title(f"{args.env}, Δ = {d}")
        ax.set_xlabel("env steps")
        ax.set_ylabel("return (3 eval episodes)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    save_figure_atomic(fig, stem.with_suffix(".png"))
    print("\n".join(lines))


if __name__ == "__main__":
    main()

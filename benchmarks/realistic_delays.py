"""Realistic delays on Pendulum-v1 (issue #31): latency processes, lost states, an action delay, a recorded trace.

    OMP_NUM_THREADS=1 python benchmarks/realistic_delays.py --jobs 2          # train what is missing, then table
    python benchmarks/realistic_delays.py --table-only                        # rebuild the table from saved runs

Every method trains with the same SB3 SAC settings, budget and seeds in each setting, and is scored in the
same delayed env (deterministic actions, evaluation seeds 10000+). Scores are normalised by uniform actions
and by delay-free SAC of the same budget and seeds: (R − R_random) / (R_sac − R_random). Besides the score,
the table reports what the realistic link costs the delay-free critic: ``transitions/step`` (replay rows
per env step), ``dropped`` (rows dropped because every bootstrap state was lost) and ``stale`` (final
evaluation episodes the wrapper's watchdog truncated because the freshest delivered state was older than
the window).

The settings (``SETTINGS``): Gamma(mean 8, shape 2, max 32) latencies; U(1,16) with 10% i.i.d. loss; a
bursty Gilbert–Elliott link (good U(1,4), bad U(8,32), switching 0.05 / 0.2, 20% loss while bad); an action
delay of 2 steps with U(1,16) observation delays; and a synthetic heavy-tailed trace (``synthetic_trace``:
1 + ⌊2·Pareto(1.5)⌋ steps, seeded, with latencies above 32 replayed as 32, as ``Trace(max=32)`` does), which
stands in for a recorded one and is labelled so. All arrive in order (``arrival="ordered"``).

The one DFBT belief (horizon 32, which covers every setting's window H + κ) is pretrained for
``--pretrain-updates`` on Pendulum's mixed dataset (collected by ``belief_accuracy.py`` when missing) and
committed beside the runs, with a JSON of how it was made. Each finished run is a JSON under
``results/realistic_delays/runs``, written atomically; the same command skips it, so the table can be built
over several sessions. Writes ``results/realistic_delays/pendulum-v1.{md,csv,png}``.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from belief_accuracy import ensure_dataset  # a sibling script: Python puts benchmarks/ on sys.path to run one
from delayed_control import belief_section, check_belief, pretrain

from sb3_dfbt.evaluation import normalized_return, random_returns
from sb3_dfbt.evaluation.methods import NEEDS_BELIEF, method_inputs, result_counts, train_and_evaluate
from sb3_dfbt.files import write_text_atomic
from sb3_dfbt.report import (
    header,
    machine_description,
    markdown_table,
    new_figure,
    save_figure,
    script_command,
    slug,
    write_csv,
    write_markdown,
)

HERE = Path(__file__).resolve().parent
FOLDER = HERE / "results" / "realistic_delays"
ENV = "Pendulum-v1"
HORIZON = 32
REFERENCE = "SAC (no delay)"
METHODS = ("DFBT-SAC", "DFBT-SAC(1)", "DFBT-SAC(1) (acted)", "SAC on DFBT belief", "BPQL", "ADRL", "A-SAC")


def synthetic_trace(n: int = 2000, seed: int = 2026) -> list[int]:
    """A heavy-tailed latency sample in steps, 1 + ⌊2·Pareto(α = 1.5)⌋: synthetic, standing in for a recorded trace."""
    rng = np.random.default_rng(seed)
    return [int(v) for v in 1 + np.floor(2 * rng.pareto(1.5, n))]


#: label -> the wrapper's delay (a JSON form), loss and action delay.
SETTINGS: dict[str, dict[str, Any]] = {
    "Gamma(8, 2, max 32)": dict(delay={"gamma": {"mean": 8, "shape": 2, "max": 32}}),
    "U(1,16), 10% loss": dict(delay=[1, 16], loss=0.1),
    "Bursty, 20% loss when bad": dict(
        delay={"bursty": {"good": [1, 4], "bad": [8, 32], "p_good_to_bad": 0.05, "p_bad_to_good": 0.2, "loss_bad": 0.2}}
    ),
    "U(1,16), action delay 2": dict(delay=[1, 16], action_delay=2),
    "synthetic heavy-tailed trace": dict(delay={"trace": {"latencies": synthetic_trace(), "max": HORIZON}}),
}


def run_path(runs: Path, setting: str, method: str, seed: int, steps: int) -> Path:
    return runs / f"{slug(setting)}--{slug(method)}--seed{seed}--{steps}.json"


def run_one(job: tuple[str, str, int, int, dict[str, str], str]) -> dict[str, Any]:
    """Train and score one (setting, method, seed); save it (runs in a worker process)."""
    setting, method, seed, steps, beliefs, out = job
    th.set_num_threads(1)
    spec = SETTINGS.get(setting, dict(delay=1))  # the delay-free reference ignores the delay
    result = train_and_evaluate(
        ENV,
        method,
        spec["delay"],
        seed,
        steps,
        beliefs=beliefs if method in NEEDS_BELIEF else None,
        loss=spec.get("loss", 0.0),
        action_delay=spec.get("action_delay", 0),
    )
    result.update(
        setting=setting, beliefs={k: Path(v).name for k, v in beliefs.items()} if method in NEEDS_BELIEF else {}
    )
    write_text_atomic(out, json.dumps(result, indent=1, default=float))
    print(f"{setting} | {method} | seed {seed}: {np.mean(result['returns']):.1f}", flush=True)
    return result


def jobs_to_run(args: argparse.Namespace, beliefs: dict[str, str]) -> list[tuple]:
    runs = args.folder / "runs"
    todo = [(REFERENCE, REFERENCE, seed) for seed in args.seeds]
    todo += [(setting, method, seed) for setting in args.settings for method in args.methods for seed in args.seeds]
    jobs = []
    for setting, method, seed in todo:
        out = run_path(runs, setting, method, seed, args.steps)
        if not out.exists():
            jobs.append((setting, method, seed, args.steps, beliefs, str(out)))
    return jobs


def the_belief(args: argparse.Namespace) -> tuple[dict[str, str], dict[str, Any]]:
    """The committed DFBT checkpoint (pretrained here first when missing), checked against the no-change guess."""
    out = Path(the_belief_path(args))
    if not out.exists():
        dataset_id = ensure_dataset(ENV, args.data_root, 0)
        pretrain(dataset_id, args.data_root, "dfbt", HORIZON, args.pretrain_updates, 1, out, 0)
    return {"dfbt": str(out)}, check_belief(str(out), HORIZON, args.data_root)


def saved_runs(folder: Path, steps: int) -> list[dict[str, Any]]:
    runs = [json.loads(p.read_text()) for p in sorted((folder / "runs").glob(f"*--{steps}.json"))]
    return [r for r in runs if r.get("steps") == steps]


def table_rows(runs: list[dict[str, Any]], r_random: float, r_sac: float) -> list[dict[str, Any]]:
    rows = []
    for setting in SETTINGS:
        for method in METHODS:
            mine = sorted(
                (r for r in runs if r["setting"] == setting and r["method"] == method), key=lambda r: r["seed"]
            )
            if not mine:
                continue
            scores = [normalized_return(float(np.mean(r["returns"])), r_random, r_sac) for r in mine]
            counts = [result_counts(r) for r in mine]
            per_step = [c["transitions_per_step"] for c in counts]
            dropped = [c["dropped_transitions"] for c in counts]
            rows.append(
                {
                    "setting": setting,
                    "method": method,
                    "normalised": f"{np.mean(scores):.2f} ± {np.std(scores):.2f}",
                    "seeds": len(scores),
                    "transitions/step": None if None in per_step else float(np.mean(per_step)),
                    "dropped": None if None in dropped else int(np.sum(dropped)),
                    "stale": int(sum(c["stale_episodes"] for c in counts)),
                    "_mean": float(np.mean(scores)),
                    "_scores": scores,
                }
            )
    return rows


def figure(rows: list[dict[str, Any]]):
    """One group of bars per setting, one bar per method, each seed's score a dot."""
    fig = new_figure((11.0, 4.8))
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / len(METHODS)
    labelled: set[str] = set()
    for s, setting in enumerate(SETTINGS):
        for m, method in enumerate(METHODS):
            row = next((r for r in rows if r["setting"] == setting and r["method"] == method), None)
            if row is None:
                continue
            x = s + (m - (len(METHODS) - 1) / 2) * width
            ax.bar(x, row["_mean"], width, color=f"C{m}", label=None if method in labelled else method)
            labelled.add(method)
            ax.scatter([x] * len(row["_scores"]), row["_scores"], color="black", s=6, zorder=3)
    ax.axhline(1.0, color="grey", linestyle="--", linewidth=1)
    ax.set_xticks(range(len(SETTINGS)), list(SETTINGS), fontsize=8)
    ax.set_ylabel("normalised return (delay-free SAC = 1)")
    ax.set_title(f"{ENV}: realistic delays")
    ax.legend(fontsize=7, ncol=4, loc="lower left")
    fig.tight_layout()
    return fig


def write_table(args: argparse.Namespace, belief_check: dict[str, Any] | None) -> None:
    runs = saved_runs(args.folder, args.steps)
    reference = [r for r in runs if r["method"] == REFERENCE]
    if not reference:
        raise SystemExit(f"{args.folder}: no {REFERENCE!r} runs at {args.steps} steps yet; train them first")
    r_sac = float(np.mean([np.mean(r["returns"]) for r in reference]))
    r_random = float(np.mean(random_returns(ENV, 10)))
    rows = table_rows(runs, r_random, r_sac)
    shown = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
    stem = args.folder / slug(ENV)
    write_csv(stem.with_suffix(".csv"), shown)
    inputs = [f"- {m}: actor on {method_inputs(m)[0]}; critic on {method_inputs(m)[1]}" for m in METHODS]
    lines = header(
        f"Realistic delays on {ENV}",
        f"{args.steps} env steps per run, SB3 SAC defaults, final score over 10 deterministic episodes on seeds "
        f"10000+; R_random = {r_random:.1f} (uniform actions), R_sac = {r_sac:.1f} (delay-free SAC, same budget, "
        f"{len(reference)} seeds)",
        f"DFBT belief: {Path(the_belief_path(args)).name} (committed here)",
        "the synthetic trace is a seeded Pareto sample (see the script), not a recorded network trace",
        command=script_command(__file__),
        machine=machine_description(versions=["torch"]),
    )
    lines += markdown_table(shown, formats={"transitions/step": ".2f"}) + ["", "What each method learns on:", ""]
    lines += inputs
    if belief_check is not None:
        lines += ["", *belief_section({"dfbt": belief_check}, HORIZON)]
    write_markdown(stem.with_suffix(".md"), lines)
    save_figure(figure(rows), stem.with_suffix(".png"))
    print("\n".join(lines))


def the_belief_path(args: argparse.Namespace) -> str:
    return str(args.folder / f"dfbt-h{HORIZON}-u{args.pretrain_updates}.pt")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=10_000, help="env steps per run")
    parser.add_argument("--jobs", type=int, default=2, help="runs trained at once (one torch thread each)")
    parser.add_argument("--pretrain-updates", type=int, default=3000, help="the DFBT belief's pretraining updates")
    parser.add_argument("--data-root", type=Path, default=HERE / "data" / "minari")
    parser.add_argument("--folder", type=Path, default=FOLDER)
    parser.add_argument("--table-only", action="store_true", help="rebuild the table from the saved runs")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    check = None
    if not args.table_only:
        beliefs, check = the_belief(args)
        jobs = jobs_to_run(args, beliefs)
        print(f"{len(jobs)} run(s) to train, {args.jobs} at a time", flush=True)
        with ProcessPoolExecutor(args.jobs) as pool:
            list(pool.map(run_one, jobs))
    write_table(args, check)


if __name__ == "__main__":
    main()

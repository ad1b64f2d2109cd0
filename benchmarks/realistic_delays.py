"""Realistic delays (issue #31): latency processes, lost states, an action delay, a recorded trace.

    OMP_NUM_THREADS=1 python benchmarks/realistic_delays.py --jobs 2          # Pendulum-v1: train what is missing
    OMP_NUM_THREADS=1 python benchmarks/realistic_delays.py --env HalfCheetah-v5 --jobs 2   # HalfCheetah, 50k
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

The DFBT belief (horizon 32, which covers every setting's window H + κ) is pretrained for
``--pretrain-updates`` on Pendulum's mixed dataset (collected by ``belief_accuracy.py`` when missing) and
committed beside the runs, with a JSON of how it was made and its check against the no-change guess
(``.check.json``, with its SHA-256): a fresh clone has the checkpoint but not the dataset to check it on. The
action delay has a belief of its own, without reward tokens (``belief_config``): the window's last κ rows are
actions whose rewards have not happened yet, and ``BeliefObservation`` refuses a belief that reads them.

HalfCheetah-v5 (``--env HalfCheetah-v5``) has one setting at the paper matrix's protocol (50k steps, 5000 random
steps first, 3 seeds): Gamma(8, 2, max 32) latencies with 10% of the states lost, for DFBT-SAC, DFBT-SAC(1),
ADRL, BPQL and SAC on the DFBT belief. Its belief is the matrix's regenerated h32 checkpoint, committed with the
matrix, and its delay-free references (R_sac) are the matrix's committed SAC (no delay) runs, which follow the same
protocol: they are not trained again.

Each finished run is a JSON under ``results/realistic_delays/runs/<env>``, written atomically; the same command
skips it, so the table can be built over several sessions. A run in progress is saved every curve point
(``runs/realistic_delays/<env>/<run>/``, git-ignored), so a killed one goes on from there. Writes
``results/realistic_delays/<env>.{md,csv,png}``.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from belief_accuracy import ensure_dataset  # a sibling script: Python puts benchmarks/ on sys.path to run one
from delayed_control import belief_section, pretrain
from matrix.beliefs import recorded_check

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
SEGMENTS = HERE / "runs" / "realistic_delays"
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
    # Its belief reads no rewards: the last κ rows' rewards are unknown (BeliefObservation refuses one that does).
    "U(1,16), action delay 2": dict(delay=[1, 16], action_delay=2, belief_config={"use_rewards": False}),
    "synthetic heavy-tailed trace": dict(delay={"trace": {"latencies": synthetic_trace(), "max": HORIZON}}),
}


@dataclass(frozen=True)
class Task:
    """One env's part of the table: its settings, methods, budget, SAC settings and DFBT belief."""

    env: str
    settings: dict[str, dict[str, Any]]
    methods: tuple[str, ...]
    steps: int
    #: The committed DFBT checkpoint, relative to this folder; ``None``: pretrained here for ``--pretrain-updates``.
    belief: str | None = None
    sac_kwargs: dict[str, Any] = field(default_factory=dict)
    #: Env steps between learning-curve points, and between the saved segments a killed run resumes from.
    eval_every: int = 2_000
    #: The committed delay-free SAC runs of the same protocol that stand in for this table's references, relative
    #: to this folder with ``{seed}`` (``None``: trained here).
    reference: str | None = None


#: The paper matrix's regenerated h32 checkpoint, committed with the matrix (``paper_matrix.py --pretrain-only``).
HALFCHEETAH_BELIEF = "../paper_matrix/halfcheetah-v5/dfbt-h32-u20000.pt"
TASKS = {
    "Pendulum-v1": Task("Pendulum-v1", SETTINGS, METHODS, 10_000),
    # One setting at the paper matrix's protocol (50k steps, 5000 random steps first, 3 seeds).
    "HalfCheetah-v5": Task(
        "HalfCheetah-v5",
        {"Gamma(8, 2, max 32), 10% loss": dict(delay={"gamma": {"mean": 8, "shape": 2, "max": 32}}, loss=0.1)},
        ("DFBT-SAC", "DFBT-SAC(1)", "ADRL", "BPQL", "SAC on DFBT belief"),
        50_000,
        belief=HALFCHEETAH_BELIEF,
        sac_kwargs=dict(learning_starts=5_000),
        eval_every=5_000,  # the matrix's: a 1000-step episode's curve point costs more than 2000 steps of training
        # The matrix's SAC (no delay) runs: the same protocol (SAC settings, budget, seeds, curve and final
        # episodes), so training them again would cost 3 runs and give the same returns; and one R_sac for both.
        reference="../paper_matrix/halfcheetah-v5/agents/sac-no-delay_none_ordered_s{seed}_50000steps.json",
    ),
}


def run_path(runs: Path, setting: str, method: str, seed: int, steps: int) -> Path:
    return runs / f"{slug(setting)}--{slug(method)}--seed{seed}--{steps}.json"


def run_one(job: tuple[str, str, str, int, int, dict[str, str], str, str]) -> dict[str, Any]:
    """Train and score one (env, setting, method, seed); save it (runs in a worker process).

    The run is saved every ``eval_every`` steps in ``segments`` (git-ignored): a run killed with its session
    goes on from there next time. The folder is removed once the result is saved.
    """
    env, setting, method, seed, steps, beliefs, segments, out = job
    th.set_num_threads(1)
    task = TASKS[env]
    spec = task.settings.get(setting, dict(delay=1))  # the delay-free reference ignores the delay
    result = train_and_evaluate(
        env,
        method,
        spec["delay"],
        seed,
        steps,
        beliefs=beliefs if method in NEEDS_BELIEF else None,
        sac_kwargs=task.sac_kwargs or None,
        loss=spec.get("loss", 0.0),
        action_delay=spec.get("action_delay", 0),
        eval_every=task.eval_every,
        resume_dir=segments,
        segment=task.eval_every,
    )
    result.update(
        setting=setting, beliefs={k: Path(v).name for k, v in beliefs.items()} if method in NEEDS_BELIEF else {}
    )
    write_text_atomic(out, json.dumps(result, indent=1, default=float))
    print(f"{setting} | {method} | seed {seed}: {np.mean(result['returns']):.1f}", flush=True)
    return result


def runs_folder(args: argparse.Namespace) -> Path:
    return args.folder / "runs" / slug(args.env)


def committed_reference(args: argparse.Namespace, seed: int) -> Path | None:
    """The task's committed delay-free SAC run of ``seed`` (the matrix's), where it has one at this budget."""
    task = TASKS[args.env]
    if task.reference is None or args.steps != task.steps:
        return None
    path = (args.folder / task.reference.format(seed=seed)).resolve()  # the folder itself may not exist yet
    return path if path.is_file() else None


def reference_runs(args: argparse.Namespace, runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The delay-free SAC runs behind R_sac: this table's own, and the committed ones of the seeds it has not."""
    own = {r["seed"]: r for r in runs if r["method"] == REFERENCE}
    paths = {s: committed_reference(args, s) for s in args.seeds if s not in own}
    committed = {s: json.loads(p.read_text()) for s, p in paths.items() if p is not None}
    return [{**r, "committed": s in committed} for s, r in sorted({**own, **committed}.items())]


def jobs_to_run(args: argparse.Namespace, beliefs: dict[str, dict[str, str]]) -> list[tuple]:
    """The runs still to train; ``beliefs`` maps each setting to the checkpoints its belief methods act on."""
    todo = [(REFERENCE, REFERENCE, seed) for seed in args.seeds if committed_reference(args, seed) is None]
    todo += [(setting, method, seed) for setting in args.settings for method in args.methods for seed in args.seeds]
    jobs = []
    for setting, method, seed in todo:
        out = run_path(runs_folder(args), setting, method, seed, args.steps)
        if not out.exists():
            segments = args.segments / slug(args.env) / out.stem
            jobs.append(
                (args.env, setting, method, seed, args.steps, beliefs.get(setting, {}), str(segments), str(out))
            )
    return jobs


def the_belief(args: argparse.Namespace, setting: str | None = None) -> tuple[dict[str, str], dict[str, Any]]:
    """The committed DFBT checkpoint of ``setting`` (for Pendulum pretrained here first when missing) and its check
    against the no-change guess: the check committed beside it while it is the same file, so a fresh clone, which
    has no dataset, needs none (for HalfCheetah the matrix's record of that same checkpoint)."""
    out = Path(the_belief_path(args, setting))
    if not out.exists():
        if TASKS[args.env].belief is not None:
            raise SystemExit(
                f"{out.name} is missing: make it with `OMP_NUM_THREADS=1 python benchmarks/paper_matrix.py "
                "--phase 3 --pretrain-only --settings 32`, then run again"
            )
        dataset_id = ensure_dataset(args.env, args.data_root, 0)
        config = belief_config(args, setting)
        pretrain(dataset_id, args.data_root, "dfbt", HORIZON, args.pretrain_updates, 1, out, 0, config)
    check = recorded_check(out, HORIZON, args.data_root)
    assert check is not None  # the checkpoint exists, so it was checked if its record was not of it
    return {"dfbt": str(out)}, check


def settings_by_belief(args: argparse.Namespace) -> dict[str, list[str]]:
    """Each DFBT checkpoint of the task (by path) and the settings whose belief methods act on it."""
    used: dict[str, list[str]] = {}
    for setting in TASKS[args.env].settings:
        used.setdefault(the_belief_path(args, setting), []).append(setting)
    return used


def the_beliefs(args: argparse.Namespace) -> dict[str, dict[str, str]]:
    """The checkpoints each of ``args.settings`` acts on, each pretrained where missing and checked once
    (:func:`the_belief`)."""
    by_setting = {}
    for settings in settings_by_belief(args).values():
        if chosen := [s for s in settings if s in args.settings]:
            beliefs, _ = the_belief(args, chosen[0])
            by_setting.update(dict.fromkeys(chosen, beliefs))
    return by_setting


def table_checks(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """The recorded check of each of the task's checkpoints that exists, by name (no dataset needed)."""
    paths = sorted(Path(p) for p in settings_by_belief(args))
    return {p.name: check for p in paths if p.is_file() and (check := recorded_check(p, HORIZON, args.data_root))}


def belief_config(args: argparse.Namespace, setting: str | None) -> dict[str, Any]:
    """The DFBT config ``setting``'s belief needs beyond the defaults (none for most settings)."""
    return dict(TASKS[args.env].settings.get(setting, {}).get("belief_config", {})) if setting else {}


def saved_runs(folder: Path, steps: int) -> list[dict[str, Any]]:
    runs = [json.loads(p.read_text()) for p in sorted(folder.glob(f"*--{steps}.json"))]
    return [r for r in runs if r.get("steps") == steps]


def table_rows(task: Task, runs: list[dict[str, Any]], r_random: float, r_sac: float) -> list[dict[str, Any]]:
    rows = []
    for setting in task.settings:
        for method in task.methods:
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


def figure(task: Task, rows: list[dict[str, Any]]):
    """One group of bars per setting, one bar per method, each seed's score a dot."""
    fig = new_figure((11.0 if len(task.settings) > 1 else 6.0, 4.8))
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / len(task.methods)
    labelled: set[str] = set()
    for s, setting in enumerate(task.settings):
        for m, method in enumerate(task.methods):
            row = next((r for r in rows if r["setting"] == setting and r["method"] == method), None)
            if row is None:
                continue
            x = s + (m - (len(task.methods) - 1) / 2) * width
            ax.bar(x, row["_mean"], width, color=f"C{m}", label=None if method in labelled else method)
            labelled.add(method)
            ax.scatter([x] * len(row["_scores"]), row["_scores"], color="black", s=6, zorder=3)
    ax.axhline(1.0, color="grey", linestyle="--", linewidth=1)
    ax.set_xticks(range(len(task.settings)), list(task.settings), fontsize=8)
    ax.set_ylabel("normalised return (delay-free SAC = 1)")
    ax.set_title(f"{task.env}: realistic delays")
    ax.legend(fontsize=7, ncol=4, loc="lower left")
    fig.tight_layout()
    return fig


def belief_lines(args: argparse.Namespace, runs: list[dict[str, Any]]) -> list[str]:
    """Which DFBT checkpoint each setting's belief methods act on; stops on a saved run that acted on another."""
    used = {Path(path).name: settings for path, settings in settings_by_belief(args).items()}
    for name, settings in used.items():
        stale = [r for r in runs if r["setting"] in settings and r.get("beliefs") and r["beliefs"]["dfbt"] != name]
        if stale:
            raise SystemExit(
                f"{len(stale)} saved run(s) of {stale[0]['setting']!r} acted on {stale[0]['beliefs']['dfbt']}, not "
                f"on its belief {name}: delete them ({runs_folder(args)}) and train them again"
            )
    if len(used) == 1:
        return [f"DFBT belief: {next(iter(used))} (committed with the results)"]
    return [
        "DFBT beliefs (committed with the results): " + "; ".join(f"{n} for {', '.join(s)}" for n, s in used.items())
    ]


def write_table(args: argparse.Namespace, checks: dict[str, dict[str, Any]]) -> None:
    task = TASKS[args.env]
    runs = saved_runs(runs_folder(args), args.steps)
    reference = reference_runs(args, runs)
    if not reference:
        raise SystemExit(f"{runs_folder(args)}: no {REFERENCE!r} runs at {args.steps} steps yet; train them first")
    r_sac = float(np.mean([np.mean(r["returns"]) for r in reference]))
    r_random = float(np.mean(random_returns(task.env, 10)))
    matrix_runs = ", the paper matrix's runs of the same protocol" if any(r["committed"] for r in reference) else ""
    rows = table_rows(task, runs, r_random, r_sac)
    shown = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
    stem = args.folder / slug(task.env)
    write_csv(stem.with_suffix(".csv"), shown)
    inputs = [f"- {m}: actor on {method_inputs(m)[0]}; critic on {method_inputs(m)[1]}" for m in task.methods]
    sac = ", ".join(f"{k} {v}" for k, v in task.sac_kwargs.items())
    lines = header(
        f"Realistic delays on {task.env}",
        f"{args.steps} env steps per run, SB3 SAC defaults{f' ({sac})' if sac else ''}, final score over 10 "
        "deterministic episodes on seeds "
        f"10000+; R_random = {r_random:.1f} (uniform actions), R_sac = {r_sac:.1f} (delay-free SAC, same budget, "
        f"{len(reference)} seeds{matrix_runs})",
        *belief_lines(args, runs),
        "the synthetic trace is a seeded Pareto sample (see the script), not a recorded network trace",
        command=script_command(__file__),
        machine=machine_description(versions=["torch"]),
    )
    lines += markdown_table(shown, formats={"transitions/step": ".2f"}) + ["", "What each method learns on:", ""]
    lines += inputs
    if checks:
        configs = {Path(p).name: belief_config(args, settings[0]) for p, settings in settings_by_belief(args).items()}
        kinds = {
            n: "DFBT" + (" (no reward tokens)" if configs.get(n, {}).get("use_rewards") is False else "")
            for n in checks
        }
        lines += ["", *belief_section({name: {**c, "kind": kinds[name]} for name, c in checks.items()}, HORIZON)]
    write_markdown(stem.with_suffix(".md"), lines)
    save_figure(figure(task, rows), stem.with_suffix(".png"))
    print("\n".join(lines))


def the_belief_path(args: argparse.Namespace, setting: str | None = None) -> str:
    config = belief_config(args, setting)
    if (committed := TASKS[args.env].belief) is not None:
        if config:
            raise SystemExit(f"{setting}: {args.env}'s task has one committed belief, not one with {config}")
        return str((args.folder / committed).resolve())
    variant = "".join(f"-{k.replace('_', '')}-{str(v).lower()}" for k, v in sorted(config.items()))
    return str(args.folder / f"dfbt{variant}-h{HORIZON}-u{args.pretrain_updates}.pt")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Pendulum-v1", choices=list(TASKS))
    parser.add_argument("--settings", nargs="+", help="default: every setting of --env's task")
    parser.add_argument("--methods", nargs="+", help="default: every method of --env's task")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, help="env steps per run (default: the task's, 10k or 50k)")
    parser.add_argument("--jobs", type=int, default=2, help="runs trained at once (one torch thread each)")
    parser.add_argument("--pretrain-updates", type=int, default=3000, help="the DFBT belief's pretraining updates")
    parser.add_argument("--data-root", type=Path, default=HERE / "data" / "minari")
    parser.add_argument("--folder", type=Path, default=FOLDER)
    parser.add_argument(
        "--segments", type=Path, default=SEGMENTS, help="where unfinished runs are saved to resume from (not committed)"
    )
    parser.add_argument("--table-only", action="store_true", help="rebuild the table from the saved runs")
    args = parser.parse_args(argv)
    task = TASKS[args.env]
    for name, known in (("settings", task.settings), ("methods", task.methods)):
        given = getattr(args, name) or list(known)
        if unknown := [x for x in given if x not in known]:
            parser.error(f"--{name} {unknown} not in {args.env}'s task: choose from {list(known)}")
        setattr(args, name, given)
    args.steps = args.steps or task.steps
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if not args.table_only:
        jobs = jobs_to_run(args, the_beliefs(args))  # each belief pretrained and checked before any run starts
        print(f"{len(jobs)} run(s) to train, {args.jobs} at a time", flush=True)
        with ProcessPoolExecutor(args.jobs) as pool:
            list(pool.map(run_one, jobs))
    write_table(args, table_checks(args))  # every setting's belief, also those of settings not run now


if __name__ == "__main__":
    main()

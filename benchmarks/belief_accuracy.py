"""Belief accuracy per horizon and latency: DFBT against the recursive baselines.

    python benchmarks/belief_accuracy.py                       # Pendulum-v1, HalfCheetah-v5, Hopper-v5
    python benchmarks/belief_accuracy.py --tasks Pendulum-v1 --pendulum-minutes 0.5   # quick look
    python benchmarks/belief_accuracy.py --tasks HalfCheetah-v5    # one task; the others' sections stay

For each task: one mixed dataset (random + SAC replay + trained-policy rollouts, collected
here if missing; on MuJoCo the SAC run is 200k steps, so the mix resembles D4RL random +
medium), then every belief trained on it with the same wall-clock budget, seed and horizon
(128), two at a time on one thread each, plus one DFBT trained for exactly as many updates as
the MLP got. Whole episodes are held out as a test split before training: neither training
nor checkpoint selection (on the validation split) sees them, and every belief is scored on
them: L1 error at horizons 1, 8, 32, 64, 128 (raw, normalised, per dimension group) and
batch-1 latency at delays 8, 32, 128 (one thread, median of 300 calls interleaved across the
beliefs, measured after all training, with nothing else running). Each task ends with the
paper's Fig. 2 claim, checked: does the recursive beliefs' error compound with the horizon,
and is DFBT's L1 at h128 at most half the best recursive belief's? Writes
``results/belief_accuracy.md`` and, per task, ``results/belief_accuracy/<task>/belief_errors.{md,csv,png}``
(``--results`` puts them elsewhere).

The run survives stops: each finished belief leaves a record beside its checkpoint
(``runs/belief_accuracy/<task>/<belief>.json``) and is not trained again while its budget is
unchanged, and one that is stopped part-way goes on from its training state (``<belief>.pt.state``,
written every 5 minutes). That matters for the equal-updates DFBT, which takes hours on a CPU
(HalfCheetah: about 6 h for the MLP's ~150k updates at h128), so the report is written once the
equal-time beliefs are done and again when it has trained. For the equal-time rows to stay fair,
and the latencies to be clean, run nothing else beside them.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import torch as th
from tqdm.auto import tqdm

from sb3_dfbt.belief import pretrain_on_dataset, resume_path_for
from sb3_dfbt.belief.evaluate import evaluate_checkpoints
from sb3_dfbt.data import collect_mixed, dataset_name, datasets_root, write_minari_dataset
from sb3_dfbt.files import write_text_atomic
from sb3_dfbt.report import header, machine_description, script_command, slug, utc_date, write_markdown

HERE = Path(__file__).resolve().parent

RESULTS = HERE / "results"
HORIZON = 128
TASKS = ("Pendulum-v1", "HalfCheetah-v5", "Hopper-v5")
BELIEFS: list[tuple[str, str, dict]] = [
    ("DFBT", "dfbt", {}),
    ("DFBT (no rewards)", "dfbt", {"use_rewards": False}),
    ("RecursiveMLP (DATS-like)", "mlp", {}),
    ("RecurrentBelief (D-Dreamer-like)", "rnn", {}),
    ("AutoregressiveTransformer (D-SAC-like)", "ar", {}),
]
DATA_BUDGETS = {  # random, SAC-run (replay), policy-rollout steps
    "Pendulum-v1": (10_000, 10_000, 10_000),
    "default": (20_000, 200_000, 20_000),  # a 200k-step SAC run: its replay and policy resemble D4RL medium
}
VAL_FRACTION, TEST_FRACTION = 0.1, 0.1
EQUAL_UPDATES = "DFBT (as many updates as the MLP)"
COMPOUNDING_MARGIN = 1.1  # a recursive error "compounds faster" when it grows over 10% more than DFBT's
RECURSIVE = ("RecursiveMLP (DATS-like)", "RecurrentBelief (D-Dreamer-like)", "AutoregressiveTransformer (D-SAC-like)")


def ensure_dataset(env_id: str, root: Path, seed: int) -> str:
    dataset_id = dataset_name(env_id, "mixed")
    if (datasets_root(root) / dataset_id / "data" / "metadata.json").is_file():
        return dataset_id
    random_steps, sac_steps, policy_steps = DATA_BUDGETS.get(env_id, DATA_BUDGETS["default"])
    mixed = collect_mixed(env_id, random_steps, sac_steps, policy_steps, seed=seed)
    for kind in ("random", "replay", "policy", "mixed"):
        write_minari_dataset(dataset_name(env_id, kind), getattr(mixed, kind), env_id, root=root, overwrite=True)
    return dataset_id


@dataclass(frozen=True)
class Job:
    """One belief's training on one task: ``minutes`` of training, or exactly ``updates``."""

    env_id: str
    dataset_id: str
    root: str
    label: str
    name: str
    config: dict
    minutes: float | None
    seed: int
    out: str
    updates: int | None = None

    @property
    def record(self) -> Path:
        """The finished training's record, beside its checkpoint."""
        return Path(self.out).with_suffix(".json")

    def budget(self) -> dict:
        return dict(
            label=self.label,
            dataset=self.dataset_id,
            belief=self.name,
            config=self.config,
            minutes=self.minutes,
            updates=self.updates,
            seed=self.seed,
            horizon=HORIZON,
        )


def finished(job: Job) -> dict | None:
    """The record of ``job``'s training if it finished with this budget and its checkpoint is there, else None."""
    if not (job.record.is_file() and Path(job.out).is_file()):
        return None
    record = json.loads(job.record.read_text())
    return record if all(record.get(k) == v for k, v in job.budget().items()) else None


def train_one(job: Job) -> dict:
    """Train ``job``'s belief (in a worker process, one thread) and save its record; a stopped one resumes."""
    th.set_num_threads(1)
    _, result = pretrain_on_dataset(
        job.dataset_id,
        job.name,
        HORIZON,
        root=job.root,
        config=job.config,
        val_fraction=VAL_FRACTION,
        test_fraction=TEST_FRACTION,
        seed=job.seed,
        metadata=dict(label=job.label),
        max_updates=job.updates,
        time_budget_s=None if job.minutes is None else 60.0 * job.minutes,
        checkpoint_path=job.out,
        resume_path=resume_path_for(job.out),  # hours at equal updates: a stop loses minutes, not the run
        progress=False,
    )
    record = {**job.budget(), "trained_updates": result.updates, "train_seconds": round(result.train_seconds, 1)}
    write_text_atomic(job.record, json.dumps(record, indent=1) + "\n")
    return record


def claim_lines(rows: list[dict]) -> list[str]:
    """The paper's Fig. 2 claim on these rows: recursive errors compound, and DFBT is at most half the best at h128."""
    by = {r["belief"]: r for r in rows}
    lines = ["The claim (the paper's Fig. 2), on the test episodes:"]
    growth = {
        b: by[b]["L1@128"] / by[b]["L1@8"] for b in RECURSIVE if b in by and by[b].get("L1@8") and by[b].get("L1@128")
    }
    if "DFBT" in by and by["DFBT"].get("L1@8") and by["DFBT"].get("L1@128"):
        dfbt_growth = by["DFBT"]["L1@128"] / by["DFBT"]["L1@8"]
        # "Faster" needs a clear margin: two flat errors (1.0× each) do not make a compounding one.
        faster = [b for b, g in growth.items() if g > COMPOUNDING_MARGIN * dfbt_growth]
        slower = [b for b in growth if b not in faster]
        lines.append(
            "- error growth from h8 to h128 (L1@128 / L1@8): "
            + ", ".join(f"{b} {g:.2f}×" for b, g in growth.items())
            + f", against DFBT {dfbt_growth:.2f}×. "
            + (
                f"Compounds faster than DFBT's (by over {COMPOUNDING_MARGIN - 1:.0%}): {', '.join(faster)}. "
                if faster
                else ""
            )
            + (f"Does not: {', '.join(slower)}." if slower else "")
        )
    best = (
        min((by[b]["L1@128"], b) for b in RECURSIVE if b in by and by[b].get("L1@128") is not None) if growth else None
    )
    for label in ("DFBT", EQUAL_UPDATES):
        if best and label in by and by[label].get("L1@128") is not None:
            ratio = by[label]["L1@128"] / best[0]
            lines.append(
                f"- {label} at h128: L1 {by[label]['L1@128']:.3f}, {ratio:.2f}× the best recursive belief ({best[1]}, "
                f"{best[0]:.3f}): the claim (≤ 0.5×) " + ("holds." if ratio <= 0.5 else "does not hold at this budget.")
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--minutes", type=float, default=15.0, help="training budget per belief on MuJoCo tasks")
    parser.add_argument("--pendulum-minutes", type=float, default=1.5, help="training budget per belief on Pendulum-v1")
    parser.add_argument("--jobs", type=int, default=2, help="beliefs trained at once (one thread each)")
    parser.add_argument("--windows", type=int, default=1024, help="held-out windows scored per task")
    parser.add_argument("--data-root", type=Path, default=HERE / "data" / "minari")
    parser.add_argument("--runs", type=Path, default=HERE / "runs" / "belief_accuracy", help="checkpoints")
    parser.add_argument("--results", type=Path, default=RESULTS, help="where the tables and plots go")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    datasets = {env_id: ensure_dataset(env_id, args.data_root, args.seed) for env_id in args.tasks}

    def job(env_id: str, label: str, name: str, config: dict, minutes: float | None, updates: int | None = None):
        out = args.runs / slug(env_id) / f"{slug(label)}.pt"
        return Job(
            env_id, datasets[env_id], str(args.data_root), label, name, config, minutes, args.seed, str(out), updates
        )

    jobs = [
        job(env_id, label, name, config, args.pendulum_minutes if env_id.startswith("Pendulum") else args.minutes)
        for env_id in args.tasks
        for label, name, config in BELIEFS
    ]
    records = train_all(jobs, args.jobs, "training beliefs")
    # DFBT again, for exactly the MLP's number of updates: the comparison at equal updates, not equal time.
    equal = [
        job(env_id, EQUAL_UPDATES, "dfbt", {}, None, records[(env_id, RECURSIVE[0])]["trained_updates"])
        for env_id in args.tasks
    ]
    records.update({(j.env_id, j.label): record for j in equal if (record := finished(j)) is not None})
    # Scored before the equal-updates DFBT (hours on a CPU) trains: the equal-time rows do not wait for it.
    write_report(args, jobs, equal, records)
    untrained = [j for j in equal if (j.env_id, j.label) not in records]
    if not untrained:
        return
    records.update(train_all(untrained, args.jobs, "DFBT at equal updates"))
    write_report(args, jobs, equal, records)


def write_report(args: argparse.Namespace, jobs: list[Job], equal: list[Job], records: dict) -> None:
    """Each task's section (scored now, with the equal-updates row once it has trained), then the whole report."""
    for env_id in args.tasks:
        done = [j for j in jobs + equal if j.env_id == env_id and (j.env_id, j.label) in records]
        write_text_atomic(
            args.results / "belief_accuracy" / slug(env_id) / "summary.md",
            "\n".join(task_section(env_id, done, records, args)) + "\n",
        )
    lines = header(
        "Belief accuracy and latency",
        f"horizon {HORIZON} for every belief; same data, split, seed and wall-clock budget per task; "
        f"{args.jobs} trained at once, one thread each",
        f"split by whole episodes: {TEST_FRACTION:.0%} test (scored here, never seen by training or checkpoint "
        f"selection), {VAL_FRACTION:.0%} validation (checkpoint selection), the rest training",
        "L1 at horizon h: mean absolute error of the forecast of s_{k+h} over held-out windows that reach that far "
        "in their episode",
        "each task's section was measured by the run its first line names (`--tasks` reruns one task and keeps the "
        "others' sections)",
        command=script_command(__file__),
        machine=machine_description(versions=["torch"]),
    )
    summaries = [args.results / "belief_accuracy" / slug(env_id) / "summary.md" for env_id in TASKS]
    for path in [p for p in summaries if p.is_file()]:
        lines += ["", *path.read_text().rstrip("\n").split("\n")]
    path = write_markdown(args.results / "belief_accuracy.md", lines)
    print(path.read_text())


def train_all(jobs: list[Job], workers: int, desc: str) -> dict[tuple[str, str], dict]:
    """Train the jobs not finished yet (``workers`` at once) and return every job's record."""
    records = {(j.env_id, j.label): finished(j) for j in jobs}
    pending = [j for j in jobs if records[(j.env_id, j.label)] is None]
    if pending:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = {pool.submit(train_one, j): j for j in pending}
            for fut in tqdm(as_completed(futures), total=len(futures), desc=desc):
                records[(futures[fut].env_id, futures[fut].label)] = fut.result()
    return {key: record for key, record in records.items() if record is not None}


def task_section(env_id: str, jobs: list[Job], records: dict, args: argparse.Namespace) -> list[str]:
    """One task's part of the report: the run that measured it, the errors and latencies, and the claim."""
    out_dir = args.results / "belief_accuracy" / slug(env_id)
    rows = evaluate_checkpoints(
        [j.out for j in jobs],
        labels=[j.label for j in jobs],
        horizons=[1, 8, 32, 64, 128],
        n_windows=args.windows,
        out_dir=out_dir,
        latency_delays=[8, 32, 128],
        quiet=True,
    )
    table = (out_dir / "belief_errors.md").read_text().rstrip("\n").split("\n")
    # Training's own count: the table's "updates" column is where the kept (best-validation) checkpoint was.
    got = ", ".join(f"{j.label} {records[(env_id, j.label)]['trained_updates']}" for j in jobs)
    return [
        f"## {env_id}",
        "",
        f"Measured on {utc_date()} by `{script_command(__file__)}`.",
        "",
        f"Dataset `{jobs[0].dataset_id}` (mixed: random + SAC replay + policy rollouts); "
        f"{jobs[0].minutes:g} min of training per belief (and {EQUAL_UPDATES}"
        + ("" if any(j.label == EQUAL_UPDATES for j in jobs) else ": still training, resumed by the next run")
        + f"); updates each trained for: {got} "
        "(the table's `updates` column is the update of the checkpoint kept, the best on validation).",
        "",
        *table,
        "",
        f"![{env_id}](belief_accuracy/{slug(env_id)}/belief_errors.png)",
        "",
        *claim_lines(rows),
    ]


if __name__ == "__main__":
    main()

"""Every method of the DFBT paper's agent tables, under the paper's protocol, one resumable matrix.

    python benchmarks/paper_matrix.py --phase 1                  # HalfCheetah Δ32, Δ128, U(1,32) independent
    python benchmarks/paper_matrix.py --phase 1 --list           # what is done, what is pending and its CPU time
    python benchmarks/paper_matrix.py --phase 1 2 --tables       # rebuild the tables and plots from the saved runs
    python benchmarks/paper_matrix.py --phase 1 --workers 16 --stop-after 9   # a bigger machine, 9 minutes
    python benchmarks/paper_matrix.py --phase 1 --storage postgresql://... --study matrix   # one worker of many

Phase 1 is HalfCheetah-v5 at Δ32, Δ128 and U(1,32) with independent arrival (the paper's
protocol: a fresh d_t each step), 50k steps, 3 seeds, for DFBT-SAC, DFBT-SAC(1), SAC on the DFBT
belief, SAC on the MLP belief (DATS-like), BPQL, ADRL, A-SAC and delay-free SAC (R_sac). Phase 2
adds SAC on the GRU (D-Dreamer-like) and AR (D-SAC-like) beliefs and DFBT-SAC with online
fine-tuning at Δ32, U(1,32) with ordered arrival (rows of their own), and Hopper-v5 at Δ32 and
U(1,32) independent. It also has one diagnostic row, HalfCheetah with no delay for SB3 SAC with its
own 8-step target (``n_steps=8``): DFBT-SAC's N-step sums, which carry the rewards of behaviour
actions with no off-policy correction, measured with no delay and no belief in the way.

Every method uses the same SB3 SAC settings: SB3's defaults (learning rate 3e-4 for actor, critic
and α; batch 256; τ 0.005; γ 0.99; [256, 256]) with the paper's 5000 random steps first
(``learning_starts``). The paper's split learning rates and actor delay are options of our own
algorithms only, so they are left at SAC's values here, and every method is on the same footing.

Beliefs are pretrained on the task's mixed dataset for a fixed number of updates (``PRETRAIN_UPDATES``,
20000, named in each checkpoint's file; never a wall-clock budget), one per horizon (32 serves Δ32
and U(1,32), 128 serves Δ128), with a test split of whole episodes; before any agent uses one it
must beat the "state does not change" guess at every horizon it serves on those test episodes.
The tables name each checkpoint with its L1 per horizon. Each check is recorded beside its
checkpoint (``<name>.check.json``, with the checkpoint's SHA-256), and both are committed (about 1 MB
each): a fresh clone rebuilds the tables and goes on with the pending runs without the dataset, which
git ignores. Each run records the SHA-256 of the checkpoint it acted on. A belief pretrained again
under the same name keeps the record it replaces (``earlier``), and a table shows each checkpoint with
the number of runs that used it: by SHA-256, or for runs from before they recorded it, the newest
checkpoint pretrained before the run started. A run that no record covers, and a cell whose seeds used
different checkpoints, get a bold line.

Every run is saved when it finishes (one JSON under ``results/paper_matrix/<env>/agents/``,
written atomically, committed; the trained agent under ``runs/paper_matrix/``, not committed),
so the matrix grows over several sessions and machines. A run in progress is also saved every
``eval_every`` steps (agent, replay buffer as plain arrays, curve so far and the run's settings,
under ``runs/paper_matrix/<env>/segments/``): a run that is killed goes on from its last segment
next time, in a fresh episode, instead of starting over. A segment saved with other settings
(SAC's, the budget's, the beliefs') is refused, with each difference named.
``--workers N`` runs N at once, one torch thread each; ``--stop-after M`` starts no run that
could not be started before M minutes and, at M minutes, stops the ones still running (their
result JSON is never written; their last segment is kept and resumed next time) and exits 0
with every finished run saved. A call lists its pending runs when it starts, and before each run it
checks again: a run that another call on the same results folder finished meanwhile is not trained
again. A run in training holds its segment folder's lock (host and PID): a second call on the same
agents folder skips it with a ``SKIPPED`` line naming the holder and leaves it pending (two calls at once
should still take different rows, ``--settings`` or ``--methods``: each skips the runs the other has started).
``--seeds`` narrows a selection too, for example to screen every variant on seed 0 before its other seeds; a
method, setting or seed that matches no planned run is refused before anything starts.
The workers die with this script, also when it is killed with ``kill -9``, so a rerun never trains beside
an orphan; the lock a killed run leaves is taken over by the next call on the same host.

On a loaned machine (many cores, minutes of time), bring the belief checkpoints and the
dataset they were checked on (``results/paper_matrix/<env>/*.pt`` and
``data/minari/sb3-dfbt/<task>-mixed-v0``, which git ignores), then run
``--workers <cores> --stop-after <minutes>``: finished runs come back as JSONs, and the runs
it stopped leave their last segment under ``runs/paper_matrix/``. ``benchmarks/loan.sh`` does
all of it for a machine with Python and PyTorch but no network: ``prepare`` packs the wheels it
lacks, the checkpoints and the dataset (about 55 MB), ``run 8`` runs the Δ128 rows there (no
local job runs them) for 8 minutes and packs the finished runs, ``collect`` adds them here.
A checkpoint whose recorded dataset root is not on the machine is checked on ``--data-root``.

With ``--storage URL --study NAME`` the matrix is an Optuna study with a ``GridSampler`` over
its runs (one trial per run, its result JSON in the trial's user attributes), and this process
is one worker: start any number, on any machines that reach the storage, one torch thread
each. The grid hands each new trial a run that no trial has finished or started; two workers
that ask at the same moment can still get the same run, and then the trial with the lower
number trains it while the other gives it up (a pruned trial) and asks again. A worker
that dies leaves its trial RUNNING; its heartbeat stops, and after the grace period the next
worker marks it FAIL and queues it again (Optuna's ``RetryHeartbeatStaleTrialCallback``). A run that
raised is queued again when a worker starts. The tables are then built from the study.

The tables show how many of the planned runs each cell has, the normalised return (by
delay-free SAC at the same budget), the raw return, and the paper's number for the same cell
(``paper_numbers.json``, 1M steps, so a budget of 50k is expected to sit below it).
"""

# The command line (the docstring above is its --help); the matrix itself is the package matrix/, one module per
# concern: plan (the runs), beliefs, execute (running them), study (--storage) and tables.
from __future__ import annotations

import argparse
from pathlib import Path

from matrix.beliefs import check_beliefs, needed_beliefs, pretrain_beliefs
from matrix.execute import run_pending
from matrix.plan import (
    AGENTS,
    EPISODES,
    EVAL_EVERY,
    HERE,
    PHASES,
    REFERENCE,
    RESULTS,
    STEPS,
    Budget,
    check_simulator,
    pending_estimate,
    planned_runs,
    saved_results,
)
from matrix.study import study_results, study_worker
from matrix.tables import build_tables

from sb3_dfbt.report import script_command


def make_parser() -> argparse.ArgumentParser:
    """The command line: which runs, how many at once, where results go; or a study's worker."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--phase", type=int, nargs="+", default=[1], choices=PHASES, help="which phases' runs")
    parser.add_argument("--workers", type=int, default=2, help="runs at once, one torch thread each")
    parser.add_argument("--stop-after", type=float, help="minutes: stop cleanly then, keeping every finished run")
    parser.add_argument("--methods", nargs="+", help="only these methods' runs (to split the matrix by hand)")
    parser.add_argument(
        "--settings", nargs="+", help="only these rows' runs, as the tables write them: 32, 'U(1,32) independent', ..."
    )
    parser.add_argument(
        "--seeds", type=int, nargs="+", help="only these seeds' runs (for example seed 0 of every variant first)"
    )
    parser.add_argument("--list", action="store_true", help="print what is done and pending, run nothing")
    parser.add_argument(
        "--tables", action="store_true", help="only rebuild the tables and plots from saved runs (of every phase)"
    )
    parser.add_argument(
        "--pretrain-only",
        action="store_true",
        help="collect the datasets and pretrain the beliefs this selection's pending runs need, then stop "
        "(regenerates a lost checkpoint with the command that made it)",
    )
    parser.add_argument("--pretrain-threads", type=int, default=1)
    parser.add_argument("--data-root", type=Path, default=HERE / "data" / "minari")
    parser.add_argument(
        "--steps", type=int, default=STEPS, help="env steps per run (other values: a quick look, saved apart by name)"
    )
    parser.add_argument("--eval-every", type=int, default=EVAL_EVERY)
    parser.add_argument("--episodes", type=int, default=EPISODES)
    parser.add_argument("--results", type=Path, default=RESULTS, help="where run JSONs, beliefs and tables go")
    parser.add_argument("--agents", type=Path, default=AGENTS, help="where trained agents go")
    parser.add_argument(
        "--storage",
        help="Optuna storage URL (postgresql://..., sqlite:///..., or a journal *.log): be one worker of a study",
    )
    parser.add_argument("--study", default="sb3-dfbt-paper-matrix", help="the study's name (with --storage)")
    parser.add_argument(
        "--heartbeat", type=float, default=60.0, help="seconds between a worker's signs of life (with --storage)"
    )
    return parser


def refuse_unmatched(parser: argparse.ArgumentParser, args: argparse.Namespace, planned: list) -> None:
    """Stop before any work where a ``--methods``, ``--settings`` or ``--seeds`` value matches no planned run."""
    for flag, asked, known in (
        ("--methods", args.methods, {r.method for r in planned}),
        ("--settings", args.settings, {r.setting for r in planned}),
        ("--seeds", args.seeds, {r.seed for r in planned}),
    ):
        unknown = [v for v in asked or () if v not in known]
        if unknown:
            parser.error(f"{flag} {unknown} match no run of phase(s) {args.phase}; they plan {sorted(map(str, known))}")


def main() -> None:
    parser = make_parser()
    args = parser.parse_args()
    if (
        args.workers < 1
        or (args.stop_after is not None and args.stop_after <= 0)
        or min(args.steps, args.eval_every, args.episodes) < 1
    ):
        parser.error("--workers, --steps, --eval-every and --episodes must be >= 1, and --stop-after > 0")
    budget = Budget(args.steps, args.eval_every, args.episodes, args.results, args.agents)
    planned = planned_runs(args.phase)
    refuse_unmatched(parser, args, planned)
    selected = [
        r
        for r in planned
        if (args.methods is None or r.method in args.methods)
        and (args.settings is None or r.setting in args.settings or r.method == REFERENCE)
        and (args.seeds is None or r.seed in args.seeds)
    ]
    pending = [r for r in selected if not r.result_path(budget).is_file()]
    every_run = planned_runs(PHASES)
    print(
        f"{len(planned)} runs planned, {sum(r.result_path(budget).is_file() for r in planned)} done, "
        f"{len(pending)} pending in this selection"
    )
    if args.list:
        for r in pending:
            print(f"  pending: {r.env_id} {r.setting} {r.method} seed {r.seed}")
        # A phase-2 cell is timed by phase 1's runs too.
        print(pending_estimate(pending, saved_results(every_run, budget)))
        return
    check_simulator()  # the tables' R_random is simulated too
    train = not args.tables
    if train:
        pretrain_beliefs(pending, budget, args.data_root, args.pretrain_threads)
    if args.pretrain_only:
        check_beliefs(pending, budget, args.data_root)  # the record a fresh clone's tables and runs stand on
        print(
            "\n".join(
                f"belief: {path} ({'made' if path.is_file() else 'missing'})"
                for *_, path in needed_beliefs(pending, budget)
            )
        )
        return
    # A study's grid is this selection, so its table is the selection's. The saved runs' table is the whole
    # matrix, whichever phases, methods or rows this call trains: a selection's table would overwrite the full
    # one in the same file.
    tabled = selected if args.storage else every_run
    checks = check_beliefs(tabled, budget, args.data_root)  # once each, before any run uses it
    command = script_command(__file__)
    if args.storage:
        if train:
            study_worker(selected, budget, args.storage, args.study, args.heartbeat, args.stop_after)
        results = study_results(selected, budget, args.storage, args.study, args.heartbeat)
        build_tables(tabled, budget, results, checks, command)
        return
    if train and pending:
        run_pending(pending, budget, args.workers, args.stop_after)
    build_tables(tabled, budget, saved_results(tabled, budget), checks, command)


if __name__ == "__main__":
    main()

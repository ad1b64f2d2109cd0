"""The matrix as an Optuna study with a ``GridSampler`` over its runs (``--storage``, ``--study``): this
process is one of any number of workers, on any machines that reach the storage."""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Iterable

import numpy as np
import torch as th

from matrix.beliefs import beliefs_for
from matrix.execute import train_one
from matrix.plan import Budget, Run
from sb3_dfbt.evaluation.methods import SegmentBusyError


def rdb_storage(url: str, heartbeat: float, attempts: int = 5):
    """Optuna's RDB storage. Workers started together on an empty database race to create its
    tables, and the losers fail on PostgreSQL's catalog (a duplicate type); the tables exist by
    then, so they simply connect again."""
    import optuna  # Lazy on purpose: only --storage needs Optuna (and its RDB drivers)
    import sqlalchemy.exc

    for attempt in range(attempts):
        try:
            return optuna.storages.RDBStorage(
                url,
                heartbeat_interval=max(1, int(heartbeat)),
                grace_period=max(2, int(2 * heartbeat)),
                heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=3),
            )
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError):
            if attempt == attempts - 1:
                raise
            time.sleep(0.5 * (attempt + 1))
    raise AssertionError("unreachable")


def open_study(url: str, name: str, cells: list[str], heartbeat: float):
    """The study, created by whichever worker comes first; a heartbeat on each trial marks dead workers."""
    import optuna  # Lazy on purpose: only --storage needs Optuna

    if url.endswith(".log"):  # a journal file: workers on one machine or a shared disk
        storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(url))
    else:
        storage = rdb_storage(url, heartbeat)
    # No fixed seed: workers with one seed draw the same run whenever they ask at once. The order
    # of the runs changes no result.
    sampler = optuna.samplers.GridSampler({"cell": cells})
    return optuna.create_study(
        study_name=name, storage=storage, sampler=sampler, load_if_exists=True, direction="maximize"
    )


def held_elsewhere(number: int, cell: str, others: Iterable) -> bool:
    """Whether trial ``number`` should give up ``cell``: another trial finished it, or an earlier one
    (a lower number) is running it. Two trials that run one cell at once see each other RUNNING, and
    only the later gives way, so exactly one of them trains it."""
    import optuna  # Lazy on purpose: only --storage needs Optuna

    state = optuna.trial.TrialState
    return any(
        t.params.get("cell") == cell and (t.state == state.COMPLETE or (t.state == state.RUNNING and t.number < number))
        for t in others
    )


def study_worker(
    runs: list[Run], budget: Budget, url: str, name: str, heartbeat: float, stop_after_min: float | None
) -> int:
    """Work on the study's cells until none is left; returns how many runs this worker did."""
    import optuna  # Lazy on purpose: only --storage needs Optuna (and its RDB drivers)

    th.set_num_threads(1)
    cells = {r.name(budget): r for r in runs}
    study = open_study(url, name, sorted(cells), heartbeat)
    state = optuna.trial.TrialState
    trials = study.get_trials(deepcopy=False)
    # A run that raised is FAIL and counts as visited for the grid: queue it again, once.
    settled = {t.params.get("cell") for t in trials if t.state in (state.COMPLETE, state.RUNNING, state.WAITING)}
    for cell in sorted({t.params.get("cell") for t in trials if t.state == state.FAIL} - settled - {None}):
        study.enqueue_trial({"cell": cell})
    worker, done = f"{socket.gethostname()}-{os.getpid()}", [0]

    def objective(trial) -> float:
        cell = trial.suggest_categorical("cell", sorted(cells))
        others = [t for t in study.get_trials(deepcopy=False) if t.number != trial.number]
        if held_elsewhere(trial.number, cell, others):
            # A repeat (the grid handed out a cell twice: two workers asked at once, or the grid is used
            # up): leave it to the trial that has it. Stop only when every cell is done or being done.
            taken = {t.params.get("cell") for t in others if t.state in (state.COMPLETE, state.RUNNING)}
            if set(cells) <= taken:
                study.stop()
            raise optuna.TrialPruned(f"{cell} is done or running in an earlier trial")
        run = cells[cell]
        trial.set_user_attr("worker", worker)
        # A run saved before (on this disk, by an earlier session or worker) counts as done.
        if not run.result_path(budget).is_file():
            try:
                train_one(run, budget, beliefs_for(run, budget))
            except SegmentBusyError as exc:  # another process on this disk trains it (a second lane, a rerun)
                raise optuna.TrialPruned(str(exc)) from None
        result = json.loads(run.result_path(budget).read_text())
        trial.set_user_attr("result", result)
        done[0] += 1
        return float(np.mean(result["returns"]))

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study.optimize(objective, timeout=None if stop_after_min is None else 60.0 * stop_after_min, gc_after_trial=True)
    print(f"worker {worker}: {done[0]} runs", flush=True)
    return done[0]


def study_results(planned: list[Run], budget: Budget, url: str, name: str, heartbeat: float) -> dict[Run, dict]:
    import optuna  # Lazy on purpose: only --storage needs Optuna

    cells = {r.name(budget): r for r in planned}
    study = open_study(url, name, sorted(cells), heartbeat)
    return {
        cells[t.params["cell"]]: t.user_attrs["result"]
        for t in study.get_trials(deepcopy=False)
        if t.state == optuna.trial.TrialState.COMPLETE and t.params.get("cell") in cells and "result" in t.user_attrs
    }

"""The paper matrix as an Optuna grid study on a real PostgreSQL server: workers share it, and none duplicates a run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import optuna
from helpers import load_benchmark

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "paper_matrix.py"
#: A small matrix: phase 1's belief-free runs (R_sac, and A-SAC, BPQL and ADRL at three delays; three seeds: 30 runs),
#: 200 steps each. Enough runs that a worker which starts late on a busy machine still finds work.
METHODS = ["SAC (no delay)", "A-SAC", "BPQL", "ADRL"]
TINY = ["--phase", "1", "--methods", *METHODS, "--steps", "200", "--eval-every", "200", "--episodes", "1"]


def worker(tmp_path: Path, url: str, study: str) -> subprocess.Popen:
    args = [
        sys.executable,
        str(SCRIPT),
        *TINY,
        "--results",
        str(tmp_path / "results"),
        "--agents",
        str(tmp_path / "agents"),
        "--storage",
        url,
        "--study",
        study,
        "--heartbeat",
        "1",
    ]
    return subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )


def test_workers_share_the_matrix_and_a_dead_workers_run_is_picked_up(tmp_path, postgres_url):
    study_name = "matrix-test"
    # A first worker is killed (SIGKILL: no clean-up at all) while it trains a run.
    first = worker(tmp_path, postgres_url, study_name)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        try:
            trials = optuna.load_study(study_name=study_name, storage=postgres_url).get_trials(deepcopy=False)
        except KeyError:  # the study does not exist yet
            trials = []
        if any(t.state == optuna.trial.TrialState.RUNNING and "cell" in t.params for t in trials):
            break
        time.sleep(0.2)
    os.kill(first.pid, signal.SIGKILL)
    first.communicate()
    time.sleep(3)  # past the grace period: its trial is stale
    # Two workers then finish the matrix together.
    workers = [worker(tmp_path, postgres_url, study_name) for _ in range(2)]
    outputs = [w.communicate(timeout=600) for w in workers]
    for w, (out, err) in zip(workers, outputs, strict=True):
        assert w.returncode == 0, f"{out[-2000:]}\n{err[-3000:]}"
    study = optuna.load_study(study_name=study_name, storage=postgres_url)
    trials = study.get_trials(deepcopy=False)
    done = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    cells = Counter(t.params["cell"] for t in done)
    assert len(cells) == 30 and set(cells.values()) == {1}, cells  # every run exactly once
    per_worker = Counter(t.user_attrs["worker"] for t in done)
    logs = "\n".join(out[-300:] + err[-1500:] for out, err in outputs)
    assert len(per_worker) >= 2 and all(n >= 1 for n in per_worker.values()), f"{per_worker}\n{logs}"
    assert any(t.state == optuna.trial.TrialState.FAIL for t in trials)  # the dead worker's trial, marked and retried
    assert all("returns" in t.user_attrs["result"] for t in done)
    assert all(0 < t.user_attrs["result"]["cpu_seconds"] < 600 for t in done)  # what `--list` plans with
    print("runs per worker:", dict(per_worker))
    # The table is built from the study: complete, every cell 3/3.
    table = (tmp_path / "results" / "halfcheetah-v5.md").read_text()
    assert "- runs: 30 of 30 planned" in table and table.count("| 3/3 |") == 10


def test_workers_that_start_together_on_an_empty_database_all_connect(postgres_url):
    """The first workers on a new database race to create Optuna's tables; none of them may fail."""
    import threading

    import psycopg

    study = load_benchmark("matrix.study")
    with psycopg.connect(postgres_url, autocommit=True) as connection:
        connection.execute("CREATE DATABASE race_test")
    url = postgres_url.rsplit("/", 1)[0] + "/race_test"
    start, errors, storages = threading.Barrier(6), [], []

    def connect() -> None:
        start.wait()
        try:
            storages.append(study.rdb_storage(url, heartbeat=1))
        except Exception as error:  # noqa: BLE001 - the test reports every failure
            errors.append(repr(error))

    threads = [threading.Thread(target=connect) for _ in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert not errors and len(storages) == 6, errors
    assert storages[0].get_all_studies() == []


def test_of_two_trials_that_run_one_cell_at_once_exactly_one_gives_way():
    """Two workers that ask the grid at once can draw the same cell; both then see the other RUNNING.
    If both gave way, the cell would never run (the grid counts a pruned trial as visited)."""
    from types import SimpleNamespace

    study = load_benchmark("matrix.study")
    state = optuna.trial.TrialState
    trial = lambda number, st, cell="x": SimpleNamespace(number=number, state=st, params={"cell": cell})  # noqa: E731
    first, second = trial(4, state.RUNNING), trial(7, state.RUNNING)
    assert not study.held_elsewhere(4, "x", [second])  # the earlier trial trains it
    assert study.held_elsewhere(7, "x", [first])  # the later one gives way
    assert study.held_elsewhere(2, "x", [trial(9, state.COMPLETE)])  # done already, by any trial
    assert not study.held_elsewhere(7, "x", [trial(4, state.FAIL), trial(5, state.PRUNED)])
    assert not study.held_elsewhere(7, "x", [trial(4, state.RUNNING, "y")])

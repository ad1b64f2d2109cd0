"""Running the pending runs: each in a worker process that saves it in segments (its segment folder locked
while it trains), workers that die with the matrix, and ``--stop-after``'s clean stop."""

from __future__ import annotations

import ctypes
import json
import multiprocessing as mp
import multiprocessing.pool
import os
import signal
import sys
import threading
import time
from pathlib import Path

import torch as th
from delayed_control import delay_label  # a sibling script: Python puts benchmarks/ on sys.path to run one
from tqdm.auto import tqdm

from matrix.beliefs import beliefs_for
from matrix.plan import SAC_KWARGS, VERSIONS, Budget, Run
from sb3_dfbt.evaluation.methods import SegmentBusyError, train_and_evaluate
from sb3_dfbt.files import file_sha256, write_text_atomic
from sb3_dfbt.report import machine_description, slug


def train_one(run: Run, budget: Budget, beliefs: dict[str, str]) -> str:
    """One run in a worker process: train, score, save the agent and then the result JSON (last, atomically).
    A run whose result is already saved is not trained again: another call (a second lane on this machine, a
    loan's collect) may have finished it after this call listed its pending runs. A run that another process
    is training raises ``SegmentBusyError`` (its segment folder is locked) before anything is written."""
    if run.result_path(budget).is_file():
        return run.name(budget)
    th.set_num_threads(1)
    started, cpu_started = time.time(), time.process_time()
    agent = budget.agents / slug(run.env_id) / f"{run.name(budget)}.zip"
    agent.parent.mkdir(parents=True, exist_ok=True)
    # Saved every eval_every steps: a run cut short (a session's end, a loan's limit, a kill) goes on from there
    # next time.
    result = train_and_evaluate(
        run.env_id,
        run.method,
        run.delay,
        run.seed,
        budget.steps,
        beliefs=beliefs,
        arrival=run.arrival,
        eval_every=budget.eval_every,
        episodes=budget.episodes,
        sac_kwargs=SAC_KWARGS,
        save_path=str(agent),
        resume_dir=agent.parent / "segments" / run.name(budget),
        segment=budget.eval_every,
    )
    result.update(
        delay=delay_label(run.delay),
        setting=run.setting,
        eval_every=budget.eval_every,
        episodes=budget.episodes,
        sac_kwargs=SAC_KWARGS,
        beliefs={k: Path(v).name for k, v in beliefs.items()},
        belief_sha256={k: file_sha256(v) for k, v in beliefs.items()},  # which checkpoint of that name
        agent=agent.name,
        started_at=started,
        finished_at=time.time(),
        cpu_seconds=round(time.process_time() - cpu_started, 1),  # unlike the wall time, not counting any pause
        machine=machine_description(versions=VERSIONS),
    )
    write_text_atomic(run.result_path(budget), json.dumps(result, indent=1) + "\n")
    return run.name(budget)


#: Linux's prctl option that has the kernel signal a process when its parent dies (<linux/prctl.h>).
PR_SET_PDEATHSIG = 1


def die_with_parent(parent: int, kernel: bool = True) -> None:
    """A pool worker's initializer: the worker ends when its parent does, also when the parent is killed with -9.

    A ``kill -9`` of this script runs none of its clean-up, so without this its workers would go on
    training beside the next call's (which then reads segments the orphan rewrites) and write their
    results after it. On Linux (``kernel``) the kernel signals the worker when its parent dies (prctl
    ``PR_SET_PDEATHSIG``); elsewhere, or if that fails, a thread checks every second that the parent
    is still there.
    """
    armed = kernel and _arm_parent_death_signal(parent)
    if os.getppid() != parent:  # the parent died before this worker got here: no signal will come
        os._exit(1)
    if not armed:
        threading.Thread(target=_exit_with_parent, args=(parent,), name="die-with-parent", daemon=True).start()


def _arm_parent_death_signal(parent: int) -> bool:
    """Have the kernel send SIGUSR1 when this worker's parent ends, and end the worker then; False where it cannot.

    The kernel signals when the parent *thread* that started the worker ends, and the pool starts its
    replacement workers (``maxtasksperchild``) from a thread of its own, which ends when the pool has no
    work left. So the handler ends the worker only if the parent process is gone: a SIGKILL there would
    kill idle workers holding the pool's queue lock, and the pool would then hang in ``terminate()``.
    """
    if not sys.platform.startswith("linux"):
        return False

    def on_parent_death(*_: object) -> None:
        if os.getppid() != parent:
            os._exit(1)  # as SIGKILL would: the parent that would read this worker's result is gone

    signal.signal(signal.SIGUSR1, on_parent_death)
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGUSR1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _exit_with_parent(parent: int, every: float = 1.0) -> None:
    while os.getppid() == parent:
        time.sleep(every)
    os._exit(1)  # the parent is gone (this process was handed to another): stop at once, as SIGKILL would


def worker_pool(workers: int, kernel: bool = True) -> multiprocessing.pool.Pool:
    """``workers`` fresh interpreters (torch threads do not survive a fork), one run each, that die with this one."""
    ctx = mp.get_context("spawn")
    return ctx.Pool(workers, initializer=die_with_parent, initargs=(os.getpid(), kernel), maxtasksperchild=1)


def run_pending(pending: list[Run], budget: Budget, workers: int, stop_after_min: float | None) -> tuple[int, int]:
    """Run ``pending`` on ``workers`` processes; returns (finished, not finished: stopped, failed or skipped).

    A run that another process is training (its segment folder is locked) is skipped, with the holder named.
    """

    deadline = None if stop_after_min is None else time.monotonic() + 60.0 * stop_after_min
    pool = worker_pool(workers)
    signal.signal(
        signal.SIGTERM, lambda *_: sys.exit(143)
    )  # `kill` stops the workers too (via finally), not only this process
    finished, failed = 0, 0
    try:
        handles = [(run, pool.apply_async(train_one, (run, budget, beliefs_for(run, budget)))) for run in pending]
        pool.close()
        with tqdm(total=len(handles), desc="matrix runs", unit="run") as bar:
            for run, handle in handles:
                while not handle.ready():
                    if deadline is not None and time.monotonic() > deadline:
                        raise TimeoutError
                    handle.wait(5.0)
                try:
                    handle.get()
                    finished += 1
                except SegmentBusyError as exc:  # another process trains it: this call leaves it alone
                    failed += 1
                    print(f"SKIPPED: {run} ({exc})", flush=True)
                except (
                    Exception
                ) as exc:  # one failed run must not stop the others; it is reported and runs again next time
                    failed += 1
                    print(f"FAILED: {run} ({type(exc).__name__}: {exc})", flush=True)
                bar.update(1)
    except TimeoutError:
        pool.terminate()  # unfinished runs leave no JSON: they will simply run again
        finished = sum(1 for r in pending if r.result_path(budget).is_file())
        print(
            f"stopped at the {stop_after_min:g}-minute limit: {finished} runs finished and saved, "
            f"{len(pending) - finished} left for next time"
        )
        return finished, len(pending) - finished
    finally:
        pool.terminate()
        pool.join()
    return finished, failed

"""Every command checks its arguments before any work: argparse-style errors (exit 2), no traceback."""

from __future__ import annotations

import errno
import shutil

import numpy as np
import pytest

import sb3_dfbt.belief
import sb3_dfbt.belief.train
import sb3_dfbt.cli
import sb3_dfbt.demo
import sb3_dfbt.files
from sb3_dfbt.belief import DFBT
from sb3_dfbt.cli import main
from sb3_dfbt.data import Episode, write_minari_dataset


@pytest.fixture
def no_work(monkeypatch):
    """Any of the commands' real work fails the test: a bad argument must be refused before it."""

    def work(*args, **kwargs):
        raise AssertionError("the command started its work before refusing a bad argument")

    # The CLI imports these names at its top, so they are replaced where it looks them up.
    for name in ["collect_mixed", "collect_random", "prepare_pretraining", "run_pretraining", "run_demo"]:
        monkeypatch.setattr(sb3_dfbt.cli, name, work, raising=False)  # raising=False: older CLIs lack some


@pytest.fixture
def h8(tmp_path):
    path = tmp_path / "h8.pt"
    DFBT(3, 1, 8, d_model=16, n_layers=1, n_heads=2).save(path)
    return str(path)


def refused(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "Traceback" not in err, err
    return err


PRE = ["pretrain", "--dataset", "sb3-dfbt/pendulum-mixed-v0", "--horizon", "8", "--out"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--updates", "-5"], "argument --updates: '-5' must be >= 1"),
        (["--updates", "0"], "argument --updates: '0' must be >= 1"),
        (["--minutes", "0"], "argument --minutes: '0' must be > 0.0"),
        (["--minutes", "-1"], "argument --minutes: '-1' must be > 0.0"),
        (["--minutes", "nan"], "argument --minutes: 'nan' must be > 0.0"),
        (["--batch-size", "0"], "argument --batch-size: '0' must be >= 1"),
        (["--lr", "0"], "argument --lr: '0' must be > 0.0"),
        (["--horizon", "0"], "argument --horizon: '0' must be >= 1"),
        (["--val-fraction", "1.5"], "argument --val-fraction: '1.5' must be >= 0.0 and < 1.0"),
        (["--val-fraction", "0.5", "--test-fraction", "0.5"], "leave no training episodes"),
        (["--config", 'd_model="64"'], "d_model='64' must be an int"),
        (["--config", "bogus=1"], r"unknown config ['bogus']"),
        (["--model", "nope"], "unknown belief 'nope'"),
        (["--threads", "0"], "argument --threads: '0' must be >= 1"),
    ],
)
def test_bad_pretrain_arguments(args, message, tmp_path, capsys, no_work):
    assert message in refused(PRE + [str(tmp_path / "out.pt")] + args, capsys)


def test_pretrain_out_folder_is_refused_before_training(tmp_path, capsys, no_work):
    assert f"--out {tmp_path} is a folder" in refused(PRE + [str(tmp_path)], capsys)


def test_pretrain_minutes_alone_runs_for_the_minutes(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    eps = [Episode(rng.normal(size=(41, 3)), rng.uniform(-1, 1, (40, 1)), rng.normal(size=40)) for _ in range(5)]
    write_minari_dataset("sb3-dfbt/pendulum-mixed-v0", eps, "Pendulum-v1", root=tmp_path)
    seen = {}
    threads = []
    monkeypatch.setattr(
        sb3_dfbt.belief.pretrain,  # where pretrain_on_dataset, which the CLI calls, looks it up
        "train_belief",
        lambda model, *a, **kw: seen.update(kw) or sb3_dfbt.belief.TrainResult(0, 0.0, None, 0, None),
    )
    import torch as th

    monkeypatch.setattr(th, "set_num_threads", threads.append)
    args = PRE + [str(tmp_path / "out.pt"), "--root", str(tmp_path)]
    assert main(args + ["--minutes", "4"]) == 0
    assert seen["max_updates"] is None and seen["time_budget_s"] == 240.0  # not the 5000-update default
    assert main(args) == 0
    assert seen["max_updates"] == 5000 and seen["time_budget_s"] is None
    assert main(args + ["--minutes", "4", "--updates", "10"]) == 0
    assert seen["max_updates"] == 10 and seen["time_budget_s"] == 240.0  # both given: whichever ends first
    assert main(args + ["--threads", "3"]) == 0
    assert threads == [1, 1, 1, 3]  # one torch thread unless told otherwise


@pytest.mark.parametrize(
    "args, message",
    [
        (["--name", "../../evil-v0"], "is not a Minari id"),
        (["--name", "/tmp/evil-v0"], "is not a Minari id"),
        (["--kind", "random", "--random-steps", "0"], "--random-steps must be >= 1 for --kind random"),
        (["--sac-steps", "0"], "--sac-steps must be >= 1 for --kind mixed"),
        (["--policy-steps", "-1"], "argument --policy-steps: '-1' must be >= 0"),
    ],
)
def test_bad_collect_arguments(args, message, tmp_path, capsys, no_work):
    assert message in refused(["collect", "--env", "Pendulum-v1", "--root", str(tmp_path)] + args, capsys)
    assert list(tmp_path.iterdir()) == []  # nothing created, inside the root or outside it


def test_collect_refuses_an_existing_dataset_before_the_sac_run(tmp_path, capsys, no_work):
    rng = np.random.default_rng(0)
    eps = [Episode(rng.normal(size=(11, 3)), rng.uniform(-1, 1, (10, 1)), rng.normal(size=10))]
    write_minari_dataset("sb3-dfbt/pendulum-policy-v0", eps, "Pendulum-v1", root=tmp_path)
    err = refused(["collect", "--env", "Pendulum-v1", "--kind", "mixed", "--root", str(tmp_path)], capsys)
    assert "'sb3-dfbt/pendulum-policy-v0' already exists" in err and "--overwrite" in err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--delay", "0"], "argument --delay: '0' must be >= 1"),
        (["--jobs", "0"], "argument --jobs: '0' must be >= 1"),
        (["--steps", "0"], "argument --steps: '0' must be >= 1"),
        (["--episodes", "0"], "argument --episodes: '0' must be >= 1"),
        (["--pretrain-updates", "-3"], "argument --pretrain-updates: '-3' must be"),
    ],
)
def test_bad_demo_arguments(args, message, capsys, no_work):
    assert message in refused(["demo"] + args, capsys)


def test_bad_evaluate_arguments(tmp_path, capsys):
    assert "no saved model at nope.zip" in refused(
        ["evaluate", "nope.zip", "--algo", "sac", "--env", "Pendulum-v1"], capsys
    )
    (tmp_path / "agent.zip").write_bytes(b"")
    base = ["evaluate", str(tmp_path / "agent.zip"), "--algo", "sac", "--env", "Pendulum-v1"]
    assert "argument --episodes: '0' must be >= 1" in refused(base + ["--episodes", "0"], capsys)
    assert "no belief checkpoint at missing.pt" in refused(base + ["--belief", "missing.pt"], capsys)


def test_bad_eval_belief_arguments(h8, capsys, no_work):
    assert "argument --windows: '0' must be >= 1" in refused(["eval-belief", h8, "--windows", "0"], capsys)
    assert "--horizons [64] exceed every checkpoint's horizon (the longest is 8)" in refused(
        ["eval-belief", h8, "--horizons", "64"], capsys
    )
    assert "argument --horizons: '0' must be >= 1" in refused(["eval-belief", h8, "--horizons", "0"], capsys)
    assert "no belief checkpoint at missing.pt" in refused(["eval-belief", "missing.pt"], capsys)


def test_results_that_would_look_like_success_are_refused_in_the_api_too():
    import gymnasium as gym

    from sb3_dfbt.belief.evaluate import horizon_errors
    from sb3_dfbt.data import WindowDataset
    from sb3_dfbt.evaluation import evaluate_returns

    rng = np.random.default_rng(0)
    data = WindowDataset([Episode(rng.normal(size=(21, 3)), rng.normal(size=(20, 1)), rng.normal(size=20))], 8)
    with pytest.raises(ValueError, match="n_windows=0 must be >= 1"):
        horizon_errors(None, data, [1, 8], n_windows=0)
    with pytest.raises(ValueError, match="must be a non-empty list"):
        horizon_errors(None, data, [])
    with pytest.raises(ValueError, match="episodes=0 must be an int >= 1"):
        evaluate_returns(lambda obs: np.zeros(1), gym.make("Pendulum-v1"), episodes=0)


def test_the_demo_api_checks_its_arguments_before_collecting(tmp_path, monkeypatch):
    from sb3_dfbt.demo import DemoBudget, run_demo

    monkeypatch.setattr(sb3_dfbt.demo, "collect_mixed", lambda *a, **k: pytest.fail("collected before checking"))
    with pytest.raises(ValueError, match="delay=0 must be an int >= 1"):
        run_demo(delay=0, out=tmp_path)
    with pytest.raises(ValueError, match="jobs=0 must be an int >= 1"):
        run_demo(jobs=0, out=tmp_path)
    with pytest.raises(ValueError, match="DemoBudget.agent_steps=0"):
        DemoBudget(agent_steps=0)
    with pytest.raises(ValueError, match="DemoBudget.pretrain_updates=-1"):
        DemoBudget(pretrain_updates=-1)
    assert list(tmp_path.iterdir()) == []


# -- the env, its spaces and the output folders are checked before any work (issue 29, item 3) ------------------
@pytest.mark.parametrize(
    "argv, message",
    [
        (["collect", "--env", "Nope-v0"], "env 'Nope-v0' cannot be made: Environment `Nope` doesn't exist"),
        (["collect", "--env", "CartPole-v1", "--kind", "random"], "its action space is Discrete(2)"),
        (["collect", "--env", "CartPole-v1", "--kind", "mixed"], "supports Box observation and Box (continuous)"),
        (["demo", "--env", "CartPole-v1", "--quick"], "its action space is Discrete(2)"),
        (["demo", "--env", "Nope-v0", "--quick"], "env 'Nope-v0' cannot be made"),
    ],
)
def test_an_unknown_env_or_unsupported_spaces_are_refused_before_work(argv, message, tmp_path, capsys, no_work):
    err = refused(argv + ["--root" if argv[0] == "collect" else "--out", str(tmp_path / "out")], capsys)
    reason = [line for line in err.splitlines() if ": error: " in line]
    assert len(reason) == 1 and message in reason[0], err  # the usage, then a one-line reason
    assert list(tmp_path.iterdir()) == []


def test_an_output_folder_that_cannot_be_written_is_refused_before_work(tmp_path, capsys, no_work, monkeypatch):
    (tmp_path / "file").write_text("")
    err = refused(["collect", "--env", "Pendulum-v1", "--root", str(tmp_path / "file" / "root")], capsys)
    assert f"--root {tmp_path / 'file' / 'root'} cannot be a folder: {tmp_path / 'file'} is a file" in err
    err = refused(["demo", "--quick", "--out", str(tmp_path / "file" / "demo")], capsys)
    assert "cannot be a folder" in err

    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(sb3_dfbt.files.tempfile, "mkstemp", read_only)  # what a read-only mount answers
    err = refused(["collect", "--env", "Pendulum-v1", "--root", str(tmp_path / "ro")], capsys)
    assert f"--root {tmp_path / 'ro'} is not writable (Read-only file system in {tmp_path})" in err
    assert "give a folder you can write to" in err
    err = refused(PRE + [str(tmp_path / "ro" / "out.pt")], capsys)
    assert "--out's folder" in err and "is not writable" in err


def _tiny(steps: int, seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    return [Episode(rng.normal(size=(steps + 1, 3)), rng.uniform(-1, 1, (steps, 1)), rng.normal(size=steps))]


@pytest.mark.parametrize("error", [ValueError("a bug deep inside"), KeyError("a bug"), TypeError("a bug")])
def test_a_bug_inside_a_command_keeps_its_traceback(error, tmp_path, monkeypatch):
    """Only input errors become usage messages: a ValueError/TypeError/KeyError from the work itself is a bug."""

    def broken(*args, **kwargs):
        raise error

    monkeypatch.setattr(sb3_dfbt.cli, "collect_random", broken)
    with pytest.raises(type(error)):
        main(["collect", "--env", "Pendulum-v1", "--kind", "random", "--random-steps", "5", "--root", str(tmp_path)])
    write_minari_dataset("sb3-dfbt/pendulum-mixed-v0", _tiny(40) * 5, "Pendulum-v1", root=tmp_path)
    monkeypatch.setattr(sb3_dfbt.belief.train, "update_step", broken)  # deep inside pretraining
    with pytest.raises(type(error)):
        main(PRE + [str(tmp_path / "out.pt"), "--root", str(tmp_path), "--updates", "5"])
    assert not (tmp_path / "out.pt").exists() and not (tmp_path / "out.pt.lock").exists()


# -- a full disk: checked before the work where the size is known, one clear line otherwise (item 5) ----------
def _disk(monkeypatch, free: int) -> None:
    usage = shutil.disk_usage("/")
    monkeypatch.setattr(sb3_dfbt.files.shutil, "disk_usage", lambda path: usage._replace(free=free))


def test_collect_refuses_a_root_without_room_before_work(tmp_path, capsys, no_work, monkeypatch):
    _disk(monkeypatch, 50_000)
    err = refused(["collect", "--env", "Pendulum-v1", "--kind", "random", "--root", str(tmp_path)], capsys)
    assert "no space left for collect --kind random: it needs about 2.1 MiB and the disk holding" in err
    assert "has 48.8 KiB free; free some space or write somewhere else" in err and "(nothing was written)" in err
    assert list(tmp_path.iterdir()) == []


def run_error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err
    reason = [line for line in err.splitlines() if ": error: " in line]
    assert exc.value.code == 1 and "Traceback" not in err and len(reason) == 1, err
    return reason[0]


def test_a_disk_that_fills_during_collect_gives_one_line_and_leaves_nothing(tmp_path, capsys, monkeypatch):
    import minari

    monkeypatch.setattr(sb3_dfbt.cli, "collect_random", lambda *a, **k: _tiny(30))

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(minari, "create_dataset_from_buffers", full)
    err = run_error(["collect", "--env", "Pendulum-v1", "--kind", "random", "--root", str(tmp_path)], capsys)
    assert "sb3-dfbt collect: error: no space left for dataset 'sb3-dfbt/pendulum-random-v0': it needs about" in err
    assert "(nothing was left half-written)" in err
    assert list(tmp_path.iterdir()) == []  # no temp folder, no partial dataset


def test_a_disk_that_fills_during_pretrain_gives_one_line_and_keeps_the_old_checkpoint(tmp_path, capsys, monkeypatch):
    import torch as th

    write_minari_dataset("sb3-dfbt/pendulum-mixed-v0", _tiny(40) * 5, "Pendulum-v1", root=tmp_path / "data")
    out = tmp_path / "ckpt" / "out.pt"
    args = PRE + [str(out), "--root", str(tmp_path / "data"), "--updates", "4", "--config", "d_model=16"]
    args += ["n_layers=1", "n_heads=2", "--resume"]

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(th, "save", full)
    err = run_error(args, capsys)
    assert f"sb3-dfbt pretrain: error: no space left for the checkpoint {out}: the disk holding" in err
    assert "free; free some space" in err
    assert sorted(p.name for p in out.parent.iterdir()) == []  # no checkpoint, no temporary, no lock
    monkeypatch.undo()
    _disk(monkeypatch, 10_000)  # known before training: the checkpoint and the resume state need more
    err = run_error(args, capsys)
    assert f"no space left for the checkpoint {out}: it needs about" in err and "(nothing was written)" in err
    assert sorted(p.name for p in out.parent.iterdir()) == []


# -- one pretraining per --out (item 10) ------------------------------------------------------------------------
def test_a_second_pretrain_on_the_same_out_refuses_naming_the_first(tmp_path, capsys):
    import json
    import socket
    import subprocess
    import sys

    from sb3_dfbt.files import process_start

    write_minari_dataset("sb3-dfbt/pendulum-mixed-v0", _tiny(40) * 5, "Pendulum-v1", root=tmp_path)
    out = tmp_path / "out.pt"
    args = PRE + [str(out), "--root", str(tmp_path), "--updates", "4", "--config", "d_model=16", "n_layers=1"]
    args += ["n_heads=2", "--resume"]
    first = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        record = {"host": socket.gethostname(), "pid": first.pid, "pid_start": process_start(first.pid)}
        (tmp_path / "out.pt.lock").write_text(json.dumps({**record, "started": "2026-01-01 00:00:00 UTC"}))
        err = run_error(args, capsys)
        assert f"pretrain --out {out} is in use by PID {first.pid} on host {socket.gethostname()!r}" in err
        assert f"If it is not running (on that host), remove {out}.lock" in err and not out.exists()
    finally:
        first.kill()
        first.wait()
    assert main(args) == 0  # the first one is gone: its lock is stale and taken over
    assert out.exists() and not (tmp_path / "out.pt.lock").exists()  # released on exit


# -- an interrupted `collect --kind mixed` goes on where it stopped (item 11) --------------------------------
class Killed(BaseException):
    """Stands for a kill between two datasets (nothing after it runs, no `except Exception` catches it)."""


def test_an_interrupted_mixed_collect_reuses_its_finished_datasets(tmp_path, capsys, monkeypatch):
    from sb3_dfbt.data import MixedDataset, load_episodes

    calls = {"random": 0, "sac": 0}

    def random(env_id, steps, seed, progress):
        calls["random"] += 1
        return _tiny(steps, seed)

    def mixed(env_id, random_steps, sac_steps, policy_steps, seed, progress):
        calls["sac"] += 1
        return MixedDataset([], _tiny(sac_steps, seed + 1), _tiny(policy_steps, seed + 2))

    monkeypatch.setattr(sb3_dfbt.cli, "collect_random", random)
    monkeypatch.setattr(sb3_dfbt.cli, "collect_mixed", mixed)
    real_write, writes = sb3_dfbt.cli.write_minari_dataset, []

    def write(dataset_id, *args, **kwargs):
        if len(writes) == 2:  # killed after the random and replay datasets, before the policy one
            raise Killed
        writes.append(dataset_id)
        return real_write(dataset_id, *args, **kwargs)

    monkeypatch.setattr(sb3_dfbt.cli, "write_minari_dataset", write)
    argv = ["collect", "--env", "Pendulum-v1", "--root", str(tmp_path), "--random-steps", "30", "--sac-steps", "20"]
    argv += ["--policy-steps", "10"]
    with pytest.raises(Killed):
        main(argv)
    assert writes == ["sb3-dfbt/pendulum-random-v0", "sb3-dfbt/pendulum-replay-v0"] and calls == {"random": 1, "sac": 1}
    monkeypatch.setattr(sb3_dfbt.cli, "write_minari_dataset", real_write)
    capsys.readouterr()
    assert main(argv) == 0  # no --overwrite needed
    out = capsys.readouterr().out
    assert "sb3-dfbt/pendulum-random-v0: already collected with these arguments (reused)" in out
    assert calls == {"random": 1, "sac": 2}  # the random data is not collected again; the policy needs the SAC run
    lengths = [len(load_episodes(f"sb3-dfbt/pendulum-{k}-v0", root=tmp_path)[0]) for k in ("random", "mixed")]
    assert lengths == [1, 3]
    assert main(argv) == 0 and calls == {"random": 1, "sac": 2}  # all there: nothing is collected
    # Other arguments are other data: that dataset is in the way, and the error says which argument differs.
    err = refused(argv[:-1] + ["11"], capsys)
    assert "'sb3-dfbt/pendulum-policy-v0' already exists" in err and "collected with policy_steps=10" in err


# -- eval-belief at horizons the held-out episodes do not reach -----------------------------------------------
@pytest.fixture
def short_episodes_checkpoint(tmp_path):
    """A horizon-64 belief whose dataset's episodes are 30 steps long: nothing held out reaches h = 32 or 64."""
    from helpers import random_episodes

    root = tmp_path / "datasets"
    write_minari_dataset("tt/short-v0", random_episodes(n=6, length=30), "Pendulum-v1", root=root)
    path = tmp_path / "h64.pt"
    metadata = dict(dataset="tt/short-v0", dataset_root=str(root), val_fraction=0.34, test_fraction=0.0, split_seed=0)
    DFBT(3, 1, 64, d_model=16, n_layers=1, n_heads=2).save(path, metadata)
    return str(path)


def test_eval_belief_shows_horizons_no_held_out_window_reaches_as_missing_with_window_counts(
    short_episodes_checkpoint, tmp_path, capsys
):
    out = tmp_path / "eval"
    argv = ["eval-belief", short_episodes_checkpoint, "--horizons", "1", "8", "32", "64", "--windows", "64"]
    assert main(argv + ["--latency", "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert "Windows scored per horizon: h1 64, h8 " in table and "h32 0, h64 0." in table
    assert "No held-out window scored reaches h = 32, 64, so those cells are –" in table
    assert "the longest held-out episode has 30 steps)" in table
    rows = [line for line in table.splitlines() if line.startswith(("| state does not change", "| h64"))][:2]
    assert all(line.endswith("| – | – |") for line in rows), rows  # L1@32 and L1@64 (no --latency columns)
    assert "0.000" not in table
    import csv

    with open(out / "belief_errors.csv") as f:
        saved = list(csv.DictReader(f))
    assert [r["windows@64"] for r in saved] == ["0", "0"] and [r["L1@64"] for r in saved] == ["", ""]
    assert all(float(r["L1@8"]) > 0 and int(r["windows@8"]) > 0 for r in saved)


def test_eval_belief_refuses_when_no_requested_horizon_is_reached(short_episodes_checkpoint, tmp_path, capsys):
    argv = ["eval-belief", short_episodes_checkpoint, "--horizons", "32", "64", "--latency", "--out", str(tmp_path)]
    err = refused(argv, capsys)
    assert "no held-out episode reaches horizons [32, 64]" in err and "give horizons up to 30" in err

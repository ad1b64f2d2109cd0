"""The ``sb3-dfbt`` command: entry points and the demo on a tiny budget."""

import subprocess
import sys

import pytest

from sb3_dfbt.cli import main
from sb3_dfbt.demo import run_demo


def test_module_entry_point_prints_help():
    out = subprocess.run([sys.executable, "-m", "sb3_dfbt", "--help"], capture_output=True, text=True, check=True)
    assert "demo" in out.stdout


def test_unknown_command_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["no-such-command"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_demo_runs_and_summarises(capsys):
    rows = run_demo(episodes=1, train_steps=300, seed=1)
    assert [r.setting for r in rows] == ["Δ=4", "Δ=8", "U(1,8) ordered", "U(1,8) independent", "Δ=4"]
    assert rows[-1].policy == "A-SAC 300 steps"
    assert rows[1].max_delay == 8 and rows[0].regressions == 0 and rows[3].regressions > 0
    assert all(-2000 < r.mean_return < 0 for r in rows)  # Pendulum returns are negative, bounded by ~-16.3/step
    assert "A-SAC 300 steps" in capsys.readouterr().out


def test_collect_pretrain_eval_belief_from_the_command_line(tmp_path, capsys):
    root = tmp_path / "datasets"
    assert main(["collect", "--env", "Pendulum-v1", "--kind", "random", "--random-steps", "1200", "--root", str(root), "--no-progress"]) == 0
    assert "sb3-dfbt/pendulum-random-v0: 6 episodes, 1200 steps" in capsys.readouterr().out
    checkpoints = []
    for model, config in (("dfbt", ["d_model=32", "n_layers=1", "n_heads=2"]), ("mlp", ["hidden=32"])):
        ckpt = tmp_path / f"{model}.pt"
        args = ["pretrain", "--dataset", "sb3-dfbt/pendulum-random-v0", "--root", str(root), "--model", model]
        args += ["--horizon", "16", "--updates", "60", "--batch-size", "16", "--val-fraction", "0.34", "--out", str(ckpt)]
        assert main(args + ["--config", *config]) == 0
        assert "best validation forecast MSE" in capsys.readouterr().out
        checkpoints.append(str(ckpt))
    out = tmp_path / "eval"
    args = ["eval-belief", *checkpoints, "--horizons", "1", "8", "16", "--windows", "64", "--latency", "8", "--out", str(out)]
    assert main(args) == 0
    table = capsys.readouterr().out
    assert "state does not change" in table and "| dfbt |" in table and "| mlp |" in table
    assert {p.name for p in out.iterdir()} == {"belief_errors.md", "belief_errors.csv", "belief_errors.png"}
    # A horizon beyond a checkpoint's own is reported as missing, not silently clipped.
    assert main(["eval-belief", checkpoints[0], "--horizons", "1", "32", "--windows", "32", "--latency", "--out", str(out)]) == 0
    assert "–" in capsys.readouterr().out

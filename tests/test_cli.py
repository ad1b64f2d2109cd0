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

"""The ``sb3-dfbt`` command: entry points and the demo on a tiny budget."""

import subprocess
import sys

import pytest

from sb3_dfbt.belief import load_belief
from sb3_dfbt.cli import main
from sb3_dfbt.data import episodes_sha256, load_episodes
from sb3_dfbt.demo import DEMO_METHODS, DemoBudget, demo_methods, learns_on, run_demo


def test_module_entry_point_prints_help():
    out = subprocess.run([sys.executable, "-m", "sb3_dfbt", "--help"], capture_output=True, text=True, check=True)
    assert "demo" in out.stdout


def test_unknown_command_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["no-such-command"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_demo_runs_the_whole_pipeline_and_writes_table_and_plots(tmp_path, capsys):
    import numpy as np

    from sb3_dfbt.belief import load_belief
    from sb3_dfbt.data import load_episodes
    from sb3_dfbt.evaluation import normalized_return, random_returns

    budget = DemoBudget(
        random_steps=400,
        sac_data_steps=400,
        policy_steps=400,
        pretrain_updates=40,
        agent_steps=300,
        eval_every=150,
        episodes=1,
        sac_kwargs=dict(learning_starts=100),
    )
    rows = run_demo(delay=4, out=tmp_path, seed=1, jobs=2, budget=budget, progress=False)
    assert [r.method for r in rows] == list(demo_methods("Pendulum-v1", 4)) != list(DEMO_METHODS)
    r_random = float(np.mean(random_returns("Pendulum-v1", 1)))
    r_sac = rows[-1].mean
    for r in rows:
        assert r.normalized == pytest.approx(normalized_return(r.mean, r_random, r_sac))
        assert [x for x, _ in r.curve] == [150, 300] and r.seconds_per_step > 0
    assert rows[-1].normalized == pytest.approx(1.0)
    printed = capsys.readouterr().out
    assert "[4/4] evaluate" in printed and "DFBT-SAC" in printed and "normalised" in printed
    assert {p.name for p in tmp_path.iterdir()} >= {
        "demo.md",
        "demo.csv",
        "demo.png",
        "dfbt-h4.pt",
        "datasets",
        "agents",
    }
    assert load_belief(tmp_path / "dfbt-h4.pt").horizon == 4
    episodes, meta = load_episodes("sb3-dfbt/pendulum-mixed-v0", root=tmp_path / "datasets")
    assert sum(len(e) for e in episodes) == 1200 and meta["env_id"] == "Pendulum-v1"
    table = (tmp_path / "demo.md").read_text()
    assert all(f"| {m} | {learns_on(m)} |" in table for m in demo_methods("Pendulum-v1", 4))
    assert "DFBT pretrained for 40 updates" in table  # a number of updates, not seconds: the same on any machine
    assert sorted(p.name for p in (tmp_path / "agents").iterdir()) == [
        "a-sac.zip",
        "bpql.zip",
        "dfbt-sac-1-acted.zip",  # no tuned config ships for Δ4: the shared-settings variant
        "dfbt-sac-forecast.zip",
        "sac-no-delay.zip",
        "sac-on-dfbt-belief.zip",
    ]


def test_collect_pretrain_eval_belief_from_the_command_line(tmp_path, capsys):
    root = tmp_path / "datasets"
    assert (
        main(
            [
                "collect",
                "--env",
                "Pendulum-v1",
                "--kind",
                "random",
                "--random-steps",
                "1200",
                "--root",
                str(root),
                "--no-progress",
            ]
        )
        == 0
    )
    assert "sb3-dfbt/pendulum-random-v0: 6 episodes, 1200 steps" in capsys.readouterr().out
    checkpoints = []
    fingerprint = episodes_sha256(load_episodes("sb3-dfbt/pendulum-random-v0", root=root)[0])
    for model, config in (("dfbt", ["d_model=32", "n_layers=1", "n_heads=2"]), ("mlp", ["hidden=32"])):
        ckpt = tmp_path / f"{model}.pt"
        args = ["pretrain", "--dataset", "sb3-dfbt/pendulum-random-v0", "--root", str(root), "--model", model]
        args += [
            "--horizon",
            "16",
            "--updates",
            "60",
            "--batch-size",
            "16",
            "--val-fraction",
            "0.34",
            "--test-fraction",
            "0.15",
        ]
        args += ["--out", str(ckpt), "--config", *config]
        assert main(args + (["--resume"] if model == "dfbt" else [])) == 0
        assert "best validation forecast MSE" in capsys.readouterr().out
        assert not (tmp_path / f"{model}.pt.state").exists()  # with --resume, the state goes once training is done
        assert load_belief(ckpt).checkpoint_metadata["dataset_sha256"] == fingerprint
        checkpoints.append(str(ckpt))
    (tmp_path / "dfbt.pt.state").write_bytes(b"junk")
    with pytest.raises(SystemExit) as stop:
        main(args + ["--out", str(tmp_path / "dfbt.pt"), "--resume"])
    assert stop.value.code == 2 and "not a belief training state" in capsys.readouterr().err
    out = tmp_path / "eval"
    args = [
        "eval-belief",
        *checkpoints,
        "--horizons",
        "1",
        "8",
        "16",
        "--windows",
        "64",
        "--latency",
        "8",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    table = capsys.readouterr().out
    assert "state does not change" in table and "| dfbt |" in table and "| mlp |" in table
    assert "(test split): 1 episodes, 200 steps" in table  # held out from training and checkpoint selection
    assert {p.name for p in out.iterdir()} == {"belief_errors.md", "belief_errors.csv", "belief_errors.png"}
    # A horizon beyond every checkpoint's own is refused before any work, not clipped or reported empty.
    with pytest.raises(SystemExit) as exc:
        main(
            ["eval-belief", checkpoints[0], "--horizons", "1", "32", "--windows", "32", "--latency", "--out", str(out)]
        )
    assert exc.value.code == 2 and "exceed every checkpoint's horizon (the longest is 16)" in capsys.readouterr().err


def test_delay_arguments_parse_or_say_what_to_give():
    import argparse

    from sb3_dfbt.cli import parse_delay_arg

    assert (
        parse_delay_arg("8") == 8
        and parse_delay_arg("1,8") == (1, 8)
        and parse_delay_arg("1:32") == (1, 32)
        and parse_delay_arg("0") == 0
    )
    for bad in ("8,1", "-3", "a", "1,2,3"):
        with pytest.raises(argparse.ArgumentTypeError, match="give a delay like 8"):
            parse_delay_arg(bad)


def test_collect_help_shows_the_default_budgets_and_the_time_per_kind(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["collect", "--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for flag, default in (("--random-steps", 20000), ("--sac-steps", 40000), ("--policy-steps", 20000)):
        assert f"{flag} {flag.upper()[2:].replace('-', '_')}" in text and f"(default {default}" in text
    assert "took 9.3 minutes" in text and "one CPU core" in text
    for kind, time in (("random", "under a minute"), ("replay", "about 9 minutes"), ("policy", "about 9 minutes")):
        assert f"--kind {kind}: {time}" in text
    assert "--kind mixed: about 9.3 minutes" in text


def test_collect_writes_plain_progress_lines_in_a_log(tmp_path):
    """stderr a file, as in a batch job: no bar (no carriage returns), a line at the start and every 10 %."""
    log = tmp_path / "collect.log"
    with log.open("w") as stderr:
        subprocess.run(
            [sys.executable, "-m", "sb3_dfbt", "collect", "--env", "Pendulum-v1", "--root", str(tmp_path / "data")]
            + ["--random-steps", "200", "--sac-steps", "150", "--policy-steps", "100"],
            stdout=subprocess.DEVNULL,
            stderr=stderr,
            check=True,
            timeout=300,
        )
    text = log.read_text()
    assert "\r" not in text
    lines = text.splitlines()
    for part, total in (("random", 200), ("SAC", 150), ("policy", 100)):
        mine = [line for line in lines if line.startswith(f"Pendulum-v1 {part}: ")]
        assert mine[0].startswith(f"Pendulum-v1 {part}: {total} steps to go"), mine
        done = [f"{total * k // 10}/{total} steps ({10 * k}%)" for k in range(1, 11)]
        assert [line.split(": ")[1].split(",")[0] for line in mine[1:]] == done, mine
    assert "about" in lines[2] and "s left" in lines[2]  # the time still to go


def test_collect_progress_lines_go_to_stderr_not_a_terminal(tmp_path, capsys):
    from sb3_dfbt.data import collect_random

    collect_random("Pendulum-v1", 30, progress=True)
    err = capsys.readouterr().err  # pytest's capture is not a terminal
    assert err.splitlines()[0] == "Pendulum-v1 random: 30 steps to go, a line every 3"
    assert len(err.splitlines()) == 11 and "30/30 steps (100%)" in err.splitlines()[-1]
    collect_random("Pendulum-v1", 30, progress=False)
    assert capsys.readouterr().err == ""

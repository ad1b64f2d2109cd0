"""benchmarks/realistic_delays.py on a tiny budget: its settings build, runs resume from files, the table counts."""

import json
from pathlib import Path

import pytest
from helpers import load_benchmark


def test_every_setting_builds_a_window_the_belief_covers():
    import gymnasium as gym

    from sb3_dfbt import DelayedObservation

    bench = load_benchmark("realistic_delays")
    for label, spec in bench.SETTINGS.items():
        env = DelayedObservation(gym.make("Pendulum-v1"), spec["delay"], loss=spec.get("loss", 0.0),
                                 action_delay=spec.get("action_delay", 0))  # fmt: skip
        assert env.window_length <= bench.HORIZON, label
    trace = bench.synthetic_trace()
    assert trace == bench.synthetic_trace() and min(trace) >= 1 and max(trace) > bench.HORIZON  # heavy-tailed


def test_tiny_runs_are_saved_skipped_when_done_and_tabled(tmp_path, capsys):
    bench = load_benchmark("realistic_delays")
    args = bench.parse_args(
        ["--settings", "U(1,16), 10% loss", "--methods", "BPQL", "--seeds", "0", "--steps", "200",
         "--folder", str(tmp_path), "--segments", str(tmp_path / "segments")]
    )  # fmt: skip
    jobs = bench.jobs_to_run(args, beliefs={})
    assert [(j[1], j[2]) for j in jobs] == [("SAC (no delay)", "SAC (no delay)"), ("U(1,16), 10% loss", "BPQL")]
    assert all(Path(j[-2]).parent == tmp_path / "segments" / "pendulum-v1" for j in jobs)  # a folder per run
    for job in jobs:
        bench.run_one(job)
        assert not Path(job[-2]).exists()  # finished: its segments are removed, its result saved
    assert bench.jobs_to_run(args, beliefs={}) == []  # a finished run is not trained again
    saved = json.loads(next((tmp_path / "runs" / "pendulum-v1").glob("u-1-16--10-loss--bpql--*")).read_text())
    assert saved["loss"] == 0.1 and saved["dropped_transitions"] >= 0
    bench.write_table(args, {})
    table = (tmp_path / "pendulum-v1.md").read_text()
    assert "| U(1,16), 10% loss | BPQL |" in table and "dropped" in table and "stale" in table
    assert (tmp_path / "pendulum-v1.png").stat().st_size > 0


def test_the_halfcheetah_task_is_one_lossy_gamma_setting_on_the_matrixs_committed_belief(tmp_path):
    bench = load_benchmark("realistic_delays")
    args = bench.parse_args(["--env", "HalfCheetah-v5", "--folder", str(tmp_path / "realistic_delays")])
    assert args.steps == 50_000 and args.settings == ["Gamma(8, 2, max 32), 10% loss"]
    assert args.methods == ["DFBT-SAC", "DFBT-SAC(1)", "ADRL", "BPQL", "SAC on DFBT belief"]
    assert bench.the_belief_path(args) == str(tmp_path / "paper_matrix" / "halfcheetah-v5" / "dfbt-h32-u20000.pt")
    with pytest.raises(SystemExit, match="paper_matrix.py --phase 3 --pretrain-only --settings 32"):
        bench.the_belief(args)  # no checkpoint there: the command that makes it, before any run
    jobs = bench.jobs_to_run(args, beliefs={s: {"dfbt": "belief.pt"} for s in args.settings})
    assert len(jobs) == 3 + 5 * 3 and {j[0] for j in jobs} == {"HalfCheetah-v5"}
    assert bench.TASKS["HalfCheetah-v5"].eval_every == 5_000  # the matrix's curve interval, and segment
    assert all("/halfcheetah-v5/" in j[-1] and j[-1].endswith("--50000.json") for j in jobs)
    with pytest.raises(SystemExit):
        bench.parse_args(["--env", "HalfCheetah-v5", "--settings", "U(1,16), 10% loss"])  # Pendulum's, not its own


def test_halfcheetah_takes_its_references_from_the_matrixs_committed_runs_of_the_same_protocol(tmp_path):
    import shutil

    bench = load_benchmark("realistic_delays")
    args = bench.parse_args(["--env", "HalfCheetah-v5", "--folder", str(tmp_path / "realistic_delays")])
    committed = bench.FOLDER.parent / "paper_matrix" / "halfcheetah-v5" / "agents"
    mine = tmp_path / "paper_matrix" / "halfcheetah-v5" / "agents"
    mine.mkdir(parents=True)
    for seed in (0, 2):  # seed 1's is missing here: that one is trained
        name = f"sac-no-delay_none_ordered_s{seed}_50000steps.json"
        shutil.copy(committed / name, mine / name)
    jobs = bench.jobs_to_run(args, beliefs={s: {"dfbt": "belief.pt"} for s in args.settings})
    assert [(j[1], j[3]) for j in jobs if j[2] == bench.REFERENCE] == [(bench.REFERENCE, 1)]
    matrix_run = json.loads((mine / "sac-no-delay_none_ordered_s0_50000steps.json").read_text())
    assert (matrix_run["steps"], matrix_run["sac_kwargs"], matrix_run["episodes"]) == (
        50_000,
        {"learning_starts": 5_000},
        10,
    )
    assert bench.TASKS["HalfCheetah-v5"].sac_kwargs == matrix_run["sac_kwargs"]  # the same protocol, so R_sac is one
    own = {"method": bench.REFERENCE, "seed": 1, "returns": [1.0]}
    refs = bench.reference_runs(args, [own])
    assert [(r["seed"], r["committed"]) for r in refs] == [(0, True), (1, False), (2, True)]
    assert refs[0]["returns"] == matrix_run["returns"]
    args.steps = 20_000  # another budget: the matrix's runs are not of it
    assert bench.committed_reference(args, 0) is None


def test_halfcheetah_takes_the_matrixs_committed_check_of_the_same_checkpoint_without_its_dataset(tmp_path):
    import shutil

    bench = load_benchmark("realistic_delays")
    args = bench.parse_args(["--env", "HalfCheetah-v5", "--folder", str(tmp_path / "realistic_delays")])
    args.data_root = tmp_path / "no-datasets-here"
    committed = bench.FOLDER.parent / "paper_matrix" / "halfcheetah-v5"
    mine = tmp_path / "paper_matrix" / "halfcheetah-v5"
    mine.mkdir(parents=True)
    for name in ("dfbt-h32-u20000.pt", "dfbt-h32-u20000.check.json"):
        shutil.copy(committed / name, mine / name)
    beliefs, check = bench.the_belief(args)
    assert beliefs == {"dfbt": bench.the_belief_path(args)}
    assert set(check["errors"]) == set(range(1, 33)) and check["path"] == bench.the_belief_path(args)
    assert "| DFBT | `dfbt-h32-u20000.pt` |" in "\n".join(bench.belief_section({"dfbt": check}, bench.HORIZON))
    with open(mine / "dfbt-h32-u20000.pt", "ab") as f:
        f.write(b"\0")  # other bytes under the same name: the record is not theirs, so it is checked afresh
    with pytest.raises(FileNotFoundError, match="no Minari dataset"):
        bench.the_belief(args)  # ... on a dataset this machine does not have


def test_pendulum_takes_its_committed_check_of_the_committed_belief_without_the_dataset(tmp_path, monkeypatch):
    import shutil
    import sys

    from sb3_dfbt.files import file_sha256

    bench = load_benchmark("realistic_delays")
    args = bench.parse_args(["--folder", str(tmp_path)])
    args.data_root = tmp_path / "no-datasets-here"  # a fresh clone: the checkpoint and its record, no dataset
    name = Path(bench.the_belief_path(args)).name
    for suffix in (".pt", ".json", ".check.json"):
        shutil.copy(bench.FOLDER / name.replace(".pt", suffix), tmp_path / name.replace(".pt", suffix))
    beliefs, check = bench.the_belief(args)
    assert beliefs == {"dfbt": str(tmp_path / name)} and set(check["errors"]) == set(range(1, 33))
    assert check["sha256"] == file_sha256(tmp_path / name)  # the record is of these very bytes
    with open(tmp_path / name, "ab") as f:
        f.write(b"\0")

    def check_belief(path, horizon, data_root):
        raise RuntimeError(f"checked afresh: {Path(path).name}, h{horizon}")

    monkeypatch.setattr(sys.modules["matrix.beliefs"], "check_belief", check_belief)
    with pytest.raises(RuntimeError, match=f"checked afresh: {name}, h32"):
        bench.the_belief(args)  # other bytes under the same name: the record is not theirs


def test_a_pretrained_beliefs_record_names_no_folder_of_the_machine_that_made_it(tmp_path, monkeypatch):
    delayed_control = load_benchmark("delayed_control")
    seen = []
    monkeypatch.setattr(delayed_control, "cli", lambda argv: seen.append(argv) or Path(argv[-2]).write_bytes(b"ckpt"))
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "results" / "dfbt-h32-u3000.pt"
    out.parent.mkdir()
    delayed_control.pretrain("sb3-dfbt/pendulum-mixed-v0", Path("data/minari"), "dfbt", 32, 3000, 1, out, 0)
    assert str(tmp_path / "data" / "minari") in seen[0]  # the call itself gets the absolute root...
    command = json.loads(out.with_suffix(".json").read_text())["command"]
    assert str(tmp_path) not in command  # ...the committed record, the paths as run from the working folder
    assert "--root data/minari" in command and "--out results/dfbt-h32-u3000.pt" in command


def test_git_keeps_the_tables_inputs_the_runs_and_the_belief(tmp_path):
    """Git ignores ``runs/`` (trained agents) and ``*.pt``: this table's run JSONs and belief must still be
    committed, or a fresh clone trains them again (the HalfCheetah checkpoints were once lost that way)."""
    import shutil
    import subprocess

    git = shutil.which("git")
    repo = Path(__file__).resolve().parents[1]
    if git is None or not (repo / ".git").exists():
        pytest.skip("needs git and this checkout's .git")  # an installed package: no .gitignore to check
    bench = load_benchmark("realistic_delays")
    folder = bench.FOLDER.relative_to(repo)
    belief, blind = (folder / f"{name}-h{bench.HORIZON}-u3000.pt" for name in ("dfbt", "dfbt-userewards-false"))
    kept = [folder / "runs" / "pendulum-v1" / "x--seed0--10000.json", belief, belief.with_suffix(".check.json")]
    kept += [blind, blind.with_suffix(".check.json")]
    ignored = [bench.SEGMENTS.relative_to(repo) / "pendulum-v1" / "x--seed0--10000" / "state.json"]
    paths = [str(p) for p in (*kept, *ignored)]
    out = subprocess.run([git, "check-ignore", "--no-index", *paths], cwd=repo, capture_output=True, text=True)
    assert out.stdout.split() == [str(p) for p in ignored]


def test_the_action_delay_acts_on_a_belief_without_reward_tokens_and_older_runs_are_refused(tmp_path, monkeypatch):
    """The window's last κ rows have no rewards yet: that setting's belief methods get a belief that reads none."""
    bench = load_benchmark("realistic_delays")
    args = bench.parse_args(["--folder", str(tmp_path), "--methods", "DFBT-SAC", "BPQL", "--seeds", "0"])
    late = "U(1,16), action delay 2"
    assert (
        bench.belief_config(args, late) == {"use_rewards": False}
        and bench.belief_config(args, "Gamma(8, 2, max 32)") == {}
    )
    assert Path(bench.the_belief_path(args, late)).name == "dfbt-userewards-false-h32-u3000.pt"
    assert Path(bench.the_belief_path(args, "Gamma(8, 2, max 32)")).name == "dfbt-h32-u3000.pt"
    made = []

    def pretrain(dataset, root, kind, horizon, updates, threads, out, seed, config=None):
        made.append((out.name, config))
        out.write_bytes(b"ckpt")

    monkeypatch.setattr(bench, "pretrain", pretrain)
    monkeypatch.setattr(bench, "ensure_dataset", lambda env, root, seed: "sb3-dfbt/pendulum-mixed-v0")
    monkeypatch.setattr(bench, "recorded_check", lambda path, horizon, root: {"path": str(path)})
    beliefs = bench.the_beliefs(args)
    assert sorted(made) == [("dfbt-h32-u3000.pt", {}), ("dfbt-userewards-false-h32-u3000.pt", {"use_rewards": False})]
    checks = bench.table_checks(args)
    assert sorted(checks) == ["dfbt-h32-u3000.pt", "dfbt-userewards-false-h32-u3000.pt"]
    jobs = {(j[1], j[2]): j[5] for j in bench.jobs_to_run(args, beliefs)}
    assert jobs[late, "DFBT-SAC"] == {"dfbt": str(tmp_path / "dfbt-userewards-false-h32-u3000.pt")}
    assert jobs["Gamma(8, 2, max 32)", "DFBT-SAC"] == {"dfbt": str(tmp_path / "dfbt-h32-u3000.pt")}
    lines = bench.belief_lines(args, [])
    assert lines == [
        "DFBT beliefs (committed with the results): dfbt-h32-u3000.pt for Gamma(8, 2, max 32), U(1,16), 10% loss, "
        "Bursty, 20% loss when bad, synthetic heavy-tailed trace; dfbt-userewards-false-h32-u3000.pt for "
        "U(1,16), action delay 2"
    ]
    before = {"setting": late, "method": "DFBT-SAC", "beliefs": {"dfbt": "dfbt-h32-u3000.pt"}}
    with pytest.raises(SystemExit, match=r"1 saved run\(s\) of 'U\(1,16\), action delay 2' acted on dfbt-h32-u3000.pt"):
        bench.belief_lines(args, [before])  # from before the refusal: its forecasts read unknown rewards
    assert bench.belief_lines(args, [{**before, "method": "BPQL", "beliefs": {}}]) == lines

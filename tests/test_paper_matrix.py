"""The paper matrix's claim verdicts against hand-worked numbers, and the delay-shift scores' cache."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import load_benchmark

from sb3_dfbt.evaluation.methods import NEEDS_BELIEF
from sb3_dfbt.files import file_sha256
from sb3_dfbt.report import parse_utc_date

paper_matrix = load_benchmark("paper_matrix")  # the command line: main() and the names it looks up
plan = load_benchmark("matrix.plan")
beliefs = load_benchmark("matrix.beliefs")
execute = load_benchmark("matrix.execute")
tables = load_benchmark("matrix.tables")
belief_section = load_benchmark("delayed_control").belief_section
SCRIPT = Path(paper_matrix.__file__)


@pytest.mark.parametrize(
    ("ours", "theirs", "expected"),
    [
        ([0.8, 0.7, 0.9], [0.4, 0.3, 0.5], "holds"),  # 0.8 − 0.082 > 0.4 + 0.082
        ([0.4, 0.3, 0.5], [0.8, 0.7, 0.9], "does not hold"),
        ([0.6, 0.4, 0.8], [0.5, 0.4, 0.6], "within the seeds' spread"),  # 0.6 − 0.163 < 0.5 + 0.082
        ([0.8], [0.4, 0.3], "no verdict with one seed (difference +0.45)"),
        ([], [0.4], "not measured yet"),
    ],
)
def test_verdict(ours, theirs, expected):
    assert tables.verdict(ours, theirs) == expected


def test_claims_section_compares_with_the_best_rival_and_checks_the_belief_ratio():
    """The best rival is the best other method but DFBT-SAC's own fine-tuned variant."""
    norms = {
        ("32", "DFBT-SAC (forecast)"): [0.8, 0.9],
        ("32", "DFBT-SAC(1)"): [0.4, 0.5],
        ("32", "BPQL"): [0.6, 0.7],  # the best rival, so "best method" is against BPQL
        ("32", "DFBT-SAC (fine-tuned)"): [0.9, 1.0],  # DFBT-SAC itself with fine-tuning: no rival
        ("32", "SAC on DFBT belief"): [0.1, 0.1],
        ("32", "SAC on recursive belief"): [],
    }
    errors = lambda l1: {1: {"model": l1[0]}, 32: {"model": l1[1]}}  # noqa: E731
    checks = {
        Path("dfbt-h32-u20000.pt"): {"kind": "dfbt", "errors": errors([0.3, 0.4])},
        Path("mlp-h32-u20000.pt"): {"kind": "recursive", "errors": errors([0.2, 0.9])},
    }
    norms[("none", plan.REFERENCE)] = [1.1, 0.9]  # the 8-step target alone, with no delay
    norms[("none", plan.EIGHT_STEP_SAC)] = [0.5, 0.6]
    text = "\n".join(tables.claims_section(norms, checks))
    assert "- delay none: with no delay, 1-step targets beat 8-step ones (SAC against SAC with SB3's 8-step" in text
    assert "**holds**. SAC (no delay) 1.00 (2 of 3 seeds); SAC (no delay, 8-step) 0.55 (2 of 3 seeds)." in text
    assert "delay none: DFBT-SAC is the best method" not in text  # no DFBT-SAC run with no delay
    assert "DFBT-SAC is the best method: **holds**. DFBT-SAC (forecast) 0.85 (2 of 3 seeds); BPQL 0.65" in text
    assert "N-step targets beat 1-step ones (DFBT-SAC against DFBT-SAC(1)): **holds**" in text
    assert "(SAC on the DFBT belief against SAC on the MLP belief): **not measured yet**" in text
    # 0.4 ≤ 0.5 × 0.9; growth 0.9 / 0.2 = 4.5 for the MLP, 0.4 / 0.3 = 1.3 for DFBT
    assert "the recursive MLP's: **holds** (0.400 against 0.900, 0.44×)" in text
    assert (
        "growing faster with the horizon than DFBT's: **holds** (L1@32 / L1@1 is 4.5 for the MLP, 1.3 for DFBT" in text
    )


def test_a_belief_check_is_recorded_and_stands_in_where_the_checkpoint_is_not_on_this_machine(tmp_path, monkeypatch):
    """The committed check record keeps a belief's table row without a re-check (a fresh clone has no dataset),
    even where the checkpoint itself is absent."""
    budget = plan.Budget(results=tmp_path, agents=tmp_path / "runs")
    run = plan.Run("HalfCheetah-v5", "SAC on DFBT belief", 32, "ordered", 0)
    (ckpt,) = (path for *_, path in beliefs.needed_beliefs([run], budget))
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"weights v1")
    calls = []

    def fake_check(path, horizon, data_root=None):
        calls.append(Path(path).read_bytes())
        errors = {h: {"model": np.float32(0.1 * h), "no_change": 1.0} for h in range(1, 33)}
        return dict(path=path, model="DFBTBelief", dataset="d", split="test", episodes=3, steps=30,
                    best_update=20000, info={}, split_key=("d", 0.1, 0.1, 0), errors=errors)  # fmt: skip

    monkeypatch.setattr(beliefs, "check_belief", fake_check)
    first = beliefs.check_beliefs([run], budget)[ckpt]
    record = json.loads(beliefs.check_record(ckpt).read_text())
    assert record["path"] == ckpt.name and record["sha256"] == file_sha256(ckpt)
    assert beliefs.check_beliefs([run], budget)[ckpt] == first and len(calls) == 1  # same bytes: not again
    ckpt.unlink()
    kept = beliefs.check_beliefs([run], budget)[ckpt]
    assert kept == first and len(calls) == 1
    assert kept["errors"][32]["model"] == pytest.approx(3.2) and kept["split_key"] == ("d", 0.1, 0.1, 0)
    assert "`dfbt-h32-u20000.pt`" in "\n".join(belief_section({"dfbt": kept}, 32))
    ckpt.write_bytes(b"weights v2")  # pretrained again: checked again, and the record follows it
    beliefs.check_beliefs([run], budget)
    assert calls == [b"weights v1", b"weights v2"]
    record = json.loads(beliefs.check_record(ckpt).read_text())
    assert record["sha256"] == file_sha256(ckpt)
    (replaced,) = record["earlier"]  # runs may have used v1: its check is kept
    assert replaced["sha256"] == first["sha256"] != record["sha256"] and "earlier" not in replaced
    assert beliefs.check_beliefs([run], budget)[ckpt]["earlier"][0]["errors"][32] == first["errors"][32]


def belief_check(sha256, date, lost=""):
    errors = {h: {"model": 0.1 * h, "no_change": 1.0} for h in (1, 2, 4, 8, 16, 32)}
    info = {"threads": 1, "updates": 20000, "wall_seconds": 60.0, "date": date} if date else {}
    return dict(path="dfbt-h32-u20000.pt", kind="dfbt", sha256=sha256, lost=lost, info=info, errors=errors,
                episodes=3, split="test", dataset="d", split_key=("d", 0.1, 0.1, 0), best_update=20000)  # fmt: skip


def test_a_run_is_attributed_to_the_checkpoint_it_used_by_hash_or_else_by_date():
    lost = belief_check(None, "2026-12-15 03:35 UTC", lost="gone with a machine")
    remade = belief_check("bbb", "2026-12-17 08:02 UTC") | {"earlier": [lost]}
    day = lambda d, h: parse_utc_date(f"2026-12-{d} {h}:00 UTC")  # noqa: E731
    used = lambda res: beliefs.checkpoint_used(res, "dfbt", remade)  # noqa: E731
    assert used({"belief_sha256": {"dfbt": "bbb"}, "started_at": day(15, 4)}) is remade  # the hash wins
    assert used({"belief_sha256": {"dfbt": "ccc"}, "started_at": day(18, 4)}) is None  # bytes no record has
    assert used({"started_at": day(15, 4)}) is lost  # no hash: the newest made before the run began
    assert used({"started_at": day(17, 9)}) is remade
    assert used({"started_at": day(14, 4)}) is None  # before any of them
    given = belief_check("aaa", None)  # a checkpoint someone gave, with no record of when it was made
    assert beliefs.checkpoint_used({"started_at": 0.0}, "dfbt", given) is given
    assert beliefs.checkpoint_used({"started_at": 0.0}, "dfbt", given | {"info": {"threads": 1}}) is not None


def test_the_belief_section_counts_the_runs_on_each_checkpoint_and_names_mixed_cells():
    lost = belief_check(None, "2026-12-15 03:35 UTC", lost="gone with a machine")
    checks = {
        Path("halfcheetah-v5/dfbt-h32-u20000.pt"): belief_check("bbb", "2026-12-17 08:02 UTC") | {"earlier": [lost]}
    }
    run = lambda seed: plan.Run("HalfCheetah-v5", "SAC on DFBT belief", 32, "ordered", seed)  # noqa: E731
    on = {"beliefs": {"dfbt": "dfbt-h32-u20000.pt"}}
    when = parse_utc_date("2026-12-16 00:00 UTC")
    done = {run(0): on | {"started_at": when}, run(1): on | {"started_at": when}}
    lines, chosen = tables.belief_lines(done, checks)
    text = "\n".join(lines)
    assert "`dfbt-h32-u20000.pt` (SHA-256 bbb; 0 runs)" in text  # the checked one, though no run used it
    assert "Earlier checkpoints of these names, since lost (gone with a machine):" in text
    assert "`dfbt-h32-u20000.pt` (SHA-256 not recorded; 2 runs)" in text.split("since lost")[1]
    assert "**" not in text and chosen[Path("halfcheetah-v5/dfbt-h32-u20000.pt")]["sha256"] is None  # most runs
    done[run(2)] = on | {"belief_sha256": {"dfbt": "bbb"}, "started_at": when}
    done[run(3)] = on | {"belief_sha256": {"dfbt": "ccc"}, "started_at": when}
    warnings = [line for line in tables.belief_lines(done, checks)[0] if line.startswith("**")]
    assert warnings == [
        "**32 SAC on DFBT belief s3 used a `dfbt-h32-u20000.pt` no check record has**",
        "**32 SAC on DFBT belief: its seeds used different checkpoints of one name** (see the runs counts above)",
    ]
    # Two beliefs in one cell, each the same checkpoint on every seed: not a mixed cell.
    checks[Path("halfcheetah-v5/mlp-h32-u20000.pt")] = belief_check("ddd", "2026-12-17 08:02 UTC")
    both = {"beliefs": {"dfbt": "dfbt-h32-u20000.pt", "mlp": "mlp-h32-u20000.pt"}}
    done = {run(s): both | {"belief_sha256": {"dfbt": "bbb", "mlp": "ddd"}, "started_at": when} for s in (0, 1)}
    assert not [line for line in tables.belief_lines(done, checks)[0] if line.startswith("**")]


def test_delay_shift_scores_are_saved_and_reused_until_the_agent_changes(tmp_path, monkeypatch):
    from sb3_dfbt.evaluation.methods import method_env, method_model
    from sb3_dfbt.report import slug

    delay_shift = load_benchmark("delay_shift")
    budget = plan.Budget(steps=100, results=tmp_path / "results", agents=tmp_path / "agents")
    run = plan.Run("Pendulum-v1", "A-SAC", (1, 32), "independent", 0)
    agent = method_model("A-SAC", method_env("Pendulum-v1", "A-SAC", (1, 32), arrival="independent"), seed=0)
    (budget.agents / "pendulum-v1").mkdir(parents=True)
    agent.save(budget.agents / "pendulum-v1" / "agent.zip")
    result = {"agent": "agent.zip", "finished_at": 1.0}

    def score():
        return delay_shift.shift_returns(run, result, delay_shift.Target(8), budget, episodes=2)

    first = score()
    cache = budget.results / slug("Pendulum-v1") / "delay_shift" / f"{run.name(budget)}@8_2ep.json"
    assert len(first) == 2 and json.loads(cache.read_text())["returns"] == first

    def no_evaluation(*args, **kwargs):
        raise AssertionError("scored again")

    monkeypatch.setattr(delay_shift, "evaluate_returns", no_evaluation)
    assert score() == first  # read back, not scored again
    result["finished_at"] = 2.0  # the agent was retrained: its old score no longer holds
    with pytest.raises(AssertionError, match="scored again"):
        score()
    # An agent that reads its 32-row window cannot be scored at U(1,64): no score, nothing saved.
    assert delay_shift.shift_returns(run, result, delay_shift.Target((1, 64), "independent"), budget, 2) is None
    # Nor at Δ0, where there is no window to read.
    assert delay_shift.shift_returns(run, result, delay_shift.Target(0), budget, 2) is None


def test_delay_shift_scores_the_u32_agents_on_realistic_links_in_their_own_window(tmp_path):
    from sb3_dfbt.delays import Bursty, Gamma
    from sb3_dfbt.wrappers.delay import find_delayed_observation

    delay_shift = load_benchmark("delay_shift")
    budget = plan.Budget(steps=100, results=tmp_path / "results", agents=tmp_path / "agents")
    targets = {t.label: t for t in delay_shift.SHIFTS["U(1,32) independent"]}
    assert {"8", "U(1,64) independent", "U(1,32) independent, 10% loss"} <= set(targets)
    assert {"Gamma(8, 2, max 32) independent", "Bursty (U(1,4) / U(8,32), 20% loss when bad) ordered"} <= set(targets)
    run = plan.Run("Pendulum-v1", "BPQL", (1, 32), "independent", 0)  # reads the window: each link must fit it
    built = {}
    for label in ("Gamma(8, 2, max 32) independent", "Bursty (U(1,4) / U(8,32), 20% loss when bad) ordered",
                  "U(1,32) independent, 10% loss"):  # fmt: skip
        assert delay_shift.fits("BPQL", targets[label]), label
        built[label] = find_delayed_observation(delay_shift.shift_env(run, targets[label], budget))
    assert all(env.horizon == delay_shift.WINDOW for env in built.values())
    gamma = built["Gamma(8, 2, max 32) independent"]
    assert gamma.delay_process == Gamma(mean=8, shape=2, max=32) and gamma.arrival == "independent"
    assert isinstance(built["Bursty (U(1,4) / U(8,32), 20% loss when bad) ordered"].delay_process, Bursty)
    lossy = built["U(1,32) independent, 10% loss"]
    assert lossy.loss == 0.1 and (lossy.delay_low, lossy.delay_high) == (1, 32)


def test_delay_shift_at_delay_zero_gives_a_belief_agent_the_true_state(tmp_path):
    from sb3_dfbt.wrappers.delay import find_delayed_observation

    delay_shift = load_benchmark("delay_shift")
    budget = plan.Budget(steps=100, results=tmp_path / "results", agents=tmp_path / "agents")
    env = delay_shift.shift_env(plan.Run("Pendulum-v1", "DFBT-SAC(1)", 32, "ordered", 0), delay_shift.Target(0), budget)
    assert env is not None and env.spec.id == "Pendulum-v1" and find_delayed_observation(env) is None
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3,) and np.isclose(np.hypot(obs[0], obs[1]), 1.0)  # (cos θ, sin θ, θ̇) of now


def test_delay_shift_main_scores_a_saved_matrix_agent_at_each_shift_and_writes_its_table(tmp_path, monkeypatch, capsys):
    """End to end, on HalfCheetah as the matrix runs it: an A-SAC agent trained at U(1,32) (untrained here) and the
    delay-free SAC reference, saved as the matrix saves them; every other cell has no run yet."""
    from sb3_dfbt.evaluation.methods import method_env, method_model
    from sb3_dfbt.report import slug

    delay_shift = load_benchmark("delay_shift")
    budget = plan.Budget(steps=100, results=tmp_path / "results", agents=tmp_path / "agents")
    run = plan.Run("HalfCheetah-v5", "A-SAC", (1, 32), "independent", 0)
    env = method_env(run.env_id, run.method, run.delay, arrival=run.arrival)
    folder = budget.agents / slug(run.env_id)
    folder.mkdir(parents=True)
    method_model(run.method, env, seed=0).save(folder / f"{run.name(budget)}.zip")
    for r, returns in ((run, [-300.0]), (plan.Run(run.env_id, plan.REFERENCE, None, "ordered", 0), [700.0])):
        r.result_path(budget).parent.mkdir(parents=True, exist_ok=True)
        saved = dict(returns=returns, agent=f"{r.name(budget)}.zip", finished_at=1.0)
        r.result_path(budget).write_text(json.dumps(saved))
    argv = ["delay_shift.py", "--episodes", "1", "--steps", "100", "--results", str(budget.results)]
    monkeypatch.setattr(sys, "argv", argv + ["--agents", str(budget.agents)])
    delay_shift.main()
    table = (budget.results / "delay_shift_halfcheetah-v5.md").read_text()
    assert "| A-SAC | U(1,32) independent |" in table and "| n/a |" in table
    assert "| A-SAC | U(1,32) independent |" in capsys.readouterr().out  # printed too
    saved = json.loads((budget.results / "delay_shift_halfcheetah-v5.json").read_text())
    mine = {r["scored"]: r for r in saved["rows"] if r["method"] == "A-SAC" and r["trained"] == "U(1,32) independent"}
    assert set(mine) == {t.label for t in delay_shift.SHIFTS["U(1,32) independent"]}
    # A-SAC reads its 32-row window: scored on every link that fits it, never at Δ0 or U(1,64)
    assert not mine["0 (true state)"]["fits"] and not mine["U(1,64) independent"]["fits"]
    assert {label for label, r in mine.items() if r["runs"] == 1} == {label for label, r in mine.items() if r["fits"]}
    assert sum(r["fits"] for r in mine.values()) == 5
    home = (-300.0 - saved["r_random"]) / (700.0 - saved["r_random"])  # its saved score, on the matrix's normalisation
    assert saved["r_sac"] == 700.0 and all(r["home"] == [pytest.approx(home)] for r in mine.values())
    assert all(r["runs"] == 0 for r in saved["rows"] if r["method"] != "A-SAC")  # no run of theirs saved
    cached = list((budget.results / "halfcheetah-v5" / "delay_shift").glob("*.json"))
    assert len(cached) == 5  # each score saved as it was made: a rerun scores nothing again
    assert all(r["absent"] == 0 for r in saved["rows"])
    # On a fresh clone the agent is gone: its saved scores stay, and a link it was never scored on (here one
    # whose score is removed) leaves it out of that row, at home too, and counts it instead of failing.
    (folder / f"{run.name(budget)}.zip").unlink()
    gamma = next(p for p in cached if "gamma" in p.name)
    gamma.unlink()
    delay_shift.main()
    again = json.loads((budget.results / "delay_shift_halfcheetah-v5.json").read_text())
    mine = {r["scored"]: r for r in again["rows"] if r["method"] == "A-SAC" and r["trained"] == "U(1,32) independent"}
    lost = mine["Gamma(8, 2, max 32) independent"]
    assert (lost["runs"], lost["absent"], lost["home"], lost["scores"]) == (0, 1, [], [])
    assert mine["8"]["runs"] == 1 and mine["8"]["absent"] == 0  # still read from its saved score
    assert "| agents absent |" in (budget.results / "delay_shift_halfcheetah-v5.md").read_text()


def test_loan_collect_adds_the_runs_the_matrix_lacks_and_keeps_its_own(tmp_path):
    import shutil
    import subprocess
    import tarfile

    from helpers import BENCHMARKS

    repo = tmp_path / "repo"
    (repo / "benchmarks").mkdir(parents=True)
    shutil.copy(BENCHMARKS / "loan.sh", repo / "benchmarks" / "loan.sh")
    ours = repo / "benchmarks/results/paper_matrix/halfcheetah-v5/agents/a_s0.json"
    ours.parent.mkdir(parents=True)
    ours.write_text('{"ours": true}')
    back = tmp_path / "back"
    (back / "halfcheetah-v5/agents").mkdir(parents=True)
    for name in ("a_s0", "a_s1"):
        (back / f"halfcheetah-v5/agents/{name}.json").write_text('{"ours": false}')
    with tarfile.open(back / "runs.tar.gz", "w:gz") as tar:
        tar.add(back / "halfcheetah-v5", arcname="./halfcheetah-v5")
    out = subprocess.run(
        ["bash", str(repo / "benchmarks/loan.sh"), "collect", str(back)], capture_output=True, text=True, check=True
    ).stdout
    assert "kept ours: benchmarks/results/paper_matrix/halfcheetah-v5/agents/a_s0.json" in out and "added 1 runs" in out
    assert json.loads(ours.read_text()) == {"ours": True}  # a run the matrix has is never overwritten
    assert json.loads((ours.parent / "a_s1.json").read_text()) == {"ours": False}


def test_a_run_another_call_finished_meanwhile_is_not_trained_again(tmp_path, monkeypatch):
    budget = plan.Budget(steps=100, results=tmp_path / "results", agents=tmp_path / "agents")
    run = plan.Run("Pendulum-v1", "A-SAC", 32, "ordered", 0)

    def trained(*args, **kwargs):
        raise AssertionError("trained")

    monkeypatch.setattr(execute, "train_and_evaluate", trained)
    with pytest.raises(AssertionError, match="trained"):  # nothing saved yet: it trains
        execute.train_one(run, budget, {})
    run.result_path(budget).parent.mkdir(parents=True)
    run.result_path(budget).write_text(json.dumps({"returns": [1.0]}))
    assert execute.train_one(run, budget, {}) == run.name(budget)
    assert json.loads(run.result_path(budget).read_text()) == {"returns": [1.0]}  # kept as the other call saved it


def test_pending_estimate_uses_the_median_of_finished_runs_of_the_same_env_and_method():
    run = lambda method, seed: plan.Run("Pendulum-v1", method, 32, "ordered", seed)  # noqa: E731
    done = {
        run("BPQL", 0): {"resumed_from": None, "started_at": 0.0, "finished_at": 3600.0},
        run("BPQL", 1): {"resumed_from": None, "started_at": 0.0, "finished_at": 7200.0},
        run("BPQL", 2): {"resumed_from": 20000, "started_at": 0.0, "finished_at": 60.0},  # resumed: its wall is short
    }
    text = plan.pending_estimate([run("BPQL", 3), run("A-SAC", 0)], done)
    assert text.startswith("about 1.5 CPU-hours for 1 pending runs")  # median of 1 h and 2 h (the resumed run skipped)
    assert text.endswith("; 1 more with no finished run of their env and method that ran from start to end yet")
    assert plan.pending_estimate([run("A-SAC", 0)], done).startswith("no estimate: none of the 1 pending")
    assert plan.pending_estimate([], done) == "nothing pending"


def test_pending_estimate_takes_a_runs_cpu_time_over_its_wall_time_which_counts_pauses():
    run = lambda seed: plan.Run("Pendulum-v1", "BPQL", 32, "ordered", seed)  # noqa: E731
    done = {
        # paused for 9 h of its 10 h wall: its CPU time is the hour it trained
        run(0): {"resumed_from": None, "started_at": 0.0, "finished_at": 36000.0, "cpu_seconds": 3600.0},
        run(1): {"resumed_from": None, "started_at": 0.0, "finished_at": 36000.0, "cpu_seconds": 3600.0},
        run(2): {"resumed_from": None, "started_at": 0.0, "finished_at": 7200.0},  # from before runs recorded it
    }
    assert plan.pending_estimate([run(3), run(4)], done).startswith("about 2.0 CPU-hours for 2 pending runs")


def test_list_times_a_later_phase_by_the_finished_runs_of_an_earlier_one(tmp_path, monkeypatch, capsys):
    budget = plan.Budget(50_000, 5_000, 10, tmp_path / "results", tmp_path / "agents")
    done = plan.Run("HalfCheetah-v5", "DFBT-SAC(1)", 32, "ordered", 0)  # a phase-1 run
    assert done in plan.phase_runs(1) and done not in plan.phase_runs(2)
    done.result_path(budget).parent.mkdir(parents=True)
    done.result_path(budget).write_text(json.dumps({"resumed_from": None, "started_at": 0.0, "finished_at": 1800.0}))
    argv = [
        "paper_matrix.py",
        "--phase",
        "2",
        "--list",
        "--results",
        str(budget.results),
        "--agents",
        str(budget.agents),
    ]
    monkeypatch.setattr("sys.argv", argv)
    paper_matrix.main()
    out = capsys.readouterr().out
    # Phase 2 has DFBT-SAC(1) at U(1,32) ordered on HalfCheetah, 3 seeds: half an hour each.
    assert "about 1.5 CPU-hours for 3 pending runs" in out
    assert "pending: HalfCheetah-v5 U(1,32) ordered DFBT-SAC(1) seed 0" in out
    monkeypatch.setattr("sys.argv", [*argv[:2], "1", "2", *argv[3:]])
    paper_matrix.main()
    # 66 + 81 planned, less HalfCheetah's 3 delay-free SAC runs, which both phases plan: each is one run.
    assert capsys.readouterr().out.startswith("144 runs planned, 1 done, 143 pending")


def test_seeds_select_runs_and_a_value_that_matches_no_run_is_refused(tmp_path, monkeypatch, capsys):
    argv = ["paper_matrix.py", "--phase", "3", "--list", "--results", str(tmp_path), "--agents", str(tmp_path)]
    monkeypatch.setattr("sys.argv", [*argv, "--seeds", "0", "--methods", "DFBT-SAC (cut)"])
    paper_matrix.main()
    pending = [line for line in capsys.readouterr().out.splitlines() if line.startswith("  pending:")]
    # DFBT-SAC (cut) at Δ32, Δ128 and U(1,32) independent, seed 0 only.
    assert len(pending) == 3 and all(line.endswith("DFBT-SAC (cut) seed 0") for line in pending)
    for wrong in (["--seeds", "3"], ["--methods", "DFBT-SAC (typo)"], ["--settings", "U(1,33) independent"]):
        monkeypatch.setattr("sys.argv", [*argv, *wrong])
        with pytest.raises(SystemExit):  # before any work, with the values the phases do plan
            paper_matrix.main()
        assert "match no run of phase(s) [3]" in capsys.readouterr().err


def test_a_call_that_trains_one_phase_still_tables_every_phase(tmp_path, monkeypatch):
    # A lane training phase 2's Hopper runs once rewrote HalfCheetah's table with only its phase-2 cells.
    tabled = {}
    monkeypatch.setattr(paper_matrix, "check_simulator", lambda: None)
    monkeypatch.setattr(paper_matrix, "check_beliefs", lambda runs, budget, root: {})
    monkeypatch.setattr(paper_matrix, "build_tables", lambda runs, *rest: tabled.update(runs=runs))
    argv = ["paper_matrix.py", "--phase", "2", "--methods", "BPQL", "--tables", "--results", str(tmp_path)]
    monkeypatch.setattr("sys.argv", argv)
    paper_matrix.main()
    assert set(tabled["runs"]) == set(plan.planned_runs(plan.PHASES))
    assert plan.Run("HalfCheetah-v5", "DFBT-SAC(1)", 32, "ordered", 0) in tabled["runs"]  # phase 1's


def test_belief_accuracy_reuses_a_finished_belief_only_while_its_budget_is_the_same(tmp_path):
    belief_accuracy = load_benchmark("belief_accuracy")
    out = tmp_path / "dfbt.pt"
    job = belief_accuracy.Job("Pendulum-v1", "sb3-dfbt/pendulum-mixed-v0", "root", "DFBT", "dfbt", {}, 1.5, 0, str(out))
    assert belief_accuracy.finished(job) is None  # nothing trained yet
    job.record.write_text(json.dumps({**job.budget(), "trained_updates": 800, "train_seconds": 90.0}))
    assert belief_accuracy.finished(job) is None, "a record without its checkpoint is not a finished training"
    out.write_bytes(b"checkpoint")
    assert belief_accuracy.finished(job)["trained_updates"] == 800
    longer = belief_accuracy.Job(**{**job.__dict__, "minutes": 15.0})
    assert longer.record == job.record and belief_accuracy.finished(longer) is None  # another budget: train again


def test_targets_section_takes_the_best_dfbt_sac_variant_per_setting_against_its_target_and_the_best_rival():
    norms = {
        ("none", plan.MIXTURE_SAC): [1.0, 0.98, 0.96],
        ("32", "DFBT-SAC (forecast)"): [0.5, 0.6, 0.55],
        ("32", "DFBT-SAC (mixture, acted)"): [0.8, 0.7, 0.75],  # the best variant: 0.75 ≥ 0.70
        ("32", "ADRL"): [0.3, 0.2, 0.25],
        ("128", "DFBT-SAC(1) (acted)"): [0.5],  # one seed: no verdict yet
        ("128", "BPQL"): [0.1, 0.1, 0.1],
        ("U(1,32) independent", "DFBT-SAC(1)"): [0.7, 0.6],
        ("U(1,32) independent", "SAC on DFBT belief"): [0.6, 0.7],  # within the spread
    }
    text = "\n".join(tables.targets_section(norms))
    assert "- no delay, SAC (no delay, 8-step mixture) ≥ 0.90 of 1-step SAC: **met**, 0.98 ± 0.02 (3 of 3" in text
    assert (
        "- delay 32: DFBT-SAC (mixture, acted) 0.75 ± 0.04 (3 of 3 seeds) against the target 0.70: **met**; ahead "
        "of every other method (the best is ADRL, 0.25 ± 0.04 (3 of 3 seeds)): **holds**." in text
    )
    assert "- delay 128: DFBT-SAC(1) (acted) 0.50 ± 0.00 (1 of 3 seeds) against the target 0.55: **no verdict" in text
    assert (
        "- delay U(1,32) independent: DFBT-SAC(1) 0.65 ± 0.05 (2 of 3 seeds) against the target 0.80: **missed so "
        "far**; ahead of every other method (the best is SAC on DFBT belief, 0.65 ± 0.05 (2 of 3 seeds)): **within "
        "the seeds' spread**." in text
    )
    assert "no DFBT-SAC run yet" not in text
    del norms[("128", "DFBT-SAC(1) (acted)")]
    assert "- delay 128: no DFBT-SAC run yet (target 0.55)." in tables.targets_section(norms)


def test_belief_accuracy_claim_names_which_recursive_beliefs_compound():
    belief_accuracy = load_benchmark("belief_accuracy")
    row = lambda name, l8, l128: {"belief": name, "L1@8": l8, "L1@128": l128}  # noqa: E731
    mlp, gru, ar = belief_accuracy.RECURSIVE
    rows = [row("DFBT", 0.455, 0.458), row(mlp, 0.542, 1.046), row(gru, 0.483, 0.489), row(ar, 0.467, 1.009)]
    text = "\n".join(belief_accuracy.claim_lines(rows))
    # The GRU's flat error (1.01×) is not "compounding", though it is a hair above DFBT's 1.01×.
    assert f"Compounds faster than DFBT's (by over 10%): {mlp}, {ar}. Does not: {gru}." in text
    assert f"DFBT at h128: L1 0.458, 0.94× the best recursive belief ({gru}, 0.489)" in text
    assert "does not hold at this budget" in text


def test_the_matrix_refuses_another_mujoco_than_its_runs_were_made_under(tmp_path):
    pins = tmp_path / "constraints.txt"
    pins.write_text("# comment\nmujoco==4.0.1  # the simulator\ngymnasium==1.4.0\n")
    assert plan.pinned_versions(pins) == {"mujoco": "4.0.1", "gymnasium": "1.4.0"}
    plan.check_simulator("4.0.1", pins)
    with pytest.raises(SystemExit, match=r"mujoco 4\.1\.0 is installed, but .* under mujoco 4\.0\.1 .*pip install -c"):
        plan.check_simulator("4.1.0", pins)
    # the project's own file pins the version this venv has (make installs with it)
    plan.check_simulator()


def test_the_curve_column_averages_each_seeds_evaluations_after_learning_starts_then_normalises():
    start = plan.SAC_KWARGS["learning_starts"]
    # The evaluation at learning_starts scores an untrained policy: ±999 must not count.
    seed_a = [[start, 999.0], [start + 5000, 50.0], [start + 10000, 70.0]]  # mean 60 -> 0.60
    seed_b = [[start, -999.0], [start + 5000, 20.0], [start + 10000, 40.0]]  # mean 30 -> 0.30
    assert tables.normalised_curve_cell([seed_a, seed_b], r_random=0.0, r_sac=100.0) == "0.45 ± 0.15"
    assert tables.normalised_curve_cell([seed_a], r_random=0.0, r_sac=None) is None  # no reference yet
    assert tables.normalised_curve_cell([], r_random=0.0, r_sac=100.0) is None
    # A quick look shorter than learning_starts has nothing to average: the cell stays empty, the table is built.
    assert tables.curve_mean([[start, 1.0]], after=start) is None
    assert tables.normalised_curve_cell([seed_a, [[start, 1.0]]], r_random=0.0, r_sac=100.0) is None


# -- issue 29 item 9: the workers die with the matrix, also by kill -9 ---------------------------------------------
def _stat(pid: int) -> list[str] | None:
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text[text.rindex(")") + 2 :].split()  # state, ppid, ...


def _running(pid: int) -> bool:
    stat = _stat(pid)
    return stat is not None and stat[0] not in ("Z", "X")  # a zombie has ended: it only waits to be reaped


def _pool_workers(parent: int) -> list[int]:
    """The multiprocessing workers among ``parent``'s children, read from /proc."""
    found = []
    for proc in Path("/proc").glob("[0-9]*"):
        stat = _stat(int(proc.name))
        with contextlib.suppress(OSError):
            if stat is not None and int(stat[1]) == parent and b"spawn_main" in (proc / "cmdline").read_bytes():
                found.append(int(proc.name))
    return found


def _kill_parent_then_wait_for_workers(parent: subprocess.Popen, workers: list[int], seconds: float) -> list[int]:
    os.kill(parent.pid, signal.SIGKILL)  # no clean-up at all, as a session's end or the OOM killer does
    parent.wait()
    deadline = time.monotonic() + seconds
    while any(_running(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    return [w for w in workers if _running(w)]


def _wait_for(condition, seconds: float = 120) -> None:
    deadline = time.monotonic() + seconds
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.2)


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads the processes from /proc (Linux)")
def test_kill_9_of_the_matrix_takes_its_training_worker_with_it(tmp_path):
    args = ["--phase", "1", "--methods", "A-SAC", "--settings", "32", "--workers", "1", "--episodes", "1"]
    args += ["--steps", "50000", "--eval-every", "50000", "--results", str(tmp_path / "r"), "--agents"]
    args += [str(tmp_path / "a")]  # one 50k-step run trains for minutes: long past the kill
    # This checkout's sb3_dfbt, whichever one is installed
    path = os.pathsep.join([str(SCRIPT.parents[1]), *filter(None, [os.environ.get("PYTHONPATH")])])
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path}
    matrix = subprocess.Popen([sys.executable, str(SCRIPT), *args], stdout=subprocess.DEVNULL, env=env)
    workers: list[int] = []
    try:
        _wait_for(lambda: matrix.poll() is not None or any((tmp_path / "a").glob("*")))  # a worker trains a run
        workers = _pool_workers(matrix.pid)
        assert workers and matrix.poll() is None, "the matrix started no worker"
        time.sleep(1.0)
        left = _kill_parent_then_wait_for_workers(matrix, workers, 10)
        assert not left, f"workers {left} outlived the matrix they trained for"
    finally:
        for w in workers:
            if _running(w):
                os.kill(w, signal.SIGKILL)
        if matrix.poll() is None:
            matrix.kill()
            matrix.wait()


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads the processes from /proc (Linux)")
def test_without_the_kernels_signal_a_worker_still_ends_soon_after_its_parent(tmp_path):
    started = tmp_path / "started"
    code = (
        "import time\n"
        "import helpers\n"
        "from matrix import execute\n"
        "pool = execute.worker_pool(1, kernel=False)  # the portable fallback: a thread that watches the parent\n"
        f"pool.apply_async(helpers.touch_then_sleep, ({str(started)!r}, 120))\n"
        "time.sleep(120)\n"
    )
    path = os.pathsep.join([str(SCRIPT.parent), str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])
    parent = subprocess.Popen(
        [sys.executable, "-c", code], env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path}
    )
    workers: list[int] = []
    try:
        _wait_for(lambda: started.exists() or parent.poll() is not None)
        workers = _pool_workers(parent.pid)
        assert started.exists() and workers, "the pool's worker did not start its task"
        left = _kill_parent_then_wait_for_workers(parent, workers, 10)
        assert not left, f"workers {left} outlived their parent"
    finally:
        for w in workers:
            if _running(w):
                os.kill(w, signal.SIGKILL)
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def test_a_pool_that_outlives_its_replacement_workers_thread_still_ends_cleanly():
    """The kernel's signal also comes when the pool's own thread that started a worker ends: it must not kill it."""
    code = (
        "import time\n"
        "from matrix import execute\n"
        "pool = execute.worker_pool(2)  # one run per worker: the third task runs on a replacement\n"
        "handles = [pool.apply_async(time.sleep, (0.3,)) for _ in range(3)]\n"
        "pool.close()\n"
        "[h.get() for h in handles]\n"
        "time.sleep(1)  # the pool's thread has ended by now; an idle worker killed with the queue's lock hangs this:\n"
        "pool.terminate()\n"
        "pool.join()\n"
    )
    path = os.pathsep.join([str(SCRIPT.parent), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path}
    done = subprocess.run([sys.executable, "-c", code], env=env, timeout=120)
    assert done.returncode == 0


def test_a_run_another_process_is_training_is_skipped_with_the_holder_named(tmp_path, capsys):
    budget = plan.Budget(steps=100, results=tmp_path / "results", agents=tmp_path / "agents")
    run = plan.Run("Pendulum-v1", "A-SAC", 4, "ordered", 0)
    folder = budget.agents / "pendulum-v1" / "segments" / run.name(budget)
    folder.mkdir(parents=True)
    holder = json.dumps({"host": "elsewhere", "pid": 4242, "started": "2026-12-18 10:00:00 UTC"})
    lock = folder.with_name(folder.name + ".lock")
    lock.write_text(holder)  # a run in training on another machine that shares this disk
    sigterm = signal.getsignal(signal.SIGTERM)
    try:
        assert execute.run_pending([run], budget, 1, None) == (0, 1)
    finally:
        signal.signal(signal.SIGTERM, sigterm)
    out = capsys.readouterr().out
    assert f"SKIPPED: {run} (the run whose segments are in {folder} is in use by PID 4242 on host 'elsewhere'" in out
    assert not run.result_path(budget).exists() and list(folder.iterdir()) == []
    assert lock.read_text() == holder


def test_phase_3_plans_the_new_variants_on_the_papers_settings_with_their_references():
    runs = plan.phase_runs(3)
    no_delay = (plan.MIXTURE_SAC, plan.CUT_SAC)
    settings = {r.setting for r in runs if r.method not in (plan.REFERENCE, *no_delay)}
    assert settings == {"32", "128", "U(1,32) independent"}
    assert {r.method for r in runs} == {*plan.PHASE3_METHODS, plan.REFERENCE, *no_delay}
    # per seed: the two corrected no-delay rows and R_sac, then the variants in 3 settings
    assert len(runs) == 3 * (3 + 3 * len(plan.PHASE3_METHODS))
    assert [r.method for r in runs[:6]] == [plan.MIXTURE_SAC] * 3 + [plan.CUT_SAC] * 3
    assert {r.setting for r in runs[:6]} == {"none"}
    assert all(m in NEEDS_BELIEF for m in plan.PHASE3_METHODS) and not set(no_delay) & set(NEEDS_BELIEF)


def test_pretrain_only_makes_the_selections_beliefs_and_trains_no_run(tmp_path, monkeypatch, capsys):
    made = []
    monkeypatch.setattr(paper_matrix, "check_simulator", lambda: None)
    monkeypatch.setattr(paper_matrix, "pretrain_beliefs", lambda runs, *rest: made.extend(runs))
    monkeypatch.setattr(paper_matrix, "run_pending", lambda *a, **k: pytest.fail("a run was trained"))
    monkeypatch.setattr(paper_matrix, "build_tables", lambda *a, **k: pytest.fail("tables were built"))
    argv = ["paper_matrix.py", "--phase", "3", "--pretrain-only", "--results", str(tmp_path / "r")]
    monkeypatch.setattr("sys.argv", [*argv, "--agents", str(tmp_path / "a")])
    paper_matrix.main()
    assert {r.method for r in made} >= set(plan.PHASE3_METHODS)
    out = capsys.readouterr().out
    assert "dfbt-h32-u20000.pt (missing)" in out and "dfbt-h128-u20000.pt (missing)" in out


def test_rewriting_a_checkpoints_absolute_dataset_root_keeps_the_belief_and_the_runs_that_cite_it(
    tmp_path, monkeypatch
):
    """Old checkpoints carry the training machine's folder; rewritten, they are the same belief to every reader."""
    import torch as th
    from helpers import random_episodes

    from sb3_dfbt.belief import load_belief
    from sb3_dfbt.belief.checkpoint import read_checkpoint
    from sb3_dfbt.belief.pretrain import pretrain_on_dataset
    from sb3_dfbt.data import write_minari_dataset

    root = tmp_path / "data" / "minari"
    write_minari_dataset("tt/abs-v0", random_episodes(n=4, length=20), "Pendulum-v1", root=root)
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")  # the root lies outside the working folder: recorded absolute
    ckpt = tmp_path / "mlp-h4-u2.pt"
    pretrain_on_dataset("tt/abs-v0", "mlp", 4, root=root, config=dict(hidden=8), max_updates=2, checkpoint_path=ckpt)
    assert read_checkpoint(ckpt)["metadata"]["dataset_root"] == str(root)
    before, weights = file_sha256(ckpt), read_checkpoint(ckpt)["state_dict"]
    beliefs.check_record(ckpt).write_text(json.dumps(belief_check(before, "2026-12-17 08:02 UTC")))
    with pytest.raises(ValueError, match="must be relative"):
        beliefs.rewrite_dataset_root(ckpt, str(root))
    assert beliefs.rewrite_dataset_root(ckpt, "data/minari")
    assert not beliefs.rewrite_dataset_root(ckpt, "data/minari")  # already relative: left as it is
    payload = read_checkpoint(ckpt)
    assert payload["metadata"]["dataset_root"] == "data/minari"
    assert str(tmp_path) not in ckpt.read_bytes().decode("latin-1")
    assert payload["metadata"]["dataset"] == "tt/abs-v0" and payload["state_dict"].keys() == weights.keys()
    assert all(th.equal(payload["state_dict"][k], w) for k, w in weights.items())
    monkeypatch.chdir(tmp_path)  # a reader in the folder the root is relative to finds the data again
    assert load_belief(ckpt).checkpoint_metadata["dataset_root"] == "data/minari"
    record = beliefs.load_check(ckpt)
    assert record["sha256"] == file_sha256(ckpt) != before and record["same_belief_sha256"] == [before]
    assert beliefs.recorded_check(ckpt, 4) is not None  # the record follows the new bytes: no check needed
    assert beliefs.checkpoint_used({"belief_sha256": {"mlp": before}}, "mlp", record) is record
    assert beliefs.checkpoint_used({"belief_sha256": {"mlp": record["sha256"]}}, "mlp", record) is record
    assert f"; the same belief as {before[:12]}, whose metadata" in tables.checkpoint_label(record, 3)

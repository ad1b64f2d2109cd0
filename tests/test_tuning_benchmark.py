"""benchmarks/tuning.py without training: the studies' shipped configs, the journal's bookkeeping, the budget check."""

import inspect
import json

import pytest
from helpers import load_benchmark


@pytest.fixture
def tuning(tmp_path, monkeypatch):
    """The script with its repository moved to ``tmp_path`` (journals, scratch and the yml it records)."""
    bench = load_benchmark("tuning")
    (tmp_path / "hyperparams").mkdir()
    (tmp_path / "hyperparams" / "dfbt_sac.yml").write_bytes(bench.CONFIG.read_bytes())
    monkeypatch.setattr(bench, "ROOT", tmp_path)
    monkeypatch.setattr(bench, "CONFIG", tmp_path / "hyperparams" / "dfbt_sac.yml")
    monkeypatch.setattr(bench, "FOLDER", tmp_path / "benchmarks" / "results" / "tuning")
    monkeypatch.setattr(bench, "SCRATCH", tmp_path / "benchmarks" / "runs" / "tuning")
    return bench


def test_the_halfcheetah_study_starts_from_the_shipped_mujoco_config(tuning):
    from sb3_dfbt import DFBTSAC

    # The enqueued trial 0, converted as rl-zoo3 converts a trial, is the yml's entry: the study measures the default.
    shipped = tuning.tuned_kwargs(tuning.STUDIES["halfcheetah-d32"].shipped_params)
    yml = tuning.shipped_kwargs("HalfCheetah-Delay32-v5")
    policy_kwargs = yml.pop("policy_kwargs")
    assert policy_kwargs == "dict(net_arch=[256, 256])" and shipped.pop("policy_kwargs") == {"net_arch": [256, 256]}
    left_to_the_yml = {"buffer_size", "learning_starts", "policy_delay_mode"}  # the sampler never touches these
    assert yml["policy_delay_mode"] == "catch_up" and yml["learning_starts"] == 5000
    defaults = {k: p.default for k, p in inspect.signature(DFBTSAC).parameters.items()}
    yml = {k: yml.get(k, defaults[k]) for k in {*yml, *shipped} if k not in left_to_the_yml}  # the yml omits defaults
    assert yml == {**shipped, "actor_learning_rate": pytest.approx(shipped["actor_learning_rate"])}
    assert tuning.STUDIES["halfcheetah-d32"].steps == tuning.HALFCHEETAH_STEPS < 50_000


def test_a_new_study_records_a_relative_command_and_enqueues_the_shipped_config(tuning):
    import optuna

    tuning.storage_of("halfcheetah-d32").parent.mkdir(parents=True)
    tuning.prepare_study("halfcheetah-d32")
    tuning.prepare_study("halfcheetah-d32")  # a resumed run adds nothing
    study = tuning.load_study("halfcheetah-d32")
    command = study.user_attrs["command"]
    assert command.startswith(
        "python benchmarks/tuning.py run halfcheetah-d32: python -m rl_zoo3.train --algo dfbt_sac"
    )
    assert "--env HalfCheetah-Delay32-v5" in command and "-n 25000" in command and "--eval-episodes 5" in command
    assert "--conf-file hyperparams/dfbt_sac.yml" in command and str(tuning.ROOT) not in command
    [trial] = study.get_trials(states=[optuna.trial.TrialState.WAITING])
    assert (
        trial.params == tuning.HALFCHEETAH_SHIPPED or trial.system_attrs["fixed_params"] == tuning.HALFCHEETAH_SHIPPED
    )


def test_a_study_whose_command_changes_part_way_keeps_which_trials_ran_under_the_earlier_one(tuning, monkeypatch):
    import dataclasses

    assert tuning.STUDIES["halfcheetah-d32"].pruner == "none" and tuning.STUDIES["pendulum-d16"].pruner == "median"
    monkeypatch.setitem(
        tuning.STUDIES, "halfcheetah-d32", dataclasses.replace(tuning.STUDIES["halfcheetah-d32"], pruner="median")
    )
    tuning.storage_of("halfcheetah-d32").parent.mkdir(parents=True)
    tuning.prepare_study("halfcheetah-d32")
    study = tuning.load_study("halfcheetah-d32")
    study.tell(study.ask(), 484.0)
    monkeypatch.setitem(
        tuning.STUDIES, "halfcheetah-d32", dataclasses.replace(tuning.STUDIES["halfcheetah-d32"], pruner="none")
    )
    tuning.prepare_study("halfcheetah-d32")
    tuning.prepare_study("halfcheetah-d32")  # unchanged since: nothing more recorded
    attrs = tuning.load_study("halfcheetah-d32").user_attrs
    assert "--pruner none" in attrs["command"]
    [earlier] = attrs["earlier_commands"]
    assert earlier["trials"] == 1 and "--pruner median" in earlier["command"]


def test_trials_a_killed_worker_left_running_are_marked_failed(tuning):
    import optuna

    tuning.storage_of("pendulum-d16").parent.mkdir(parents=True)
    study = optuna.create_study(storage=tuning.journal("pendulum-d16"), study_name="pendulum-d16", direction="maximize")
    study.ask()  # RUNNING, as a killed worker leaves it
    done = study.ask()
    study.tell(done, -200.0)
    assert tuning.fail_abandoned_trials("pendulum-d16") == 1
    states = [t.state for t in tuning.load_study("pendulum-d16").trials]
    assert states == [optuna.trial.TrialState.FAIL, optuna.trial.TrialState.COMPLETE]
    assert tuning.finished("pendulum-d16") == (1, 0, -200.0)


def test_worker_seeds_are_new_at_every_run_and_come_from_the_committed_journal(tuning):
    tuning.storage_of("halfcheetah-d32").parent.mkdir(parents=True)
    tuning.prepare_study("halfcheetah-d32")  # trial 0: the shipped config, enqueued
    first = tuning.worker_seeds("halfcheetah-d32", 2)
    study = tuning.load_study("halfcheetah-d32")
    study.tell(study.ask(), 484.0)
    study.ask()  # a trial the next run's worker starts, killed with the session
    tuning.fail_abandoned_trials("halfcheetah-d32")
    # A fresh machine has no worker logs in the git-ignored scratch folder: only the journal says what ran before.
    assert not tuning.SCRATCH.exists()
    resumed = tuning.worker_seeds("halfcheetah-d32", 2)
    base = tuning.WORKER_SEEDS
    assert first == [base + 100, base + 101] and resumed == [base + 200, base + 201]
    assert not set(first + resumed) & {*tuning.CHECK_SEEDS, 0, 1, 2}


def test_rank_correlation_is_spearmans_rho():
    bench = load_benchmark("tuning")
    assert bench.rank_correlation([1, 2, 3, 4], [1, 2, 3, 4]) == 1.0
    assert bench.rank_correlation([1, 2, 3, 4], [4, 3, 2, 1]) == -1.0
    # ranks (1, 2, 3, 4) against (1, 2.5, 2.5, 4): 1 - 6·Σd²/(n(n²-1)) does not hold with ties; Pearson of ranks does
    assert bench.rank_correlation([1, 2, 3, 4], [1, 5, 5, 9]) == pytest.approx(0.9486832980505138)


def _matrix_run(results, method, delay, seed, curve, final):
    """A finished matrix run, saved where the matrix saves it (``Run.result_path``)."""
    from matrix.plan import Budget, Run

    run = Run("HalfCheetah-v5", method, delay, "ordered", seed)
    path = run.result_path(Budget(results=results))
    path.parent.mkdir(parents=True, exist_ok=True)
    result = dict(method=method, setting=run.setting, seed=seed, curve=curve, returns=[final, final])
    path.write_text(json.dumps(result))


def test_budget_ranks_the_matrix_cells_at_each_evaluation_against_their_final_score(tuning, tmp_path, monkeypatch):
    results = tmp_path / "paper_matrix"
    # Four cells of three seeds: at 25k they are in their final order, at 10k in the reverse order.
    cells = [("A-SAC", 32), ("BPQL", 32), ("DFBT-SAC (forecast)", 32), ("DFBT-SAC (forecast)", 128)]
    for i, (method, delay) in enumerate(cells):
        for seed in range(3):
            _matrix_run(results, method, delay, seed, [[10_000, 10.0 - i], [25_000, float(i)]], 100.0 * i + seed)
    _matrix_run(results, "ADRL", 32, 0, [[10_000, 0.0], [25_000, 0.0]], 0.0)  # one seed: not a finished cell
    monkeypatch.setattr(tuning, "MATRIX_RESULTS", results)
    cells = tuning.matrix_cells(results)
    assert set(cells) == {"A-SAC @ 32", "BPQL @ 32", "DFBT-SAC (forecast) @ 32", "DFBT-SAC (forecast) @ 128"}
    assert cells["BPQL @ 32"] == {"curve": {10_000: 9.0, 25_000: 1.0}, "final": 101.0}
    tuning.budget("halfcheetah-d32")
    rows = (tuning.FOLDER / "halfcheetah-d32" / "budget.csv").read_text().splitlines()
    assert rows[1].startswith("10000,-1.0,-1.0,A-SAC @ 32,4")
    assert rows[2].startswith("25000,1.0,1.0,DFBT-SAC (forecast) @ 128,1")
    assert (tuning.FOLDER / "halfcheetah-d32" / "budget.png").stat().st_size > 0


def test_the_matrix_candidates_are_the_halfcheetah_studys_trials_as_rl_zoo3_ran_them():
    """Each candidate: the yml's HalfCheetah-Delay32-v5 entry with the committed journal's trial over it."""
    from sb3_dfbt.evaluation.methods import HALFCHEETAH_D32_CANDIDATES, method_spec, study_candidate

    bench = load_benchmark("tuning")  # the real journal, committed
    trials = bench.load_study("halfcheetah-d32").trials
    assert [round(trials[n].value, 1) for n in HALFCHEETAH_D32_CANDIDATES] == [1034.5, 1184.8, 1348.3]
    yml = bench.shipped_kwargs("HalfCheetah-Delay32-v5")
    for n, kwargs in HALFCHEETAH_D32_CANDIDATES.items():
        ran = {**yml, **bench.tuned_kwargs(trials[n].params)}  # rl-zoo3 puts the sampled parameters over the entry's
        assert dict(kwargs) == ran
        assert dict(method_spec(study_candidate(n)).kwargs) == ran


def _copy_committed_journal(tuning, name: str) -> None:
    """Put the committed journal of study ``name`` where the (redirected) benchmark reads it."""
    import shutil

    tuning.storage_of(name).parent.mkdir(parents=True)
    shutil.copyfile(tuning.HERE / "results" / "tuning" / name / "study.log", tuning.storage_of(name))


def test_the_halfcheetah_check_trains_configs_as_rl_zoo3_ran_them_and_refuses_another_trials_runs(tuning):
    _copy_committed_journal(tuning, "halfcheetah-d32")
    configs = tuning.check_configs("halfcheetah-d32", trial=1)
    label, kwargs, number = configs["tuned"]
    assert (label, number) == ("tuned (trial 1)", 1)
    # the yml's keys the sampler leaves alone come with it, as rl-zoo3 ran the trial
    assert kwargs["learning_starts"] == 5000 and kwargs["policy_delay_mode"] == "catch_up" and kwargs["n_steps"] == 16
    assert configs["shipped"][1]["n_steps"] == 8 and configs["shipped"][1]["learning_starts"] == 5000
    spec = tuning.STUDIES["halfcheetah-d32"]
    assert (spec.check_steps, spec.check_sac_kwargs) == (50_000, {"learning_starts": 5000})
    folder = tuning.FOLDER / "halfcheetah-d32" / "check"
    folder.mkdir()
    (folder / "tuned-seed1000.json").write_text(json.dumps({"trial": 1, "returns": [0.0]}))
    with pytest.raises(SystemExit, match="checked trial 1, not trial 18: .* or pass --trial 1"):
        tuning.check("halfcheetah-d32", [1000], jobs=1, trial=18)


def test_the_check_trains_seed_by_seed_so_that_a_stopped_check_compares_like_with_like(tuning, monkeypatch):
    _copy_committed_journal(tuning, "halfcheetah-d32")
    trained = []

    class RecordingPool:  # stands in for the process pool: records the order the runs would train in, trains none
        def __init__(self, jobs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def map(self, fn, todo):
            trained.extend((run[1], run[2]) for run in todo)
            return []

    monkeypatch.setattr(tuning, "ProcessPoolExecutor", RecordingPool)
    monkeypatch.setattr(tuning, "check_table", lambda *args: None)
    tuning.check("halfcheetah-d32", [1000, 1001], jobs=1, trial=18)
    labels = [label for label, _ in trained[:4]]
    assert labels == ["tuned (trial 18)", "shipped before the study", "SAC on DFBT belief", "SAC (no delay)"]
    assert [seed for _, seed in trained] == [1000] * 4 + [1001] * 4


def test_a_table_only_check_trains_nothing_and_tables_the_seeds_every_config_has_finished(tuning, monkeypatch):
    _copy_committed_journal(tuning, "halfcheetah-d32")
    monkeypatch.setattr(tuning, "ProcessPoolExecutor", None)  # any training would fail here
    tabled = []
    monkeypatch.setattr(tuning, "check_table", lambda name, configs, seeds: tabled.append(list(seeds)))
    with pytest.raises(SystemExit, match="no seed of \\[1000, 1001\\] has a finished run .* without --table-only"):
        tuning.check("halfcheetah-d32", [1000, 1001], jobs=1, trial=18, table_only=True)
    folder = tuning.FOLDER / "halfcheetah-d32" / "check"
    for prefix, (_, _, number) in tuning.check_configs("halfcheetah-d32", trial=18).items():
        (folder / f"{prefix}-seed1001.json").write_text(json.dumps({"trial": number, "returns": [0.0]}))
    (folder / "tuned-seed1000.json").write_text(json.dumps({"trial": 18, "returns": [0.0]}))  # seed 1000 unfinished
    tuning.check("halfcheetah-d32", [1000, 1001], jobs=1, trial=18, table_only=True)
    assert tabled == [[1001]]

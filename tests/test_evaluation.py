"""Evaluation: held-out seeds, normalised returns, stored references, the evaluate command."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from sb3_dfbt import DelayedObservation
from sb3_dfbt.cli import main
from sb3_dfbt.evaluation import evaluate_returns, load_references, normalized_return, random_returns, save_references


def test_normalized_return():
    assert normalized_return(-500.0, -1200.0, -200.0) == pytest.approx(0.7)
    assert normalized_return(-1200.0, -1200.0, -200.0) == 0.0
    with pytest.raises(ValueError, match="undefined"):
        normalized_return(1.0, 2.0, 2.0)


def test_returns_are_reproducible_and_seeded_apart_from_training():
    env = DelayedObservation(gym.make("Pendulum-v1"), 4)
    policy = lambda obs: np.clip(-obs["observation"][2:3], -2, 2).astype(np.float32)  # noqa: E731
    first = evaluate_returns(policy, env, episodes=2)
    assert first == evaluate_returns(policy, env, episodes=2)
    assert first != evaluate_returns(policy, env, episodes=2, seed=0)
    assert len(random_returns("Pendulum-v1", 2)) == 2


def test_references_round_trip(tmp_path):
    path = tmp_path / "refs.json"
    save_references(path, "Pendulum-v1", [-1200.0, -1100.0], [-150.0, -170.0], {"steps": 10})
    save_references(path, "Hopper-v5", [10.0], [1000.0], {"steps": 10})
    ref = load_references(path, "Pendulum-v1")
    assert ref["random_return"] == -1150.0 and ref["sac_return"] == -160.0 and ref["measured"]["steps"] == 10
    assert set(json.loads(path.read_text())) == {"Pendulum-v1", "Hopper-v5"}
    with pytest.raises(KeyError, match="no references for Walker2d"):
        load_references(path, "Walker2d-v5")
    with pytest.raises(FileNotFoundError, match="delayed_control"):
        load_references(tmp_path / "none.json", "Pendulum-v1")


@pytest.mark.parametrize("algo", ["bpql", "adrl"])
def test_evaluate_command(tmp_path, capsys, algo):
    from sb3_dfbt.zoo import ALGOS

    env = DelayedObservation(gym.make("Pendulum-v1"), 4)
    model = ALGOS[algo]("MlpPolicy", env, learning_starts=20, seed=0).learn(40)
    model.save(tmp_path / "agent.zip")
    save_references(tmp_path / "refs.json", "Pendulum-v1", [-1200.0], [-150.0], {})
    args = [
        "evaluate",
        str(tmp_path / "agent.zip"),
        "--algo",
        algo,
        "--env",
        "Pendulum-v1",
        "--delay",
        "4",
        "--episodes",
        "1",
    ]
    assert main(args + ["--references", str(tmp_path / "refs.json")]) == 0
    out = capsys.readouterr().out
    assert "over 1 episodes (seeds 10000+)" in out and "normalised" in out
    # Another algorithm's file is recognised by its policy class, before anything is built.
    expected = "does not load as DFBTSAC.*saved by another algorithm.*give the --algo that saved it"
    with pytest.raises(SystemExit, match=expected):
        main(["evaluate", str(tmp_path / "agent.zip"), "--algo", "dfbt_sac", "--env", "Pendulum-v1", "--delay", "4"])


def test_compared_methods_build_their_agents(tmp_path):
    from stable_baselines3 import SAC

    from sb3_dfbt import DFBTSAC, BeliefObservation
    from sb3_dfbt.belief import make_belief
    from sb3_dfbt.evaluation.methods import METHODS, method_env, method_model, train_and_evaluate

    path = tmp_path / "dfbt.pt"
    make_belief("dfbt", 3, 1, 4, d_model=16, n_layers=1, n_heads=2).save(path)
    beliefs = {"dfbt": str(path), "recursive": str(path)}
    for method, n_steps, actor_input in [
        ("DFBT-SAC", 8, None),
        ("DFBT-SAC (forecast)", 8, "forecast"),
        ("DFBT-SAC (acted)", 8, "acted"),
        ("DFBT-SAC(1)", 1, None),
    ]:
        model = method_model(method, method_env("Pendulum-v1", method, 4, beliefs), seed=0)
        assert isinstance(model, DFBTSAC) and model.n_steps == n_steps
        assert actor_input is None or model.actor_input == actor_input
    env = method_env("Pendulum-v1", "SAC on DFBT belief", (1, 4), beliefs, arrival="independent")
    assert isinstance(env, BeliefObservation) and env.env.arrival == "independent"
    assert type(method_model("SAC on DFBT belief", env, seed=0)) is SAC
    with pytest.raises(ValueError, match="unknown method"):
        method_model("DFBT-SAC (other)", env, seed=0)
    assert "SAC on DFBT belief" in METHODS
    run = dict(eval_every=30, curve_episodes=1, episodes=1, sac_kwargs=dict(learning_starts=20))
    bpql = train_and_evaluate("Pendulum-v1", "BPQL", 4, 0, 60, **run)
    assert (
        0.5 < bpql["transitions_per_step"] <= 1.0
    )  # one per delivered state; the open episode's last ones are pending
    assert train_and_evaluate("Pendulum-v1", "A-SAC", 4, 0, 60, **run)["transitions_per_step"] is None


def test_the_paper_matrix_methods_build_their_agents(tmp_path):
    from stable_baselines3 import SAC
    from stable_baselines3.common.buffers import NStepReplayBuffer

    from sb3_dfbt import ADRL, DFBTSAC, BeliefObservation
    from sb3_dfbt.belief import RecurrentBelief, make_belief
    from sb3_dfbt.common.nstep_mixture import MixtureNStepReplayBuffer
    from sb3_dfbt.evaluation.methods import NEEDS_BELIEF, method_env, method_model

    beliefs = {}
    for kind, name, config in [
        ("dfbt", "dfbt", dict(d_model=16, n_layers=1, n_heads=2)),
        ("rnn", "rnn", dict(deter=8, stoch=2, hidden=8)),
        ("ar", "ar", dict(d_model=16, n_layers=1, n_heads=2)),
    ]:
        beliefs[kind] = str(tmp_path / f"{name}.pt")
        make_belief(name, 3, 1, 4, **config).save(beliefs[kind])
    adrl = method_model("ADRL", method_env("Pendulum-v1", "ADRL", (1, 4), arrival="independent"), seed=0)
    assert isinstance(adrl, ADRL) and adrl.n_steps == 3
    tuned = method_model(
        "DFBT-SAC (fine-tuned)", method_env("Pendulum-v1", "DFBT-SAC (fine-tuned)", 4, beliefs), seed=0
    )
    assert isinstance(tuned, DFBTSAC) and tuned.belief_finetune and tuned.n_steps == 8
    for method in ("SAC on GRU belief", "SAC on AR belief"):
        env = method_env("Pendulum-v1", method, 4, beliefs)
        assert isinstance(env, BeliefObservation) and type(method_model(method, env, seed=0)) is SAC
    assert isinstance(method_env("Pendulum-v1", "SAC on GRU belief", 4, beliefs).belief, RecurrentBelief)
    with pytest.raises(ValueError, match="pass beliefs=\\{'ar'"):
        method_env("Pendulum-v1", "SAC on AR belief", 4, {"dfbt": beliefs["dfbt"]})
    assert set(NEEDS_BELIEF.values()) == {"dfbt", "recursive", "rnn", "ar"}
    # The 8-step diagnostic: SB3's own n-step buffer, on the env with no delay (the delay given is not used).
    eight = method_model("SAC (no delay, 8-step)", method_env("Pendulum-v1", "SAC (no delay, 8-step)", 4), seed=0)
    assert type(eight) is SAC and isinstance(eight.replay_buffer, NStepReplayBuffer)
    assert eight.replay_buffer.n_steps == 8 and eight.replay_buffer.gamma == eight.gamma
    assert eight.observation_space.shape == (3,)  # Pendulum's own state, no delay window
    # The corrected diagnostic: the mixture buffer, with the agent's own gamma (SB3 passes it only to its own buffer).
    mixed = method_model("SAC (no delay, 8-step mixture)", method_env("Pendulum-v1", "SAC (no delay)", 4), 0, gamma=0.9)
    assert isinstance(mixed.replay_buffer, MixtureNStepReplayBuffer)
    assert (mixed.replay_buffer.n_steps, mixed.replay_buffer.gamma) == (8, 0.9)


def test_an_eight_step_sac_loads_without_sb3s_spurious_warning_and_keeps_its_n_steps(tmp_path, recwarn):
    from stable_baselines3 import SAC
    from stable_baselines3.common.buffers import NStepReplayBuffer

    from sb3_dfbt.evaluation.methods import load_agent, method_env, method_model

    method = "SAC (no delay, 8-step)"
    env = method_env("Pendulum-v1", method, 4)
    method_model(method, env, seed=0, gamma=0.95).save(tmp_path / "eight.zip")
    recwarn.clear()
    loaded = load_agent(method, tmp_path / "eight.zip", env=env)
    assert not [w for w in recwarn if "is ignored" in str(w.message)]
    assert isinstance(loaded.replay_buffer, NStepReplayBuffer)
    assert (loaded.replay_buffer.n_steps, loaded.replay_buffer.gamma) == (8, 0.95)
    spoiled = SAC.load(tmp_path / "eight.zip", replay_buffer_kwargs={"n_steps": 3, "gamma": 0.95})
    spoiled.save(tmp_path / "spoiled.zip")  # a buffer that lost the agent's n-step setting is refused
    with pytest.raises(ValueError, match="n_steps=3, gamma=0.95, but the agent n_steps=8"):
        load_agent(method, tmp_path / "spoiled.zip", env=env)


def test_a_segment_resumes_only_under_the_settings_that_saved_it(tmp_path):
    from sb3_dfbt.evaluation.methods import read_segment, run_settings

    saved = run_settings(method="BPQL", delay=(1, 4), seed=0, sac_kwargs={"learning_starts": 50})
    (tmp_path / "state.json").write_text(json.dumps(dict(steps_done=100, settings=saved)))
    assert read_segment(tmp_path, run_settings(method="BPQL", delay=(1, 4), seed=0, sac_kwargs={"learning_starts": 50}))
    other = run_settings(method="BPQL", delay=4, seed=0, sac_kwargs={"learning_starts": 60})
    with pytest.raises(ValueError, match="delay: saved \\[1, 4\\], now 4; sac_kwargs: saved .*50.*, now .*60") as error:
        read_segment(tmp_path, other)
    assert "delete the folder to start this run over" in str(error.value)
    with pytest.raises(ValueError, match="seed: saved 0, now not given"):
        read_segment(tmp_path, run_settings(method="BPQL", delay=(1, 4), sac_kwargs={"learning_starts": 50}))

    # A schedule is kept by its name: its repr's memory address would differ in the next process.
    def linear(progress: float) -> float:
        return 3e-4 * progress

    schedule = run_settings(sac_kwargs={"learning_rate": linear, "activation": gym.Env})["sac_kwargs"]
    assert schedule == {
        "learning_rate": f"{__name__}.test_a_segment_resumes_only_under_the_settings_that_saved_it.<locals>.linear",
        "activation": "gymnasium.core.Env",
    }
    (tmp_path / "state.json").write_text(json.dumps(dict(steps_done=100)))  # saved before settings were recorded
    with pytest.warns(UserWarning, match="does not record the settings"):
        assert read_segment(tmp_path, saved) == dict(steps_done=100)


@pytest.mark.parametrize("method", ["BPQL", "A-SAC", "SAC (no delay, 8-step)", "SAC (no delay, 8-step mixture)"])
def test_a_run_in_saved_segments_resumes_after_a_kill(tmp_path, method):
    from sb3_dfbt.evaluation.methods import train_and_evaluate

    run = dict(eval_every=100, curve_episodes=1, episodes=1, sac_kwargs=dict(learning_starts=50, buffer_size=1000))
    whole = train_and_evaluate("Pendulum-v1", method, (1, 4), 0, 300, **run)
    in_segments = train_and_evaluate(
        "Pendulum-v1", method, (1, 4), 0, 300, resume_dir=tmp_path / "a", segment=100, **run
    )
    assert (
        in_segments["returns"] == whole["returns"] and in_segments["curve"] == whole["curve"]
    )  # segments change nothing
    assert not (tmp_path / "a").exists()  # a finished run leaves no segments behind

    def killed_at(n):
        if seen.append(n) or sum(seen) >= 200:
            raise KeyboardInterrupt

    seen: list[int] = []
    with pytest.raises(KeyboardInterrupt):
        train_and_evaluate(
            "Pendulum-v1", method, (1, 4), 0, 300, resume_dir=tmp_path / "b", segment=100, on_steps=killed_at, **run
        )
    state = json.loads((tmp_path / "b" / "state.json").read_text())
    assert state["steps_done"] == 100 and sorted(p.name for p in (tmp_path / "b").iterdir()) == [
        "agent-100.zip",
        "buffer-100.pkl",
        "state.json",
    ]
    assert state["settings"]["method"] == method and state["settings"]["delay"] == [1, 4]
    with pytest.raises(ValueError, match="other settings \\(seed: saved 0, now 1\\)"):  # not this run's segment
        train_and_evaluate("Pendulum-v1", method, (1, 4), 1, 300, resume_dir=tmp_path / "b", segment=100, **run)
    resumed = train_and_evaluate("Pendulum-v1", method, (1, 4), 0, 300, resume_dir=tmp_path / "b", segment=100, **run)
    assert resumed["resumed_from"] == 100 and [x for x, _ in resumed["curve"]] == [100, 200, 300]
    assert resumed["curve"][0] == whole["curve"][0]  # the saved part of the curve is kept as it was


# -- issue 29 item 9: one process per run, by the segment folder's lock --------------------------------------------
def _files(folder):
    return {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.iterdir()}


def test_a_second_training_of_a_run_in_progress_is_refused_without_touching_its_segments(tmp_path):
    import os
    import signal
    import socket
    import subprocess
    import sys
    import time
    from pathlib import Path

    from sb3_dfbt.evaluation.methods import SegmentBusyError, train_and_evaluate

    folder = tmp_path / "segments"
    run = dict(eval_every=100_000, curve_episodes=1, episodes=1, sac_kwargs=dict(learning_starts=50, buffer_size=1000))
    code = (
        "from sb3_dfbt.evaluation.methods import train_and_evaluate\n"
        f"train_and_evaluate('Pendulum-v1', 'A-SAC', 4, 0, 100_000, resume_dir={str(folder)!r}, segment=50, **{run!r})"
    )
    repo = Path(__file__).resolve().parents[1]
    first = subprocess.Popen([sys.executable, "-c", code], cwd=repo, env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + 120
        while not (folder / "state.json").is_file() and first.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert (folder / "state.json").is_file(), "the first training saved no segment"
        first.send_signal(signal.SIGSTOP)  # holds still: its files stay as they are unless the second touches them
        time.sleep(0.5)  # a write already under way lands
        before = _files(folder)
        holder = f"PID {first.pid} on host '{socket.gethostname()}'"
        with pytest.raises(SegmentBusyError, match=f"segments are in {folder} is in use by {holder}.*wait for"):
            train_and_evaluate("Pendulum-v1", "A-SAC", 4, 0, 100_000, resume_dir=folder, segment=50, **run)
        assert _files(folder) == before and folder.with_name("segments.lock").is_file()
    finally:
        first.kill()
        first.wait()


def test_the_method_registry_is_frozen_and_the_old_names_are_its_views():
    import dataclasses

    from sb3_dfbt import ADRL, BPQL, DFBTSAC
    from sb3_dfbt.evaluation.methods import (
        DFBT_SAC_KWARGS,
        METHOD_SPECS,
        METHODS,
        NEEDS_BELIEF,
        NO_DELAY,
        SAC_METHOD_KWARGS,
        TARGET_VARIANTS,
        MethodSpec,
        method_spec,
    )

    assert METHODS == tuple(METHOD_SPECS) and all(isinstance(s, MethodSpec) for s in METHOD_SPECS.values())
    spec = method_spec("DFBT-SAC (retrace)")
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.belief = "rnn"  # type: ignore[misc]
    with pytest.raises(TypeError):
        spec.kwargs["n_steps"] = 1  # type: ignore[index]
    with pytest.raises(TypeError):
        METHOD_SPECS["new"] = spec  # type: ignore[index]
    assert (spec.cls, spec.belief, dict(spec.kwargs), spec.target_variant) == (
        DFBTSAC,
        "dfbt",
        {"n_steps": 8, "n_step_correction": "retrace"},
        True,
    )
    assert (method_spec("BPQL").cls, method_spec("ADRL").cls) == (BPQL, ADRL)
    no_delay = (
        "SAC (no delay)",
        "SAC (no delay, 8-step)",
        "SAC (no delay, 8-step mixture)",
        "SAC (no delay, 8-step cut)",
    )
    assert NO_DELAY == no_delay
    assert SAC_METHOD_KWARGS["SAC (no delay, 8-step)"] == {"n_steps": 8}
    assert set(DFBT_SAC_KWARGS) == {m for m in METHODS if m.startswith("DFBT-SAC")} >= set(TARGET_VARIANTS)
    assert NEEDS_BELIEF == {m: s.belief for m, s in METHOD_SPECS.items() if s.observation == "belief"}
    with pytest.raises(ValueError, match="unknown method"):
        method_spec("SAC (typo)")
    with pytest.raises(ValueError, match="belief kind"):
        MethodSpec("x", DFBTSAC, "dict", belief="dfbt")


def test_a_run_takes_a_delay_process_loss_and_an_action_delay_and_records_them(tmp_path):
    from sb3_dfbt.evaluation.methods import method_env, train_and_evaluate
    from sb3_dfbt.wrappers.delay import find_delayed_observation

    process = {"gamma": {"mean": 3, "shape": 2, "max": 6}}
    env = find_delayed_observation(method_env("Pendulum-v1", "BPQL", process, loss=0.2, action_delay=1))
    assert (env.loss, env.action_delay, env.window_length) == (0.2, 1, 7)
    run = dict(eval_every=100, curve_episodes=1, episodes=1, sac_kwargs=dict(learning_starts=50, buffer_size=1000))
    result = train_and_evaluate("Pendulum-v1", "BPQL", process, 0, 200, loss=0.2, action_delay=1, **run)
    assert (result["loss"], result["action_delay"]) == (0.2, 1) and result["dropped_transitions"] >= 0
    plain = train_and_evaluate("Pendulum-v1", "BPQL", process, 0, 200, **run)
    assert "loss" not in plain and plain["returns"] != result["returns"]  # the lossy link is another run

"""DelayedObservation in the ecosystem: env checkers, SB3 vector envs, spec round trips."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_dfbt import DelayedObservation

CASES = [
    dict(delay=4),
    dict(delay=(1, 6)),
    dict(delay=(1, 6), arrival="independent"),
    dict(delay=(0, 3), flatten=True),
]


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "HalfCheetah-v5"])
@pytest.mark.parametrize("kwargs", CASES, ids=lambda k: "-".join(f"{v}" for v in k.values()))
def test_env_checkers_pass(env_id, kwargs):
    with warnings.catch_warnings():
        # Both checkers warn about unbounded reward windows and the base envs' own spaces: by design.
        warnings.simplefilter("ignore")
        gym_check_env(DelayedObservation(gym.make(env_id), **kwargs), skip_render_check=True)
        sb3_check_env(DelayedObservation(gym.make(env_id), **kwargs), warn=False)


def make_delayed(delay=(1, 8), arrival="ordered"):
    return lambda: DelayedObservation(gym.make("Pendulum-v1", max_episode_steps=30), delay, arrival=arrival)


@pytest.mark.parametrize("vec_cls", [DummyVecEnv, SubprocVecEnv])
def test_runs_in_sb3_vector_envs(vec_cls):
    kwargs = {"start_method": "spawn"} if vec_cls is SubprocVecEnv else {}
    venv = vec_cls([make_delayed(), make_delayed((2, 8), "independent")], **kwargs)
    try:
        venv.seed(0)
        obs = venv.reset()
        assert obs["actions"].shape == (2, 8, 1) and obs["mask"].shape == (2, 8)
        episode_ends, delays = 0, []
        for _ in range(70):
            obs, _, dones, infos = venv.step(np.zeros((2, 1), np.float32))
            for i, info in enumerate(infos):
                assert info["delay"] == int(obs["delay"][i, 0]) or dones[i]
                delays.append(info["delay"])
                if dones[i]:
                    episode_ends += 1
                    assert "pending_indices" in info and "terminal_observation" in info
        assert episode_ends == 4  # 2 envs x 70 steps / 30-step episodes, rounded down
        assert max(delays) <= 8 and min(delays) >= 0
    finally:
        venv.close()


def test_vecenv_seed_reproduces_delays():
    def delays(seed):
        venv = DummyVecEnv([make_delayed(), make_delayed()])
        venv.seed(seed)
        venv.reset()
        return [tuple(venv.step(np.zeros((2, 1), np.float32))[0]["delay"][:, 0]) for _ in range(40)]

    assert delays(3) == delays(3) != delays(4)


@pytest.mark.parametrize("delay", [5, (1, 5), [2, 7]])
def test_gym_make_spec_round_trip(delay):
    env = DelayedObservation(gym.make("Pendulum-v1"), delay, arrival="independent", privileged_info=True)
    rebuilt = gym.make(env.spec)
    assert isinstance(rebuilt, DelayedObservation)
    assert (rebuilt.delay_low, rebuilt.delay_high, rebuilt.arrival) == (env.delay_low, env.delay_high, "independent")
    from_json = gym.make(gym.envs.registration.EnvSpec.from_json(env.spec.to_json()))
    for other in (rebuilt, from_json):
        a, info_a = env.reset(seed=11)
        b, info_b = other.reset(seed=11)
        for t in range(30):
            action = np.array([np.sin(t)], np.float32)
            a, _, _, _, info_a = env.step(action)
            b, _, _, _, info_b = other.step(action)
            assert info_a["delay"] == info_b["delay"]
            for key in a:
                np.testing.assert_array_equal(a[key], b[key])

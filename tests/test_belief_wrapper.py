"""BeliefObservation: the agent sees forecast d_t of x_t, checked against an exact belief."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import CounterEnv, CountingBelief, action_for

from sb3_dfbt import BeliefObservation, DelayedObservation
from sb3_dfbt.belief import DFBT


@pytest.mark.parametrize("delay, arrival", [(3, "ordered"), ((0, 6), "ordered"), ((1, 6), "independent")])
def test_observation_is_forecast_number_d_t(delay, arrival):
    base = DelayedObservation(CounterEnv(length=40), delay, arrival=arrival, privileged_info=True)
    env = BeliefObservation(base, CountingBelief(1, 2, horizon=8))
    assert env.observation_space == base.dict_observation_space["observation"]
    obs, info = env.reset(seed=0)
    for t in range(40):
        x = info["delayed_observation"]
        d = int(x["delay"][0])
        assert info["forecast"].shape == (d, 1)
        np.testing.assert_array_equal(info["forecast"][:, 0], x["observation"][0] + np.arange(1, d + 1))
        assert obs[0] == info["true_observation"][0] == t  # an exact belief recovers the present
        obs, _, terminated, truncated, info = env.step(action_for(t))
    assert terminated


def test_dfbt_forecast_is_used_unchanged():
    torch.manual_seed(0)
    belief = DFBT(3, 1, horizon=8, d_model=16, n_layers=1, n_heads=2)
    with torch.no_grad():
        belief.head.weight.normal_()  # a belief that does not just repeat s_k
    env = BeliefObservation(DelayedObservation(gym.make("Pendulum-v1"), (1, 8)), belief)
    obs, info = env.reset(seed=1)
    np.testing.assert_array_equal(obs, info["delayed_observation"]["observation"])  # d_0 = 0
    for _ in range(12):
        obs, _, _, _, info = env.step(env.action_space.sample())
        x = info["delayed_observation"]
        d = int(x["delay"][0])
        with torch.no_grad():
            t = {k: torch.as_tensor(v[None]) for k, v in x.items()}
            expected = belief.forecast(t["observation"], t["actions"][:, :d], t["rewards"][:, :d], t["mask"][:, :d])[
                0, -1
            ]
        np.testing.assert_allclose(obs, expected.numpy().astype(obs.dtype), rtol=1e-5, atol=1e-6)
        assert obs.dtype == env.observation_space.dtype


def test_bad_combinations_are_refused_with_a_fix(tmp_path):
    delayed = DelayedObservation(gym.make("Pendulum-v1"), 16)
    with pytest.raises(ValueError, match="--horizon 16"):
        BeliefObservation(delayed, DFBT(3, 1, horizon=8))
    with pytest.raises(ValueError, match="obs_dim=17"):
        BeliefObservation(delayed, DFBT(17, 6, horizon=16))
    with pytest.raises(TypeError, match="flatten=False"):
        BeliefObservation(DelayedObservation(gym.make("Pendulum-v1"), 4, flatten=True), DFBT(3, 1, horizon=8))
    with pytest.raises(TypeError, match="DelayedObservation"):
        BeliefObservation(gym.make("Pendulum-v1"), DFBT(3, 1, horizon=8))
    with pytest.raises(TypeError, match="checkpoint path"):
        BeliefObservation(delayed, object())
    path = tmp_path / "small.pt"
    DFBT(3, 1, horizon=8).save(path)
    with pytest.raises(ValueError, match="small.pt.*--horizon 16"):
        BeliefObservation(delayed, path)


def test_loads_a_checkpoint_and_trains_sb3(tmp_path):
    from stable_baselines3 import SAC

    path = tmp_path / "belief.pt"
    DFBT(3, 1, horizon=8, d_model=16, n_layers=1, n_heads=2).save(path)
    env = BeliefObservation(DelayedObservation(gym.make("Pendulum-v1"), (1, 8)), str(path))
    model = SAC("MlpPolicy", env, learning_starts=50, seed=0).learn(120)
    action, _ = model.predict(env.reset(seed=3)[0], deterministic=True)
    assert env.action_space.contains(action)


def test_vec_belief_matches_the_single_env_wrapper():
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_dfbt import DFBTSAC, VecBeliefObservation

    torch.manual_seed(0)
    belief = DFBT(3, 1, horizon=8, d_model=16, n_layers=1, n_heads=2)
    with torch.no_grad():
        belief.head.weight.normal_()
    make = lambda: DelayedObservation(gym.make("Pendulum-v1", max_episode_steps=20), (1, 8))  # noqa: E731
    singles = [BeliefObservation(make(), belief) for _ in range(3)]
    venv = VecBeliefObservation(DummyVecEnv([make for _ in range(3)]), belief)
    assert venv.observation_space == singles[0].observation_space
    venv.seed(4)
    states = venv.reset()
    expected = [env.reset(seed=4 + i)[0] for i, env in enumerate(singles)]
    np.testing.assert_allclose(states, np.stack(expected), rtol=1e-5)
    rng = np.random.default_rng(0)
    for _ in range(25):  # crosses an episode end at step 20
        actions = rng.uniform(-2, 2, size=(3, 1)).astype(np.float32)
        states, _, dones, infos = venv.step(actions)
        for i, env in enumerate(singles):
            s, _, term, trunc, info = env.step(actions[i])
            if term or trunc:
                np.testing.assert_allclose(infos[i]["terminal_observation"], s, rtol=1e-4, atol=1e-5)
                np.testing.assert_allclose(infos[i]["forecast"], info["forecast"], rtol=1e-4, atol=1e-5)
                s, _ = env.reset()
            np.testing.assert_allclose(states[i], s, rtol=1e-4, atol=1e-5)
    DFBTSAC("MlpPolicy", venv, learning_starts=20, batch_size=8, seed=0).learn(60)

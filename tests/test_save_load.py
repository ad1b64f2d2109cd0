"""sb3-contrib-style save/load tests: same predictions, same parameters, training goes on."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from test_run import belief_env

from sb3_dfbt import DFBTSAC


@pytest.mark.parametrize("n_steps", [1, 8])
def test_save_load_round_trip(tmp_path, n_steps):
    env = belief_env((1, 6))
    model = DFBTSAC("MlpPolicy", env, n_steps=n_steps, learning_starts=30, batch_size=16, seed=1)
    model.learn(80)
    obs = np.stack([env.observation_space.sample() for _ in range(5)])
    before = model.predict(obs, deterministic=True)[0]
    params = {k: v.clone() for k, v in model.policy.state_dict().items()}
    path = tmp_path / "dfbt_sac.zip"
    model.save(path)
    model.save_replay_buffer(tmp_path / "buffer.pkl")

    loaded = DFBTSAC.load(path, env=belief_env((1, 6)))
    assert loaded.n_steps == n_steps and loaded.gamma == model.gamma
    for k, v in loaded.policy.state_dict().items():
        th.testing.assert_close(v, params[k])
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], before)
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    assert loaded.replay_buffer.size() == model.replay_buffer.size()
    loaded.learn(40, reset_num_timesteps=False)  # training continues after loading
    assert loaded.num_timesteps == model.num_timesteps + 40

    without_env = DFBTSAC.load(path)  # like any SB3 model: predicting needs no env
    np.testing.assert_allclose(without_env.predict(obs, deterministic=True)[0], before)


def test_dfbt_sac_remembers_its_belief_checkpoint(tmp_path, capsys):
    import gymnasium as gym

    from sb3_dfbt import BeliefObservation, DelayedObservation
    from sb3_dfbt.belief import DFBT
    from sb3_dfbt.cli import main

    DFBT(3, 1, 8, d_model=16, n_layers=1, n_heads=2).save(tmp_path / "belief.pt")
    env = BeliefObservation(DelayedObservation(gym.make("Pendulum-v1"), 4), str(tmp_path / "belief.pt"))
    DFBTSAC("MlpPolicy", env, learning_starts=10, seed=0).learn(20).save(tmp_path / "agent.zip")
    assert DFBTSAC.load(tmp_path / "agent.zip").belief_checkpoint == str(tmp_path / "belief.pt")
    # `evaluate` rebuilds the env with that belief when --belief is not given.
    assert main(["evaluate", str(tmp_path / "agent.zip"), "--algo", "dfbt_sac", "--env", "Pendulum-v1", "--delay", "4", "--episodes", "1"]) == 0
    assert "over 1 episodes" in capsys.readouterr().out


def test_bpql_save_load_round_trip(tmp_path):
    import gymnasium as gym

    from sb3_dfbt import BPQL, DelayedObservation

    make = lambda: DelayedObservation(gym.make("Pendulum-v1"), 4)  # noqa: E731
    model = BPQL("MlpPolicy", make(), learning_starts=30, batch_size=16, seed=2).learn(80)
    obs, _ = make().reset(seed=5)
    before = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "bpql.zip")
    loaded = BPQL.load(tmp_path / "bpql.zip", env=make())
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], before)
    assert loaded.critic.q_networks[0][0].in_features == 4
    loaded.learn(30, reset_num_timesteps=False)

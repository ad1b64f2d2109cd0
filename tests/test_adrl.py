"""ADRL (AD-SAC): runs, saves and loads, its target by hand, and its rows on the counter env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from helpers import CounterEnv, reward_for
from stable_baselines3.common.env_util import make_vec_env

from sb3_dfbt import ADRL, DelayedObservation
from sb3_dfbt.common.delay_free import DelayFreeSamples


def pendulum(delay=4, arrival="ordered", flatten=False):
    return DelayedObservation(gym.make("Pendulum-v1"), delay, arrival=arrival, flatten=flatten)


@pytest.mark.parametrize("delay, arrival", [(4, "ordered"), ((1, 6), "independent")])
def test_adrl_runs_and_trains_both_actors(delay, arrival):
    model = ADRL("MlpPolicy", pendulum(delay, arrival), learning_starts=50, batch_size=32, seed=0)
    aux_before = [p.detach().clone() for p in model.aux_actor.parameters()]
    model.learn(150)
    assert model.n_steps == 3 and model.aux_delay == 0 and model.replay_buffer.size() > 0
    assert model.critic.q_networks[0][0].in_features == 3 + 1  # the auxiliary (delay-free) state + action
    assert model.aux_actor.latent_pi[0].in_features == 3  # π_aux reads the state
    assert model.actor.latent_pi[0].in_features == model.observation_space.shape[0]  # π reads the augmented state
    assert any(not th.equal(a, b) for a, b in zip(aux_before, model.aux_actor.parameters(), strict=True))
    assert model.log_ent_coef_aux is not None and model.log_ent_coef_aux.item() != 0.0  # α_aux is tuned


def test_adrl_runs_on_flattened_vector_envs_and_refuses_what_it_cannot_do():
    venv = make_vec_env(lambda: pendulum((1, 5), flatten=True), n_envs=2, seed=0)
    ADRL("MlpPolicy", venv, learning_starts=40, batch_size=16, seed=0).learn(120)
    with pytest.raises(ValueError, match="aux_delay=2: only δ = 0"):
        ADRL("MlpPolicy", venv, aux_delay=2)
    with pytest.raises(ValueError, match="n_critics=3"):
        ADRL("MlpPolicy", venv, policy_kwargs=dict(n_critics=3))
    with pytest.raises(ValueError, match="n_steps="):
        ADRL("MlpPolicy", venv, n_steps=2.5)
    with pytest.raises(TypeError, match="DelayedObservation"):
        ADRL("MlpPolicy", gym.make("Pendulum-v1"))


def test_adrl_target_matches_a_hand_computation():
    model = ADRL("MlpPolicy", pendulum(), gamma=0.9, learning_starts=10, seed=0)
    th.manual_seed(0)
    x_dim = model.observation_space.shape[0]
    data = DelayFreeSamples(
        observations=th.randn(3, 3),
        actions=th.rand(3, 1) * 2 - 1,
        next_observations=th.randn(3, 3),
        dones=th.tensor([[0.0], [1.0], [0.0]]),
        rewards=th.tensor([[1.0], [2.0], [-3.0]]),
        discounts=th.tensor([[0.9**3], [0.9**2], [0.9]]),
        next_actor_inputs=th.randn(3, x_dim),
    )
    alpha, alpha_aux = th.tensor(0.2), th.tensor(0.05)
    model.log_ent_coef_aux.data.fill_(float(np.log(0.05)))
    a_aux, logp_aux = th.tensor([[0.1], [0.9], [-0.4]]), th.tensor([0.3, -0.2, 1.0])
    a_agent, logp_agent = th.tensor([[0.5], [-0.25], [0.0]]), th.tensor([-1.0, 0.5, 2.0])
    model.aux_actor.action_log_prob = lambda s: (a_aux, logp_aux)  # a₁, log π_aux(a₁|s') fixed by hand
    model.actor.action_log_prob = lambda x: (a_agent, logp_agent)  # a₂, log π(a₂|x')
    target = model.critic_target_values(data, alpha)
    with th.no_grad():
        q1_aux = model.critic_target(data.next_observations, a_aux)[0]
        q2_agent = model.critic_target(data.next_observations, a_agent)[1]
    for i in range(3):
        v = min(
            float(q1_aux[i]) - float(alpha_aux) * float(logp_aux[i]),
            float(q2_agent[i]) - float(alpha) * float(logp_agent[i]),
        )
        hand = float(data.rewards[i]) + (1 - float(data.dones[i])) * float(data.discounts[i]) * v
        assert float(target[i]) == pytest.approx(hand, rel=1e-5, abs=1e-6)
    assert float(target[1]) == pytest.approx(2.0)  # a terminal transition ignores the bootstrap


@pytest.mark.parametrize("delay, arrival", [(5, "ordered"), ((1, 8), "independent")])
def test_adrl_rows_are_exact_three_step_sums_on_delivered_states(delay, arrival):
    gamma, N = 0.9, 3
    model = ADRL(
        "MlpPolicy",
        DelayedObservation(CounterEnv(length=60), delay, arrival=arrival),
        gamma=gamma,
        learning_starts=10_000,
        seed=0,
    )
    model.learn(120)
    buf = model.replay_buffer
    size = buf.size()
    k = buf.observations[:size, 0].astype(int)
    n = (buf.next_observations[:size, 0] - k).astype(int)
    assert size == 120 and sorted(k) == sorted(list(range(60)) * 2)
    assert np.all((n >= 1) & (n <= N)) and (n == N).mean() > 0.5
    np.testing.assert_allclose(buf.discounts[:size, 0], gamma**n, rtol=1e-6)
    np.testing.assert_allclose(
        buf.rewards[:size, 0],
        [sum(gamma**i * reward_for(kk + i) for i in range(nn)) for kk, nn in zip(k, n, strict=True)],
        rtol=1e-5,
    )
    np.testing.assert_array_equal(buf.dones[:size, 0] == 1, k + n == 60)


def test_adrl_save_load_round_trip(tmp_path):
    model = ADRL("MlpPolicy", pendulum((1, 6)), learning_starts=30, batch_size=16, seed=1)
    model.learn(80)
    env = pendulum((1, 6))
    obs = np.stack([model.observation_space.sample() for _ in range(5)])
    before = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "adrl.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = ADRL.load(tmp_path / "adrl.zip", env=env)
    assert loaded.n_steps == 3 and loaded.aux_delay == 0
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], before)
    for a, b in zip(model.aux_actor.parameters(), loaded.aux_actor.parameters(), strict=True):
        th.testing.assert_close(a, b)
    assert model.log_ent_coef_aux.item() != 0.0  # tuned away from its start, then saved and restored
    assert loaded.log_ent_coef_aux.item() == pytest.approx(model.log_ent_coef_aux.item())
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps == 120

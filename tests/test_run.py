"""sb3-contrib-style run tests for the delayed-RL algorithms."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from helpers import BELIEF, CounterEnv, belief_env, check_rows, counter_env_with_belief, reward_for
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from sb3_dfbt import DFBTSAC, BeliefObservation, DelayedObservation
from sb3_dfbt.belief import DFBT
from sb3_dfbt.common.delay_free import DelayFreeSamples


@pytest.mark.parametrize("n_steps", [1, 8])
@pytest.mark.parametrize("delay, arrival", [(4, "ordered"), ((1, 8), "ordered"), ((0, 8), "independent")])
def test_dfbt_sac_runs(n_steps, delay, arrival):
    model = DFBTSAC("MlpPolicy", belief_env(delay, arrival), n_steps=n_steps, learning_starts=50, batch_size=32, seed=0)
    model.learn(total_timesteps=150)
    assert model.replay_buffer.size() > 0
    assert model.n_steps == n_steps


def test_dfbt_sac_with_several_envs_and_gradient_steps():
    venv = make_vec_env(lambda: belief_env((1, 6)), n_envs=2, seed=0)
    model = DFBTSAC("MlpPolicy", venv, learning_starts=40, train_freq=2, gradient_steps=2, batch_size=16, seed=0)
    model.learn(total_timesteps=200)
    assert model.replay_buffer.size() > 0


def test_dfbt_sac_refuses_envs_without_delay_or_belief():
    with pytest.raises(TypeError, match="BeliefObservation"):
        DFBTSAC("MlpPolicy", gym.make("Pendulum-v1"))
    with pytest.raises(TypeError, match="BeliefObservation"):
        DFBTSAC("MlpPolicy", DelayedObservation(gym.make("Pendulum-v1"), 3, flatten=True))


def test_sac_n_step_buffer_is_never_built():
    model = DFBTSAC("MlpPolicy", belief_env(), n_steps=8, learning_starts=10)
    assert type(model.replay_buffer).__name__ == "DelayFreeReplayBuffer"
    assert model.n_steps == 8


@pytest.mark.parametrize("actor_input", ["forecast", "acted"])
@pytest.mark.parametrize(
    "delay, arrival", [(6, "ordered"), ((1, 8), "ordered"), ((1, 8), "independent"), ((1, 32), "ordered")]
)
def test_buffer_rows_match_the_multi_step_equation(delay, arrival, actor_input):
    """Every index of every episode gives exactly one row, with the right s_j, rewards, γ^n, s_{j+n} and u_{j+n}."""
    gamma, N = 0.9, 8
    env = counter_env_with_belief(delay, arrival)
    model = DFBTSAC("MlpPolicy", env, n_steps=N, actor_input=actor_input, gamma=gamma, learning_starts=10_000, seed=0)
    model.learn(total_timesteps=180)  # three 60-step episodes, no gradient step
    k = check_rows(model.replay_buffer, gamma, N, 60, env.delayed_env.horizon)
    assert sorted(k) == sorted(list(range(60)) * 3)
    assert model.n_transitions == 180 == model.num_timesteps  # one transition per env step


@pytest.mark.parametrize("actor_input", ["forecast", "acted"])
def test_buffer_rows_through_an_auto_resetting_vec_env_with_two_envs(actor_input):
    gamma, N = 0.9, 8
    venv = make_vec_env(lambda: counter_env_with_belief((1, 8), "independent", length=45), n_envs=2, seed=0)
    model = DFBTSAC("MlpPolicy", venv, n_steps=N, actor_input=actor_input, gamma=gamma, learning_starts=10_000, seed=0)
    model.learn(total_timesteps=180)  # 90 steps per env: two 45-step episodes each
    k = check_rows(model.replay_buffer, gamma, N, 45, 8)
    assert sorted(k) == sorted(list(range(45)) * 4)


def test_bpql_gives_one_row_per_index_under_stochastic_delays():
    from sb3_dfbt import BPQL

    model = BPQL(
        "MlpPolicy", DelayedObservation(CounterEnv(length=50), (1, 16)), gamma=0.9, learning_starts=10_000, seed=0
    )
    model.learn(150)
    buf = model.replay_buffer
    k = buf.observations[: buf.size(), 0].astype(int)
    assert sorted(k) == sorted(list(range(50)) * 3)
    np.testing.assert_array_equal(buf.next_observations[: buf.size(), 0], k + 1)


def _filled_model(dones: float, **kwargs):
    model = DFBTSAC("MlpPolicy", belief_env(), learning_starts=0, batch_size=8, seed=0, **kwargs)
    buf = model.replay_buffer
    rng = np.random.default_rng(0)
    for name in ("observations", "next_observations", "next_actor_inputs"):
        getattr(buf, name)[:16] = rng.normal(size=(16, 3))
    buf.actions[:16] = rng.uniform(-1, 1, size=(16, 1))
    buf.rewards[:16], buf.discounts[:16], buf.dones[:16] = 1.0, 0.9, dones
    buf.pos = 16
    model.set_logger(configure(format_strings=[]))
    return model


def _params(module):
    return [p.detach().clone() for p in module.parameters()]


def _changed(before, module):
    return any(not th.equal(a, b) for a, b in zip(before, module.parameters(), strict=True))


def test_terminal_states_never_train_the_actor_or_the_entropy_coefficient():
    model = _filled_model(dones=1.0)
    actor, critic, log_alpha = _params(model.actor), _params(model.critic), model.log_ent_coef.detach().clone()
    model.train(gradient_steps=3, batch_size=8)
    assert _changed(critic, model.critic), "the critic learns termination"
    assert not _changed(actor, model.actor), "a terminal state is never an actor input"
    assert th.equal(model.log_ent_coef.detach(), log_alpha)
    alive = _filled_model(dones=0.0)
    actor = _params(alive.actor)
    alive.train(gradient_steps=1, batch_size=8)
    assert _changed(actor, alive.actor)


def test_paper_optimiser_options():
    model = _filled_model(dones=0.0, learning_rate=1e-3, actor_learning_rate=3e-4, policy_delay=2)
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(3e-4)
    assert model.critic.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    assert model.ent_coef_optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    actor = _params(model.actor)
    model.train(gradient_steps=1, batch_size=8)  # critic update 1 of 2: no actor update yet
    assert not _changed(actor, model.actor)
    model.train(gradient_steps=1, batch_size=8)
    assert _changed(actor, model.actor)
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(3e-4)  # kept by the schedule in train()
    with pytest.raises(ValueError, match="policy_delay"):
        DFBTSAC("MlpPolicy", belief_env(), policy_delay=0)
    with pytest.raises(ValueError, match="actor_input"):
        DFBTSAC("MlpPolicy", belief_env(), actor_input="agent")


def test_critic_target_matches_a_hand_computation():
    model = DFBTSAC("MlpPolicy", belief_env(), gamma=0.9, learning_starts=10, seed=0)
    th.manual_seed(0)
    data = DelayFreeSamples(
        observations=th.randn(3, 3),
        actions=th.rand(3, 1) * 2 - 1,
        next_observations=th.randn(3, 3),
        dones=th.tensor([[0.0], [1.0], [0.0]]),
        rewards=th.tensor([[1.0], [2.0], [-3.0]]),
        discounts=th.tensor([[0.9**4], [0.9**2], [0.9]]),
        next_actor_inputs=th.randn(3, 3),
    )
    alpha = th.tensor(0.2)
    fixed_actions, fixed_logp = th.tensor([[0.5], [-0.25], [0.0]]), th.tensor([-1.0, 0.5, 2.0])
    model.actor.action_log_prob = lambda inputs: (fixed_actions, fixed_logp)  # a', log π(a'|u) fixed by hand
    target = model.critic_target_values(data, alpha)
    with th.no_grad():
        q1, q2 = model.critic_target(data.next_observations, fixed_actions)
    for i in range(3):
        soft_v = min(float(q1[i]), float(q2[i])) - 0.2 * float(fixed_logp[i])
        hand = float(data.rewards[i]) + (1 - float(data.dones[i])) * float(data.discounts[i]) * soft_v
        assert float(target[i]) == pytest.approx(hand, rel=1e-5, abs=1e-6)
    assert float(target[1]) == pytest.approx(2.0)  # a terminal transition ignores the bootstrap


@pytest.mark.parametrize("delay, arrival", [(4, "ordered"), ((1, 6), "independent")])
def test_bpql_runs_on_the_dict_env(delay, arrival):
    from sb3_dfbt import BPQL

    model = BPQL(
        "MlpPolicy",
        DelayedObservation(gym.make("Pendulum-v1"), delay, arrival=arrival),
        learning_starts=50,
        batch_size=32,
        seed=0,
    )
    model.learn(150)
    assert model.replay_buffer.size() > 0
    assert model.critic.q_networks[0][0].in_features == 3 + 1  # observed state + action: delay-free
    assert model.actor.latent_pi[0].in_features == model.observation_space.shape[0]  # augmented state


def test_bpql_runs_on_flattened_vector_envs():
    from sb3_dfbt import BPQL

    venv = make_vec_env(lambda: DelayedObservation(gym.make("Pendulum-v1"), (1, 5), flatten=True), n_envs=2, seed=0)
    BPQL("MlpPolicy", venv, learning_starts=40, batch_size=16, seed=0).learn(120)
    with pytest.raises(ValueError, match="1-step"):
        BPQL("MlpPolicy", venv, n_steps=4)
    with pytest.raises(TypeError, match="DelayedObservation"):
        BPQL("MlpPolicy", gym.make("Pendulum-v1"))


def test_bpql_rows_pair_observed_states_with_the_agents_next_input():
    from sb3_dfbt import BPQL

    delay, gamma = 5, 0.9
    model = BPQL(
        "MlpPolicy", DelayedObservation(CounterEnv(length=60), delay), gamma=gamma, learning_starts=10_000, seed=0
    )
    model.learn(120)
    buf = model.replay_buffer
    size = buf.size()
    k = buf.observations[:size, 0].astype(int)
    assert size == 120 and sorted(k) == sorted(list(range(60)) * 2)
    np.testing.assert_array_equal(buf.next_observations[:size, 0], k + 1)
    np.testing.assert_allclose(buf.rewards[:size, 0], [reward_for(kk) for kk in k])
    np.testing.assert_allclose(buf.discounts[:size, 0], gamma)
    # x_{k+1}: its observed state is s_{k+1-d_{k+1}} and its delay d_{k+1} = min(k+1, Δ) (last entry).
    np.testing.assert_array_equal(buf.next_actor_inputs[:size, 0], np.maximum(0, k + 1 - delay))
    np.testing.assert_array_equal(buf.next_actor_inputs[:size, -1], np.minimum(k + 1, delay))


def test_online_belief_finetuning_trains_the_envs_belief(tmp_path):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_dfbt.belief import load_belief

    th.manual_seed(0)
    shared = DFBT(3, 1, 8, **BELIEF)
    initial = {k: v.clone() for k, v in shared.state_dict().items()}
    venv = DummyVecEnv(
        [lambda: BeliefObservation(DelayedObservation(gym.make("Pendulum-v1", max_episode_steps=50), 4), shared)]
    )
    model = DFBTSAC(
        "MlpPolicy",
        venv,
        learning_starts=20,
        batch_size=16,
        belief_finetune=True,
        finetune_every=50,
        finetune_updates=5,
        seed=0,
    )
    model.learn(200)
    assert model._finetuner.updates > 0 and len(model._finetuner.episodes) == 4
    ep = model._finetuner.episodes[0]
    assert ep.observations.shape == (51, 3) and ep.actions.shape == (50, 1)
    assert np.all(np.abs(ep.actions) <= 2.0)  # env actions, not SAC's [-1, 1] buffer actions
    assert any(not th.equal(v, initial[k]) for k, v in shared.state_dict().items())
    model.save_belief(tmp_path / "finetuned.pt")
    assert load_belief(tmp_path / "finetuned.pt").checkpoint_metadata["finetuned_updates"] == model._finetuner.updates
    assert not DFBTSAC("MlpPolicy", belief_env(), learning_starts=10).belief_finetune  # off by default


def test_extra_forecasts_are_one_batched_belief_call_per_step():
    """States delivered beside a fresher one, in every env, share one belief call per VecEnv step."""
    venv = make_vec_env(lambda: counter_env_with_belief((1, 16), "ordered", length=60), n_envs=2, seed=0)
    model = DFBTSAC("MlpPolicy", venv, n_steps=8, actor_input="forecast", learning_starts=10_000, seed=0)
    belief = venv.get_attr("belief")[0]
    calls, real_forecast = [], belief.forecast

    def counting_forecast(observation, *args):
        calls.append(observation.shape[0])
        return real_forecast(observation, *args)

    for env_belief in venv.get_attr("belief"):
        env_belief.forecast = counting_forecast
    batches = []
    real_windows = model._forecast_windows
    model._forecast_windows = lambda requests: batches.append(len(requests)) or real_windows(requests)
    model.learn(240)
    assert model.n_transitions == 240
    assert len(batches) < 240 / 2, "at most one extra call per VecEnv step, and none when nothing needs one"
    assert max(batches) > 2, "one call serves several states (and both envs)"
    assert len(calls) == 240 + len(
        batches
    )  # each env's own call per step (none at reset: d_0 = 0), plus the batched ones


class _StopAt(BaseCallback):
    """Stops training (returns False, or raises) at a given env step."""

    def __init__(self, step: int, raise_error: bool = False):
        super().__init__()
        self.step, self.raise_error = step, raise_error

    def _on_step(self) -> bool:
        if self.num_timesteps == self.step:
            if self.raise_error:
                raise RuntimeError("stop")
            return False
        return True


@pytest.mark.parametrize("stop", ["false", "raise", "max_episodes"])
def test_resuming_after_a_stop_keeps_every_row_exact(stop):
    """A callback that stops learn() mid-episode (or at an episode's end) loses no step and shifts no row."""
    from stable_baselines3.common.callbacks import StopTrainingOnMaxEpisodes

    gamma, N = 0.9, 8
    model = DFBTSAC(
        "MlpPolicy", counter_env_with_belief((1, 8), "ordered"), n_steps=N, gamma=gamma, learning_starts=10_000, seed=0
    )
    callback = {
        "false": _StopAt(37),
        "raise": _StopAt(37, raise_error=True),
        "max_episodes": StopTrainingOnMaxEpisodes(1),
    }[stop]
    try:
        model.learn(180, callback=callback)
    except RuntimeError:
        assert stop == "raise"
    stopped_at = model.num_timesteps
    assert stopped_at == (60 if stop == "max_episodes" else 37)
    model.learn(180 - stopped_at, reset_num_timesteps=False)
    assert model.num_timesteps == 180
    k = check_rows(model.replay_buffer, gamma, N, 60, 8)
    assert sorted(k) == sorted(list(range(60)) * 3) and model.n_transitions == 180

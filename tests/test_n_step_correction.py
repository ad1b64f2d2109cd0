"""DFBTSAC(n_step_correction=...): the rows in the agent's buffer, the behaviour log-probs, the row weights
and the weighted critic loss by hand, save/load, and the refusals (the builder's rows: test_transitions.py)."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
import torch as th
from helpers import belief_env, check_rows, counter_env_with_belief
from stable_baselines3.common.logger import configure
from stable_baselines3.common.noise import NormalActionNoise

from sb3_dfbt import DFBTSAC
from sb3_dfbt.common.delay_free import DelayFreeSamples

GAMMA, N = 0.9, 4
CORRECTIONS = [None, "mixture", "retrace", "cut"]


def counter_agent(correction, **kw):
    kw = {"n_steps": N, "gamma": GAMMA, "learning_starts": 10_000, "seed": 0, **kw}
    return DFBTSAC("MlpPolicy", counter_env_with_belief((1, 8)), n_step_correction=correction, **kw)


# -- the rows the agent stores ----------------------------------------------------------------------------------
@pytest.mark.parametrize("correction", ["mixture", "retrace", "cut"])
def test_the_agents_buffer_holds_every_n_prime_row(correction):
    """One 60-step episode under U(1, 8): rows (k, n') for n' = 1..n_k, each an exact n'-step row."""
    model = counter_agent(correction).learn(60)
    buf = model.replay_buffer
    k = check_rows(buf, GAMMA, N, 60, 8)  # every row: R, γ^{n'}, s_{k+n'}, u_{k+n'} and done exact for its n'
    n = (buf.next_observations[: buf.size(), 0] - k).astype(int)
    rows = Counter(zip(k.tolist(), n.tolist(), strict=True))
    assert max(rows.values()) == 1, "a row twice"
    counts = Counter(k.tolist())
    assert set(counts) == set(range(60)) and model.n_transitions == buf.size() == sum(counts.values()) > 60
    for kk, c in counts.items():
        assert sorted(m for (j, m) in rows if j == kk) == list(range(1, c + 1)), "n' = 1..n_k, none missing"


def test_retrace_rows_carry_the_behaviour_steps_and_log_probs_of_the_acting_policy():
    """No training (gradient_steps=0), so the acting actor is the current one: log μ recomputed by hand now equals
    the stored one after the warm-up, −d log 2 during it, and retrace's weight is λ^{n'−1} (ρ = 1)."""
    learning_starts = 20
    model = counter_agent("retrace", learning_starts=learning_starts, gradient_steps=0, retrace_lambda=0.8)
    model.learn(60)
    buf, size = model.replay_buffer, model.replay_buffer.size()
    k = buf.observations[:size, 0].astype(int)
    n = (buf.next_observations[:size, 0] - k).astype(int)
    action_of = {int(kk): buf.actions[b] for b, kk in enumerate(k)}  # one episode: a_k is the same in all k's rows
    warm = -2 * math.log(2.0)  # the uniform density on [-1, 1]^2 (SB3's scaled actions)
    for b in range(size):
        m = n[b] - 1
        np.testing.assert_array_equal(buf.intermediate_mask[b], [1.0] * m + [0.0] * (N - 1 - m))
        for i in range(m):
            t = k[b] + i + 1
            np.testing.assert_array_equal(buf.intermediate_actions[b, i], action_of[t])
            assert buf.intermediate_inputs[b, i, 0] == t  # ŝ_t of the exact belief: what the agent acted on
            expected = (
                warm
                if t < learning_starts
                else model.policy_log_prob(buf.intermediate_inputs[b, i][None], action_of[t][None]).item()
            )
            assert buf.intermediate_log_probs[b, i] == pytest.approx(expected, rel=1e-5, abs=1e-5)
    after = np.array([k[b] + 1 >= learning_starts for b in range(size)])  # rows whose steps all follow the warm-up
    assert (n[after] > 1).sum() > 20 and (n[~after] > 1).any()  # both kinds of behaviour step were checked
    data = buf._get_samples(np.flatnonzero(after))
    w = model.critic_row_weights(data)[:, 0].numpy()
    np.testing.assert_allclose(w, 0.8 ** (n[after] - 1.0), rtol=1e-4)
    model.n_step_correction = "cut"
    np.testing.assert_array_equal(model.critic_row_weights(data)[:, 0].numpy(), 1.0)


# -- the weights and the loss by hand -----------------------------------------------------------------------------
M_PI, LOG_STD = 0.2, math.log(0.5)


def known_actor(model):
    """π(·|v) = tanh(N(0.2, 0.5²)) whatever v: the actor's mean and log-std layers are constants."""
    with th.no_grad():
        for layer, value in ((model.actor.mu, M_PI), (model.actor.log_std, LOG_STD)):
            layer.weight.zero_()
            layer.bias.fill_(value)


def log_pi_by_hand(a: float) -> float:
    """log of SAC's squashed Gaussian: log N(atanh a; m, σ) − log(1 − a² + 1e−6)."""
    u, sigma = math.atanh(a), math.exp(LOG_STD)
    return -0.5 * ((u - M_PI) / sigma) ** 2 - LOG_STD - 0.5 * math.log(2 * math.pi) - math.log(1 - a * a + 1e-6)


#: Four rows for N = 4: n' = 1, 2, 3, 4; each intermediate step as (a_{j+i}, ρ_i = π/μ chosen by hand).
ROWS = [[], [(0.3, 2.0)], [(-0.5, 0.25), (0.9, math.e)], [(0.1, 0.5), (0.2, 0.8), (-0.3, 1.5)]]


def hand_batch(obs_dim=3):
    B, M = len(ROWS), N - 1
    actions, log_mu, mask = np.full((B, M, 1), 0.99), np.full((B, M), 50.0), np.zeros((B, M))  # padding: junk
    for b, steps in enumerate(ROWS):
        for i, (a, rho) in enumerate(steps):
            actions[b, i, 0], log_mu[b, i], mask[b, i] = a, log_pi_by_hand(a) - math.log(rho), 1.0
    rng = np.random.default_rng(0)
    t = lambda x: th.as_tensor(np.asarray(x), dtype=th.float32)  # noqa: E731
    return DelayFreeSamples(
        observations=t(rng.normal(size=(B, obs_dim))),
        actions=t(rng.uniform(-1, 1, (B, 1))),
        next_observations=t(rng.normal(size=(B, obs_dim))),
        dones=t(np.zeros((B, 1))),
        rewards=t(np.ones((B, 1))),
        discounts=t(np.full((B, 1), 0.9)),
        next_actor_inputs=t(rng.normal(size=(B, obs_dim))),
        intermediate_actions=t(actions),
        intermediate_inputs=t(rng.normal(size=(B, M, obs_dim))),
        intermediate_log_probs=t(log_mu),
        intermediate_mask=t(mask),
    )


def test_the_policys_log_prob_is_sacs_squashed_gaussian_by_hand():
    model = DFBTSAC("MlpPolicy", belief_env(4), n_steps=N, n_step_correction="retrace", seed=0)
    known_actor(model)
    a = np.array([[0.3], [-0.5], [0.9], [0.999999]], np.float32)
    got = model.policy_log_prob(np.random.default_rng(1).normal(size=(4, 3)), a).numpy()
    np.testing.assert_allclose(got[:3], [log_pi_by_hand(float(x)) for x in a[:3, 0]], rtol=1e-5)
    assert np.isfinite(got[3])  # clipped inside (−1, 1) for atanh, as SB3 does


def test_retrace_and_cut_weights_by_hand():
    lam = 0.9
    model = DFBTSAC("MlpPolicy", belief_env(4), n_steps=N, n_step_correction="retrace", retrace_lambda=lam, seed=0)
    known_actor(model)
    data = hand_batch()
    # retrace: Π_{i<n'} λ min(1, ρ_i)
    expected = [1.0, lam * 1.0, lam * 0.25 * lam * 1.0, lam * 0.5 * lam * 0.8 * lam * 1.0]
    np.testing.assert_allclose(model.critic_row_weights(data)[:, 0].numpy(), expected, rtol=1e-5)
    # cut at 0.3: row 2 has ρ_1 = 0.25 < 0.3; at 0.6 row 3's ρ_1 = 0.5 goes too; row 1 (ρ = 2) and row 0 stay
    model.n_step_correction, model.cut_ratio = "cut", 0.3
    np.testing.assert_array_equal(model.critic_row_weights(data)[:, 0].numpy(), [1.0, 1.0, 0.0, 1.0])
    model.cut_ratio = 0.6
    np.testing.assert_array_equal(model.critic_row_weights(data)[:, 0].numpy(), [1.0, 1.0, 0.0, 0.0])
    model.n_step_correction = "mixture"
    assert model.critic_row_weights(data) is None


def test_the_weighted_critic_loss_is_the_hand_formula_through_train():
    """½ Σ_i mean_b w_b (Q_i(s_j, a_j) − y_b)², the batch mean (not over Σ w); a weight-0 row's target is ignored."""
    model = DFBTSAC("MlpPolicy", belief_env(4), n_steps=N, n_step_correction="cut", cut_ratio=0.3, seed=0)
    known_actor(model)
    data = hand_batch()
    model.set_logger(configure(None, []))
    y = th.tensor([[1.0], [-2.0], [1e6], [0.5]])  # row 2 weighs 0 ("cut"): its huge target must not count
    model.critic_target_values = lambda data, ent_coef: y  # a fixed target y_b (the equation is tested elsewhere)
    buffer = model.replay_buffer
    buffer.sample, buffer.size = (lambda batch_size, env=None: data), (lambda: 4)
    with th.no_grad():
        q1, q2 = model.critic(data.observations, data.actions)
    w = th.tensor([[1.0], [1.0], [0.0], [1.0]])
    expected = 0.5 * (((w * (q1 - y) ** 2).sum() + (w * (q2 - y) ** 2).sum()) / 4).item()
    model.train(gradient_steps=1, batch_size=4)
    assert model.logger.name_to_value["train/critic_loss"] == pytest.approx(expected, rel=1e-5)
    assert model.logger.name_to_value["train/critic_row_weight"] == pytest.approx(0.75)


# -- saving and loading --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("correction", CORRECTIONS)
def test_save_load_keeps_the_correction_and_the_buffer_round_trips(tmp_path, correction):
    model = counter_agent(correction, retrace_lambda=0.7, cut_ratio=0.2, learning_starts=30, batch_size=8)
    model.learn(80)
    model.save(tmp_path / "agent.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = DFBTSAC.load(tmp_path / "agent.zip", env=counter_env_with_belief((1, 8)))
    assert (loaded.n_step_correction, loaded.retrace_lambda, loaded.cut_ratio) == (correction, 0.7, 0.2)
    assert DFBTSAC.load(tmp_path / "agent.zip").n_step_correction == correction  # without an env too
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    names = model.replay_buffer._array_names()
    assert ("intermediate_mask" in names) == (correction in ("retrace", "cut"))
    with np.load(tmp_path / "buffer.pkl") as archive:
        assert set(archive.files) == {*names, "format", "meta"}
    size = model.replay_buffer.size()
    assert loaded.replay_buffer.size() == size
    for name in names:
        np.testing.assert_array_equal(
            getattr(loaded.replay_buffer, name)[:size], getattr(model.replay_buffer, name)[:size]
        )
    loaded.learn(30, reset_num_timesteps=False)  # training goes on, with the saved correction's rows
    check_rows(loaded.replay_buffer, GAMMA, N, 60, 8)


def test_a_buffer_with_other_rows_is_refused(tmp_path):
    retrace, plain, mixture = counter_agent("retrace"), counter_agent(None), counter_agent("mixture")
    retrace.learn(40)
    plain.learn(40)
    retrace.save_replay_buffer(tmp_path / "retrace.pkl")
    plain.save_replay_buffer(tmp_path / "plain.pkl")
    with pytest.raises(
        ValueError, match="the file has the rows' intermediate steps .* and this agent's buffer has not"
    ):
        plain.load_replay_buffer(tmp_path / "retrace.pkl")
    with pytest.raises(ValueError, match="the file has not the rows' intermediate steps"):
        counter_agent("cut").load_replay_buffer(tmp_path / "plain.pkl")
    other_n = counter_agent("retrace", n_steps=6)
    with pytest.raises(
        ValueError, match=r"intermediate_actions rows have shape \(3, 2\), this agent's buffer needs \(5, 2\)"
    ):
        other_n.load_replay_buffer(tmp_path / "retrace.pkl")
    assert other_n.replay_buffer.size() == 0
    mixture.load_replay_buffer(tmp_path / "plain.pkl")  # None and "mixture" rows have the same layout
    assert mixture.replay_buffer.size() == plain.replay_buffer.size()


# -- refusals ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", ["retrace-ish", "None", 1, True, ("mixture",)])
def test_an_unknown_correction_is_refused_with_the_choices(bad):
    with pytest.raises(ValueError, match=r"n_step_correction=.*use one of \(None, 'mixture', 'retrace', 'cut'\)"):
        DFBTSAC("MlpPolicy", belief_env(4), n_step_correction=bad)


@pytest.mark.parametrize("bad", [0.0, -0.5, 1.5, float("nan"), True, "1"])
def test_retrace_lambda_must_be_in_0_1(bad):
    with pytest.raises(ValueError, match=r"retrace_lambda=.* must be a number in \(0, 1\]"):
        DFBTSAC("MlpPolicy", belief_env(4), n_step_correction="retrace", retrace_lambda=bad)


@pytest.mark.parametrize("bad", [0.0, 1.0, 1.5, float("nan"), False])
def test_cut_ratio_must_be_in_0_1(bad):
    with pytest.raises(ValueError, match=r"cut_ratio=.* must be a number in \(0, 1\)"):
        DFBTSAC("MlpPolicy", belief_env(4), n_step_correction="cut", cut_ratio=bad)


@pytest.mark.parametrize("correction", ["retrace", "cut"])
def test_a_behaviour_density_we_cannot_compute_is_refused(correction):
    noise = NormalActionNoise(np.zeros(1), np.ones(1))
    with pytest.raises(ValueError, match="action_noise and use_sde change the behaviour density"):
        DFBTSAC("MlpPolicy", belief_env(4), n_step_correction=correction, action_noise=noise)
    with pytest.raises(ValueError, match="action_noise and use_sde change the behaviour density"):
        DFBTSAC("MlpPolicy", belief_env(4), n_step_correction=correction, use_sde=True)
    DFBTSAC("MlpPolicy", belief_env(4), n_step_correction="mixture", action_noise=noise)  # no density needed


def test_a_saved_agent_with_a_bad_correction_is_refused(tmp_path):
    counter_agent(None).save(tmp_path / "agent.zip")
    with pytest.raises(ValueError, match="n_step_correction='evil'"):
        DFBTSAC.load(tmp_path / "agent.zip", n_step_correction="evil")


def test_the_registered_variants_build_with_their_settings():
    from sb3_dfbt.evaluation.methods import NEEDS_BELIEF, TARGET_VARIANTS, method_model, method_spec

    expected = {
        "DFBT-SAC(1) (acted)": (1, "acted", None),
        "DFBT-SAC (mixture)": (8, "forecast", "mixture"),
        "DFBT-SAC (retrace)": (8, "forecast", "retrace"),
        "DFBT-SAC (cut)": (8, "forecast", "cut"),
        "DFBT-SAC (retrace, acted)": (8, "acted", "retrace"),
        "DFBT-SAC (mixture, acted)": (8, "acted", "mixture"),
    }
    assert set(TARGET_VARIANTS) == set(expected)
    for method, settings in expected.items():
        model = method_model(method, belief_env(8), seed=0)
        assert (model.n_steps, model.actor_input, model.n_step_correction) == settings and NEEDS_BELIEF[
            method
        ] == "dfbt"
    tuned = "DFBT-SAC (tuned, Pendulum Δ16)"
    for _ in range(2):  # SB3 writes into policy_kwargs: the registry's own stays as it was
        model = method_model(tuned, belief_env(16, horizon=16), seed=0)
        assert (model.n_steps, model.actor_input, model.n_step_correction, model.batch_size) == (
            12,
            "acted",
            "mixture",
            1024,
        )
        assert model.policy_kwargs["net_arch"] == [400, 300]
    assert dict(method_spec(tuned).kwargs["policy_kwargs"]) == {"net_arch": [400, 300]}

"""Causal n-step transitions: every delivered state gives one, and every tuple matches the equation."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium.wrappers import TimeLimit
from helpers import CounterEnv, CountingBelief, action_for, reward_for
from hypothesis import given, settings
from hypothesis import strategies as st

from sb3_dfbt import BeliefObservation, DelayedObservation
from sb3_dfbt.belief import DFBT
from sb3_dfbt.common.transitions import DelayedTransitionBuilder, forecast_requests

GAMMA = 0.9


def acted_input(t: int) -> np.ndarray:
    """What the tests say the agent acted on at time t (distinct from any forecast)."""
    return np.array([1000.0 + t], dtype=np.float32)


def run(delay, arrival="ordered", n_steps=4, length=40, seed=0, mode="forecast", truncate_at=None, belief=None):
    """Drive a builder through one counter-env episode; check each transition when it is emitted.

    Returns the transitions, T, the delivery time of each index and the forecast requests made.
    """
    base = CounterEnv(length=length, terminate=truncate_at is None)
    if truncate_at is not None:
        base = TimeLimit(base, truncate_at)
    belief = belief or CountingBelief(1, 2, horizon=32)
    env = BeliefObservation(DelayedObservation(base, delay, arrival=arrival), belief)
    H = env.delayed_env.horizon
    obs, info = env.reset(seed=seed)
    builder = DelayedTransitionBuilder(n_steps, GAMMA, H, mode)
    builder.start(obs, acted_input(0) if mode == "acted" else obs)
    delivered_at = {0: 0}
    requests_made = []

    def forecaster(requests):
        requests_made.extend(requests)
        return forecast_requests(belief, requests)

    emitted, t, done = [], 0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(action_for(t))
        t += 1
        done = terminated or truncated
        for k in info["arrived_indices"]:
            delivered_at[int(k)] = t
        if done:
            for k in info["pending_indices"]:
                delivered_at[int(k)] = t
        actor_in = acted_input(t) if mode == "acted" else obs
        for tr in builder.step(action_for(t - 1), reward, info, actor_in, terminated, truncated, forecaster=forecaster):
            k, n = tr.index, tr.n
            assert delivered_at[k] <= t and delivered_at[k + n] <= t, (
                f"transition {k}->{k + n} used a state not delivered by t={t}"
            )
            latency = delivered_at[k] - k
            assert n == (1 if latency == 0 else min(n_steps, latency, H)), f"index {k}, latency {latency}: n={n}"
            assert tr.observation[0] == k and tr.next_observation[0] == k + n
            np.testing.assert_array_equal(tr.action, action_for(k))
            assert tr.reward == pytest.approx(sum(GAMMA**i * reward_for(k + i) for i in range(n)))
            assert tr.discount == pytest.approx(GAMMA**n)
            assert tr.done == (terminated and k + n == t)
            if mode == "acted":
                assert tr.next_actor_input[0] == 1000 + k + n  # the agent's own input at k + n
            elif isinstance(belief, CountingBelief):
                assert tr.next_actor_input[0] == k + n  # forecast n of an exact belief is s_{k+n}
            emitted.append(tr)
    assert builder.t == -1 and not builder.open
    return emitted, t, delivered_at, requests_made


@pytest.mark.parametrize("mode", ["forecast", "acted"])
@pytest.mark.parametrize(
    "delay, arrival",
    [(3, "ordered"), ((1, 8), "ordered"), ((1, 8), "independent"), ((1, 32), "ordered"), ((0, 6), "ordered")],
)
def test_every_index_gives_exactly_one_transition(delay, arrival, mode):
    emitted, T, delivered_at, _ = run(delay, arrival, n_steps=8, length=120, seed=3, mode=mode)
    assert sorted(tr.index for tr in emitted) == list(range(T)), "every index 0..T-1 starts exactly one transition"
    assert sorted(delivered_at) == list(range(T + 1))
    assert any(tr.done for tr in emitted), "the critic must see the termination"


def test_states_delivered_beside_a_fresher_one_are_used():
    """U(1,32) ordered: most states arrive with or after a fresher one; they all give transitions, with long n."""
    emitted, T, _, requests = run((1, 32), "ordered", n_steps=8, length=300, seed=1)
    assert len(emitted) == T
    assert requests, "states older than the freshest need forecasts from their own windows"
    n = np.array([tr.n for tr in emitted])
    assert np.mean(n == 8) > 0.5  # the latency is mostly above N, so n = N is the common case


def test_forecast_requests_carry_each_states_own_window():
    _, _, _, requests = run((1, 8), "ordered", n_steps=8, length=80, seed=2)
    assert requests
    for r in requests:
        assert r.observation[0] == r.index
        np.testing.assert_array_equal(r.actions, np.stack([action_for(r.index + i) for i in range(r.n)]))
        np.testing.assert_allclose(r.rewards, [reward_for(r.index + i) for i in range(r.n)])


@pytest.mark.parametrize("delay, arrival", [(5, "ordered"), ((1, 8), "ordered"), ((1, 8), "independent")])
def test_forecast_input_is_forecast_n_of_the_states_own_window(delay, arrival):
    """With a belief that depends on its inputs, u_{j+n} equals forecast n computed from s_j's window by hand."""
    th.manual_seed(0)
    belief = DFBT(1, 2, horizon=16, d_model=16, n_layers=1, n_heads=2)
    with th.no_grad():
        belief.head.weight.normal_()
    emitted, T, _, _ = run(delay, arrival, n_steps=4, length=60, seed=4, belief=belief)
    assert len(emitted) == T
    for tr in emitted:
        k, n = tr.index, tr.n
        acts = th.as_tensor(np.stack([action_for(k + i) for i in range(n)]))[None]
        rews = th.tensor([[reward_for(k + i) for i in range(n)]], dtype=th.float32)
        with th.no_grad():
            expected = belief.forecast(th.tensor([[float(k)]]), acts, rews, th.ones(1, n))[0, n - 1]
        np.testing.assert_allclose(tr.next_actor_input, expected.numpy(), rtol=1e-4, atol=1e-4)


def test_truncation_is_not_termination():
    emitted, T, _, _ = run(5, truncate_at=30, length=1000)
    assert T == 30 and len(emitted) == 30 and not any(tr.done for tr in emitted)
    assert max(tr.index + tr.n for tr in emitted) == 30  # the tail still bootstraps on s_T


def test_one_step_acted_mode_pairs_each_state_with_the_next_input():
    emitted, T, _, _ = run(4, n_steps=1, mode="acted")
    assert all(tr.n == 1 for tr in emitted) and sorted(tr.index for tr in emitted) == list(range(T))


def test_bad_use_is_refused():
    builder = DelayedTransitionBuilder(4, GAMMA, 4, "forecast")
    with pytest.raises(RuntimeError, match="start"):
        builder.step(action_for(0), 1.0, {}, np.zeros(1), False, False)
    with pytest.raises(ValueError, match="actor_input"):
        DelayedTransitionBuilder(4, GAMMA, 4, "agent")
    builder.start(np.zeros(1), np.zeros(1))
    info = {"arrived_indices": [0], "arrived_observations": [np.zeros(1)], "observed_index": 0, "delay": 1}
    with pytest.raises(RuntimeError, match="delivered twice"):
        builder.step(action_for(0), 1.0, info, np.zeros(1), False, False)


@settings(max_examples=40, deadline=None)
@given(
    low=st.integers(0, 6),
    width=st.integers(0, 8),
    arrival=st.sampled_from(["ordered", "independent"]),
    mode=st.sampled_from(["forecast", "acted"]),
    n_steps=st.integers(1, 10),
    length=st.integers(1, 60),
    seed=st.integers(0, 10_000),
)
def test_any_delay_process_gives_one_causal_transition_per_index(low, width, arrival, mode, n_steps, length, seed):
    high = max(1, low + width)
    emitted, T, _, _ = run((low, high), arrival, n_steps, length, seed, mode=mode)
    assert sorted(tr.index for tr in emitted) == list(range(T))


# -- n_step_correction: a row for every n' = 1..n, each stored once its own bootstrap state is delivered ---------
def behaviour_log_prob_for(t: int) -> float:
    """The behaviour log-probability the tests say a_t was taken with (distinct per step)."""
    return -0.25 * t - 1.0


def run_rows(delay, arrival="ordered", correction="mixture", n_steps=4, length=40, seed=0, mode="forecast", **kw):
    """One counter-env episode through a builder with ``n_step_correction``: (row, step it was stored at) pairs,
    T, the delivery step of each index (from info["arrived_indices"] / ["pending_indices"]), terminated, H."""
    truncate_at = kw.get("truncate_at")
    base = CounterEnv(length=length, terminate=truncate_at is None)
    base = base if truncate_at is None else TimeLimit(base, truncate_at)
    belief = CountingBelief(1, 2, horizon=32)
    env = BeliefObservation(DelayedObservation(base, delay, arrival=arrival), belief)
    H = env.delayed_env.horizon
    obs, info = env.reset(seed=seed)
    builder = DelayedTransitionBuilder(n_steps, GAMMA, H, mode, n_step_correction=correction)
    builder.start(obs, acted_input(0) if mode == "acted" else obs)
    delivered_at, rows, t, terminated, truncated = {0: 0}, [], 0, False, False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(action_for(t))
        t += 1
        for k in [*info["arrived_indices"], *(info["pending_indices"] if terminated or truncated else [])]:
            delivered_at[int(k)] = t
        actor_in = acted_input(t) if mode == "acted" else obs
        stored = builder.step(
            action_for(t - 1),
            reward,
            info,
            actor_in,
            terminated,
            truncated,
            forecaster=lambda requests: forecast_requests(belief, requests),
            behaviour_log_prob=behaviour_log_prob_for(t - 1),
        )
        rows += [(tr, t) for tr in stored]
    assert builder.t == -1 and not builder.open
    return rows, t, delivered_at, terminated, H


def expected_rows(delivered_at, T, N, H):
    """By hand: s_j, delivered with latency t_j − j, gives n' = 1..n, n = min(N, latency, H) (1 for latency 0)."""
    out = []
    for j in range(T):
        latency = delivered_at[j] - j
        n = 1 if latency == 0 else min(N, latency, H)
        out += [(j, m) for m in range(1, n + 1)]
    return out


@pytest.mark.parametrize("mode", ["forecast", "acted"])
@pytest.mark.parametrize(
    "delay, arrival", [(3, "ordered"), ((1, 8), "ordered"), ((1, 8), "independent"), ((0, 6), "ordered")]
)
def test_mixture_gives_every_n_prime_row_each_stored_once_its_bootstrap_state_is_delivered(delay, arrival, mode):
    N = 6
    rows, T, delivered_at, terminated, H = run_rows(delay, arrival, "mixture", N, length=80, seed=5, mode=mode)
    assert sorted((tr.index, tr.n) for tr, _ in rows) == expected_rows(delivered_at, T, N, H)
    for tr, stored_at in rows:
        j, m = tr.index, tr.n
        # causal, and not later than needed: s_j and s_{j+n'} delivered (u_{j+n'} is known by then)
        assert stored_at == max(delivered_at[j], delivered_at[j + m]), (j, m, stored_at)
        assert tr.observation[0] == j and tr.next_observation[0] == j + m and j + m <= T
        np.testing.assert_array_equal(tr.action, action_for(j))
        assert tr.reward == pytest.approx(sum(GAMMA**i * reward_for(j + i) for i in range(m)))
        assert tr.discount == pytest.approx(GAMMA**m)
        assert tr.done == (terminated and j + m == T)
        assert tr.next_actor_input[0] == (1000 + j + m if mode == "acted" else j + m)
        assert tr.intermediate_actions is None  # "mixture" keeps no behaviour data
    assert any(tr.n > 1 for tr, _ in rows) and any(tr.done for tr, _ in rows)


def test_mixture_rows_under_constant_delay_by_hand():
    """Δ = 3, N = 2, T = 6: s_k arrives at k + 3, s_0 at reset; s_4..s_6 are pending at T (latency 2, 1, 0).
    s_0 (latency 0) gives n' = 1; s_1..s_4 give n' = 1, 2; s_5 (latency 1) gives n' = 1; none goes past s_6."""
    rows, T, delivered_at, _, _ = run_rows(3, "ordered", "mixture", n_steps=2, length=6, mode="acted")
    assert T == 6 and delivered_at == {0: 0, 1: 4, 2: 5, 3: 6, 4: 6, 5: 6, 6: 6}
    # (j, n', R, γ^n', s_{j+n'}, the step the row was stored at)
    got = sorted((tr.index, tr.n, tr.reward, tr.discount, tr.next_observation[0], at) for tr, at in rows)
    r, g = reward_for, GAMMA
    expected = [
        (0, 1, r(0), g, 1, 4),
        (1, 1, r(1), g, 2, 5),
        (1, 2, r(1) + g * r(2), g**2, 3, 6),
        (2, 1, r(2), g, 3, 6),
        (2, 2, r(2) + g * r(3), g**2, 4, 6),
        (3, 1, r(3), g, 4, 6),
        (3, 2, r(3) + g * r(4), g**2, 5, 6),
        (4, 1, r(4), g, 5, 6),
        (4, 2, r(4) + g * r(5), g**2, 6, 6),
        (5, 1, r(5), g, 6, 6),
    ]
    assert len(got) == len(expected)
    for row, want in zip(got, expected, strict=True):
        assert row == pytest.approx(want)


def test_mixture_never_crosses_a_truncation_and_does_not_terminate():
    rows, T, _, _, _ = run_rows(5, truncate_at=30, length=1000)
    assert T == 30 and not any(tr.done for tr, _ in rows)
    assert max(tr.index + tr.n for tr, _ in rows) == 30


@pytest.mark.parametrize("correction", ["retrace", "cut"])
@pytest.mark.parametrize("mode", ["forecast", "acted"])
def test_weighted_corrections_carry_each_rows_intermediate_steps(correction, mode):
    rows, T, delivered_at, _, H = run_rows((1, 8), "ordered", correction, 5, length=60, seed=2, mode=mode)
    assert sorted((tr.index, tr.n) for tr, _ in rows) == expected_rows(delivered_at, T, 5, H)  # the mixture's rows
    for tr, _ in rows:
        later = range(tr.index + 1, tr.index + tr.n)  # j+1..j+n'−1
        assert tr.intermediate_actions.shape == (tr.n - 1, 2)
        np.testing.assert_array_equal(tr.intermediate_actions, np.reshape([action_for(i) for i in later], (-1, 2)))
        # v_{j+i}: what the agent acted on at j+i (the env's belief state ŝ_{j+i} = j+i, or the test's acted input)
        inputs = [acted_input(i) if mode == "acted" else [float(i)] for i in later]
        np.testing.assert_array_equal(tr.intermediate_inputs, np.reshape(inputs, (-1, 1)))
        np.testing.assert_allclose(tr.intermediate_log_probs, [behaviour_log_prob_for(i) for i in later])


def test_corrections_are_checked():
    with pytest.raises(ValueError, match=r"n_step_correction='retrace-ish': use one of \(None, 'mixture'"):
        DelayedTransitionBuilder(4, GAMMA, 4, n_step_correction="retrace-ish")
    builder = DelayedTransitionBuilder(4, GAMMA, 4, "acted", n_step_correction="retrace")
    builder.start(np.zeros(1), np.zeros(1))
    info = {"arrived_indices": [], "arrived_observations": [], "observed_index": 0, "delay": 1}
    with pytest.raises(ValueError, match="needs each action's behaviour_log_prob"):
        builder.step(action_for(0), 1.0, info, np.zeros(1), False, False)


@settings(max_examples=25, deadline=None)
@given(
    low=st.integers(0, 6),
    width=st.integers(0, 8),
    arrival=st.sampled_from(["ordered", "independent"]),
    n_steps=st.integers(1, 10),
    length=st.integers(1, 50),
    seed=st.integers(0, 10_000),
)
def test_mixture_gives_sum_of_n_j_rows_under_any_delay_process(low, width, arrival, n_steps, length, seed):
    rows, T, delivered_at, _, H = run_rows((low, max(1, low + width)), arrival, "mixture", n_steps, length, seed)
    assert sorted((tr.index, tr.n) for tr, _ in rows) == expected_rows(delivered_at, T, n_steps, H)

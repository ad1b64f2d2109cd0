"""Causal n-step transitions: every delivered state gives one, and every tuple matches the equation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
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
    torch.manual_seed(0)
    belief = DFBT(1, 2, horizon=16, d_model=16, n_layers=1, n_heads=2)
    with torch.no_grad():
        belief.head.weight.normal_()
    emitted, T, _, _ = run(delay, arrival, n_steps=4, length=60, seed=4, belief=belief)
    assert len(emitted) == T
    for tr in emitted:
        k, n = tr.index, tr.n
        acts = torch.as_tensor(np.stack([action_for(k + i) for i in range(n)]))[None]
        rews = torch.tensor([[reward_for(k + i) for i in range(n)]], dtype=torch.float32)
        with torch.no_grad():
            expected = belief.forecast(torch.tensor([[float(k)]]), acts, rews, torch.ones(1, n))[0, n - 1]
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

"""Causal n-step transitions: only delivered states, and every tuple matches the equation."""

from __future__ import annotations

import numpy as np
import pytest
from counter_env import CounterEnv, action_for, reward_for
from gymnasium.wrappers import TimeLimit
from hypothesis import given, settings
from hypothesis import strategies as st
from test_belief_wrapper import CountingBelief

from sb3_dfbt import BeliefObservation, DelayedObservation
from sb3_dfbt.common.transitions import DelayedTransitionBuilder

GAMMA = 0.9


def run(delay, arrival="ordered", n_steps=4, length=40, seed=0, mode="forecast", truncate_at=None):
    """Drive a builder through one counter-env episode; check each transition when it is emitted."""
    base = CounterEnv(length=length, terminate=truncate_at is None)
    if truncate_at is not None:
        base = TimeLimit(base, truncate_at)
    env = BeliefObservation(DelayedObservation(base, delay, arrival=arrival), CountingBelief(1, 2, horizon=16))
    H = env.delayed_env.horizon
    obs, info = env.reset(seed=seed)
    builder = DelayedTransitionBuilder(n_steps, GAMMA, H, mode)
    builder.start(obs, obs)
    delivered = {0}
    emitted, t, done = [], 0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(action_for(t))
        t += 1
        done = terminated or truncated
        delivered |= set(int(k) for k in info["arrived_indices"])
        for tr in builder.step(action_for(t - 1), reward, info, obs, terminated, truncated):
            k, n = tr.index, tr.n
            if not done:  # before the end, only what has arrived may be used
                assert {k, k + n} <= delivered, f"transition {k}->{k + n} used a state not delivered by t={t}"
            assert tr.observation[0] == k and tr.next_observation[0] == k + n
            np.testing.assert_array_equal(tr.action, action_for(k))
            assert tr.reward == pytest.approx(sum(GAMMA**i * reward_for(k + i) for i in range(n)))
            assert tr.discount == pytest.approx(GAMMA**n)
            assert tr.done == (terminated and k + n == t)
            assert tr.next_actor_input[0] == k + n  # the exact belief forecasts s_{k+n}
            assert 1 <= n <= n_steps
            emitted.append(tr)
    return emitted, t


@pytest.mark.parametrize("delay", [1, 3, 8])
def test_constant_delay_gives_one_transition_per_index_with_n_min_N_d(delay):
    emitted, T = run(delay, n_steps=4)
    assert sorted(tr.index for tr in emitted) == list(range(T)), "every index starts exactly one transition"
    for tr in emitted:
        if tr.index + delay <= T - 1 and tr.index > 0:
            assert tr.n == min(4, delay)
    assert any(tr.done for tr in emitted), "the critic must see the termination"
    assert all(tr.index + tr.n <= T for tr in emitted)


def test_truncation_is_not_termination():
    emitted, T = run(5, truncate_at=30, length=1000)
    assert T == 30 and not any(tr.done for tr in emitted)
    assert max(tr.index + tr.n for tr in emitted) == 30  # the tail still bootstraps on s_T


def test_agent_mode_uses_the_agents_own_input_at_k_plus_1():
    emitted, T = run(4, n_steps=1, mode="agent")
    assert all(tr.n == 1 for tr in emitted) and sorted(tr.index for tr in emitted) == list(range(T))


@settings(max_examples=40, deadline=None)
@given(
    low=st.integers(0, 6),
    width=st.integers(0, 8),
    arrival=st.sampled_from(["ordered", "independent"]),
    n_steps=st.integers(1, 10),
    length=st.integers(1, 60),
    seed=st.integers(0, 10_000),
)
def test_any_delay_process_gives_causal_distinct_transitions(low, width, arrival, n_steps, length, seed):
    high = max(1, low + width)
    emitted, T = run((low, high), arrival, n_steps, length, seed)
    indices = [tr.index for tr in emitted]
    assert len(indices) == len(set(indices)), "an observed index gave two transitions"
    assert all(0 <= k < T for k in indices)

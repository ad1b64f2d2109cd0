"""DelayedObservation: every timing rule of its docstring, checked exactly on a counter env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import TimeLimit
from helpers import CounterEnv, action_for, reward_for
from hypothesis import given, settings
from hypothesis import strategies as st

from sb3_dfbt import DelayedObservation, flatten_delayed_observation


def run_episode(env: DelayedObservation, seed: int | None = 0, max_steps: int = 10_000) -> list[int]:
    """Play one counter-env episode, check every invariant at every step; return d_0, d_1, ..."""
    low, high, H = env.delay_low, env.delay_high, env.horizon
    obs, info = env.reset(seed=seed)
    delivered_at: dict[int, int] = {}

    def deliver(t: int, info: dict) -> None:
        indices, rows = info["arrived_indices"], info["arrived_observations"]
        assert indices.dtype.kind == "i" and len(indices) == len(rows)
        assert list(indices) == sorted(indices)
        for k, row in zip(indices, rows, strict=True):
            assert row[0] == k  # the delivered state is s_k itself
            assert 0 <= k <= t and k not in delivered_at, f"state {k} delivered twice or from the future"
            delivered_at[int(k)] = t

    deliver(0, info)
    assert list(info["arrived_indices"]) == [0] and info["delay"] == 0
    delays, prev_index, t, done = [0], 0, 0, False
    while not done:
        check_window(env, obs, info, t)
        if env.privileged_info:
            assert info["true_observation"][0] == t
        t += 1
        obs, reward, terminated, truncated, info = env.step(action_for(t - 1))
        assert reward == reward_for(t - 1)  # rewards are not delayed
        done = terminated or truncated
        deliver(t, info)
        d, k = info["delay"], info["observed_index"]
        delays.append(d)
        assert 0 <= d <= min(t, H)
        assert k in delivered_at, "the agent observes a state that was never delivered"
        if env.arrival == "ordered":
            assert k == max(delivered_at) and k >= prev_index
            if t >= low:
                assert d >= low
        else:
            assert min(low, t) <= d <= min(high, t)
            assert set(info["arrived_indices"]) <= {k}
        prev_index = k
        assert t < max_steps
    check_window(env, obs, info, t)
    pending = info["pending_indices"]
    assert [row[0] for row in info["pending_observations"]] == list(pending)
    assert sorted(list(delivered_at) + list(pending)) == list(range(t + 1)), "arrived + pending must cover 0..T once"
    if env.arrival == "ordered":
        for k, when in delivered_at.items():
            assert when - k <= high and (k == 0 or when - k >= low)
    return delays


def check_window(env: DelayedObservation, obs: dict, info: dict, t: int) -> None:
    H, d, k = env.horizon, info["delay"], info["observed_index"]
    assert k == t - d and obs["observation"][0] == k
    assert obs["delay"].dtype == np.float32 and obs["delay"][0] == d
    np.testing.assert_array_equal(obs["mask"], np.r_[np.ones(d), np.zeros(H - d)])
    expected_actions = np.zeros((H, 2), np.float32)
    expected_rewards = np.zeros(H, np.float32)
    for i in range(d):
        expected_actions[i] = action_for(k + i)  # row i leads from s_{k+i} to s_{k+i+1}
        expected_rewards[i] = reward_for(k + i)
    np.testing.assert_array_equal(obs["actions"], expected_actions)
    np.testing.assert_array_equal(obs["rewards"], expected_rewards)
    assert env.observation_space.contains(obs)


@pytest.mark.parametrize("arrival", ["ordered", "independent"])
@pytest.mark.parametrize("delay", [1, 3, 8])
def test_constant_delay_ramps_up_then_stays(delay, arrival):
    env = DelayedObservation(CounterEnv(length=30), delay, arrival=arrival)
    assert run_episode(env) == [min(t, delay) for t in range(31)]


def test_ordered_stochastic_never_goes_back_and_stays_in_bounds():
    env = DelayedObservation(CounterEnv(length=300), (2, 9))
    delays = run_episode(env, seed=3)
    assert set(delays[9:]) <= set(range(2, 10))
    assert len(set(delays[9:])) > 3, "delays should vary"


def test_independent_mode_can_go_back():
    env = DelayedObservation(CounterEnv(length=200), (1, 16), arrival="independent")
    run_episode(env, seed=0)
    env.reset(seed=0)
    indices = [env.step(action_for(t))[4]["observed_index"] for t in range(200)]
    assert any(b < a for a, b in zip(indices, indices[1:], strict=True)), "independent delays should sometimes regress"


def test_zero_low_delay_can_show_the_present():
    env = DelayedObservation(CounterEnv(length=200), (0, 2))
    delays = run_episode(env, seed=1)
    assert 0 in delays[1:]


@pytest.mark.parametrize("arrival", ["ordered", "independent"])
def test_same_seed_same_delays(arrival):
    env = DelayedObservation(CounterEnv(length=100), (1, 12), arrival=arrival)
    first, again = run_episode(env, seed=7), run_episode(env, seed=7)
    other = run_episode(env, seed=8)
    assert first == again and first != other
    # A fresh wrapper with the same seed reproduces them too, whatever the env's own randomness.
    assert run_episode(DelayedObservation(CounterEnv(length=100), (1, 12), arrival=arrival), seed=7) == first


def test_unseeded_reset_continues_the_stream():
    env = DelayedObservation(CounterEnv(length=60), (1, 12))
    first = run_episode(env, seed=5)
    second = run_episode(env, seed=None)
    assert first != second
    assert run_episode(env, seed=5) == first


def test_privileged_info_is_off_by_default():
    env = DelayedObservation(CounterEnv(length=5), 2)
    _, info = env.reset(seed=0)
    assert "true_observation" not in info
    run_episode(DelayedObservation(CounterEnv(length=20), (1, 4), privileged_info=True))


def test_truncation_reports_pending_states():
    env = DelayedObservation(TimeLimit(CounterEnv(length=1000, terminate=False), 25), 5)
    run_episode(env)
    env.reset(seed=0)
    for t in range(25):
        _, _, terminated, truncated, info = env.step(action_for(t))
    assert truncated and not terminated
    assert list(info["pending_indices"]) == [21, 22, 23, 24, 25]
    assert "pending_indices" not in env.reset()[1]


def test_never_steps_a_finished_env():
    base = CounterEnv(length=3)
    env = DelayedObservation(base, 2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(action_for(0))
    env.reset(seed=0)
    for t in range(3):
        env.step(action_for(t))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(action_for(3))
    assert not base.stepped_after_end


def test_flatten_concatenates_in_documented_order():
    kwargs = dict(delay=(1, 6))
    dict_env = DelayedObservation(CounterEnv(length=40), **kwargs)
    flat_env = DelayedObservation(CounterEnv(length=40), flatten=True, **kwargs)
    H = dict_env.horizon
    assert flat_env.observation_space.shape == (1 + 2 * H + H + H + 1,)
    d_obs, _ = dict_env.reset(seed=2)
    f_obs, _ = flat_env.reset(seed=2)
    for t in range(40):
        assert flat_env.observation_space.contains(f_obs)
        expected = np.concatenate(
            [d_obs["observation"], d_obs["actions"].ravel(), d_obs["rewards"], d_obs["mask"], d_obs["delay"]]
        )
        np.testing.assert_array_equal(f_obs, expected)
        d_obs = dict_env.step(action_for(t))[0]
        f_obs = flat_env.step(action_for(t))[0]
    batch = {key: np.stack([d_obs[key]] * 3) for key in d_obs}
    np.testing.assert_array_equal(flatten_delayed_observation(batch), np.stack([f_obs] * 3))


def test_window_bounds_include_zero_padding():
    env = DelayedObservation(gym.make("Pendulum-v1"), 3)  # actions live in [-2, 2]
    space = env.observation_space
    assert space["actions"].shape == (3, 1) and space["actions"].low.min() == -2 and space["actions"].high.max() == 2
    positive = DelayedObservation(TimeLimit(_PositiveActionEnv(), 10), 3).observation_space["actions"]
    assert positive.low.min() == 0.0 and positive.high.max() == 2.0
    assert space["delay"].low[0] == 0 and space["delay"].high[0] == 3


class _PositiveActionEnv(CounterEnv):
    def __init__(self):
        super().__init__()
        self.action_space = gym.spaces.Box(1.0, 2.0, (2,), np.float32)


@pytest.mark.parametrize(
    "delay, error, match",
    [
        (0, ValueError, "int in 1..100000"),
        (-3, ValueError, "int in 1..100000"),
        (10**9, ValueError, "int in 1..100000"),
        ((1, 10**9), ValueError, "1 <= high <= 100000"),
        ((5, 2), ValueError, "low <= high"),
        ((-1, 2), ValueError, "0 <= low"),
        ((0, 0), ValueError, "1 <= high"),
        ((1, 2, 3), TypeError, "two ints"),
        ((1.0, 2), TypeError, "two ints"),
        (2.5, TypeError, "float"),
        (True, TypeError, "bool"),
        ("8", TypeError, "str"),
    ],
)
def test_bad_delay_is_refused(delay, error, match):
    with pytest.raises(error, match=match):
        DelayedObservation(CounterEnv(), delay)


def test_bad_arrival_and_spaces_are_refused():
    with pytest.raises(ValueError, match="ordered"):
        DelayedObservation(CounterEnv(), 2, arrival="fifo")
    with pytest.raises(TypeError, match="Box action"):
        DelayedObservation(gym.make("CartPole-v1"), 2)
    with pytest.raises(TypeError, match="Box observation"):
        DelayedObservation(gym.make("FrozenLake-v1"), 2)


def test_numpy_ints_and_lists_are_accepted():
    env = DelayedObservation(CounterEnv(), [np.int64(1), 4])
    assert (env.delay_low, env.delay_high, env.horizon) == (1, 4, 4)
    assert DelayedObservation(CounterEnv(), np.int32(3)).horizon == 3


@settings(max_examples=60, deadline=None)
@given(
    low=st.integers(0, 12),
    width=st.integers(0, 12),
    arrival=st.sampled_from(["ordered", "independent"]),
    length=st.integers(1, 80),
    seed=st.integers(0, 2**31 - 1),
)
def test_invariants_hold_for_any_delay_range(low, width, arrival, length, seed):
    high = max(low + width, 1)
    env = DelayedObservation(CounterEnv(length=length), (low, high), arrival=arrival, privileged_info=True)
    delays = run_episode(env, seed=seed)
    assert len(delays) == length + 1
    if low == high:
        assert delays == [min(t, low) for t in range(length + 1)]


def test_a_longer_window_keeps_the_shape_under_shorter_delays():
    """horizon=H: the observation of Δ8 in a 32-row window, so an agent trained at U(1,32) can be scored at Δ8."""
    from helpers import action_for

    env = DelayedObservation(CounterEnv(length=40), 8, horizon=32)
    obs, _ = env.reset(seed=0)
    assert obs["actions"].shape == (32, 2) and env.observation_space["mask"].shape == (32,)
    for t in range(20):
        obs, *_ = env.step(action_for(t))
    assert obs["mask"].sum() == 8 and obs["observation"][0] == 20 - 8
    np.testing.assert_array_equal(obs["actions"][:8, 0], np.arange(12, 20))
    assert not obs["actions"][8:].any()
    for bad in (4, 10**6, 8.0):
        with pytest.raises(ValueError, match="the window must hold the largest delay"):
            DelayedObservation(CounterEnv(), 8, horizon=bad)

"""The delay-free mixture of 1..n-step targets (``MixtureNStepReplayBuffer``) and its cut (``CutNStepReplayBuffer``),
hand-computed on a counter buffer."""

import numpy as np
import pytest
from gymnasium import spaces

from sb3_dfbt.common.nstep_mixture import MixtureNStepReplayBuffer

GAMMA = 0.5


def counter_buffer(n_steps: int, terminated_at: int = 5, truncated_at: int = 9, size: int = 12):
    """s_t = t, r_t = t + 1; the episode terminates after step ``terminated_at``, is cut after ``truncated_at``."""
    box = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    buffer = MixtureNStepReplayBuffer(size, box, box, device="cpu", n_steps=n_steps, gamma=GAMMA)
    for t in range(truncated_at + 1):
        done = t in (terminated_at, truncated_at)
        buffer.add(
            np.array([[t]]), np.array([[t + 1]]), np.array([[0.0]]), np.array([t + 1.0]), np.array([done]),
            [{"TimeLimit.truncated": t == truncated_at}],
        )  # fmt: skip
    return buffer


def by_hand(j: int, m: int) -> float:
    return sum(GAMMA**i * (j + i + 1) for i in range(m))


def test_row_0_with_three_steps_is_the_hand_sum():
    np.random.seed(0)
    buffer = counter_buffer(4)
    for _ in range(200):
        s = buffer._get_samples(np.array([0]))
        m = round(np.log(float(s.discounts)) / np.log(GAMMA))
        if m == 3:
            assert float(s.rewards) == pytest.approx(1 + 0.5 * 2 + 0.25 * 3)  # 2.75
            assert float(s.next_observations) == 3.0 and float(s.dones) == 0.0
            return
    raise AssertionError("n' = 3 was never drawn in 200 samples")


def test_every_row_sums_to_its_own_horizon_and_stops_at_the_episode_end():
    np.random.seed(1)
    buffer = counter_buffer(4)
    inds = np.repeat(np.arange(10), 400)
    s = buffer._get_samples(inds)
    m = np.rint(np.log(s.discounts.numpy().ravel()) / np.log(GAMMA)).astype(int)
    for j in range(10):
        to_end = (5 if j <= 5 else 9) - j + 1  # steps left in j's episode, j's own included
        ms = m[inds == j]
        # n' ~ U{1..4}, cut at the episode's end: every allowed horizon appears, no other
        assert set(ms) == set(range(1, min(4, to_end) + 1)), (j, sorted(set(ms)))
    rewards, nxt, dones = s.rewards.numpy().ravel(), s.next_observations.numpy().ravel(), s.dones.numpy().ravel()
    for j, mm, r, n, d in zip(inds, m, rewards, nxt, dones, strict=True):
        assert r == pytest.approx(by_hand(j, mm))
        assert n == j + mm
        # terminated after step 5: no bootstrap there; truncated after step 9: bootstrap (a time limit)
        assert d == (1.0 if j + mm - 1 == 5 else 0.0)


def test_horizons_are_uniform_far_from_episode_ends():
    np.random.seed(2)
    buffer = counter_buffer(4, terminated_at=20, truncated_at=29, size=40)
    s = buffer._get_samples(np.zeros(4000, dtype=int))
    m = np.rint(np.log(s.discounts.numpy().ravel()) / np.log(GAMMA)).astype(int)
    counts = np.bincount(m, minlength=5)[1:]
    assert np.all(np.abs(counts / 4000 - 0.25) < 0.03), counts


def test_a_row_never_reads_past_the_newest_step():
    np.random.seed(3)
    buffer = counter_buffer(4, terminated_at=50, truncated_at=7, size=20)  # newest step: 7, not an episode end
    buffer.timeouts[7] = buffer.dones[7] = 0  # as if the episode goes on
    s = buffer._get_samples(np.repeat(np.array([6]), 200))
    assert s.next_observations.numpy().max() <= 8.0  # s_{7+1} at most: step 8 is not stored yet


def test_sac_trains_on_it():
    import gymnasium as gym
    from stable_baselines3 import SAC

    model = SAC(
        "MlpPolicy", gym.make("Pendulum-v1"), learning_starts=50, seed=0,
        replay_buffer_class=MixtureNStepReplayBuffer, replay_buffer_kwargs=dict(n_steps=4, gamma=0.99),
    )  # fmt: skip
    model.learn(120)
    assert isinstance(model.replay_buffer, MixtureNStepReplayBuffer) and model.replay_buffer.n_steps == 4


# -- the cut: rows stop before the first intermediate action the current policy has become unlikely to take ----
def cut_buffer(n_steps: int, log_mu: list[float], log_pi: dict[int, float], cut_ratio: float = 0.1):
    """The counter buffer with log μ per step, and a 'current policy' whose log π depends on the state s_t = t."""
    import torch as th

    from sb3_dfbt.common.nstep_mixture import CutNStepReplayBuffer

    box = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    buffer = CutNStepReplayBuffer(30, box, box, device="cpu", n_steps=n_steps, gamma=GAMMA, cut_ratio=cut_ratio)
    for t, mu in enumerate(log_mu):
        buffer.set_behaviour_log_prob(np.array([mu]))
        buffer.add(
            np.array([[t]]), np.array([[t + 1]]), np.array([[0.0]]), np.array([t + 1.0]), np.array([False]),
            [{"TimeLimit.truncated": False}],
        )  # fmt: skip
    buffer.log_prob = lambda obs, actions: th.tensor([log_pi.get(int(o), 0.0) for o in obs.ravel()])
    return buffer


def sampled_horizons(buffer, j: int, draws: int = 400) -> tuple[set[int], list]:
    s = buffer._get_samples(np.full(draws, j))
    m = np.rint(np.log(s.discounts.numpy().ravel()) / np.log(GAMMA)).astype(int)
    return set(m), list(zip(m, s.rewards.numpy().ravel(), s.next_observations.numpy().ravel(), strict=True))


def test_a_row_is_cut_before_the_first_unlikely_intermediate_action_and_sums_by_hand():
    np.random.seed(4)
    # log μ = 0 everywhere; the current policy finds a_3 unlikely (ρ_3 = e^-3 < 0.1), a_5 too, the rest likely.
    buffer = cut_buffer(4, [0.0] * 12, {3: -3.0, 5: -3.0})
    ms, rows = sampled_horizons(buffer, 1)  # row 1: intermediates a_2 (ρ 1), a_3 (cut), a_4
    assert ms == {1, 2}  # n' ∈ 1..4 drawn; n' ≥ 3 would sum r_3, earned by the unlikely a_3: cut to m = 2
    for m, r, nxt in rows:
        assert r == pytest.approx(by_hand(1, m)) and nxt == 1 + m
    ms, _ = sampled_horizons(buffer, 3)  # a_3 is row 3's own action, which Q(s_3, a_3) conditions on: no cut
    assert ms == {1, 2}  # its intermediates: a_4 (ρ 1), a_5 (cut)
    ms, _ = sampled_horizons(buffer, 6)  # nothing unlikely ahead: the plain mixture
    assert ms == {1, 2, 3, 4}


def test_the_cut_uses_the_behaviour_log_prob_stored_with_each_action():
    np.random.seed(5)
    # The current policy gives every action log π = -3; only where μ was as unlikely (log μ = -3) is ρ = 1.
    buffer = cut_buffer(4, [-3.0] * 3 + [0.0] + [-3.0] * 8, {t: -3.0 for t in range(12)})
    ms, _ = sampled_horizons(buffer, 0)  # a_1, a_2 have ρ = 1; a_3 had log μ = 0: ρ_3 = e^-3, cut
    assert ms == {1, 2, 3}


def test_the_cut_buffer_refuses_a_missing_log_mu_or_policy_and_a_bad_ratio():
    from sb3_dfbt.common.nstep_mixture import CutNStepReplayBuffer

    box = spaces.Box(-1, 1, (1,), np.float32)
    with pytest.raises(ValueError, match=r"cut_ratio=1.5 must be a number in \(0, 1\)"):
        CutNStepReplayBuffer(10, box, box, n_steps=4, cut_ratio=1.5)
    buffer = CutNStepReplayBuffer(10, box, box, device="cpu", n_steps=4)
    with pytest.raises(ValueError, match="needs each action's log μ"):
        buffer.add(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1), np.zeros(1), [{}])
    buffer.set_behaviour_log_prob(np.zeros(1))
    buffer.add(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1), np.zeros(1), [{}])
    with pytest.raises(ValueError, match="use it through CutNStepSAC"):
        buffer._get_samples(np.array([0]))


def test_cut_sac_records_log_mu_uniform_in_warm_up_then_its_actor_and_resumes_from_a_segment(tmp_path):
    import gymnasium as gym

    from sb3_dfbt.common.nstep_mixture import CutNStepReplayBuffer, CutNStepSAC
    from sb3_dfbt.evaluation.methods import _load_buffer, _save_buffer, load_agent, method_model

    model = CutNStepSAC("MlpPolicy", gym.make("Pendulum-v1"), n_steps=4, learning_starts=50, seed=0, gamma=0.9)
    model.learn(80)
    buffer = model.replay_buffer
    assert isinstance(buffer, CutNStepReplayBuffer) and (buffer.n_steps, buffer.gamma, buffer.cut_ratio) == (
        4,
        0.9,
        0.1,
    )
    assert np.allclose(buffer.behaviour_log_probs[:50, 0], -np.log(2.0))  # uniform on [-1, 1]: density 1/2
    # After the warm-up: the actor's log π of the action at that step's state (the actor trained since, so not now).
    assert not np.allclose(buffer.behaviour_log_probs[50:80, 0], -np.log(2.0))
    assert np.isfinite(buffer.behaviour_log_probs[:80]).all()
    # A segment keeps log μ, and the saved agent loads with its buffer's cut and its actor attached.
    _save_buffer(model, tmp_path / "buffer.pkl")
    model.save(tmp_path / "agent.zip")
    again = load_agent("SAC (no delay, 8-step cut)", tmp_path / "agent.zip", env=gym.make("Pendulum-v1"))
    assert type(again) is CutNStepSAC and again.replay_buffer.cut_ratio == 0.1 and again.replay_buffer.n_steps == 4
    _load_buffer(again, tmp_path / "buffer.pkl")
    assert np.array_equal(again.replay_buffer.behaviour_log_probs[:80], buffer.behaviour_log_probs[:80])
    assert again.replay_buffer.log_prob is not None and len(again.replay_buffer.sample(8).rewards) == 8
    registry = method_model("SAC (no delay, 8-step cut)", gym.make("Pendulum-v1"), seed=0, gamma=0.95)
    assert (registry.replay_buffer.n_steps, registry.replay_buffer.gamma) == (8, 0.95)

"""BeliefObservation: the agent sees forecast d_t of x_t, checked against an exact belief."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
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
    th.manual_seed(0)
    belief = DFBT(3, 1, horizon=8, d_model=16, n_layers=1, n_heads=2)
    with th.no_grad():
        belief.head.weight.normal_()  # a belief that does not just repeat s_k
    env = BeliefObservation(DelayedObservation(gym.make("Pendulum-v1"), (1, 8)), belief)
    obs, info = env.reset(seed=1)
    np.testing.assert_array_equal(obs, info["delayed_observation"]["observation"])  # d_0 = 0
    for _ in range(12):
        obs, _, _, _, info = env.step(env.action_space.sample())
        x = info["delayed_observation"]
        d = int(x["delay"][0])
        with th.no_grad():
            t = {k: th.as_tensor(v[None]) for k, v in x.items()}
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

    th.manual_seed(0)
    belief = DFBT(3, 1, horizon=8, d_model=16, n_layers=1, n_heads=2)
    with th.no_grad():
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


# --- the env a belief was pretrained on (#32 part 3) ------------------------------------------


def _cheetah_belief(tmp_path, metadata=None):
    """A belief the size of HalfCheetah-v5 (17/6), saved as ``sb3-dfbt pretrain`` saves one pretrained there."""
    path = tmp_path / "HalfCheetah-v5-dfbt-h8.pt"
    DFBT(17, 6, horizon=8, d_model=16, n_layers=1, n_heads=2).save(
        path, {"env_id": "HalfCheetah-v5", "dataset": "sb3-dfbt/halfcheetah-mixed-v0"} if metadata is None else metadata
    )
    return path


def test_a_belief_pretrained_on_another_env_of_the_same_sizes_is_refused(tmp_path):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_dfbt import VecBeliefObservation
    from sb3_dfbt.belief import load_belief

    path = _cheetah_belief(tmp_path)
    walker = lambda: DelayedObservation(gym.make("Walker2d-v5"), 8)  # noqa: E731
    for env, belief in (
        (walker(), path),
        (gym.make("Walker2d-Delay8-v5"), str(path)),
        (walker(), load_belief(path)),  # the model object remembers its checkpoint's env too
    ):
        with pytest.raises(ValueError, match="pretrained on HalfCheetah-v5, but the env is Walker2d-v5") as refused:
            BeliefObservation(env, belief)
        message = str(refused.value)
        assert "allow_env_mismatch=True" in message
        assert "sb3-dfbt collect --env Walker2d-v5 --kind mixed" in message
        pretrain = "sb3-dfbt pretrain --dataset sb3-dfbt/walker2d-mixed-v0 --model dfbt --horizon 8"
        assert f"{pretrain} --out beliefs/Walker2d-v5-dfbt-h8.pt" in message
    with pytest.raises(ValueError, match="(?s)HalfCheetah-v5, but the env is Walker2d-v5.*allow_env_mismatch"):
        VecBeliefObservation(DummyVecEnv([walker, walker]), path)
    cheetah = lambda: DelayedObservation(gym.make("HalfCheetah-v5"), 8)  # noqa: E731
    with pytest.raises(ValueError, match="the env is Walker2d-v5"):  # every env is checked
        VecBeliefObservation(DummyVecEnv([cheetah, walker]), path)
    # The same task passes, under its own id or a delayed one.
    BeliefObservation(DelayedObservation(gym.make("HalfCheetah-v5"), 8), path)
    VecBeliefObservation(DummyVecEnv([lambda: gym.make("HalfCheetah-Delay8-v5")]), path)


def test_allow_env_mismatch_is_the_override_and_survives_a_spec_round_trip(tmp_path):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_dfbt import VecBeliefObservation

    path = _cheetah_belief(tmp_path)
    env = BeliefObservation(DelayedObservation(gym.make("Walker2d-v5"), 8), str(path), allow_env_mismatch=True)
    assert env.reset(seed=0)[0].shape == (17,)
    rebuilt = gym.make(env.spec)
    assert rebuilt.spec.additional_wrappers[-1].kwargs["allow_env_mismatch"] is True
    assert rebuilt.reset(seed=0)[0].shape == (17,)
    walker = lambda: DelayedObservation(gym.make("Walker2d-v5"), 8)  # noqa: E731
    assert VecBeliefObservation(DummyVecEnv([walker]), path, allow_env_mismatch=True).reset().shape == (1, 17)


def test_an_unknown_env_on_either_side_passes(tmp_path):
    from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv

    unrecorded = _cheetah_belief(tmp_path, metadata={})
    BeliefObservation(DelayedObservation(gym.make("Walker2d-v5"), 8), unrecorded)  # no env id in the checkpoint
    BeliefObservation(DelayedObservation(gym.make("Walker2d-v5"), 8), DFBT(17, 6, horizon=8))  # a new model
    no_spec = Walker2dEnv()
    assert no_spec.spec is None
    BeliefObservation(DelayedObservation(no_spec, 8), _cheetah_belief(tmp_path))  # an env without a spec


@pytest.mark.parametrize(
    "name, kind",
    [
        ("mlp.pt", "mlp"),
        ("beliefs/Pendulum-v1-rnn-h8.pt", "rnn"),
        ("Pendulum-v1-ar-h8.pt", "ar"),
        ("RecursiveMLP.pt", "mlp"),
        ("beliefs/Pendulum-v1-dfbt-h8.pt", "dfbt"),
        ("belief.pt", "dfbt"),  # names no kind: the default, DFBT
    ],
)
def test_a_missing_checkpoint_hint_pretrains_the_kind_its_name_names(tmp_path, name, kind):
    path = tmp_path / name
    with pytest.raises(FileNotFoundError) as missing:
        BeliefObservation(gym.make("Pendulum-Delay8-v1"), str(path))
    assert "sb3-dfbt collect --env Pendulum-v1 --kind mixed" in str(missing.value)
    assert f"sb3-dfbt pretrain --dataset sb3-dfbt/pendulum-mixed-v0 --model {kind} --horizon 8 --out {path}" in str(
        missing.value
    )


def test_a_missing_checkpoint_hint_under_an_action_delay_pretrains_a_dfbt_without_reward_tokens(tmp_path):
    """The hint's belief must pass the refusal below: the κ rows' rewards have not happened yet."""
    path = tmp_path / "beliefs" / "Pendulum-v1-dfbt-h10.pt"
    with pytest.raises(FileNotFoundError) as missing:
        BeliefObservation(DelayedObservation(gym.make("Pendulum-v1"), 8, action_delay=2), str(path))
    assert f"--model dfbt --horizon 10 --config use_rewards=false --out {path}" in str(missing.value)
    with pytest.raises(FileNotFoundError) as missing:
        BeliefObservation(DelayedObservation(gym.make("Pendulum-v1"), 8, action_delay=2), str(tmp_path / "mlp.pt"))
    assert "--model mlp --horizon 10 --out" in str(missing.value)  # a recursive belief reads no rewards


def test_a_belief_that_reads_rewards_is_refused_under_an_action_delay(tmp_path):
    """With κ > 0 the window's last κ rows are actions whose rewards have not happened (0 under the mask)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_dfbt.belief.checkpoint import save_belief
    from sb3_dfbt.wrappers.vec_belief import VecBeliefObservation

    th.manual_seed(0)
    reads, blind = (DFBT(3, 1, horizon=8, d_model=16, n_layers=1, n_heads=2, use_rewards=u) for u in (True, False))
    for belief in (reads, blind):
        with th.no_grad():
            belief.head.weight.normal_()
    late = lambda: DelayedObservation(gym.make("Pendulum-v1"), (1, 6), action_delay=2)  # noqa: E731
    # Why: the forecast the agent acts on (number d_t + κ) changes with the unknown rows' "rewards".
    env = late()
    x, _ = env.reset(seed=0)
    for _ in range(4):
        x, *_ = env.step(env.action_space.sample())
    d = int(x["delay"][0])
    other = {**x, "rewards": x["rewards"].copy()}
    other["rewards"][d - 2 : d] = -5.0  # any value: they are not known yet
    for belief, moves in ((reads, True), (blind, False)):
        wrapper = BeliefObservation(DelayedObservation(gym.make("Pendulum-v1"), (1, 6)), belief)
        assert (not np.array_equal(wrapper.forecast(x)[-1], wrapper.forecast(other)[-1])) is moves
    with pytest.raises(ValueError, match=r"reads the window's rewards, but with action_delay=2.*use_rewards=false"):
        BeliefObservation(late(), reads)
    save_belief(reads, tmp_path / "reads.pt")
    with pytest.raises(ValueError, match=r"the belief at .*reads\.pt reads the window's rewards"):
        BeliefObservation(late(), str(tmp_path / "reads.pt"))
    with pytest.raises(ValueError, match=r"action_delay=2"):
        VecBeliefObservation(DummyVecEnv([late, late]), reads)
    assert BeliefObservation(late(), blind).belief is blind and VecBeliefObservation(DummyVecEnv([late]), blind)
    assert BeliefObservation(DelayedObservation(gym.make("Pendulum-v1"), (1, 6)), reads).belief is reads  # κ = 0
    assert reads.reads_rewards and not blind.reads_rewards and not CountingBelief(1, 2, horizon=8).reads_rewards

"""Offline data: episodes, held-out splits, windows at episode boundaries, Minari round trip."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import CounterEnv, action_for

from sb3_dfbt import DelayedObservation
from sb3_dfbt.data import (
    Episode,
    EpisodeRecorder,
    NormStats,
    WindowDataset,
    collect_random,
    load_episodes,
    split_episodes,
    split_train_val_test,
    write_minari_dataset,
)


def counting_episode(first: float, steps: int, terminated: bool = True) -> Episode:
    obs = (first + np.arange(steps + 1, dtype=np.float32))[:, None]
    actions = np.stack([action_for(int(first) + k) for k in range(steps)])
    rewards = first + np.arange(steps) + 0.5
    return Episode(obs, actions, rewards, terminated=terminated, truncated=not terminated)


def test_windows_never_cross_an_episode_boundary():
    data = WindowDataset([counting_episode(0, 5), counting_episode(100, 10)], horizon=6)
    assert len(data) == 15  # one window per transition
    batch = data.batch(data.starts[[3]])  # starts at s_3 of the first episode, which ends at s_5
    np.testing.assert_array_equal(batch["observation"], [[3.0]])
    np.testing.assert_array_equal(batch["mask"], [[1, 1, 0, 0, 0, 0]])
    np.testing.assert_array_equal(batch["targets"][0, :, 0], [4, 5, 0, 0, 0, 0])
    np.testing.assert_array_equal(batch["rewards"][0], [3.5, 4.5, 0, 0, 0, 0])
    np.testing.assert_array_equal(batch["actions"][0, 2:], 0.0)
    assert not np.any(batch["states"] >= 100), "a window read into the next episode"
    for key in ("observation", "actions", "rewards", "mask", "targets"):
        assert batch[key].dtype == np.float32


def test_every_sampled_window_stays_inside_its_episode():
    episodes = [counting_episode(1000 * i, n) for i, n in enumerate([1, 3, 7, 20, 2])]
    data = WindowDataset(episodes, horizon=8)
    batch = data.sample(500, np.random.default_rng(0))
    episode_of = (batch["observation"][:, 0] // 1000).astype(int)
    valid = batch["mask"] > 0
    targets = batch["targets"][..., 0]
    assert np.all(valid[:, 0]), "every window has at least one real step"
    assert np.all((targets // 1000).astype(int)[valid] == np.repeat(episode_of[:, None], 8, 1)[valid])
    # The mask is a prefix: once an episode has ended it stays ended.
    assert np.all(np.diff(batch["mask"], axis=1) <= 0)


def test_windows_match_the_delay_wrappers_layout():
    """A dataset window starting at s_k equals what DelayedObservation shows at time k + Δ."""
    delay, length = 4, 30
    env = DelayedObservation(EpisodeRecorder(CounterEnv(length=length)), delay)
    seen = [env.reset(seed=0)[0]]
    for t in range(length):
        seen.append(env.step(action_for(t))[0])
    recorded = env.env.finish()  # the undelayed trajectory underneath, as a dataset would hold it
    assert len(recorded) == 1 and recorded[0].terminated
    np.testing.assert_array_equal(recorded[0].observations, counting_episode(0, length).observations)
    data = WindowDataset(recorded, horizon=delay)
    for t in range(delay, length + 1):
        window = data.batch(data.starts[[t - delay]])
        for key in ("observation", "actions", "rewards", "mask"):
            np.testing.assert_array_equal(window[key][0], seen[t][key], err_msg=f"{key} at t={t}")


def test_split_is_by_episode_and_reproducible():
    episodes = [counting_episode(1000 * i, 10 + i) for i in range(20)]
    train, val = split_episodes(episodes, 0.25, seed=3)
    train2, val2 = split_episodes(episodes, 0.25, seed=3)
    ids = lambda eps: sorted(int(e.observations[0, 0]) for e in eps)  # noqa: E731
    assert ids(val) == ids(val2) and ids(train) == ids(train2)
    assert set(ids(train)).isdisjoint(ids(val)) and len(train) + len(val) == 20
    held = sum(len(e) for e in val) / sum(len(e) for e in episodes)
    assert 0.2 <= held <= 0.35
    assert ids(split_episodes(episodes, 0.25, seed=4)[1]) != ids(val)
    with pytest.raises(ValueError):
        split_episodes(episodes, 1.0)


def test_test_split_is_held_out_before_validation():
    episodes = [counting_episode(1000 * i, 10 + i) for i in range(20)]
    ids = lambda eps: sorted(int(e.observations[0, 0]) for e in eps)  # noqa: E731
    train, val, test = split_train_val_test(episodes, 0.25, 0.2, seed=3)
    assert test and val and len(train) + len(val) + len(test) == 20
    assert set(ids(test)).isdisjoint(ids(train) + ids(val)) and set(ids(train)).isdisjoint(ids(val))
    assert ids(test) == ids(
        split_train_val_test(episodes, 0.1, 0.2, seed=3)[2]
    )  # the test set does not depend on validation
    no_test = split_train_val_test(episodes, 0.25, 0.0, seed=3)
    assert no_test[2] == [] and [ids(x) for x in no_test[:2]] == [
        ids(x) for x in split_episodes(episodes, 0.25, seed=3)
    ]


def test_episode_shapes_are_checked():
    with pytest.raises(ValueError, match="observations"):
        Episode(np.zeros((3, 2)), np.zeros((3, 1)), np.zeros(3))


def test_norm_stats_leave_constant_dims_unscaled():
    ep = Episode(np.c_[np.arange(6.0), np.full(6, 7.0)], np.zeros((5, 1)), np.arange(5.0))
    stats = NormStats.from_episodes([ep])
    assert stats.obs_std[1] == 1.0 and stats.obs_mean[1] == 7.0
    assert stats.obs_std[0] == pytest.approx(np.arange(6.0).std())


def test_random_collection_keeps_episode_ends():
    episodes = collect_random("Pendulum-v1", 450, seed=0, progress=False)
    assert [len(e) for e in episodes] == [200, 200, 50]
    assert episodes[0].truncated and not episodes[0].terminated  # Pendulum ends by its time limit
    assert episodes[2].truncated  # cut by the budget
    again = collect_random("Pendulum-v1", 450, seed=0, progress=False)
    np.testing.assert_array_equal(episodes[1].actions, again[1].actions)


def test_minari_write_and_read_with_a_relative_root(tmp_path, monkeypatch):
    # Minari joins a relative root onto itself when it sizes the files: the root is made absolute.
    monkeypatch.chdir(tmp_path)
    episodes = collect_random("Pendulum-v1", 400, seed=2, progress=False)
    path = write_minari_dataset("test/relative-v0", episodes, "Pendulum-v1", root="out/datasets")
    assert path.is_absolute() and path.is_relative_to(tmp_path)
    loaded, _ = load_episodes("test/relative-v0", root="out/datasets")
    assert sum(len(e) for e in loaded) == 400


def test_minari_round_trip(tmp_path):
    episodes = collect_random("Pendulum-v1", 450, seed=1, progress=False)
    path = write_minari_dataset("test/pendulum-random-v0", episodes, "Pendulum-v1", root=tmp_path)
    assert (path / "data" / "metadata.json").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".sb3-dfbt")], "temporary folder left behind"
    for source in ("test/pendulum-random-v0", path, path / "data"):
        loaded, meta = load_episodes(source, root=tmp_path)
        assert meta["env_id"] == "Pendulum-v1" and len(loaded) == len(episodes)
        for a, b in zip(episodes, loaded, strict=True):
            np.testing.assert_allclose(a.observations, b.observations)
            np.testing.assert_allclose(a.actions, b.actions)
            np.testing.assert_allclose(a.rewards, b.rewards)
            assert (a.terminated, a.truncated) == (b.terminated, b.truncated)
    with pytest.raises(FileExistsError, match="overwrite"):
        write_minari_dataset("test/pendulum-random-v0", episodes[:1], "Pendulum-v1", root=tmp_path)
    write_minari_dataset("test/pendulum-random-v0", episodes[:1], "Pendulum-v1", root=tmp_path, overwrite=True)
    assert len(load_episodes("test/pendulum-random-v0", root=tmp_path)[0]) == 1
    with pytest.raises(FileNotFoundError, match="sb3-dfbt collect"):
        load_episodes("test/no-such-v0", root=tmp_path)

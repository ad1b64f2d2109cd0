"""Belief models: the forecast contract, causality, checkpoints, and that training helps."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest
import torch as th

from sb3_dfbt.belief import (
    DFBT,
    PAPER_CONFIG,
    AutoregressiveTransformer,
    RecurrentBelief,
    RecursiveMLP,
    evaluate,
    load_belief,
    make_belief,
    train_belief,
)
from sb3_dfbt.belief.evaluate import check_beats_no_change, forecast_latencies_ms, held_out_split
from sb3_dfbt.data import Episode, NormStats, WindowDataset, collect_random, episodes_sha256, split_episodes

OBS, ACT, H = 5, 2, 12
SMALL = {
    DFBT: dict(d_model=32, n_layers=2, n_heads=2),
    RecursiveMLP: dict(hidden=32),
    RecurrentBelief: dict(deter=32, stoch=4, hidden=32),
    AutoregressiveTransformer: dict(d_model=32, n_layers=2, n_heads=2),
}
MODELS = list(SMALL)


def build(cls, **extra):
    th.manual_seed(0)
    model = cls(OBS, ACT, H, **{**SMALL[cls], **extra}).eval()
    # Non-trivial weights everywhere (heads start at zero by design) and non-trivial statistics.
    with th.no_grad():
        for p in model.parameters():
            p.add_(0.1 * th.randn_like(p))
        model.obs_mean.copy_(th.linspace(-1, 1, OBS))
        model.obs_std.copy_(th.linspace(0.5, 2, OBS))
        model.rew_std.fill_(3.0)
    return model


def window(B=3, L=H, seed=0):
    g = th.Generator().manual_seed(seed)
    return (
        th.randn(B, OBS, generator=g),
        th.randn(B, L, ACT, generator=g),
        th.randn(B, L, generator=g),
        th.ones(B, L),
    )


@pytest.mark.parametrize("cls", MODELS)
def test_forecast_shape_and_attributes(cls):
    model = build(cls)
    assert (model.obs_dim, model.act_dim, model.horizon) == (OBS, ACT, H)
    obs, actions, rewards, mask = window()
    with th.no_grad():
        out = model.forecast(obs, actions, rewards, mask)
    assert out.shape == (3, H, OBS) and th.isfinite(out).all()
    assert model.forecast(obs, actions[:, :0], rewards[:, :0], mask[:, :0]).shape == (3, 0, OBS)


@pytest.mark.parametrize("cls", MODELS)
def test_forecast_i_ignores_what_comes_after_i(cls):
    model = build(cls)
    obs, actions, rewards, mask = window()
    i = 4
    changed_a, changed_r, changed_m = actions.clone(), rewards.clone(), mask.clone()
    changed_a[:, i + 1 :] = 9.0
    changed_r[:, i + 1 :] = -9.0
    changed_m[:, i + 1 :] = 0.0
    with th.no_grad():
        base = model.forecast(obs, actions, rewards, mask)
        other = model.forecast(obs, changed_a, changed_r, changed_m)
    th.testing.assert_close(base[:, : i + 1], other[:, : i + 1])
    assert not th.allclose(base[:, i + 1 :], other[:, i + 1 :]), "later actions should matter"


@pytest.mark.parametrize("cls", MODELS)
def test_shorter_window_gives_the_same_first_forecasts(cls):
    model = build(cls)
    obs, actions, rewards, mask = window()
    with th.no_grad():
        full = model.forecast(obs, actions, rewards, mask)
        short = model.forecast(obs, actions[:, :5], rewards[:, :5], mask[:, :5])
    th.testing.assert_close(full[:, :5], short)


@pytest.mark.parametrize("cls", MODELS)
def test_bad_windows_and_config_are_refused(cls):
    model = build(cls)
    obs, actions, rewards, mask = window(L=H)
    too_long = th.zeros(3, H + 1, ACT)
    with pytest.raises(ValueError, match="horizon"):
        model.forecast(obs, too_long, th.zeros(3, H + 1), th.ones(3, H + 1))
    with pytest.raises(ValueError, match="expects observation"):
        model.forecast(obs[:, :2], actions, rewards, mask)
    with pytest.raises(TypeError, match="unknown config"):
        cls(OBS, ACT, H, no_such_knob=1)


def test_rewards_are_used_by_dfbt_only_when_asked():
    obs, actions, rewards, mask = window()
    for use_rewards in (True, False):
        model = build(DFBT, use_rewards=use_rewards)
        with th.no_grad():
            moved = model.forecast(obs, actions, rewards + 1.0, mask) - model.forecast(obs, actions, rewards, mask)
        assert (moved.abs().max() > 1e-4) == use_rewards
    # The recursive baselines never read rewards.
    for cls in (RecursiveMLP, RecurrentBelief, AutoregressiveTransformer):
        model = build(cls)
        with th.no_grad():
            th.testing.assert_close(
                model.forecast(obs, actions, rewards + 1, mask), model.forecast(obs, actions, rewards, mask)
            )


def test_paper_size_is_one_config_away():
    model = DFBT(17, 6, 128, **PAPER_CONFIG)
    assert len(model.blocks) == 10 and model.config["d_model"] == 256 and model.config["dropout"] == 0.1
    assert model.blocks[0].n_heads == 4


@pytest.mark.parametrize("cls", MODELS)
def test_save_load_round_trip(cls, tmp_path):
    model = build(cls)
    path = tmp_path / "belief.pt"
    model.save(path, {"note": "round trip"})
    loaded = load_belief(path, obs_dim=OBS, act_dim=ACT, min_horizon=H)
    assert type(loaded) is cls and loaded.config == model.config and not loaded.training
    assert loaded.checkpoint_metadata["note"] == "round trip"
    th.testing.assert_close(loaded.obs_std, model.obs_std)
    obs, actions, rewards, mask = window()
    with th.no_grad():
        th.testing.assert_close(
            loaded.forecast(obs, actions, rewards, mask), model.forecast(obs, actions, rewards, mask)
        )
    assert [p.name for p in tmp_path.iterdir()] == ["belief.pt"], "temporary file left behind"


class _RunsCode:
    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_checkpoint_that_would_run_code_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    evil = _RunsCode()
    evil.marker = marker
    path = tmp_path / "evil.pt"
    th.save({"format": "sb3-dfbt-belief", "model": "DFBT", "payload": evil}, path)
    with pytest.raises(ValueError, match="refusing to load"):
        load_belief(path)
    assert not marker.exists(), "loading executed code from the file"
    with open(tmp_path / "evil.pkl", "wb") as f:
        pickle.dump(evil, f)
    with pytest.raises(ValueError, match=r"evil\.pkl"):
        load_belief(tmp_path / "evil.pkl")
    assert not marker.exists()


def test_junk_foreign_and_mismatched_checkpoints_are_refused(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"definitely not a checkpoint")
    with pytest.raises(ValueError, match=r"junk\.pt.*not a sb3-dfbt belief"):
        load_belief(junk)
    foreign = tmp_path / "foreign.pt"
    th.save({"weights": th.zeros(3)}, foreign)
    with pytest.raises(ValueError, match="format marker"):
        load_belief(foreign)
    with pytest.raises(FileNotFoundError, match="sb3-dfbt pretrain"):
        load_belief(tmp_path / "missing.pt")
    path = tmp_path / "dfbt.pt"
    build(DFBT).save(path)
    with pytest.raises(ValueError, match="obs_dim=5 but the env has obs_dim=17"):
        load_belief(path, obs_dim=17)
    with pytest.raises(ValueError, match="act_dim"):
        load_belief(path, act_dim=6)
    with pytest.raises(ValueError, match="--horizon 32"):
        load_belief(path, min_horizon=32)
    tampered = th.load(path, weights_only=True)
    tampered["config"]["d_model"] = 64
    th.save(tampered, tmp_path / "tampered.pt")
    with pytest.raises(ValueError, match="do not match"):
        load_belief(tmp_path / "tampered.pt")


@pytest.fixture(scope="module")
def pendulum_windows():
    episodes = collect_random("Pendulum-v1", 4000, seed=0, progress=False)
    train, val = split_episodes(episodes, 0.25, seed=0)
    return WindowDataset(train, 8), WindowDataset(val, 8), NormStats.from_episodes(train)


@pytest.mark.parametrize("name", ["dfbt", "mlp", "rnn", "ar"])
def test_short_training_beats_the_no_change_guess(name, pendulum_windows, tmp_path):
    train, val, stats = pendulum_windows
    small = {
        "dfbt": SMALL[DFBT],
        "mlp": SMALL[RecursiveMLP],
        "rnn": SMALL[RecurrentBelief],
        "ar": SMALL[AutoregressiveTransformer],
    }
    model = make_belief(name, 3, 1, 8, stats, **small[name])
    path = tmp_path / f"{name}.pt"
    updates = 400 if name == "rnn" else 150  # the latent model needs longer to start forecasting
    result = train_belief(
        model,
        train,
        val,
        max_updates=updates,
        batch_size=32,
        val_windows=128,
        progress=False,
        checkpoint_path=path,
        log_dir=tmp_path / "tb",
        evaluations=3,
    )
    assert result.updates == updates and len(result.history) == 3
    assert result.best_val_mse < 0.75 * result.no_change_val_mse
    reloaded = load_belief(path)
    assert reloaded.checkpoint_metadata["val_forecast_mse"] == pytest.approx(result.best_val_mse)
    assert any(p.name.startswith("events") for p in (tmp_path / "tb").iterdir())


def test_training_is_reproducible(pendulum_windows):
    train, val, stats = pendulum_windows
    losses = []
    for _ in range(2):
        th.manual_seed(0)  # the initial weights; train_belief seeds the rest
        model = make_belief("dfbt", 3, 1, 8, stats, **SMALL[DFBT])
        losses.append(
            train_belief(
                model, train, val, max_updates=20, batch_size=16, val_windows=64, progress=False, evaluations=1
            ).best_val_mse
        )
    assert losses[0] == losses[1]


def test_gaussian_head_trains(pendulum_windows):
    train, val, stats = pendulum_windows
    model = make_belief("dfbt", 3, 1, 8, stats, head="gaussian", **SMALL[DFBT])
    result = train_belief(
        model, train, val, max_updates=100, batch_size=32, val_windows=128, progress=False, evaluations=2
    )
    assert np.isfinite(result.best_val_mse) and result.best_val_mse < result.no_change_val_mse


class _Integrator(th.nn.Module):
    """A belief for s_{k+1} = s_k + a_k: exact, or off by ``bias`` everywhere."""

    def __init__(self, horizon: int, bias: float = 0.0):
        super().__init__()
        self.obs_dim, self.act_dim, self.horizon, self.bias = 2, 2, horizon, bias

    def forecast(self, observation, actions, rewards, mask):
        return observation[:, None] + th.cumsum(actions, 1) + self.bias


def test_check_beats_no_change():
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(10):
        actions = rng.uniform(-1, 1, (30, 2)).astype(np.float32)
        obs = np.concatenate([np.zeros((1, 2), np.float32), np.cumsum(actions, 0)])
        episodes.append(Episode(obs, actions, np.zeros(30)))
    data = WindowDataset(episodes, 6)
    errors = check_beats_no_change(_Integrator(6), data, name="exact.pt")
    assert sorted(errors) == list(range(1, 7))
    assert all(e["model"] < 1e-5 < e["no_change"] and e["n"] > 0 for e in errors.values())
    with pytest.raises(ValueError, match=r"worse\.pt does not beat .* horizon\(s\) \[1, 2, 3, 4, 5, 6\]"):
        check_beats_no_change(_Integrator(6, bias=3.0), data, name="worse.pt")
    # off by 0.55: worse than the guess at h = 1 (E|a| = 0.5), better from h = 2 on (E|a_1 + a_2| = 2/3)
    with pytest.raises(ValueError, match=r"short\.pt does not beat .* horizon\(s\) \[1\] "):
        check_beats_no_change(_Integrator(6, bias=0.55), data, name="short.pt")
    assert list(check_beats_no_change(_Integrator(6, bias=0.55), data, horizons=[2, 4])) == [2, 4]
    with pytest.raises(ValueError, match="reaches horizon"):
        check_beats_no_change(_Integrator(40), WindowDataset(episodes, 40), horizons=[31, 32], name="long.pt")


def test_latencies_are_timed_interleaved_so_rows_share_the_machines_drift(monkeypatch):
    # A fake clock: model i's forecast over a window of d steps takes (i + 1) * d ms, so the
    # medians are known exactly, and the call log shows the order the rows were timed in.
    clock, calls = [0.0], []

    class Fake:
        obs_dim, act_dim = OBS, ACT

        def __init__(self, i: int, horizon: int):
            self.i, self.horizon = i, horizon

        def eval(self):
            return self

        def forecast(self, obs, actions, rewards, mask):
            d = actions.shape[1]
            assert obs.shape == (1, OBS) and actions.shape == (1, d, ACT) and rewards.shape == mask.shape == (1, d)
            calls.append((self.i, d))
            clock[0] += (self.i + 1) * d * 1e-3

    monkeypatch.setattr(evaluate.time, "perf_counter", lambda: clock[0])
    out = forecast_latencies_ms([Fake(0, 128), Fake(1, 16)], [8, 32], calls=5, warmup=2)
    # The 16-step model gets no 32-step row; each (model, delay) pair is timed once per round.
    assert out == [{8: pytest.approx(8.0), 32: pytest.approx(32.0)}, {8: pytest.approx(16.0)}]
    assert calls == [(0, 8), (0, 32), (1, 8)] * 7


def test_the_held_out_split_is_only_taken_from_the_data_the_checkpoint_was_pretrained_on():
    rng = np.random.default_rng(0)
    episodes = [Episode(rng.normal(size=(11, 3)), rng.normal(size=(10, 1)), np.zeros(10)) for _ in range(10)]
    meta = {"dataset": "sb3-dfbt/x-mixed-v0", "val_fraction": 0.2, "test_fraction": 0.2, "split_seed": 0}
    _, held, kind = held_out_split(meta | {"dataset_sha256": episodes_sha256(episodes)}, episodes)
    assert kind == "test" and len(held) == 2
    again = [Episode(e.observations.copy(), e.actions, e.rewards) for e in episodes]  # collected again: one value
    again[7].observations[3, 1] += 1e-3
    with pytest.raises(ValueError, match=r"not the ones the checkpoint was pretrained on .* collected again"):
        held_out_split(meta | {"dataset_sha256": episodes_sha256(episodes)}, again)
    assert len(held_out_split(meta, again)[1]) == 2  # a checkpoint from before fingerprints: not checked


@pytest.mark.parametrize("cls", [DFBT, RecursiveMLP, RecurrentBelief, AutoregressiveTransformer])
def test_every_config_key_is_documented_in_the_class_docstring(cls):
    """help(Model) lists each key with its type, default, accepted values and meaning (read from config_spec)."""
    doc = cls.__doc__
    assert ">>>" in doc  # a runnable example
    for name, key in cls.config_spec.items():
        line = next((ln for ln in doc.splitlines() if ln.strip().startswith(f"- ``{name}``")), None)
        assert line is not None, f"{cls.__name__}: {name} is not documented"
        assert f"default {key.default!r}" in line and key.doc in line


def test_a_checkpoint_records_its_dataset_root_relative_to_the_working_folder(tmp_path, monkeypatch):
    """A committed checkpoint must not carry the training machine's folders; a reader finds the data again."""
    from helpers import random_episodes

    from sb3_dfbt.belief.pretrain import pretrain_on_dataset
    from sb3_dfbt.data import write_minari_dataset

    monkeypatch.chdir(tmp_path)
    root = tmp_path / "data" / "minari"  # absolute, as scripts build it from their own location
    write_minari_dataset("tt/rel-v0", random_episodes(n=4, length=20), "Pendulum-v1", root=root)
    path = tmp_path / "b.pt"
    pretrain_on_dataset(
        "tt/rel-v0", "mlp", 4, root=root, config=dict(hidden=8), max_updates=2, checkpoint_path=path, val_fraction=0.25
    )
    meta = load_belief(path).checkpoint_metadata
    assert meta["dataset_root"] == os.path.join("data", "minari") and meta["dataset"] == "tt/rel-v0"
    assert str(tmp_path) not in open(path, "rb").read().decode("latin-1")
    # Outside the working folder, the root is kept as given (it cannot be made relative without '..').
    monkeypatch.chdir(root)
    from sb3_dfbt.belief.pretrain import recorded_path

    assert recorded_path(tmp_path / "elsewhere") == str(tmp_path / "elsewhere")

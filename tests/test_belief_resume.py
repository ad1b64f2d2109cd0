"""A stopped belief pretraining goes on from its saved state and ends where the uninterrupted run ends."""

from __future__ import annotations

import pytest
import torch as th

import sb3_dfbt.belief.train as train_module
from sb3_dfbt.belief import load_belief, make_belief, train_belief
from sb3_dfbt.belief.train_state import FORMAT, resume_path_for
from sb3_dfbt.data import NormStats, WindowDataset, collect_random, split_episodes

SMALL = dict(d_model=16, n_layers=1, n_heads=2, dropout=0.1)  # dropout: the torch generator must be restored too


@pytest.fixture(scope="module")
def windows():
    episodes = collect_random("Pendulum-v1", 1200, seed=0, progress=False)
    train, val = split_episodes(episodes, 0.25, seed=0)
    return WindowDataset(train, 8), WindowDataset(val, 8), NormStats.from_episodes(train)


def pretrain(windows, path, **kwargs):
    train, val, stats = windows
    th.manual_seed(0)
    model = make_belief("dfbt", 3, 1, 8, stats, **SMALL)
    settings = dict(max_updates=30, batch_size=8, val_windows=32, evaluations=3, progress=False, seed=1)
    result = train_belief(model, train, val, checkpoint_path=path, **{**settings, **kwargs})
    return model, result


class Stop(Exception):
    pass


def pretrain_stopped_at(n, windows, path, **kwargs):
    """Start ``pretrain`` and stop it (as a kill would) when update ``n`` begins."""
    real, calls = train_module.update_step, [0]

    def step(*args, **kw):
        calls[0] += 1
        if calls[0] == n:
            raise Stop
        return real(*args, **kw)

    with pytest.MonkeyPatch.context() as m:
        m.setattr(train_module, "update_step", step)
        with pytest.raises(Stop):
            pretrain(windows, path, **kwargs)


def test_a_resumed_run_ends_with_the_uninterrupted_runs_weights(windows, tmp_path):
    straight, straight_result = pretrain(windows, tmp_path / "straight.pt")

    path = tmp_path / "resumed.pt"
    state = resume_path_for(path)
    assert state == tmp_path / "resumed.pt.state"
    # The state was last written at the validation after update 20.
    pretrain_stopped_at(25, windows, path, resume_path=state)
    assert state.is_file() and not path.exists()  # no checkpoint from an unfinished run, but its state
    resumed, result = pretrain(windows, path, resume_path=state)

    for key, value in straight.state_dict().items():
        th.testing.assert_close(resumed.state_dict()[key], value, rtol=0, atol=0, msg=key)
    assert (result.updates, result.best_update, result.best_val_mse) == (
        straight_result.updates,
        straight_result.best_update,
        straight_result.best_val_mse,
    )
    assert [h["update"] for h in result.history] == [10, 20, 30]  # the history before the stop is kept
    assert not state.exists(), "the state file goes once the run has finished"
    loaded = load_belief(path)
    assert loaded.checkpoint_metadata["updates"] == straight_result.best_update


def test_the_best_found_before_a_stop_is_the_checkpoint_when_nothing_beats_it_after(windows, tmp_path, monkeypatch):
    """The hidden best-so-far file of a killed run is gone when it restarts: the state carries the best."""
    path, state = tmp_path / "b.pt", tmp_path / "b.state"
    pretrain_stopped_at(25, windows, path, resume_path=state)
    # Resume with validation that never improves on the saved best: the checkpoint is the saved best.
    monkeypatch.setattr(train_module, "validation_mse", lambda *a, **k: float("inf"))
    _, result = pretrain(windows, path, resume_path=state)
    assert result.best_update in (10, 20) and load_belief(path).checkpoint_metadata["updates"] == result.best_update


def test_a_state_from_other_arguments_or_no_state_is_refused(windows, tmp_path):
    path, state = tmp_path / "c.pt", tmp_path / "c.state"
    pretrain_stopped_at(15, windows, path, resume_path=state)
    with pytest.raises(ValueError, match=r"other arguments: max_updates 30 \(now 40\).*remove the file"):
        pretrain(windows, path, resume_path=state, max_updates=40)
    state.write_bytes(b"not a state")
    with pytest.raises(ValueError, match=r"not a belief training state \(unreadable"):
        pretrain(windows, path, resume_path=state)
    th.save({"format": FORMAT, "code": Stop()}, state)  # an object that unpickling would construct
    with pytest.raises(ValueError, match="refusing to load, the file holds objects that would run code"):
        pretrain(windows, path, resume_path=state)
    th.save({"format": "something else"}, state)
    with pytest.raises(ValueError, match="not a belief training state"):
        pretrain(windows, path, resume_path=state)
    with pytest.raises(ValueError, match="resume_every_s"):
        pretrain(windows, path, resume_path=state, resume_every_s=0)


def test_the_state_is_written_between_validations_too(windows, tmp_path):
    path, state = tmp_path / "d.pt", tmp_path / "d.state"
    # Before the first validation (update 10).
    pretrain_stopped_at(5, windows, path, resume_path=state, resume_every_s=1e-9)
    saved = th.load(state, weights_only=True)
    assert saved["updates"] == 4 and saved["best_state"] is None

"""Hostile and broken files, and writers killed at each write point: nothing half-written, nothing lost.

A kill is injected in a child process: ``os.replace`` (every atomic write ends in one) is
patched to ``os._exit`` at its N-th call, so no ``finally`` runs, exactly as with ``kill -9``.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch as th
from helpers import random_episodes as episodes

from sb3_dfbt.belief import DFBT, RecurrentBelief, RecursiveMLP, load_belief, train_belief
from sb3_dfbt.belief.checkpoint import read_checkpoint
from sb3_dfbt.data import NormStats, WindowDataset, check_dataset_id, load_episodes, write_minari_dataset
from sb3_dfbt.files import write_text_atomic

KILL = """
import os
_real_replace, _calls = os.replace, [0]
def _replace(a, b):
    _calls[0] += 1
    if {kill_when}:
        os._exit(137)
    return _real_replace(a, b)
os.replace = _replace
"""


def run_killed(code: str, kill_at: int | str, cwd: Path) -> int:
    """Run ``code`` in a child that dies (no clean-up) at its ``kill_at``-th ``os.replace`` (or the first call
    ``os.replace(a, b)`` for which the expression ``kill_at`` holds); return the child's exit code."""
    script = KILL.format(
        kill_when=f"_calls[0] == {kill_at}" if isinstance(kill_at, int) else kill_at
    ) + textwrap.dedent(code)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), *sys.path])}
    return subprocess.run([sys.executable, "-c", script], cwd=cwd, env=env, capture_output=True, text=True).returncode


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# -- untrusted checkpoint configs -------------------------------------------------------------------
@pytest.fixture
def checkpoint(tmp_path):
    path = tmp_path / "belief.pt"
    DFBT(3, 1, 8, d_model=16, n_layers=1, n_heads=2).save(path)
    return path


def forge(path: Path, tmp_path: Path, **changes) -> Path:
    payload = read_checkpoint(path)
    for key, value in changes.items():
        if key.startswith("config."):
            payload["config"][key[7:]] = value
        elif value is None:
            payload.pop(key)
        else:
            payload[key] = value
    out = tmp_path / "forged.pt"
    th.save(payload, out)
    return out


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"config.d_model": 2**30}, r"d_model=1073741824 must be in \[1, 8192\]"),  # would allocate terabytes
        ({"config.n_layers": 10**9}, r"n_layers=1000000000 must be in \[1, 64\]"),  # would loop for ever
        (
            {"config.d_model": 4096},
            r"wrong shapes \['position: \(8, 16\) vs \(8, 4096\)",
        ),  # in range, but not these weights
        ({"config.d_model": "16"}, "d_model='16' must be an int"),  # a string number
        ({"config.dropout": float("nan")}, "dropout=nan must be finite"),
        ({"config.use_rewards": 1}, "use_rewards=1 must be true or false"),
        ({"config.head": "evil"}, "head='evil' must be one of"),
        ({"config.extra": 1}, r"unknown config \['extra'\]"),
        ({"horizon": 10**12}, "horizon=1000000000000 must be an int in 1..100000"),
        ({"obs_dim": -3}, "obs_dim=-3 must be an int"),
        ({"format_version": "1"}, "format_version='1' is not a checkpoint format version"),
        ({"format_version": True}, "format_version=True"),
        ({"state_dict": None}, "no 'state_dict'"),
        ({"config": None}, "no 'config'"),
        ({"config": [1, 2]}, "config must be a dict"),
        ({"model": "Evil"}, "unknown belief model 'Evil'"),
    ],
)
def test_forged_checkpoint_configs_are_refused_before_any_allocation(checkpoint, tmp_path, changes, match):
    forged = forge(checkpoint, tmp_path, **changes)
    with pytest.raises(ValueError, match=match) as exc:
        load_belief(forged)
    assert str(forged) in str(exc.value)  # the error names the file


def test_non_finite_weights_and_zero_std_are_refused(checkpoint, tmp_path):
    payload = read_checkpoint(checkpoint)
    payload["state_dict"]["head.bias"][0] = float("nan")
    th.save(payload, tmp_path / "nan.pt")
    with pytest.raises(ValueError, match="'head.bias' holds NaN or inf"):
        load_belief(tmp_path / "nan.pt")
    payload = read_checkpoint(checkpoint)
    payload["state_dict"]["obs_std"][1] = 0.0
    th.save(payload, tmp_path / "std.pt")
    with pytest.raises(ValueError, match="'obs_std' must be > 0"):
        load_belief(tmp_path / "std.pt")
    model = load_belief(checkpoint)
    with th.no_grad():
        model.head.weight[0, 0] = float("inf")
    with pytest.raises(ValueError, match="holds NaN or inf"):
        model.save(tmp_path / "inf.pt")
    assert not (tmp_path / "inf.pt").exists()


def test_a_saved_agent_with_a_forged_belief_spec_allocates_nothing():
    from sb3_dfbt.dfbt_sac.dfbt_sac import _build_belief

    spec = {
        "model": "DFBT",
        "obs_dim": 3,
        "act_dim": 1,
        "horizon": 8,
        "config": {"d_model": 8192, "n_layers": 64, "n_heads": 4},
    }
    with pytest.raises(ValueError, match=r"belief_spec: it describes a DFBT of [\d,]+ numbers .* more than the 2 GB"):
        _build_belief(spec)
    with pytest.raises(ValueError, match="must be a dict with model"):
        _build_belief(["DFBT"])
    with pytest.raises(ValueError, match="d_model='8' must be an int"):
        _build_belief({**spec, "config": {"d_model": "8"}})


def expanded_forgery(path: Path, tmp_path: Path, **config) -> Path:
    """``path``'s checkpoint with ``config`` changed and every tensor a stride-0 view of one stored number:
    a file of a few KB whose weights match the shapes of a belief as large as ``config`` says."""
    from sb3_dfbt.belief.checkpoint import belief_skeleton

    payload = read_checkpoint(path)
    payload["config"].update(config)
    shapes = belief_skeleton(
        "test", payload["model"], **{k: payload[k] for k in ("obs_dim", "act_dim", "horizon", "config")}
    )
    payload["state_dict"] = {k: th.ones(()).expand(v.shape) for k, v in shapes.state_dict().items()}
    out = tmp_path / "expanded.pt"
    th.save(payload, out)
    return out


def test_a_small_file_describing_billions_of_parameters_is_refused_before_anything_is_built(checkpoint, tmp_path):
    forged = expanded_forgery(checkpoint, tmp_path, d_model=4096, n_layers=16, n_heads=4)
    assert forged.stat().st_size < 100_000  # ~61 KB standing in for 3.2 G parameters (12.9 GB)
    with pytest.raises(
        ValueError, match=r"describes a DFBT of 3,222,278,157 numbers \(12.9 GB\), more than the 2 GB"
    ) as exc:
        load_belief(forged)
    assert str(forged) in str(exc.value) and "MAX_BELIEF_BYTES" in str(exc.value)  # the file, and what to raise


def test_one_size_limit_guards_every_path_that_builds_a_belief(checkpoint, monkeypatch):
    from sb3_dfbt.belief import checkpoint as checkpoint_module
    from sb3_dfbt.dfbt_sac.dfbt_sac import _build_belief

    load_belief(checkpoint)
    monkeypatch.setattr(checkpoint_module, "MAX_BELIEF_BYTES", 1000)  # smaller than this 4 K-number belief
    with pytest.raises(ValueError, match=f"{checkpoint}: the stored config describes a DFBT of"):
        load_belief(checkpoint)
    spec = {
        "model": "DFBT",
        "obs_dim": 3,
        "act_dim": 1,
        "horizon": 8,
        "config": dict(d_model=16, n_layers=1, n_heads=2),
    }
    with pytest.raises(ValueError, match="belief_spec: it describes a DFBT of"):
        _build_belief(spec)  # a saved DFBT-SAC agent's belief: the same bound


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda t: th.zeros(()).expand(t.shape), r"is expanded \(stride 0"),
        (lambda t: th.zeros(sum(t.shape)).as_strided(t.shape, (1, 1)), "overlaps itself or skips storage"),
        (lambda t: th.zeros(t.shape[0], 2 * t.shape[1])[:, ::2], "overlaps itself or skips storage"),
        (lambda t: t.to_sparse(), "not a dense tensor"),
    ],
    ids=["expanded", "overlapping", "gapped", "sparse"],
)
def test_weights_not_stored_densely_are_refused_naming_the_file_and_tensor(checkpoint, tmp_path, make, match):
    payload = read_checkpoint(checkpoint)
    payload["state_dict"]["head.weight"] = make(payload["state_dict"]["head.weight"])
    th.save(payload, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=f"{tmp_path / 'bad.pt'}: tensor 'head.weight' .*{match}"):
        load_belief(tmp_path / "bad.pt")
    payload["state_dict"]["head.weight"] = payload["state_dict"]["head.weight"].to_dense().t().contiguous().t()
    th.save(payload, tmp_path / "transposed.pt")
    load_belief(tmp_path / "transposed.pt")  # dense in another dimension order: every number stored once, fine


def test_finiteness_is_checked_a_chunk_at_a_time_to_the_last_element(checkpoint, tmp_path, monkeypatch):
    from sb3_dfbt.belief import base

    monkeypatch.setattr(base, "FINITE_CHECK_CHUNK", 7)  # so the NaN sits in a later, partial chunk
    payload = read_checkpoint(checkpoint)
    payload["state_dict"]["head.weight"].view(-1)[-1] = float("inf")
    th.save(payload, tmp_path / "inf.pt")
    with pytest.raises(ValueError, match="'head.weight' holds NaN or inf"):
        load_belief(tmp_path / "inf.pt")


def test_a_saved_agent_with_a_forged_belief_is_refused_naming_the_file(tmp_path):
    import io
    import json
    import zipfile

    from helpers import belief_env

    from sb3_dfbt import DFBTSAC

    DFBTSAC("MlpPolicy", belief_env(), learning_starts=10, seed=0).learn(12).save(tmp_path / "agent.zip")
    with zipfile.ZipFile(tmp_path / "agent.zip") as z:
        entries = {name: z.read(name) for name in z.namelist()}

    def forged(name: str, **changes: bytes) -> Path:
        with zipfile.ZipFile(tmp_path / name, "w") as z:
            for entry, data in {**entries, **changes}.items():
                z.writestr(entry, data)
        return tmp_path / name

    state = th.load(io.BytesIO(entries["belief.pth"]), weights_only=True)
    buffer = io.BytesIO()
    th.save({k: th.ones(()).expand(v.shape) if v.dim() else v for k, v in state.items()}, buffer)
    with pytest.raises(ValueError, match=r"expanded.zip: the saved agent's belief.pth: tensor '.*' .* is expanded"):
        DFBTSAC.load(forged("expanded.zip", **{"belief.pth": buffer.getvalue()}))
    data = json.loads(entries["data"])
    data["belief_spec"]["config"].update(d_model=4096, n_layers=16, n_heads=4)  # 3.2 G numbers
    with pytest.raises(ValueError, match=r"huge.zip: the saved agent's belief_spec: it describes a DFBT of 3,"):
        DFBTSAC.load(forged("huge.zip", data=json.dumps(data).encode()))


@pytest.mark.parametrize(
    "cls, config", [(DFBT, {"d_model": 8.0}), (RecursiveMLP, {"hidden": True}), (RecurrentBelief, {"kl_scale": "1"})]
)
def test_config_types_are_checked_when_building_too(cls, config):
    with pytest.raises(ValueError, match="config"):
        cls(3, 1, 8, **config)


def test_set_normalization_refuses_non_finite_statistics():
    stats = NormStats.from_episodes(episodes())
    stats.obs_mean[0] = np.nan
    with pytest.raises(ValueError, match="obs_mean is not finite"):
        DFBT(3, 1, 8).set_normalization(stats)
    stats = NormStats.from_episodes(episodes())
    stats.rew_std = 0.0
    with pytest.raises(ValueError, match=r"rew_std is not finite and > 0"):
        DFBT(3, 1, 8).set_normalization(stats)


# -- datasets ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "bad", ["../evil-v0", "/abs/evil-v0", "a/../../b-v0", "a//b-v0", "a\\b-v0", "", ".hidden-v0", "a/./b"]
)
def test_dataset_ids_that_leave_the_root_are_refused_before_touching_disk(tmp_path, bad):
    root = tmp_path / "root"
    with pytest.raises(ValueError, match="is not a Minari id"):
        write_minari_dataset(bad, episodes(), "Pendulum-v1", root=root)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError, match="not a Minari id"):
        load_episodes(bad, root=root)
    assert check_dataset_id("sb3-dfbt/pendulum-mixed-v0") == "sb3-dfbt/pendulum-mixed-v0"


@pytest.mark.parametrize("field, step", [("observations", 4), ("actions", 7), ("rewards", 0)])
def test_non_finite_data_is_refused_at_write_and_at_read(tmp_path, field, step):
    eps = episodes()
    getattr(eps[2], field)[step] = np.nan
    with pytest.raises(ValueError, match=f"episode 2 has a non-finite value in {field} at step {step}"):
        write_minari_dataset("tt/nan-v0", eps, "Pendulum-v1", root=tmp_path)
    assert not (tmp_path / "tt" / "nan-v0").exists()
    # A dataset written by someone else can still hold NaN: reading it refuses too, naming the file.
    good = write_minari_dataset("tt/good-v0", episodes(), "Pendulum-v1", root=tmp_path)
    import h5py

    with h5py.File(good / "data" / "main_data.hdf5", "r+") as f:
        f["episode_3"][field][step] = np.nan
    with pytest.raises(ValueError, match=f"data: episode 3 has a non-finite value in {field} at step {step}"):
        load_episodes("tt/good-v0", root=tmp_path)


def test_a_reward_too_large_for_float32_sums_is_refused_at_write_and_at_read(tmp_path):
    eps = episodes()
    eps[1].rewards[3] = -1e37
    with pytest.raises(ValueError, match=r"episode 1 has a reward of -1e\+37 at step 3, beyond ±1e\+12"):
        write_minari_dataset("tt/huge-v0", eps, "Pendulum-v1", root=tmp_path)
    assert not (tmp_path / "tt" / "huge-v0").exists()
    good = write_minari_dataset("tt/good-v0", episodes(), "Pendulum-v1", root=tmp_path)
    import h5py

    with h5py.File(good / "data" / "main_data.hdf5", "r+") as f:
        f["episode_2"]["rewards"][5] = 2e38  # fits float32, as Minari stores it, but not a sum of a few
    with pytest.raises(ValueError, match=r"data: episode 2 has a reward of 2e\+38 at step 5"):
        load_episodes("tt/good-v0", root=tmp_path)


WRITE = """
import numpy as np
from helpers import random_episodes as episodes
from sb3_dfbt.data import write_minari_dataset
write_minari_dataset("tt/data-v0", episodes(seed=1), "Pendulum-v1", root="root", overwrite=True)
"""


@pytest.mark.parametrize("kill_at", [1, 2])
def test_a_killed_overwrite_never_loses_the_dataset(tmp_path, kill_at):
    """kill_at=1: killed before the swap; kill_at=2: between moving the old one aside and the new one in."""
    root = tmp_path / "root"
    write_minari_dataset("tt/data-v0", episodes(seed=0), "Pendulum-v1", root=root)
    assert run_killed(WRITE, kill_at, tmp_path) == 137
    assert leftovers(root), "the killed writer left its work folder"
    if kill_at == 2:
        assert not (root / "tt" / "data-v0").exists()  # the id is missing until someone next opens it
    eps, _ = load_episodes("tt/data-v0", root=root)  # reading recovers the old dataset
    np.testing.assert_array_equal(eps[0].observations, episodes(seed=0)[0].observations)
    assert leftovers(root) == []
    write_minari_dataset("tt/data-v0", episodes(seed=1), "Pendulum-v1", root=root, overwrite=True)
    np.testing.assert_array_equal(
        load_episodes("tt/data-v0", root=root)[0][0].observations, episodes(seed=1)[0].observations
    )


# -- checkpoints and pretraining ----------------------------------------------------------------------
PRETRAIN = """
import torch as th
from helpers import random_episodes as episodes
from sb3_dfbt.belief import DFBT, train_belief
from sb3_dfbt.data import NormStats, WindowDataset
eps = episodes(seed=3)
model = DFBT(3, 1, 8, d_model=16, n_layers=1, n_heads=2)
model.set_normalization(NormStats.from_episodes(eps))
train_belief(model, WindowDataset(eps[:4], 8), WindowDataset(eps[4:], 8), max_updates=40, evaluations=4, progress=False,
             checkpoint_path="out.pt", metadata={"run": "new"})
"""


@pytest.mark.parametrize("kill_at", [1, 2, "os.path.basename(b) == 'out.pt'"])
def test_a_killed_or_failed_pretrain_run_keeps_the_previous_checkpoint(tmp_path, kill_at):
    """Killed at the first or second write of its running best, or at the final swap itself."""
    eps = episodes(seed=3)
    old = DFBT(3, 1, 8, d_model=16, n_layers=1, n_heads=2)
    old.save(tmp_path / "out.pt", {"run": "old"})
    before = (tmp_path / "out.pt").read_bytes()
    assert run_killed(PRETRAIN, kill_at, tmp_path) == 137
    assert (tmp_path / "out.pt").read_bytes() == before
    assert leftovers(tmp_path)
    # A run that fails (here: its loss becomes NaN) keeps it too, and cleans up after itself.
    model = DFBT(3, 1, 8, d_model=16, n_layers=1, n_heads=2)
    model.set_normalization(NormStats.from_episodes(eps))
    with pytest.raises(FloatingPointError, match="training loss became (nan|inf)"):
        train_belief(
            model,
            WindowDataset(eps[:4], 8),
            WindowDataset(eps[4:], 8),
            max_updates=40,
            lr=1e30,
            progress=False,
            checkpoint_path=tmp_path / "out.pt",
        )
    assert (tmp_path / "out.pt").read_bytes() == before
    # The next run that finishes removes the dead run's leftovers and replaces the checkpoint.
    assert (
        subprocess.run(
            [sys.executable, "-c", PRETRAIN],
            cwd=tmp_path,
            capture_output=True,
            env={**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), *sys.path])},
        ).returncode
        == 0
    )
    assert load_belief(tmp_path / "out.pt").checkpoint_metadata["run"] == "new"
    assert leftovers(tmp_path) == []


def test_a_killed_text_write_leaves_the_old_file(tmp_path):
    write_text_atomic(tmp_path / "table.md", "old\n")
    code = "from sb3_dfbt.files import write_text_atomic; write_text_atomic('table.md', 'new\\n')"
    assert run_killed(code, 1, tmp_path) == 137
    assert (tmp_path / "table.md").read_text() == "old\n" and leftovers(tmp_path)
    write_text_atomic(tmp_path / "table.md", "newer\n")
    assert (tmp_path / "table.md").read_text() == "newer\n" and leftovers(tmp_path) == []


def test_a_budget_that_cannot_run_is_refused_before_training():
    eps = episodes()
    model = DFBT(3, 1, 8, d_model=16, n_layers=1, n_heads=2)
    data = WindowDataset(eps, 8)
    for kwargs, match in [
        (dict(max_updates=-5), "max_updates=-5 must be an int >= 1"),
        (dict(max_updates=0), "max_updates=0"),
        (dict(max_updates=2.5), "max_updates=2.5"),
        (dict(max_updates=None, time_budget_s=0), "time_budget_s=0 must be"),
        (dict(max_updates=None, time_budget_s=-1.0), "time_budget_s=-1.0"),
        (dict(max_updates=None, time_budget_s=None), "give max_updates, time_budget_s or both"),
        (dict(batch_size=0), "batch_size=0 must be an int >= 1"),
        (dict(lr=0.0), "lr=0.0 must be a number > 0"),
    ]:
        with pytest.raises(ValueError, match=match):
            train_belief(model, data, **kwargs, progress=False)


# -- writers' leftovers on a root shared between machines (issue 29, item 12) ---------------------------------
def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def _leftover(root: Path, owner: dict | None, dataset_id: str | None, with_old: bool = True) -> Path:
    """What a writer killed during its swap leaves: a work folder holding the replaced dataset and its id."""
    work = root / f".sb3-dfbt-old-{owner['pid'] if owner else _dead_pid()}-abc"
    work.mkdir(parents=True)
    if owner is not None:
        (work / "owner.json").write_text(json.dumps(owner))
    if dataset_id is not None:
        (work / "dataset_id").write_text(dataset_id)
    if with_old:
        write_minari_dataset("tt/old-v0", episodes(seed=5), "Pendulum-v1", root=root / "elsewhere")
        os.replace(root / "elsewhere" / "tt" / "old-v0", work / "old")
    return work


@pytest.mark.parametrize(
    "owner, dataset_id, warning",
    [
        ("dead-here", "../../evil-v0", r"its dataset id cannot be read \(dataset id '../../evil-v0' is not"),
        ("dead-here", None, "its dataset id cannot be read"),
        (None, "tt/lost-v0", "no readable owner record"),
        ("other-host", "tt/lost-v0", "written by PID .* on host 'another-machine'"),
    ],
)
def test_leftovers_that_cannot_be_read_or_may_be_another_hosts_are_skipped_with_a_warning(
    tmp_path, owner, dataset_id, warning
):
    root = tmp_path / "root"
    write_minari_dataset("tt/good-v0", episodes(), "Pendulum-v1", root=root)
    host = {"dead-here": socket.gethostname(), "other-host": "another-machine"}
    record = None if owner is None else {"host": host[owner], "pid": _dead_pid(), "started": "earlier"}
    work = _leftover(root, record, dataset_id)
    with pytest.warns(RuntimeWarning, match=f"left alone: {re.escape(str(work))}, {warning}") as seen:
        eps, _ = load_episodes("tt/good-v0", root=root)  # the leftover blocks no load
    assert "remove it (it holds a replaced dataset in old/" in str(seen[0].message)
    assert len(eps) == len(episodes()) and (work / "old" / "data" / "metadata.json").is_file()  # nothing deleted
    assert not (root / "tt" / "lost-v0").exists()  # nor moved: another host's write may still be running


def test_a_dead_writer_of_this_host_is_still_recovered(tmp_path):
    root = tmp_path / "root"
    record = {"host": socket.gethostname(), "pid": _dead_pid(), "pid_start": "1", "started": "earlier"}
    _leftover(root, record, "tt/lost-v0")
    eps, _ = load_episodes("tt/lost-v0", root=root)
    np.testing.assert_array_equal(eps[0].observations, episodes(seed=5)[0].observations)
    assert leftovers(root) == []


def test_another_hosts_temporary_files_are_never_removed(tmp_path):
    from sb3_dfbt.files import HOST_TAG

    dead = _dead_pid()
    theirs = tmp_path / f".table.md.{dead}.@{'0' * 8 if HOST_TAG != '0' * 8 else '1' * 8}.xyz.tmp.md"
    ours, legacy = tmp_path / f".table.md.{dead}.@{HOST_TAG}.xyz.tmp.md", tmp_path / f".table.md.{dead}.xyz.tmp.md"
    for path in (theirs, ours, legacy):
        path.write_text("half")
    write_text_atomic(tmp_path / "table.md", "done\n")
    assert leftovers(tmp_path) == [theirs.name]


# -- files get the umask's mode, as open() gives them (item 13) -------------------------------------------------
@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_atomic_writes_get_the_mode_the_umask_gives(tmp_path, umask):
    previous = os.umask(umask)
    try:
        write_text_atomic(tmp_path / "table.md", "x\n")
        DFBT(3, 1, 8, d_model=16, n_layers=1, n_heads=2).save(tmp_path / "belief.pt")
        with open(tmp_path / "plain.txt", "w") as f:  # what a plain write gives
            f.write("x")
    finally:
        os.umask(previous)
    modes = {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir()}
    assert modes == dict.fromkeys(["table.md", "belief.pt", "plain.txt"], 0o666 & ~umask)


# -- one lock helper for every output (item 10) -----------------------------------------------------------------
def test_exclusive_lock_refuses_a_live_or_foreign_holder_and_takes_over_a_dead_one(tmp_path):
    from sb3_dfbt.files import LockHeldError, exclusive_lock, process_start

    out = tmp_path / "segment"
    lock = tmp_path / "segment.lock"
    with exclusive_lock(out, what="segment folder") as held:
        assert held == lock and json.loads(lock.read_text())["pid"] == os.getpid()
        with exclusive_lock(out):  # the holder may lock again
            pass
        assert lock.exists()
        code = (
            f"from sb3_dfbt.files import exclusive_lock\nwith exclusive_lock({str(out)!r}, what='segment folder'): pass"
        )
        other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert other.returncode == 1
        assert f"LockHeldError: segment folder {out} is in use by PID {os.getpid()} on host" in other.stderr
    assert not lock.exists()  # released
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        for holder, match in [
            ({"host": socket.gethostname(), "pid": live.pid, "pid_start": process_start(live.pid)}, f"PID {live.pid}"),
            ({"host": "another-machine", "pid": _dead_pid()}, "on host 'another-machine'"),
            ("{half-written", "which cannot be read"),
        ]:
            lock.write_text(holder if isinstance(holder, str) else json.dumps(holder))
            with pytest.raises(LockHeldError, match=match):
                with exclusive_lock(out, what="segment folder"):
                    pass
            assert lock.exists()  # never removed: its holder may be running
    finally:
        live.kill()
        live.wait()
    # Dead on this host, or a PID now used by a later process: stale, taken over.
    for holder in ({"pid": _dead_pid()}, {"pid": os.getppid(), "pid_start": "0"}):
        lock.write_text(json.dumps({"host": socket.gethostname(), **holder}))
        with exclusive_lock(out):
            assert json.loads(lock.read_text())["pid"] == os.getpid()
        assert not lock.exists() and leftovers(tmp_path) == []

"""Loading a saved SB3 agent without unpickling anything from its file.

SB3's ``.zip`` keeps most of an agent as JSON and tensors (read with ``weights_only=True``), but some entries
of its ``data`` JSON are cloudpickles (``":serialized:"``), and unpickling one can run any code: a crafted
file could write, delete or send whatever it likes the moment it is loaded. :func:`safe_custom_objects`
rebuilds every such entry from what the loader already has (the spaces from the env, or from their plain
description beside the pickle; the policy and buffer classes from the names the pickle refers to, among
the classes the algorithm could have saved; schedules and ``train_freq`` read as inert data, see
:mod:`sb3_dfbt.common.inert_pickle`) and hands them to SB3 as ``custom_objects``, which SB3 uses instead of
unpickling. An entry it cannot rebuild is refused with its key named. ``allow_pickle=True`` restores SB3's
own behaviour, for files the user made.
"""

from __future__ import annotations

import ast
import base64
import inspect
import io
import json
import pathlib
import re
import warnings
import zipfile
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common import torch_layers
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import DictReplayBuffer, NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule
from stable_baselines3.common.vec_env import VecEnv

from sb3_dfbt.common.inert_pickle import Call, InertPickleError, Ref, read_inert
from sb3_dfbt.common.nstep_mixture import CutNStepReplayBuffer, MixtureNStepReplayBuffer
from sb3_dfbt.files import InputError

Algorithm = TypeVar("Algorithm", bound=BaseAlgorithm)
AgentPath = str | pathlib.Path | io.BufferedIOBase

# SB3 (2.9.2 here; the check came with DLR-RM/stable-baselines3#2275) warns on every load of an n-step agent:
# the saved model names the NStepReplayBuffer it built itself as a "custom" replay_buffer_class, although its
# saved replay_buffer_kwargs carry n_steps.
SPURIOUS_N_STEP_WARNING = r"`n_steps=\d+` is ignored because a custom `replay_buffer_class` \(`NStepReplayBuffer`\)"
#: The replay buffers a loaded SB3 agent may name (ours add theirs through ``buffer_classes``): SB3's own, and
#: the mixture and cut n-step buffers of the delay-free diagnostic (plain arrays, like SB3's).
SB3_BUFFERS: tuple[type[ReplayBuffer], ...] = (
    ReplayBuffer,
    DictReplayBuffer,
    NStepReplayBuffer,
    MixtureNStepReplayBuffer,
    CutNStepReplayBuffer,
)
#: What a loaded agent was in the middle of: dropped, so that its next ``learn()`` starts a new episode (SB3
#: resets the env when ``_last_obs`` is None) and a new episode-statistics window.
RUN_STATE = ("_last_obs", "_last_episode_starts", "_last_original_obs", "ep_info_buffer", "ep_success_buffer")
#: Classes a ``policy_kwargs`` entry may name, by module: activations, optimisers and SB3's feature extractors.
KWARG_CLASS_MODULES = (th.nn, th.optim, torch_layers)
MAX_KWARG_TEXT = 10_000  # characters of one policy_kwargs value read as a literal: net_arch and its kind are short
_CLASS_REPR = re.compile(r"^<class '([\w.]+)'>$")
_BOX_REPR = re.compile(r"^Box\((.+), (.+), \(([\d, ]*)\), (\w+)\)$", re.DOTALL)
#: Classes that moved: the name an older agent file gives, and where the class is now.
MOVED_CLASSES = {"sb3_dfbt.common.delay_free.DelayFreeReplayBuffer": "sb3_dfbt.common.buffers.DelayFreeReplayBuffer"}
_SCHEDULES = {f"{c.__module__}.{c.__qualname__}": c for c in (FloatSchedule, ConstantSchedule, LinearSchedule)}


class UnsafeAgentFileError(InputError):
    """An agent file entry that loading would have to unpickle, which could run code (a ``ValueError``)."""


class OtherAlgorithmFileError(InputError):
    """An agent file saved by another algorithm of SB3 or this library (its policy class says so)."""


#: The packages whose policy classes a file may name without being suspect: then it is another algorithm's file.
KNOWN_POLICY_PACKAGES = ("stable_baselines3.", "sb3_contrib.", "sb3_dfbt.")


def _refuse(path: Any, key: str, why: str) -> UnsafeAgentFileError:
    return UnsafeAgentFileError(
        f"{path}: refusing to unpickle the saved entry {key!r} ({why}): unpickling a file can run any code. "
        f"Pass custom_objects={{{key!r}: ...}} to supply it, or, for a file you made yourself, load with "
        "allow_pickle=True"
    )


def read_agent_data(path: AgentPath) -> dict[str, Any]:
    """The ``data`` JSON of an SB3 agent file (``.zip`` added to a path without it, as SB3 does); nothing unpickled."""
    if isinstance(path, io.IOBase):
        start = path.tell()
        try:
            return _read_data(path, path)
        finally:
            path.seek(start)
    path = pathlib.Path(path)
    if not path.is_file() and path.with_name(path.name + ".zip").is_file():
        path = path.with_name(path.name + ".zip")
    if not path.is_file():
        raise FileNotFoundError(f"no agent file at {path}; give the .zip that model.save() wrote")
    with path.open("rb") as f:
        return _read_data(f, path)


def _read_data(file: Any, name: Any) -> dict[str, Any]:
    try:
        with zipfile.ZipFile(file) as archive:
            raw = archive.read("data")
    except (zipfile.BadZipFile, KeyError) as e:
        raise ValueError(f"{name} is not an SB3 agent file (a .zip with a 'data' entry): {e}") from e
    try:
        data = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{name}: its 'data' entry is not JSON ({e})") from e
    if not isinstance(data, dict):
        raise ValueError(f"{name}: its 'data' entry is not a JSON object")
    return data


def safe_custom_objects(
    cls: type[BaseAlgorithm],
    path: AgentPath,
    env: gym.Env | VecEnv | None = None,
    custom_objects: Mapping[str, Any] | None = None,
    buffer_classes: tuple[type[ReplayBuffer], ...] = SB3_BUFFERS,
) -> dict[str, Any]:
    """``custom_objects`` for ``cls.load(path, env=env)`` that replace every pickled entry of the file.

    :param cls: the algorithm that will load the file.
    :param path: the agent file.
    :param env: the env it will be loaded with (its spaces are used), or None (the spaces are rebuilt from
        their description in the file: Box spaces only).
    :param custom_objects: the caller's own replacements, kept as they are.
    :param buffer_classes: the replay buffer classes the file may name.
    :return: the caller's ``custom_objects`` plus one rebuilt object per other pickled entry.
    :raises UnsafeAgentFileError: for an entry that cannot be rebuilt without unpickling it.
    """
    data = read_agent_data(path)
    objects = dict(custom_objects or {})
    wrapped = cls._wrap_env(env, verbose=0) if env is not None else None
    for key, entry in data.items():
        if key in objects or not (isinstance(entry, dict) and ":serialized:" in entry):
            continue
        try:
            objects[key] = _rebuild(key, entry, data, cls, wrapped, buffer_classes)
        except (InertPickleError, ValueError, TypeError) as e:
            if isinstance(e, (UnsafeAgentFileError, OtherAlgorithmFileError)):
                raise
            raise _refuse(path, key, str(e)) from e
    return objects


def _rebuild(
    key: str,
    entry: dict[str, Any],
    data: dict[str, Any],
    cls: type[BaseAlgorithm],
    env: VecEnv | None,
    buffer_classes: tuple[type[ReplayBuffer], ...],
) -> Any:
    """The object a pickled entry ``key`` holds, rebuilt without unpickling it (ValueError where it cannot be)."""
    if key in RUN_STATE:
        return None
    if key in ("observation_space", "action_space"):
        return _space(key, entry, env)
    if key == "policy_class":
        return _policy_class(entry, cls)
    if key == "replay_buffer_class":
        return _named_class(_inert(entry), buffer_classes, "a replay buffer class")
    if key == "train_freq":
        return _train_freq(_inert(entry))
    if key in ("lr_schedule", "learning_rate", "actor_learning_rate"):
        return _schedule(key, entry, data)
    if key == "policy_kwargs":
        return {k: _kwarg(k, v) for k, v in entry.items() if not k.startswith(":")}
    raise ValueError(f"a {entry.get(':type:', 'pickled object')} this library cannot rebuild")


def _inert(entry: dict[str, Any]) -> Any:
    try:
        blob = base64.b64decode(str(entry[":serialized:"]).encode(), validate=True)
    except ValueError as e:
        raise ValueError(f"its pickle is not base64 ({e})") from e
    return read_inert(blob)


def _named_class(ref: Any, allowed: tuple[type, ...], what: str) -> type:
    """The class of ``allowed`` whose module and name the pickled reference ``ref`` (read inert) gives."""
    by_name = {f"{c.__module__}.{c.__qualname__}": c for c in allowed}
    dotted = MOVED_CLASSES.get(ref.dotted, ref.dotted) if isinstance(ref, Ref) else ""
    if dotted not in by_name:
        found = ref.dotted if isinstance(ref, Ref) else "not a class reference"
        raise ValueError(f"{what} this algorithm does not ship ({found}; known: {', '.join(sorted(by_name))})")
    return by_name[dotted]


def _policy_class(entry: dict[str, Any], cls: type[BaseAlgorithm]) -> type:
    """One of ``cls``'s policy classes; a known policy of another algorithm means another algorithm's file."""
    ref = _inert(entry)
    if isinstance(ref, Ref) and ref.module.startswith(KNOWN_POLICY_PACKAGES):
        ours = {f"{c.__module__}.{c.__qualname__}" for c in cls.policy_aliases.values()}
        if ref.dotted not in ours:
            raise OtherAlgorithmFileError(
                f"the file was saved by another algorithm: its policy is {ref.dotted}, which {cls.__name__} "
                f"does not use ({', '.join(sorted(ours))}); load it with the algorithm that saved it"
            )
    return _named_class(ref, tuple(cls.policy_aliases.values()), "a policy class")


def _train_freq(node: Any) -> TrainFreq:
    """``TrainFreq(frequency, TrainFrequencyUnit(unit))``, as SB3 pickles it."""
    name = f"{TrainFreq.__module__}.{TrainFreq.__qualname__}"
    unit_name = f"{TrainFrequencyUnit.__module__}.{TrainFrequencyUnit.__qualname__}"
    if isinstance(node, Call) and isinstance(node.ref, Ref) and node.ref.dotted == name and len(node.args) == 2:
        frequency, unit = node.args
        if (
            isinstance(frequency, int)
            and isinstance(unit, Call)
            and isinstance(unit.ref, Ref)
            and unit.ref.dotted == unit_name
            and unit.args in (("step",), ("episode",))
        ):
            return TrainFreq(frequency, TrainFrequencyUnit(unit.args[0]))
    raise ValueError("not a TrainFreq(int, TrainFrequencyUnit)")


def _schedule(key: str, entry: dict[str, Any], data: dict[str, Any]) -> Callable[[float], float]:
    """A learning-rate schedule: from the plain learning rate for ``lr_schedule``, else read as inert data."""
    if key == "lr_schedule" and isinstance(data.get("learning_rate"), (int, float)):
        return FloatSchedule(float(data["learning_rate"]))
    return _schedule_from(_inert(entry))


def _schedule_from(node: Any) -> Any:
    """SB3's FloatSchedule / ConstantSchedule / LinearSchedule rebuilt from their inert record (numbers only)."""
    if isinstance(node, (int, float)) and not isinstance(node, bool):
        return float(node)
    if not (isinstance(node, Call) and isinstance(node.ref, Ref) and node.ref.dotted in _SCHEDULES):
        raise ValueError("a schedule other than SB3's FloatSchedule, ConstantSchedule or LinearSchedule")
    if node.args or not isinstance(node.state, dict):
        raise ValueError("a schedule record of an unexpected shape")
    schedule = object.__new__(_SCHEDULES[node.ref.dotted])
    schedule.__dict__.update({str(k): _schedule_from(v) for k, v in node.state.items()})
    return schedule


def _kwarg(key: str, value: Any) -> Any:
    """A ``policy_kwargs`` value from its plain form in the file: JSON as is, a class by name, a Box by repr."""
    if not isinstance(value, str):
        return value
    if match := _CLASS_REPR.match(value):
        module, _, name = match.group(1).rpartition(".")
        for source in KWARG_CLASS_MODULES:
            cls = getattr(source, name, None)
            if isinstance(cls, type) and cls.__module__ == module:
                return cls
        raise ValueError(f"policy_kwargs[{key!r}] names {match.group(1)}, not a torch.nn / torch.optim / SB3 class")
    if value.startswith("Box("):
        return box_from_repr(value)
    if len(value) > MAX_KWARG_TEXT:
        raise ValueError(f"policy_kwargs[{key!r}] is {len(value)} characters long (at most {MAX_KWARG_TEXT} are read)")
    try:
        return ast.literal_eval(value)  # literals only: str(value) of a number, tuple, list or dict
    except (ValueError, SyntaxError):
        return value  # a plain string, as JSON keeps one
    except (RecursionError, MemoryError) as e:
        raise ValueError(f"policy_kwargs[{key!r}] is nested too deeply to read") from e


def _space(key: str, entry: dict[str, Any], env: VecEnv | None) -> spaces.Space:
    """The env's space where an env is given (its shape checked against the file's), else the file's Box."""
    described = _described_box(entry)
    if env is None:
        if described is None:
            raise ValueError(f"a {entry.get(':type:')} described only by its pickle: load with env=")
        return described
    space = getattr(env, key)
    if described is not None and (space.shape, space.dtype) != (described.shape, described.dtype):
        raise ValueError(
            f"the file's {key} is {described}, the env's is {space}: give the env the agent was trained in"
        )
    return space


def _described_box(entry: dict[str, Any]) -> spaces.Box | None:
    """The Box SB3 describes beside its pickle (dtype, shape, str(low), str(high)), or None if it is no Box."""
    if entry.get(":type:") != "<class 'gymnasium.spaces.box.Box'>":
        return None
    try:
        shape = tuple(int(n) for n in entry["_shape"])
        return _box(entry["low"], entry["high"], shape, str(entry["dtype"]))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"its Box description is unreadable ({e}): load with env=") from e


def box_from_repr(text: str) -> spaces.Box:
    """A Box from its ``repr`` (``Box(low, high, shape, dtype)``), as SB3 writes one inside ``policy_kwargs``.

    >>> box_from_repr("Box([-1. -1. -8.], [1. 1. 8.], (3,), float32)")
    Box([-1. -1. -8.], [1. 1. 8.], (3,), float32)
    """
    match = _BOX_REPR.match(text.strip())
    if match is None:
        raise ValueError(f"not a Box repr: {text[:80]!r}")
    low, high, shape_text, dtype = match.groups()
    shape = tuple(int(n) for n in shape_text.replace(",", " ").split())
    return _box(low, high, shape, dtype)


def _box(low: Any, high: Any, shape: tuple[int, ...], dtype: str) -> spaces.Box:
    kind = np.dtype(dtype)
    return spaces.Box(_numbers(low, shape).astype(kind), _numbers(high, shape).astype(kind), shape, kind.type)


def _numbers(text: Any, shape: tuple[int, ...]) -> np.ndarray:
    """The numbers numpy printed for one bound: a scalar, or every entry (a summary with '...' is refused)."""
    text = str(text)
    if "..." in text:
        raise ValueError("numpy abbreviated the bounds ('...'): load with env=")
    values = np.array([float(t) for t in text.replace("[", " ").replace("]", " ").split()], dtype=np.float64)
    if values.size == 1:
        return np.full(shape, values[0])
    if values.size != int(np.prod(shape)):
        raise ValueError(f"{values.size} bounds for shape {shape}")
    return values.reshape(shape)


def load_agent_file(
    cls: type[Algorithm],
    path: AgentPath,
    env: gym.Env | VecEnv | None = None,
    device: str = "auto",
    allow_pickle: bool = False,
) -> Algorithm:
    """``cls.load(path, env=env, device=device)``, unpickling nothing unless ``allow_pickle``, with the loaded
    n-step buffer checked, not warned about.

    >>> import tempfile
    >>> from stable_baselines3 import SAC
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "sac.zip"
    >>> SAC("MlpPolicy", "Pendulum-v1", n_steps=8).save(path)
    >>> load_agent_file(SAC, path).replay_buffer.n_steps
    8
    """
    # Our algorithms' own load is safe by default (it knows its buffer class); SB3's is made safe here.
    if "allow_pickle" in inspect.signature(cls.load).parameters:
        options: dict[str, Any] = {"allow_pickle": allow_pickle}
    else:
        options = {"custom_objects": None if allow_pickle else safe_custom_objects(cls, path, env)}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=SPURIOUS_N_STEP_WARNING)
        model = cls.load(path, env=env, device=device, **options)
    buffer = getattr(model, "replay_buffer", None)
    n_steps, gamma = getattr(model, "n_steps", 1), getattr(model, "gamma", None)
    if isinstance(buffer, MixtureNStepReplayBuffer):
        n_steps = buffer.n_steps  # the mixture's largest n is its own setting (SB3's agent n_steps stays 1)
    if isinstance(buffer, NStepReplayBuffer) and (buffer.n_steps, buffer.gamma) != (n_steps, gamma):
        raise ValueError(
            f"{path}: its replay buffer has n_steps={buffer.n_steps}, gamma={buffer.gamma}, but the agent "
            f"n_steps={n_steps}, gamma={gamma}; save the agent again with a matching buffer"
        )
    return model

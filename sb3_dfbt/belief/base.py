"""The belief interface every model implements, and the checkpoint format its ``save`` writes.

A belief reads the delayed observation x_t (the observed state s_k and the window of actions
and rewards since) and forecasts s_{k+1}, ..., s_{k+L}. Models work in normalised units:
states, actions and rewards are standardised with the dataset's statistics, which live in
buffers so that they travel with the weights in every checkpoint.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from torch import nn

from sb3_dfbt.belief.layers import masked_mean
from sb3_dfbt.data.windows import NormStats
from sb3_dfbt.files import atomic_write
from sb3_dfbt.version import __version__

#: The checkpoint format: :meth:`BeliefModel.save` writes it, :mod:`sb3_dfbt.belief.checkpoint` reads it.
FORMAT = "sb3-dfbt-belief"
FORMAT_VERSION = 1

#: Largest obs_dim, act_dim and horizon a belief may have: a bound that no real env reaches, so a
#: forged checkpoint or a typo is refused before anything is allocated.
MAX_DIM = 100_000


@dataclass(frozen=True)
class ConfigKey:
    """One config entry of a belief model: its default, the values it accepts and what it means.

    The type is the default's (``bool``, ``int``, ``float`` or ``str``); ints and floats have an
    inclusive range, strings a set of ``choices``. Checking every value against this before a
    model is built is what keeps a forged checkpoint config from allocating anything.
    """

    default: Any
    doc: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()

    def check(self, owner: str, name: str, value: Any) -> Any:
        kind = type(self.default)
        where = f"{owner} config {name}={value!r}"
        if kind is bool:
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"{where} must be true or false")
            return bool(value)
        if kind is str:
            if value not in self.choices:
                raise ValueError(f"{where} must be one of {list(self.choices)}")
            return value
        is_int = isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))
        if kind is int and not is_int:
            raise ValueError(f"{where} must be an int (got {type(value).__name__})")
        if kind is float:
            if not (is_int or isinstance(value, numbers.Real)) or isinstance(value, (bool, np.bool_)):
                raise ValueError(f"{where} must be a number (got {type(value).__name__})")
            if not math.isfinite(value):
                raise ValueError(f"{where} must be finite")
        if (self.low is not None and value < self.low) or (self.high is not None and value > self.high):
            raise ValueError(f"{where} must be in [{self.low}, {self.high}]")
        return kind(value)


def check_config(cls: type[BeliefModel], config: Mapping[str, Any]) -> dict[str, Any]:
    """``config`` completed with ``cls``'s defaults, every value checked against its :class:`ConfigKey`."""
    name = cls.__name__
    if not isinstance(config, Mapping):
        raise ValueError(f"{name} config must be a mapping of names to values, got {type(config).__name__}")
    unknown = sorted(set(config) - set(cls.config_spec))
    if unknown:
        raise TypeError(f"{name} got unknown config {unknown}; it accepts {sorted(cls.config_spec)}")
    return {key: spec.check(name, key, config.get(key, spec.default)) for key, spec in cls.config_spec.items()}


def check_dims(owner: str, **dims: Any) -> None:
    for name, value in dims.items():
        is_int = isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))
        if not is_int or not 1 <= int(value) <= MAX_DIM:
            raise ValueError(f"{owner}: {name}={value!r} must be an int in 1..{MAX_DIM}")


class BeliefModel(nn.Module):
    """Base class: ``Model(obs_dim, act_dim, horizon, **config)`` and ``forecast(...)``."""

    #: Every config key the model accepts (default, range, meaning); see :class:`ConfigKey`.
    config_spec: ClassVar[dict[str, ConfigKey]] = {}
    #: Window length the model trains on; None means its full horizon.
    train_length: ClassVar[int | None] = None
    #: Train on windows of random length (constant tokens per batch) rather than full ones.
    random_lengths: ClassVar[bool] = False
    #: Peak learning rate ``train_belief`` uses unless told otherwise.
    default_lr: ClassVar[float] = 1e-3

    # Normalisation buffers (registered in __init__, so they travel with the weights).
    obs_mean: th.Tensor
    obs_std: th.Tensor
    act_mean: th.Tensor
    act_std: th.Tensor
    rew_mean: th.Tensor
    rew_std: th.Tensor
    #: The ``metadata`` of the checkpoint the model was loaded from (empty for a new model).
    checkpoint_metadata: dict[str, Any]

    def __init__(self, obs_dim: int, act_dim: int, horizon: int, **config: Any):
        super().__init__()
        check_dims(type(self).__name__, obs_dim=obs_dim, act_dim=act_dim, horizon=horizon)
        self.config: dict[str, Any] = check_config(type(self), config)
        self.obs_dim, self.act_dim, self.horizon = int(obs_dim), int(act_dim), int(horizon)
        self.register_buffer("obs_mean", th.zeros(obs_dim))
        self.register_buffer("obs_std", th.ones(obs_dim))
        self.register_buffer("act_mean", th.zeros(act_dim))
        self.register_buffer("act_std", th.ones(act_dim))
        self.register_buffer("rew_mean", th.zeros(()))
        self.register_buffer("rew_std", th.ones(()))
        self.checkpoint_metadata = {}

    @property
    def reads_rewards(self) -> bool:
        """Whether forecasts read the window's rewards (then every reward row under the mask must be known)."""
        return False

    # -- normalisation ------------------------------------------------------------------------
    @classmethod
    def default_config(cls) -> dict[str, Any]:
        return {key: spec.default for key, spec in cls.config_spec.items()}

    def set_normalization(self, stats: NormStats) -> None:
        """Use ``stats`` (finite means, finite stds > 0) to standardise inputs and outputs."""
        for name in ("obs_mean", "obs_std", "act_mean", "act_std", "rew_mean", "rew_std"):
            value = th.as_tensor(getattr(stats, name), dtype=th.float32)
            buffer = getattr(self, name)
            if value.shape != buffer.shape:
                raise ValueError(
                    f"normalisation {name} has shape {tuple(value.shape)}; this belief needs {tuple(buffer.shape)}"
                )
            if not th.isfinite(value).all() or (name.endswith("_std") and (value <= 0).any()):
                raise ValueError(
                    f"normalisation {name} is not finite{' and > 0' if name.endswith('_std') else ''}: "
                    f"{value.tolist()}; "
                    "the data it was computed from holds NaN/inf (check the dataset)"
                )
            buffer.copy_(value)

    def normalize_inputs(
        self, observation: th.Tensor, actions: th.Tensor, rewards: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        return (
            (observation - self.obs_mean) / self.obs_std,
            (actions - self.act_mean) / self.act_std,
            (rewards - self.rew_mean) / self.rew_std,
        )

    def normalize_states(self, states: th.Tensor) -> th.Tensor:
        return (states - self.obs_mean) / self.obs_std

    # -- the public interface -----------------------------------------------------------------
    def forecast(self, observation: th.Tensor, actions: th.Tensor, rewards: th.Tensor, mask: th.Tensor) -> th.Tensor:
        """Forecasts (B, L, obs_dim): row i is ŝ_{k+i+1}, for windows of any length L <= horizon."""
        B, L = actions.shape[:2]
        if observation.shape != (B, self.obs_dim) or actions.shape[2:] != (self.act_dim,):
            raise ValueError(
                f"{type(self).__name__} expects observation (B, {self.obs_dim}) and actions (B, L, {self.act_dim}); "
                f"got {tuple(observation.shape)} and {tuple(actions.shape)}"
            )
        if rewards.shape != (B, L) or mask.shape != (B, L):
            raise ValueError(
                f"rewards and mask must be (B, L) = ({B}, {L}); got {tuple(rewards.shape)}, {tuple(mask.shape)}"
            )
        if L > self.horizon:
            raise ValueError(
                f"window length {L} exceeds this belief's horizon {self.horizon}; train one with a larger horizon"
            )
        if L == 0:
            return observation.new_zeros(B, 0, self.obs_dim)
        s, a, r = self.normalize_inputs(observation, actions, rewards)
        return self._forecast_normalized(s, a, r, mask) * self.obs_std + self.obs_mean

    def _forecast_normalized(self, s: th.Tensor, a: th.Tensor, r: th.Tensor, mask: th.Tensor) -> th.Tensor:
        raise NotImplementedError

    def loss(self, batch: dict[str, th.Tensor]) -> th.Tensor:
        """The model's own training objective on a batch of windows (normalised units)."""
        raise NotImplementedError

    def forecast_mse(self, batch: dict[str, th.Tensor]) -> th.Tensor:
        """Mean squared forecast error over valid rows, in normalised units: the common yardstick."""
        pred = self.forecast(batch["observation"], batch["actions"], batch["rewards"], batch["mask"])
        err = ((self.normalize_states(pred) - self.normalize_states(batch["targets"])) ** 2).mean(-1)
        return masked_mean(err, batch["mask"])

    def save(self, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> Path:
        """Write a checkpoint (config, weights, normalisation, versions) atomically; returns its path.

        The temporary file sits in the same folder and is renamed over ``path`` only once it is
        complete, so a killed save leaves any previous checkpoint as it was.
        """
        name = type(self).__name__
        if CHECKPOINT_CLASSES.get(name) is not type(self):
            raise TypeError(f"{name} is not a registered belief model ({sorted(CHECKPOINT_CLASSES)})")
        path = Path(path)
        state = {k: v.detach().cpu().clone() for k, v in self.state_dict().items()}
        check_finite_state(state, f"{name} (not saved to {path})")
        payload = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "model": name,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "horizon": self.horizon,
            "config": dict(self.config),
            "state_dict": state,
            "versions": {"sb3_dfbt": __version__, "torch": str(th.__version__)},
            "metadata": dict(metadata or {}),
        }
        with atomic_write(path) as tmp, open(tmp, "wb") as f:
            th.save(payload, f)
        return path


#: Elements checked at a time by :func:`check_finite_state`: its scratch memory stays small for any tensor.
FINITE_CHECK_CHUNK = 1 << 22


def dense_elements(tensor: th.Tensor, where: str, key: str) -> th.Tensor:
    """``tensor``'s elements as a flat view of its storage, refusing any tensor that is not laid out densely.

    A tensor from an untrusted file may be expanded (stride 0: one stored number repeated over a huge
    shape), overlap itself, or claim more elements than its storage holds; copying, checking or
    loading it would allocate its full size. Every element must have its own place in the storage,
    none skipped (any order of dimensions is fine), and the storage must hold them all. The view
    returned is in storage order, which is all an element-wise check needs.
    """
    what = f"{where}: tensor {key!r} ({tuple(tensor.shape)}, strides {tuple(tensor.stride())})"
    redo = "sb3-dfbt never writes one, so the file is forged or damaged; make it again (`sb3-dfbt pretrain`)"
    if tensor.layout != th.strided:
        raise ValueError(f"{where}: tensor {key!r} is {tensor.layout}, not a dense tensor; {redo}")
    numel = tensor.numel()
    if numel == 0:
        return tensor.reshape(0)
    dims = sorted((stride, size) for stride, size in zip(tensor.stride(), tensor.shape, strict=True) if size > 1)
    if any(stride == 0 for stride, _ in dims):
        raise ValueError(f"{what} is expanded (stride 0 repeats one stored number); {redo}")
    span = 1
    for stride, size in dims:
        if stride != span:
            raise ValueError(f"{what} overlaps itself or skips storage: its elements are not stored densely; {redo}")
        span *= size
    needed = (tensor.storage_offset() + numel) * tensor.element_size()
    stored = tensor.untyped_storage().nbytes()
    if stored < needed:
        raise ValueError(f"{what} needs {needed:,} bytes of storage but its storage holds {stored:,}; {redo}")
    return tensor.as_strided((numel,), (1,), tensor.storage_offset())


def check_finite_state(state: Mapping[str, th.Tensor], where: str) -> None:
    """Refuse NaN/inf weights and standard deviations that are not > 0: they would forecast NaN.

    Every tensor must be laid out densely (:func:`dense_elements`), so the check reads only the
    stored numbers, a chunk at a time, and never materialises an expanded tensor.
    """
    if not isinstance(state, Mapping):
        raise ValueError(f"{where}: the weights must map names to tensors, got {type(state).__name__}")
    for key, tensor in state.items():
        if not isinstance(tensor, th.Tensor):
            raise ValueError(f"{where}: {key!r} must be a tensor, got {type(tensor).__name__}")
        flat = dense_elements(tensor, where, key)
        for start in range(0, flat.numel(), FINITE_CHECK_CHUNK):
            chunk = flat[start : start + FINITE_CHECK_CHUNK]
            if chunk.is_floating_point() and not th.isfinite(chunk).all():
                raise ValueError(f"{where}: tensor {key!r} holds NaN or inf; retrain the belief on finite data")
            if key.endswith("_std") and (chunk <= 0).any():
                raise ValueError(f"{where}: normalisation {key!r} must be > 0, got {flat[:16].tolist()}")


#: The belief classes a checkpoint may name, by class name (see :func:`checkpointable`).
CHECKPOINT_CLASSES: dict[str, type[BeliefModel]] = {}

ModelT = TypeVar("ModelT", bound=type[BeliefModel])


def checkpointable(cls: ModelT) -> ModelT:
    """Class decorator: checkpoints may name ``cls``, so ``load_belief`` can rebuild it from its config.

    It also appends the class's config keys, read from its ``config_spec``, to its docstring:
    the documentation of every key is the spec that checks it.
    """
    CHECKPOINT_CLASSES[cls.__name__] = cls
    cls.__doc__ = (cls.__doc__ or "").rstrip() + "\n\n" + config_doc(cls) + "\n"
    return cls


def config_doc(cls: type[BeliefModel]) -> str:
    """The config keys of ``cls`` as a docstring section: name, type, default, accepted values, meaning."""
    lines = ["    Config keys (``Model(obs_dim, act_dim, horizon, **config)``; a checkpoint stores them):", ""]
    for name, key in cls.config_spec.items():
        kind = type(key.default).__name__
        if key.choices:
            accepted = "one of " + ", ".join(repr(c) for c in key.choices)
        elif kind in ("int", "float"):
            accepted = f"{key.low:g}..{key.high:g}"
        else:
            accepted = "true or false"
        lines.append(f"    - ``{name}`` ({kind}, default {key.default!r}, {accepted}): {key.doc}")
    return "\n".join(lines)

"""Pretraining a belief on offline windows: AdamW, warm-up + cosine schedule, validation,
best-checkpoint keeping, TensorBoard scalars, progress bar, seeds.
"""

from __future__ import annotations

import copy
import math
import numbers
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_dfbt.belief.base import BeliefModel
from sb3_dfbt.belief.checkpoint import belief_classes
from sb3_dfbt.belief.train_state import TrainingState
from sb3_dfbt.data.windows import NormStats, WindowDataset
from sb3_dfbt.extras import needs_extra, progress_bar
from sb3_dfbt.files import check_free_space, disk_full_is_clear, exclusive_lock, remove_stale_temporaries, temp_path

#: Names accepted by ``make_belief`` and ``sb3-dfbt pretrain --model``.
MODEL_NAMES = {
    "dfbt": "DFBT",
    "mlp": "RecursiveMLP",
    "rnn": "RecurrentBelief",
    "ar": "AutoregressiveTransformer",
}


def belief_class(name: str) -> type[BeliefModel]:
    """The belief class for a short name (``dfbt``, ``mlp``, ``rnn``, ``ar``) or a class name."""
    classes = belief_classes()
    cls_name = MODEL_NAMES.get(name, name)
    if cls_name not in classes:
        raise ValueError(f"unknown belief {name!r}; choose one of {sorted(MODEL_NAMES)} or {sorted(classes)}")
    return classes[cls_name]


def make_belief(
    name: str, obs_dim: int, act_dim: int, horizon: int, stats: NormStats | None = None, **config: Any
) -> BeliefModel:
    """Build a belief by short name (``dfbt``, ``mlp``, ``rnn``, ``ar``) or class name."""
    model = belief_class(name)(obs_dim, act_dim, horizon, **config)
    if stats is not None:
        model.set_normalization(stats)
    return model


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def check_budget(max_updates: Any, time_budget_s: Any, batch_size: Any = 64, lr: Any = 1e-3) -> None:
    """Refuse a training budget that could not run as asked, before any work (see ``train_belief``)."""
    if max_updates is None and time_budget_s is None:
        raise ValueError("give max_updates, time_budget_s or both")
    if max_updates is not None and (not _is_int(max_updates) or max_updates < 1):
        raise ValueError(f"max_updates={max_updates!r} must be an int >= 1 (or None with a time budget)")
    if time_budget_s is not None and (
        isinstance(time_budget_s, bool)
        or not isinstance(time_budget_s, numbers.Real)
        or not 0 < float(time_budget_s) < math.inf
    ):
        raise ValueError(f"time_budget_s={time_budget_s!r} must be a number of seconds > 0 (or None with max_updates)")
    if not _is_int(batch_size) or batch_size < 1:
        raise ValueError(f"batch_size={batch_size!r} must be an int >= 1")
    if isinstance(lr, bool) or not isinstance(lr, numbers.Real) or not 0 < float(lr) < math.inf:
        raise ValueError(f"lr={lr!r} must be a number > 0")


def to_tensors(batch: dict[str, np.ndarray], device: th.device | str = "cpu") -> dict[str, th.Tensor]:
    return {k: th.as_tensor(v, device=device) for k, v in batch.items()}


@th.no_grad()
def validation_mse(model: BeliefModel, data: WindowDataset, starts: np.ndarray, batch_size: int = 256) -> float:
    """Forecast MSE (normalised units) over the model's full horizon, averaged over valid rows."""
    was_training = model.training
    model.eval()
    total, count = 0.0, 0.0
    for i in range(0, len(starts), batch_size):
        batch = to_tensors(data.batch(starts[i : i + batch_size], min(model.horizon, data.horizon)))
        n = float(batch["mask"].sum())
        total += float(model.forecast_mse(batch)) * n
        count += n
    model.train(was_training)
    return total / max(count, 1.0)


def no_change_mse(model: BeliefModel, data: WindowDataset, starts: np.ndarray) -> float:
    """The same yardstick for the guess "the state does not change" (ŝ_{k+i} = s_k)."""
    batch = to_tensors(data.batch(starts, min(model.horizon, data.horizon)))
    err = (
        (model.normalize_states(batch["targets"]) - model.normalize_states(batch["observation"])[:, None]) ** 2
    ).mean(-1)
    return float((err * batch["mask"]).sum() / batch["mask"].sum().clamp_min(1.0))


@dataclass
class TrainResult:
    updates: int
    train_seconds: float
    best_val_mse: float | None
    best_update: int
    no_change_val_mse: float | None
    history: list[dict[str, float]] = field(default_factory=list)


@dataclass(frozen=True)
class Schedule:
    """When training stops and how the learning rate moves: a budget in updates, seconds or both."""

    max_updates: int | None
    time_budget_s: float | None
    warmup_updates: int

    def fraction_done(self, updates: int, seconds: float) -> float:
        """How much of the budget is spent: the larger of the two fractions (whichever ends first)."""
        parts = []
        if self.max_updates is not None:
            parts.append(updates / self.max_updates)
        if self.time_budget_s is not None:
            parts.append(seconds / self.time_budget_s)
        return max(parts)

    def lr_scale(self, updates: int, seconds: float) -> float:
        """Linear warm-up, then cosine decay over the budget (in updates or in seconds)."""
        frac = self.fraction_done(updates, seconds)
        return min(1.0, (updates + 1) / self.warmup_updates) * 0.5 * (1.0 + math.cos(math.pi * frac))


def window_lengths(
    model: BeliefModel, train: WindowDataset, window_length: int | None, random_lengths: bool | str
) -> tuple[list[int], np.ndarray]:
    """The window lengths training draws from, and how often each is drawn.

    Random lengths: windows of L = 8, 16, ... up to the training length, each batch holding the
    same number of tokens, so short horizons see many more windows for the same compute.
    "uniform" draws each L equally often; "proportional" draws L with probability ∝ L, which
    keeps more of the budget on the long horizons.
    """
    if random_lengths not in (False, True, "uniform", "proportional"):
        raise ValueError(f"random_lengths={random_lengths!r}: use False, True, 'uniform' or 'proportional'")
    length = min(window_length or model.train_length or model.horizon, model.horizon, train.horizon)
    lengths = (
        sorted({min(length, 2**j) for j in range(3, max(3, length.bit_length()) + 1)}) if random_lengths else [length]
    )
    weights = np.array(lengths, float) if random_lengths == "proportional" else np.ones(len(lengths))
    return lengths, weights / weights.sum()


def update_step(model: BeliefModel, opt: th.optim.Optimizer, batch: dict[str, th.Tensor], grad_clip: float) -> float:
    """One gradient step on the model's own objective; returns the loss (refused when not finite)."""
    loss = model.loss(batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    th.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    opt.step()
    return loss.item()


class BestKeeper:
    """Validate now and then, keep the best weights, and write them beside the target checkpoint.

    The running best goes to a hidden file next to ``target``; :meth:`finish` renames it over
    ``target`` in one step, so a run that is killed or fails leaves the previous checkpoint as it was.
    """

    def __init__(
        self,
        model: BeliefModel,
        val: WindowDataset | None,
        *,
        val_windows: int,
        seed: int,
        target: Path | None,
        metadata: dict[str, Any] | None,
    ) -> None:
        self.model, self.val, self.target, self.metadata = model, val, target, metadata
        self.starts = val.fixed_starts(val_windows, seed) if val is not None and len(val) else None
        self.baseline = no_change_mse(model, val, self.starts) if val is not None and self.starts is not None else None
        self.running = None if target is None else temp_path(target, "running")
        self.best_state: dict[str, th.Tensor] | None = None
        self.best_metadata: dict[str, Any] | None = None
        self.best_written = False  # whether `running` holds the best weights (not so after a resume)
        self.result = TrainResult(0, 0.0, None, 0, self.baseline)

    def restore(self, state: TrainingState) -> None:
        """The best so far of the run ``state`` was saved from."""
        self.best_state, self.best_metadata = state.best_state, state.best_metadata
        self.result.best_val_mse, self.result.best_update = state.best_val_mse, state.best_update
        self.result.history = list(state.history)

    def validate(self, updates: int, seconds: float, loss: float) -> float | None:
        """Forecast MSE on the validation windows (None without them); keeps and writes a new best."""
        if self.val is None or self.starts is None:
            return None
        val_mse = validation_mse(self.model, self.val, self.starts)
        self.result.history.append(dict(update=updates, seconds=seconds, train_loss=loss, val_mse=val_mse))
        if self.result.best_val_mse is None or val_mse < self.result.best_val_mse:
            self.result.best_val_mse, self.result.best_update = val_mse, updates
            self.best_state = copy.deepcopy(self.model.state_dict())
            self.best_metadata = _metadata(self.metadata, updates, seconds, val_mse, self.baseline)
            if self.running is not None:
                self.model.save(self.running, self.best_metadata)
                self.best_written = True
        return val_mse

    def finish(self, updates: int, seconds: float) -> TrainResult:
        """Load the best weights back and swap the checkpoint in."""
        self.result.updates, self.result.train_seconds = updates, seconds
        if self.best_state is not None:
            self.model.load_state_dict(self.best_state)
            if self.running is not None and not self.best_written:  # found before a resume: not written since
                self.model.save(self.running, self.best_metadata)
        elif self.running is not None:  # never validated: the final weights are the checkpoint
            self.model.save(self.running, _metadata(self.metadata, updates, seconds, None, self.baseline))
        if self.running is not None and self.target is not None:
            os.replace(self.running, self.target)  # the finished run's best checkpoint, in one rename
        self.model.eval()
        return self.result

    def abandon(self) -> None:
        if self.running is not None:
            self.running.unlink(missing_ok=True)


def _checkpoint_target(
    checkpoint_path: str | os.PathLike | None, model: BeliefModel, resume_path: str | os.PathLike | None
) -> Path | None:
    """The checkpoint file, its folder made, dead runs' leftovers removed, and room checked for what is written."""
    if checkpoint_path is None:
        return None
    target = Path(checkpoint_path)
    if target.is_dir():
        raise IsADirectoryError(f"checkpoint_path {target} is a folder; give a file name, e.g. {target / 'belief.pt'}")
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(target)
    # The running best and its replacement (2 copies), and with a resume file: weights, 2 Adam moments, best.
    weights = sum(t.numel() * t.element_size() for t in model.state_dict().values())
    copies = 2 + (4 if resume_path is not None else 0)
    check_free_space(target.parent, copies * weights + (1 << 20), f"the checkpoint {target}")
    return target


def _tensorboard(log_dir: str | os.PathLike) -> Any:
    # Lazy on purpose: TensorBoard is optional (the [zoo] extra), needed only with log_dir.
    with needs_extra("zoo", f"TensorBoard logging of belief training (log_dir={str(log_dir)!r})"):
        from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(log_dir))


def _progress_bar(model: BeliefModel, schedule: Schedule, progress: bool) -> Any:
    """tqdm's bar (the [report] extra) when ``progress``, else a silent stand-in that needs nothing."""
    by_time = schedule.time_budget_s is not None
    return progress_bar(
        progress,
        f"pretraining {type(model).__name__}",
        total=round(schedule.time_budget_s) if schedule.time_budget_s is not None else schedule.max_updates,
        unit="s" if by_time else "upd",
        desc=f"pretrain {type(model).__name__}",
        # seconds advance in fractions: show them rounded
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}{postfix}]" if by_time else None,
    )


def train_belief(
    model: BeliefModel,
    train: WindowDataset,
    val: WindowDataset | None = None,
    *,
    max_updates: int | None = 5_000,
    time_budget_s: float | None = None,
    batch_size: int = 64,
    lr: float | None = None,
    weight_decay: float = 1e-4,
    warmup_updates: int = 200,
    grad_clip: float = 1.0,
    window_length: int | None = None,
    random_lengths: bool | str | None = None,
    evaluations: int = 10,
    val_windows: int = 512,
    seed: int = 0,
    checkpoint_path: str | os.PathLike | None = None,
    log_dir: str | os.PathLike | None = None,
    progress: bool = True,
    metadata: dict[str, Any] | None = None,
    resume_path: str | os.PathLike | None = None,
    resume_every_s: float = 300.0,
) -> TrainResult:
    """Train ``model`` with its own objective until ``max_updates`` or ``time_budget_s`` (whichever first).

    The time budget counts training only: validation pauses the clock, so a model whose
    forecasts are slow to evaluate is not charged for it. The best weights on validation
    (forecast MSE over the full horizon, ``evaluations`` times over the budget) are kept and
    loaded back at the end. With ``checkpoint_path`` they are also written, each time they
    improve, to a hidden file beside it, which replaces ``checkpoint_path`` in one rename only
    when the run finishes (see :class:`BestKeeper`).

    With ``resume_path`` (e.g. ``resume_path_for(checkpoint_path)``) the run can be stopped and
    started again: its :class:`~sb3_dfbt.belief.train_state.TrainingState` is written there
    after every validation and every ``resume_every_s`` seconds (wall clock), and a run given an
    existing state goes on from it (the same arguments are required, and checked). With an update
    budget the resumed run ends with the weights of the uninterrupted one. The state file is
    removed when the run finishes.
    """
    lr = model.default_lr if lr is None else lr
    _check_settings(max_updates, time_budget_s, batch_size, lr, evaluations, val_windows, warmup_updates)
    lengths, weights = window_lengths(
        model, train, window_length, model.random_lengths if random_lengths is None else random_lengths
    )
    target = _checkpoint_target(checkpoint_path, model, resume_path)
    with _guarded(target):
        th.manual_seed(seed)
        rng = np.random.default_rng(seed)
        warmup = warmup_updates if max_updates is None else max(1, min(warmup_updates, max_updates // 10))
        schedule = Schedule(max_updates, time_budget_s, warmup)
        opt = th.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay, betas=(0.9, 0.999))
        keeper = BestKeeper(model, val, val_windows=val_windows, seed=seed, target=target, metadata=metadata)
        settings = dict(
            **asdict(schedule), batch_size=batch_size, lr=lr, weight_decay=weight_decay, grad_clip=grad_clip
        )
        settings |= dict(lengths=lengths, length_weights=[float(w) for w in weights], evaluations=evaluations)
        settings |= dict(val_windows=val_windows, seed=seed)
        resume = _Resume.start(
            resume_path, resume_every_s, model, opt, rng, keeper, _signature(model, train, val, settings)
        )
        with _reporting(model, schedule, progress, log_dir) as (bar, writer):
            try:
                next_eval, updates, train_seconds = resume.next_eval, resume.updates, resume.train_seconds
                bar.update(updates if time_budget_s is None else min(train_seconds, bar.total))
                model.train()
                while schedule.fraction_done(updates, train_seconds) < 1.0:
                    start = time.perf_counter()
                    scale = schedule.lr_scale(updates, train_seconds)
                    _set_lr(opt, lr * scale)
                    L = lengths[rng.choice(len(lengths), p=weights)] if len(lengths) > 1 else lengths[0]
                    batch = to_tensors(train.sample(max(1, batch_size * lengths[-1] // L), rng, L))
                    loss = update_step(model, opt, batch, grad_clip)
                    _check_finite(loss, model, updates, lr, target)
                    updates += 1
                    elapsed = time.perf_counter() - start
                    train_seconds += elapsed
                    bar.update(
                        1 if time_budget_s is None else max(0.0, min(elapsed, bar.total - bar.n))
                    )  # no overshoot
                    if writer is not None and updates % 20 == 0:
                        _log_scalars(writer, updates, {"train/loss": loss, "train/lr": lr * scale})
                    frac = schedule.fraction_done(updates, train_seconds)
                    validated = frac >= next_eval or frac >= 1.0
                    if validated:
                        next_eval += 1.0 / evaluations
                        _show_validation(keeper.validate(updates, train_seconds, loss), loss, updates, bar, writer)
                    if validated or resume.due():  # the state after a validation holds its best
                        resume.save(updates, train_seconds, next_eval)
                result = keeper.finish(updates, train_seconds)
                resume.finish()
                return result
            except BaseException:
                keeper.abandon()
                raise


@contextmanager
def _guarded(target: Path | None) -> Iterator[None]:
    """One writer per checkpoint (:func:`~sb3_dfbt.files.exclusive_lock`); a full disk is named by the checkpoint."""
    if target is None:
        yield
        return
    with (
        exclusive_lock(target, what="belief checkpoint"),
        disk_full_is_clear(target.parent, f"the checkpoint {target}"),
    ):
        yield


@contextmanager
def _reporting(model: BeliefModel, schedule: Schedule, progress: bool, log_dir: str | os.PathLike | None) -> Iterator:
    """The progress bar and the TensorBoard writer (without ``log_dir``: none), closed however the run ends."""
    writer = None if log_dir is None else _tensorboard(log_dir)
    bar = _progress_bar(model, schedule, progress)
    try:
        yield bar, writer
    finally:
        bar.close()
        if writer is not None:
            writer.close()


def _set_lr(opt: th.optim.Optimizer, lr: float) -> None:
    for group in opt.param_groups:
        group["lr"] = lr


def _check_settings(
    max_updates: Any,
    time_budget_s: Any,
    batch_size: Any,
    lr: Any,
    evaluations: Any,
    val_windows: Any,
    warmup_updates: Any,
) -> None:
    check_budget(max_updates, time_budget_s, batch_size, lr)
    for name, value in (("evaluations", evaluations), ("val_windows", val_windows), ("warmup_updates", warmup_updates)):
        if not _is_int(value) or value < 1:
            raise ValueError(f"{name}={value!r} must be an int >= 1")


def _log_scalars(writer: Any, updates: int, scalars: dict[str, float]) -> None:
    for name, value in scalars.items():
        writer.add_scalar(name, value, updates)


def _show_validation(val_mse: float | None, loss: float, updates: int, bar: Any, writer: Any) -> None:
    if val_mse is not None:
        bar.set_postfix(loss=f"{loss:.4f}", val=f"{val_mse:.4f}", refresh=False)
        if writer is not None:
            writer.add_scalar("val/forecast_mse", val_mse, updates)


def _check_finite(loss: float, model: BeliefModel, updates: int, lr: float, target: Path | None) -> None:
    if not math.isfinite(loss):
        raise FloatingPointError(
            f"the {type(model).__name__} training loss became {loss} at update {updates + 1}; "
            f"lower the learning rate (now {lr}) or check the data for extreme values"
            + ("" if target is None else f" ({target} was left as it was)")
        )


def _signature(
    model: BeliefModel, train: WindowDataset, val: WindowDataset | None, settings: dict[str, Any]
) -> dict[str, Any]:
    """What a saved training state must match to be resumed: the model, the data's size and every setting."""
    return {
        "model": type(model).__name__,
        "config": dict(model.config),
        "dims": (model.obs_dim, model.act_dim, model.horizon),
        "train_windows": len(train),
        "val_windows_available": None if val is None else len(val),
        **settings,
    }


@dataclass
class _Resume:
    """The training state's file: read at the start when there is one, written now and then, removed at the end."""

    path: Path | None
    every_s: float
    model: BeliefModel
    opt: th.optim.Optimizer
    rng: np.random.Generator
    keeper: BestKeeper
    signature: dict[str, Any]
    updates: int = 0
    train_seconds: float = 0.0
    next_eval: float = 0.0
    last_save: float = 0.0

    @classmethod
    def start(
        cls,
        path: str | os.PathLike | None,
        every_s: float,
        model: BeliefModel,
        opt: th.optim.Optimizer,
        rng: np.random.Generator,
        keeper: BestKeeper,
        signature: dict[str, Any],
    ) -> _Resume:
        if isinstance(every_s, bool) or not isinstance(every_s, numbers.Real) or not every_s > 0:
            raise ValueError(f"resume_every_s={every_s!r} must be a number of seconds > 0")
        resume = cls(None if path is None else Path(path), float(every_s), model, opt, rng, keeper, signature)
        resume.next_eval, resume.last_save = 1.0 / signature["evaluations"], time.monotonic()
        if resume.path is not None and resume.path.is_file():
            state = TrainingState.load(resume.path, signature)
            model.load_state_dict(state.model)
            opt.load_state_dict(state.optimizer)
            rng.bit_generator.state = state.numpy_rng
            th.set_rng_state(state.torch_rng)
            keeper.restore(state)
            resume.updates, resume.train_seconds, resume.next_eval = state.updates, state.train_seconds, state.next_eval
        return resume

    def due(self) -> bool:
        return self.path is not None and time.monotonic() - self.last_save >= self.every_s

    def save(self, updates: int, train_seconds: float, next_eval: float) -> None:
        if self.path is None:
            return
        TrainingState(
            signature=self.signature,
            updates=updates,
            train_seconds=train_seconds,
            next_eval=next_eval,
            model=self.model.state_dict(),
            optimizer=self.opt.state_dict(),
            numpy_rng=dict(self.rng.bit_generator.state),
            torch_rng=th.get_rng_state(),
            best_state=self.keeper.best_state,
            best_metadata=self.keeper.best_metadata,
            best_val_mse=self.keeper.result.best_val_mse,
            best_update=self.keeper.result.best_update,
            history=self.keeper.result.history,
        ).save(self.path)
        self.last_save = time.monotonic()

    def finish(self) -> None:
        if self.path is not None:
            self.path.unlink(missing_ok=True)


def _metadata(
    extra: dict[str, Any] | None, updates: int, seconds: float, val_mse: float | None, baseline: float | None
):
    return {
        **(extra or {}),
        "updates": updates,
        "train_seconds": round(seconds, 2),
        "val_forecast_mse": val_mse,
        "no_change_val_mse": baseline,
    }

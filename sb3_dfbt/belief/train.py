"""Pretraining a belief on offline windows: AdamW, warm-up + cosine schedule, validation,
best-checkpoint keeping, TensorBoard scalars, progress bar, seeds.
"""

from __future__ import annotations

import copy
import math
import numbers
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from sb3_dfbt.belief.base import BeliefModel
from sb3_dfbt.belief.checkpoint import belief_classes
from sb3_dfbt.data.windows import NormStats, WindowDataset
from sb3_dfbt.files import remove_stale_temporaries, temp_path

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
        or not 0 < time_budget_s < math.inf
    ):
        raise ValueError(f"time_budget_s={time_budget_s!r} must be a number of seconds > 0 (or None with max_updates)")
    if not _is_int(batch_size) or batch_size < 1:
        raise ValueError(f"batch_size={batch_size!r} must be an int >= 1")
    if isinstance(lr, bool) or not isinstance(lr, numbers.Real) or not 0 < lr < math.inf:
        raise ValueError(f"lr={lr!r} must be a number > 0")


def to_tensors(batch: dict[str, np.ndarray], device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(v, device=device) for k, v in batch.items()}


@torch.no_grad()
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
) -> TrainResult:
    """Train ``model`` with its own objective until ``max_updates`` or ``time_budget_s`` (whichever first).

    The time budget counts training only: validation pauses the clock, so a model whose
    forecasts are slow to evaluate is not charged for it. The best weights on validation
    (forecast MSE over the full horizon) are kept and loaded back at the end. With
    ``checkpoint_path`` they are also written, each time they improve, to a hidden file beside
    it, which replaces ``checkpoint_path`` in one rename only when the run finishes: a run
    that is killed or fails leaves the previous checkpoint as it was.
    """
    lr = model.default_lr if lr is None else lr
    random_lengths = model.random_lengths if random_lengths is None else random_lengths
    check_budget(max_updates, time_budget_s, batch_size, lr)
    for name, value in (("evaluations", evaluations), ("val_windows", val_windows), ("warmup_updates", warmup_updates)):
        if not _is_int(value) or value < 1:
            raise ValueError(f"{name}={value!r} must be an int >= 1")
    target = None if checkpoint_path is None else Path(checkpoint_path)
    if target is not None:
        if target.is_dir():
            raise IsADirectoryError(
                f"checkpoint_path {target} is a folder; give a file name, e.g. {target / 'belief.pt'}"
            )
        target.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(target)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if max_updates is not None:
        warmup_updates = max(1, min(warmup_updates, max_updates // 10))
    length = min(window_length or model.train_length or model.horizon, model.horizon, train.horizon)
    # Random lengths: windows of L = 8, 16, ... up to ``length``, each batch holding the same
    # number of tokens, so short horizons see many more windows for the same compute.
    # "uniform" draws each L equally often; "proportional" draws L with probability ∝ L, which
    # keeps more of the budget on the long horizons.
    if random_lengths not in (False, True, "uniform", "proportional"):
        raise ValueError(f"random_lengths={random_lengths!r}: use False, True, 'uniform' or 'proportional'")
    lengths = (
        sorted({min(length, 2**j) for j in range(3, max(3, length.bit_length()) + 1)}) if random_lengths else [length]
    )
    weights = np.array(lengths, float) if random_lengths == "proportional" else np.ones(len(lengths))
    weights /= weights.sum()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay, betas=(0.9, 0.999))
    val_starts = val.fixed_starts(val_windows, seed) if val is not None and len(val) else None
    baseline = no_change_mse(model, val, val_starts) if val_starts is not None else None
    writer = None
    if log_dir is not None:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(log_dir))

    bar = tqdm(
        total=max_updates if time_budget_s is None else round(time_budget_s),
        unit="upd" if time_budget_s is None else "s",
        desc=f"pretrain {type(model).__name__}",
        disable=not progress,
        # seconds advance in fractions: show them rounded
        bar_format=None
        if time_budget_s is None
        else "{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}{postfix}]",
    )

    def fraction_done(updates: int, seconds: float) -> float:
        parts = []
        if max_updates is not None:
            parts.append(updates / max_updates)
        if time_budget_s is not None:
            parts.append(seconds / time_budget_s)
        return max(parts)

    result = TrainResult(0, 0.0, None, 0, baseline)
    best_state = None
    running = None if target is None else temp_path(target, "running")
    try:
        next_eval, updates, train_seconds = 1.0 / evaluations, 0, 0.0
        model.train()
        while fraction_done(updates, train_seconds) < 1.0:
            start = time.perf_counter()
            frac = fraction_done(updates, train_seconds)
            # Linear warm-up, then cosine decay over the budget (in updates or in seconds).
            scale = min(1.0, (updates + 1) / warmup_updates) * 0.5 * (1.0 + math.cos(math.pi * frac))
            for group in opt.param_groups:
                group["lr"] = lr * scale
            L = lengths[rng.choice(len(lengths), p=weights)] if len(lengths) > 1 else length
            loss = model.loss(to_tensors(train.sample(max(1, batch_size * length // L), rng, L)))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
            opt.step()
            loss_value = loss.item()
            if not math.isfinite(loss_value):
                raise FloatingPointError(
                    f"the {type(model).__name__} training loss became {loss_value} at update {updates + 1}; "
                    f"lower the learning rate (now {lr}) or check the data for extreme values"
                    + ("" if target is None else f" ({target} was left as it was)")
                )
            updates += 1
            elapsed = time.perf_counter() - start
            train_seconds += elapsed
            bar.update(
                1 if time_budget_s is None else max(0.0, min(elapsed, bar.total - bar.n))
            )  # the last update overshoots
            if writer is not None and updates % 20 == 0:
                writer.add_scalar("train/loss", loss_value, updates)
                writer.add_scalar("train/lr", lr * scale, updates)
            frac = fraction_done(updates, train_seconds)
            if val_starts is not None and (frac >= next_eval or frac >= 1.0):
                next_eval += 1.0 / evaluations
                val_mse = validation_mse(model, val, val_starts)
                result.history.append(
                    dict(update=updates, seconds=train_seconds, train_loss=loss_value, val_mse=val_mse)
                )
                if writer is not None:
                    writer.add_scalar("val/forecast_mse", val_mse, updates)
                bar.set_postfix(loss=f"{loss_value:.4f}", val=f"{val_mse:.4f}", refresh=False)
                if result.best_val_mse is None or val_mse < result.best_val_mse:
                    result.best_val_mse, result.best_update = val_mse, updates
                    best_state = copy.deepcopy(model.state_dict())
                    if checkpoint_path is not None:
                        model.save(running, _metadata(metadata, updates, train_seconds, val_mse, baseline))
        bar.close()
        if writer is not None:
            writer.close()
        result.updates, result.train_seconds = updates, train_seconds
        if best_state is not None:
            model.load_state_dict(best_state)
        elif running is not None:
            model.save(running, _metadata(metadata, updates, train_seconds, None, baseline))
        if running is not None:
            os.replace(running, target)  # the finished run's best checkpoint, in one rename
        model.eval()
        return result
    except BaseException:
        if running is not None:
            running.unlink(missing_ok=True)
        bar.close()
        raise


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

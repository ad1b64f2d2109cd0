"""Act on a belief: replace the delayed observation by the forecast of the present state.

This wrapper forecasts with a belief model, so it sits above :mod:`sb3_dfbt.belief` in the
layering (the delay wrapper sits below everything); ``sb3_dfbt.BeliefObservation`` loads it,
and torch with it, on first use.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch as th

from sb3_dfbt.belief.base import BeliefModel
from sb3_dfbt.belief.checkpoint import load_belief
from sb3_dfbt.belief.train import MODEL_NAMES
from sb3_dfbt.data import dataset_name
from sb3_dfbt.wrappers.delay import DelayedObs, DelayWindow, find_delayed_observation
from sb3_dfbt.wrappers.registration import base_env_id

__all__ = ["BeliefObservation"]


def _find_delay_wrapper(env: gym.Env) -> DelayWindow:
    delayed = find_delayed_observation(env)
    if delayed is not None:
        return delayed
    raise TypeError(
        f"BeliefObservation wraps a DelayedObservation (or ExternalDelivery) env, got {env}; "
        "use BeliefObservation(DelayedObservation(env, delay), belief)"
    )


def belief_kind(path: str | os.PathLike) -> str | None:
    """The ``sb3-dfbt pretrain --model`` name a checkpoint's file name names, or None.

    The file name's parts (split at ``-``, ``_`` and ``.``) are matched against the short names
    (``dfbt``, ``mlp``, ``rnn``, ``ar``) and the class names: ``beliefs/Pendulum-v1-mlp-h8.pt`` and
    ``recurrentbelief.pt`` name ``mlp`` and ``rnn``, ``beliefs/Pendulum-v1-h8.pt`` names none.

    Example:
        >>> belief_kind("beliefs/Pendulum-v1-mlp-h8.pt"), belief_kind("rnn.pt"), belief_kind("belief.pt")
        ('mlp', 'rnn', None)
    """
    names = {**{short: short for short in MODEL_NAMES}, **{cls.lower(): short for short, cls in MODEL_NAMES.items()}}
    for part in re.split(r"[-_.]+", Path(path).stem.lower()):
        if part in names:
            return names[part]
    return None


def model_name(belief: BeliefModel) -> str:
    """The ``--model`` name of a belief's class (its class name for a class outside :data:`MODEL_NAMES`)."""
    cls = type(belief).__name__
    return next((short for short, name in MODEL_NAMES.items() if name == cls), cls)


def pretrain_commands(
    env_id: str, horizon: int, out: str | os.PathLike, model: str = "dfbt", action_delay: int = 0
) -> str:
    """The two shell commands that make a ``model`` checkpoint (``dfbt``, ``mlp``, ``rnn``, ``ar``) for ``env_id``.

    Under an ``action_delay`` a DFBT is pretrained without reward tokens (see :func:`check_belief_action_delay`).
    """
    config = " --config use_rewards=false" if model == "dfbt" and action_delay > 0 else ""
    return (
        f"sb3-dfbt collect --env {env_id} --kind mixed\n"
        f"sb3-dfbt pretrain --dataset {dataset_name(env_id, 'mixed')} --model {model} --horizon {horizon}{config} "
        f"--out {out}"
    )


def check_belief_env(
    belief: BeliefModel,
    env_id: str | None,
    horizon: int,
    path: str | None,
    allow_env_mismatch: bool = False,
    action_delay: int = 0,
) -> None:
    """Refuse a belief pretrained on another env than ``env_id`` (the wrapped task's id), unless allowed.

    The env a belief was pretrained on is the ``env_id`` its checkpoint's metadata records (the
    dataset's env, written by ``sb3-dfbt pretrain``). Two envs of the same sizes (HalfCheetah-v5 and
    Walker2d-v5 are both 17/6) pass every size check, but a belief forecasts the dynamics it was
    trained on. A belief with no recorded env id (a new model, a checkpoint saved without it) or an
    env without a spec passes: there is nothing to compare.
    """
    recorded = belief.checkpoint_metadata.get("env_id")
    if allow_env_mismatch or not isinstance(recorded, str) or env_id is None or recorded == env_id:
        return
    kind = model_name(belief)
    out = f"beliefs/{env_id}-{kind}-h{horizon}.pt"  # a new file: never the other env's checkpoint
    raise ValueError(
        f"{path or 'the belief'} was pretrained on {recorded}, but the env is {env_id}: its forecasts follow "
        f"{recorded}'s dynamics, even where the sizes match. Pretrain a belief on {env_id} data:\n"
        + pretrain_commands(env_id, horizon, out, kind, action_delay)
        + f"\nor, if you mean to use this belief on {env_id}, pass allow_env_mismatch=True "
        "(`allow_env_mismatch: true` in an rl-zoo3 env_wrapper's BeliefObservation kwargs)"
    )


def resolve_belief(
    belief: Any,
    obs_dim: int,
    act_dim: int,
    horizon: int,
    device: str = "auto",
    env_id: str | None = None,
    allow_env_mismatch: bool = False,
    action_delay: int = 0,
) -> tuple[BeliefModel, th.device, str | None]:
    """The belief model for an env, from a model or a checkpoint path, checked to fit it.

    Returns ``(model in eval mode on its device, device, checkpoint path or None)``. A missing
    checkpoint raises ``FileNotFoundError`` with the commands that make it (for ``env_id``, and
    the belief kind the file name names, see :func:`belief_kind`). A belief pretrained on another
    env than ``env_id`` is refused unless ``allow_env_mismatch`` (see :func:`check_belief_env`), and
    one that reads rewards under an ``action_delay`` (see :func:`check_belief_action_delay`).
    """
    torch_device = th.device(("cuda" if th.cuda.is_available() else "cpu") if device == "auto" else device)
    path = str(belief) if isinstance(belief, (str, os.PathLike)) else None
    if path is not None:
        if not os.path.isfile(path):
            raise FileNotFoundError(
                f"no belief checkpoint at {path}. Make it (collecting takes about 10 minutes on one CPU core with the "
                "default budgets, see `sb3-dfbt collect --help`) with:\n"
                + pretrain_commands(env_id or "<base env id>", horizon, path, belief_kind(path) or "dfbt", action_delay)
            )
        belief = load_belief(path, obs_dim=obs_dim, act_dim=act_dim, min_horizon=horizon, device=torch_device)
    elif not isinstance(belief, BeliefModel):
        raise TypeError(f"belief must be a sb3_dfbt belief model or a checkpoint path, got {type(belief).__name__}")
    if (belief.obs_dim, belief.act_dim) != (obs_dim, act_dim):
        raise ValueError(
            f"the belief forecasts obs_dim={belief.obs_dim} from act_dim={belief.act_dim}, but the env has "
            f"obs_dim={obs_dim}, act_dim={act_dim}: pretrain a belief on data from this env"
        )
    if belief.horizon < horizon:
        raise ValueError(
            f"the belief's horizon {belief.horizon} is shorter than the env's window {horizon} (its largest "
            f"observation delay H plus its action delay κ): pretrain one with --horizon {horizon} or more"
        )
    check_belief_env(belief, env_id, horizon, path, allow_env_mismatch, action_delay)
    check_belief_action_delay(belief, action_delay, path)
    return belief.to(torch_device).eval(), torch_device, path


def check_belief_action_delay(belief: BeliefModel, action_delay: int, path: str | None = None) -> None:
    """Refuse a belief that reads rewards when the env has an action delay κ > 0.

    With κ > 0 the window's last κ rows are actions already chosen but not yet applied: their
    rewards have not happened, so those rows hold 0. A belief that reads rewards would take
    them as rewards of 0 and forecast the state the decision meets from rewards that never
    were (measured on Pendulum-v1 at U(1,16) with κ = 2: L1 0.79 from that state, against 0.05
    for a DFBT without reward tokens). A belief without reward tokens forecasts it from the
    actions alone.
    """
    if action_delay > 0 and belief.reads_rewards:
        name = f"the belief at {path}" if path else f"this {type(belief).__name__}"
        raise ValueError(
            f"{name} reads the window's rewards, but with action_delay={action_delay} the last {action_delay} "
            "rows are actions whose rewards have not happened yet, so its forecasts would be wrong. Use a belief "
            "without reward tokens: `sb3-dfbt pretrain ... --config use_rewards=false` (or DFBT(..., "
            "use_rewards=False))"
        )


def forecast_batch(
    belief: BeliefModel, x: dict[str, np.ndarray], device: th.device | str
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Belief states and forecasts 1..d_i for a batch of delayed observations (leading dim B).

    Forecast i of a causal belief does not depend on later rows, so the batch is forecast once
    at its longest delay and row i keeps its first d_i rows. With d_i = 0 the state is s_t itself.
    """
    delays = np.rint(np.asarray(x["delay"])[:, 0]).astype(int)
    states = np.asarray(x["observation"], dtype=np.float32).copy()
    forecasts = [np.zeros((0, belief.obs_dim), np.float32) for _ in delays]
    L = int(delays.max(initial=0))
    if L > 0:
        with th.inference_mode():
            t = {
                k: th.as_tensor(np.asarray(x[k]), dtype=th.float32, device=device)
                for k in ("observation", "actions", "rewards", "mask")
            }
            out = (
                belief.forecast(t["observation"], t["actions"][:, :L], t["rewards"][:, :L], t["mask"][:, :L])
                .cpu()
                .numpy()
            )
        for i, d in enumerate(delays):
            if d > 0:
                forecasts[i] = out[i, :d]
                states[i] = out[i, d - 1]
    return states, forecasts


class BeliefObservation(gym.Wrapper[np.ndarray, np.ndarray, DelayedObs, np.ndarray], gym.utils.RecordConstructorArgs):
    """Observe ŝ_t, the belief's forecast of the current state, instead of the delayed Dict x_t.

    ŝ_t is forecast number d_t + κ from x_t (the window's ``"delay"``: with an action delay κ, the
    state the agent's action will meet; s_t itself when that is 0), so the observation space
    is the base env's and any SB3 algorithm learns on it unchanged ("SAC on the DFBT belief").
    ``info["forecast"]`` holds forecasts 1..d_t + κ (shape (d_t + κ, obs_dim)) and
    ``info["delayed_observation"]`` holds x_t.

    :param env: a :class:`DelayedObservation` env (not flattened).
    :param belief: a belief model, or the path of a belief checkpoint.
    :param device: torch device for the belief, ``"auto"`` picks CUDA when available.
    :param allow_env_mismatch: use a belief whose checkpoint records another env than this one (its
        ``env_id`` metadata against the wrapped task's id, the base id of a delayed id such as
        ``Pendulum-Delay8-v1``). Off by default: such a belief is refused with a ``ValueError``
        that names both envs, since its forecasts follow the other env's dynamics even where the
        sizes match. Turn it on only when you mean it (a belief for a variant of the same task).
        A belief with no recorded env id, or an env without a spec, is never refused for this.

    Example:
        >>> import gymnasium as gym
        >>> from sb3_dfbt import BeliefObservation, DelayedObservation
        >>> from sb3_dfbt.belief import DFBT
        >>> env = BeliefObservation(DelayedObservation(gym.make("Pendulum-v1"), 4), DFBT(3, 1, horizon=8))
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, info["forecast"].shape
        ((3,), (0, 3))
        >>> obs, *_, info = env.step(env.action_space.sample())
        >>> info["forecast"].shape, info["delayed_observation"]["delay"]
        ((1, 3), array([1.], dtype=float32))
    """

    def __init__(self, env: gym.Env, belief: Any, device: str = "auto", *, allow_env_mismatch: bool = False) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, belief=belief, device=device, allow_env_mismatch=allow_env_mismatch, _disable_deepcopy=True
        )
        gym.Wrapper.__init__(self, env)
        delayed = _find_delay_wrapper(env)
        if not isinstance(env.observation_space, gym.spaces.Dict) or delayed.flatten:
            raise TypeError("BeliefObservation needs the Dict observation: build DelayedObservation with flatten=False")
        base_space = delayed.dict_observation_space["observation"]
        assert isinstance(base_space, gym.spaces.Box)  # DelayedObservation accepts only Box observation spaces
        if len(base_space.shape) != 1:
            raise TypeError(f"beliefs forecast flat state vectors; the observation space has shape {base_space.shape}")
        #: belief_path: the checkpoint the belief came from (None when a model object was given).
        self.belief, self.device, self.belief_path = resolve_belief(
            belief,
            base_space.shape[0],
            delayed.act_dim,
            delayed.window_length,
            device,
            env_id=base_env_id(env),
            allow_env_mismatch=allow_env_mismatch,
            action_delay=delayed.action_delay,
        )
        self.delayed_env = delayed
        self.observation_space = base_space

    def set_belief_weights(self, state_dict: dict[str, Any]) -> None:
        """Load weights into the belief (how an agent's saved belief reaches envs in other processes)."""
        self.belief.load_state_dict(state_dict)

    def forecast(self, x: dict[str, np.ndarray]) -> np.ndarray:
        """Forecasts 1..d_t of one delayed observation, as an array (d_t, obs_dim)."""
        return forecast_batch(self.belief, {k: np.asarray(v)[None] for k, v in x.items()}, self.device)[1][0]

    def _belief_state(self, x: dict[str, np.ndarray], info: dict[str, Any]) -> np.ndarray:
        forecasts = self.forecast(x)
        info["forecast"] = forecasts
        info["delayed_observation"] = x
        state = forecasts[-1] if len(forecasts) else x["observation"]
        return np.asarray(state, dtype=self.observation_space.dtype)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        x, info = self.env.reset(seed=seed, options=options)
        assert isinstance(x, dict)  # checked in __init__: the delay wrapper is not flattened
        return self._belief_state(x, info), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        x, reward, terminated, truncated, info = self.env.step(action)
        assert isinstance(x, dict)
        return self._belief_state(x, info), reward, terminated, truncated, info

"""The compared methods, built one way for the demo, the benchmarks and anyone's own study.

================================  =======================================================
method                            agent and the env it learns in
================================  =======================================================
``DFBT-SAC``                      :class:`~sb3_dfbt.DFBTSAC` (N = 8, the class's default ``actor_input``) on
                                  ``BeliefObservation`` (DFBT)
``DFBT-SAC (forecast)``           the same with ``actor_input="forecast"`` (the paper: the actor learns on
                                  forecast n from s_j's own window)
``DFBT-SAC (acted)``              the same with ``actor_input="acted"`` (the actor learns on the input the
                                  agent acted on at j + n)
``DFBT-SAC(1)``                   :class:`~sb3_dfbt.DFBTSAC` with N = 1 and ``actor_input="forecast"`` (the paper's)
``DFBT-SAC (fine-tuned)``         ``DFBT-SAC (forecast)`` with online belief fine-tuning (the paper's Table 4)
``A-SAC``                         SB3 SAC on ``DelayedObservation(flatten=True)``
``BPQL``                          :class:`~sb3_dfbt.BPQL` on the Dict ``DelayedObservation``
``ADRL``                          :class:`~sb3_dfbt.ADRL` (AD-SAC, N = 3, auxiliary delay 0) on the Dict
                                  ``DelayedObservation``
``SAC on recursive belief``       SB3 SAC on ``BeliefObservation`` with a recursive belief (the DATS-like MLP)
``SAC on GRU belief``             the same with the D-Dreamer-like ``RecurrentBelief``
``SAC on AR belief``              the same with the D-SAC-like ``AutoregressiveTransformer``
``SAC on DFBT belief``            SB3 SAC on ``BeliefObservation`` with the DFBT checkpoint DFBT-SAC uses
``SAC (no delay)``                SB3 SAC on the base env: the reference R_sac
================================  =======================================================

:func:`train_and_evaluate` also reports ``transitions_per_step``: the transitions an agent built on the
delay-free critic (DFBT-SAC, BPQL, ADRL) stored per env step (``n_transitions / num_timesteps``), ``None`` for
plain SAC.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np

METHODS = (
    "DFBT-SAC",
    "DFBT-SAC (forecast)",
    "DFBT-SAC (acted)",
    "DFBT-SAC(1)",
    "A-SAC",
    "BPQL",
    "ADRL",
    "SAC on recursive belief",
    "SAC on DFBT belief",
    "SAC (no delay)",
    "DFBT-SAC (fine-tuned)",
    "SAC on GRU belief",
    "SAC on AR belief",
)
NEEDS_BELIEF = {
    "DFBT-SAC": "dfbt",
    "DFBT-SAC (forecast)": "dfbt",
    "DFBT-SAC (acted)": "dfbt",
    "DFBT-SAC(1)": "dfbt",
    "SAC on recursive belief": "recursive",
    "SAC on DFBT belief": "dfbt",
    "DFBT-SAC (fine-tuned)": "dfbt",
    "SAC on GRU belief": "rnn",
    "SAC on AR belief": "ar",
}
#: DFBTSAC settings per method; ``actor_input`` is given only where the method names it.
DFBT_SAC_KWARGS: dict[str, dict[str, Any]] = {
    "DFBT-SAC": dict(n_steps=8),
    "DFBT-SAC (forecast)": dict(n_steps=8, actor_input="forecast"),
    "DFBT-SAC (acted)": dict(n_steps=8, actor_input="acted"),
    "DFBT-SAC(1)": dict(n_steps=1, actor_input="forecast"),  # the paper's DFBT-SAC(1): forecast 1 from s_j's window
    "DFBT-SAC (fine-tuned)": dict(n_steps=8, actor_input="forecast", belief_finetune=True),
}


def method_env(env_id: str, method: str, delay, beliefs: Mapping[str, Any] | None = None, arrival: str = "ordered",
               device: str = "cpu", horizon: int | None = None) -> gym.Env:
    """The env ``method`` learns and is scored in; ``beliefs`` maps the kinds of ``NEEDS_BELIEF``
    (``"dfbt"``, ``"recursive"``, ``"rnn"``, ``"ar"``) to checkpoints (run on ``device``).
    ``horizon`` is the delay window's length (default: the largest delay; see ``DelayedObservation``)."""
    from sb3_dfbt import BeliefObservation, DelayedObservation

    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {METHODS}")
    base = gym.make(env_id)
    if method == "SAC (no delay)":
        return base
    if method == "A-SAC":
        return DelayedObservation(base, delay, arrival=arrival, flatten=True, horizon=horizon)
    if method in ("BPQL", "ADRL"):
        return DelayedObservation(base, delay, arrival=arrival, horizon=horizon)
    kind = NEEDS_BELIEF[method]
    if not beliefs or kind not in beliefs:
        raise ValueError(f"{method} acts on a belief: pass beliefs={{{kind!r}: <checkpoint>}}")
    return BeliefObservation(DelayedObservation(base, delay, arrival=arrival, horizon=horizon), beliefs[kind], device=device)


def method_model(method: str, env: gym.Env, seed: int, **sac_kwargs: Any):
    """A fresh agent for ``method``, with the same SAC settings for every method."""
    from stable_baselines3 import SAC

    from sb3_dfbt import ADRL, BPQL, DFBTSAC

    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {METHODS}")
    if method in DFBT_SAC_KWARGS:
        return DFBTSAC("MlpPolicy", env, seed=seed, **{**DFBT_SAC_KWARGS[method], **sac_kwargs})
    if method == "BPQL":
        return BPQL("MlpPolicy", env, seed=seed, **sac_kwargs)
    if method == "ADRL":
        return ADRL("MlpPolicy", env, seed=seed, **sac_kwargs)
    return SAC("MlpPolicy", env, seed=seed, **sac_kwargs)


def train_and_evaluate(
    env_id: str,
    method: str,
    delay,
    seed: int,
    steps: int,
    *,
    beliefs: Mapping[str, str] | None = None,
    arrival: str = "ordered",
    eval_every: int = 2_000,
    curve_episodes: int = 3,
    episodes: int = 10,
    on_steps: Callable[[int], None] | None = None,
    sac_kwargs: Mapping[str, Any] | None = None,
    save_path: str | None = None,
) -> dict[str, Any]:
    """Train one agent with a learning curve, then score it on the evaluation seeds.

    Returns ``returns`` (final, deterministic, seeds ``EVAL_SEED_OFFSET``+), ``curve``
    (``(step, mean return)`` every ``eval_every`` steps, on other evaluation seeds),
    ``seconds_per_step`` (training wall time per env step, evaluations excluded) and
    ``transitions_per_step`` (replay transitions stored per env step by the delay-free
    critic's buffer, ``model.n_transitions / model.num_timesteps``; ``None`` for plain SAC).
    ``on_steps(n)`` is called as training advances by ``n`` steps (for a progress bar);
    with ``save_path`` the trained agent is saved there (an SB3 ``.zip``).
    """
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_dfbt.evaluation import EVAL_SEED_OFFSET, evaluate_returns

    model = method_model(method, method_env(env_id, method, delay, beliefs, arrival), seed, **dict(sac_kwargs or {}))
    # DFBT-SAC's evaluation env acts with the agent's own belief object, so fine-tuned weights are scored.
    own_belief = getattr(model, "belief", None)
    eval_beliefs = {**(beliefs or {}), "dfbt": own_belief} if own_belief is not None else beliefs
    eval_env = method_env(env_id, method, delay, eval_beliefs, arrival)
    curve: list[tuple[int, float]] = []
    seconds = [0.0]
    report_every = max(1, min(eval_every, 500))

    class Curve(BaseCallback):
        def _on_training_start(self) -> None:
            self.start = time.perf_counter()

        def _on_step(self) -> bool:
            if on_steps is not None and self.num_timesteps % report_every == 0:
                on_steps(report_every)
            if self.num_timesteps % eval_every == 0 and self.num_timesteps < steps:
                seconds[0] += time.perf_counter() - self.start
                curve.append((self.num_timesteps, float(np.mean(evaluate_returns(model, eval_env, curve_episodes, EVAL_SEED_OFFSET + 500)))))
                self.start = time.perf_counter()
            return True

        def _on_training_end(self) -> None:
            seconds[0] += time.perf_counter() - self.start
            if on_steps is not None and steps % report_every:
                on_steps(steps % report_every)

    model.learn(steps, callback=Curve())
    if save_path is not None:
        model.save(save_path)
    returns = evaluate_returns(model, eval_env, episodes, EVAL_SEED_OFFSET)
    curve.append((steps, float(np.mean(returns))))
    n_transitions = getattr(model, "n_transitions", None)
    per_step = None if n_transitions is None or not model.num_timesteps else int(n_transitions) / model.num_timesteps
    return dict(env_id=env_id, method=method, seed=seed, steps=steps, arrival=arrival, returns=returns, curve=curve,
                seconds_per_step=seconds[0] / steps, transitions_per_step=per_step)

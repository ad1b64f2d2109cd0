"""The compared methods, built one way for the demo, the benchmarks and anyone's own study.

==================================================  ====================================================================
method                                              agent and the env it learns in
==================================================  ====================================================================
``DFBT-SAC``                                        :class:`~sb3_dfbt.DFBTSAC` (N = 8, the class's default
                                                    ``actor_input``) on ``BeliefObservation`` (DFBT)
``DFBT-SAC (forecast)``                             the same with ``actor_input="forecast"`` (the paper: the actor
                                                    learns on forecast n from s_j's own window)
``DFBT-SAC (acted)``                                the same with ``actor_input="acted"`` (the actor learns on the input
                                                    the agent acted on at j + n)
``DFBT-SAC(1)``                                     :class:`~sb3_dfbt.DFBTSAC` with N = 1 and ``actor_input="forecast"``
                                                    (the paper's)
``DFBT-SAC(1) (acted)``                             :class:`~sb3_dfbt.DFBTSAC` with N = 1 and ``actor_input="acted"`` (a
                                                    1-step critic, the actor on the inputs it acts on)
``DFBT-SAC (mixture)``                              ``DFBT-SAC`` with ``n_step_correction="mixture"``: a row for each n'
                                                    = 1..n (the authors' code in effect)
``DFBT-SAC (retrace)``                              ``DFBT-SAC`` with ``n_step_correction="retrace"``: those rows
                                                    weighted by Π λ min(1, π/μ) of their intermediate actions
``DFBT-SAC (cut)``                                  ``DFBT-SAC`` with ``n_step_correction="cut"``: those rows dropped
                                                    once an intermediate action's π/μ is below ``cut_ratio``
``DFBT-SAC (retrace, acted)``                       ``DFBT-SAC (retrace)`` with ``actor_input="acted"``
``DFBT-SAC (mixture, acted)``                       ``DFBT-SAC (mixture)`` with ``actor_input="acted"`` (what the
                                                    Pendulum studies' best trials share, at the paper's N = 8)
``DFBT-SAC(1) (acted, policy delay 2)``             ``DFBT-SAC(1) (acted)`` with ``policy_delay=2``: the actor and α
                                                    update every second critic update (SB3's and TD3's way), so half as
                                                    often
``DFBT-SAC(1) (acted, policy delay 2, catch-up)``   the same with ``policy_delay_mode="catch_up"``: two actor updates
                                                    every second step, as the authors' code runs it
``DFBT-SAC (tuned, Pendulum Δ16)``                  the shipped ``Pendulum-Delay16-v1`` config (``PENDULUM_D16_TUNED``:
                                                    the Optuna study's winner, N = 12, mixture, acted, its own SAC
                                                    settings)
``DFBT-SAC (halfcheetah-d32 trial N)``              candidates from the HalfCheetah Δ32 study, trials 1, 18 and 8
                                                    (``HALFCHEETAH_D32_CANDIDATES``: the mixture, N = 16, 15 and 13,
                                                    their own SAC settings)
``DFBT-SAC (fine-tuned)``                           ``DFBT-SAC (forecast)`` with online belief fine-tuning (the paper's
                                                    Table 4)
``A-SAC``                                           SB3 SAC on ``DelayedObservation(flatten=True)``
``BPQL``                                            :class:`~sb3_dfbt.BPQL` on the Dict ``DelayedObservation``
``ADRL``                                            :class:`~sb3_dfbt.ADRL` (AD-SAC, N = 3, auxiliary delay 0) on the
                                                    Dict ``DelayedObservation``
``SAC on recursive belief``                         SB3 SAC on ``BeliefObservation`` with a recursive belief (the
                                                    DATS-like MLP)
``SAC on GRU belief``                               the same with the D-Dreamer-like ``RecurrentBelief``
``SAC on AR belief``                                the same with the D-SAC-like ``AutoregressiveTransformer``
``SAC on DFBT belief``                              SB3 SAC on ``BeliefObservation`` with the DFBT checkpoint DFBT-SAC
                                                    uses
``SAC (no delay)``                                  SB3 SAC on the base env: the reference R_sac
``SAC (no delay, 8-step)``                          SB3 SAC with ``n_steps=8`` (SB3's n-step replay buffer) on the base
                                                    env: DFBT-SAC's 8-step target alone, with no delay and no belief (a
                                                    diagnostic)
``SAC (no delay, 8-step mixture)``                  the same with the mixture correction (``MixtureNStepReplayBuffer``:
                                                    n' ~ U{1..8} per sampled row), DFBT-SAC's
                                                    ``n_step_correction="mixture"`` with no delay
``SAC (no delay, 8-step cut)``                      the mixture rows, each cut before the first intermediate action with
                                                    π/μ < 0.1 (``CutNStepSAC``): the ``"cut"`` correction with no delay
==================================================  ====================================================================

:func:`train_and_evaluate` also reports ``transitions_per_step`` (with ``dropped_transitions`` and the final
evaluation's ``stale_episodes`` beside it): the transitions an agent built on the
delay-free critic (DFBT-SAC, BPQL, ADRL) stored per env step (``n_transitions / num_timesteps``), ``None`` for
plain SAC. It is about 1 for the uncorrected target, and about the mean n for an ``n_step_correction`` (a row
per n' = 1..n).
"""

from __future__ import annotations

import copy
import functools
import inspect
import io
import json
import os
import shutil
import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal, TypeVar, cast

import gymnasium as gym
import numpy as np
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_dfbt.adrl import ADRL
from sb3_dfbt.bpql import BPQL
from sb3_dfbt.common.delay_free import DelayFreeCriticSAC
from sb3_dfbt.common.loading import load_agent_file
from sb3_dfbt.common.nstep_mixture import CutNStepSAC, MixtureNStepReplayBuffer
from sb3_dfbt.dfbt_sac import DFBTSAC
from sb3_dfbt.evaluation import EVAL_SEED_OFFSET, evaluate_episodes, evaluate_returns
from sb3_dfbt.files import LockHeldError, atomic_write, exclusive_lock, write_bytes_atomic, write_text_atomic
from sb3_dfbt.wrappers.belief import BeliefObservation
from sb3_dfbt.wrappers.delay import Arrival, DelayedObservation, DelaySpec

#: How a method's agent sees the delayed task: the base env (no delay), the flat or Dict ``DelayedObservation``,
#: or a ``BeliefObservation`` over it.
Observation = Literal["base", "flat", "dict", "belief"]
_TARGETS = {
    None: "uncorrected {n}-step target",
    "mixture": "mixture of the 1..n-step targets (N = {n})",
    "retrace": "1..n-step targets weighted by truncated π/μ (N = {n})",
    "cut": "1..n-step targets, cut where π/μ < 0.1 (N = {n})",
}


@dataclass(frozen=True)
class MethodSpec:
    """One compared method: its agent's class and settings, the env it learns in, what it learns on."""

    name: str
    #: The SB3 class of its agent (what loads its saved ``.zip``).
    cls: type[OffPolicyAlgorithm]
    observation: Observation
    #: The class's own settings (DFBTSAC's N, actor input and correction; SAC's ``n_steps``), under the caller's.
    kwargs: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    #: The belief kind it acts on (``"dfbt"``, ``"recursive"``, ``"rnn"``, ``"ar"``), for ``observation="belief"``.
    belief: str | None = None
    #: (what the actor learns on, what the critic learns on): a line each, for tables.
    inputs: tuple[str, str] = ("", "")
    #: One of DFBT-SAC's target and actor-input variants (issue #30), measured in studies of their own.
    target_variant: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "kwargs", MappingProxyType(dict(self.kwargs)))
        if (self.belief is not None) != (self.observation == "belief"):
            raise ValueError(f"{self.name}: a belief kind goes with observation='belief', and only with it")

    @property
    def no_delay(self) -> bool:
        """Whether it learns in the base env, with no delay (``method_env`` ignores the delay for it)."""
        return self.observation == "base"


def _dfbt_sac(name: str, *, target_variant: bool = False, **kwargs: Any) -> MethodSpec:
    """A DFBT-SAC method on the DFBT belief; its inputs line follows from N, the actor input and the correction."""
    n = kwargs.get("n_steps", 8)
    acted = kwargs.get("actor_input", DFBTSAC.actor_input) == "acted"
    actor = "the DFBT forecast it acted on" if acted else "forecast n of s_j's own window (DFBT)"
    target = "1-step target" if n == 1 else _TARGETS[kwargs.get("n_step_correction")].format(n=n)
    inputs = (actor, f"delivered states s_j, {target}")
    return MethodSpec(name, DFBTSAC, "belief", kwargs, "dfbt", inputs, target_variant)


def _sac_on_belief(name: str, belief: str, forecast: str) -> MethodSpec:
    return MethodSpec(name, SAC, "belief", belief=belief, inputs=(forecast, "the same forecast, 1-step target"))


#: ``hyperparams/dfbt_sac.yml``'s ``Pendulum-Delay16-v1`` entry as DFBTSAC arguments (a test keeps the two equal):
#: the winner of the Optuna study ``benchmarks/results/tuning/pendulum-d16``, checked on 5 unseen seeds there.
PENDULUM_D16_TUNED: Mapping[str, Any] = MappingProxyType(
    {
        "learning_rate": 0.001308159342262921,
        "actor_learning_rate": 0.0005539717370920638,
        "gamma": 0.9733822187731392,
        "batch_size": 1024,
        "tau": 0.03000008812598715,
        "train_freq": 7,
        "gradient_steps": 7,
        "policy_delay": 2,
        "n_steps": 12,
        "n_step_correction": "mixture",
        "actor_input": "acted",
        "policy_kwargs": {"net_arch": [400, 300]},
    }
)
#: Candidates from the ``halfcheetah-d32`` Optuna study (benchmarks/tuning.py, 25k env steps per trial), by trial,
#: as DFBTSAC arguments: ``hyperparams/dfbt_sac.yml``'s MuJoCo entry with the trial's parameters over it, exactly as
#: rl-zoo3 ran it (a test keeps them equal to the committed journal). Checked at the paper matrix's 50k: nothing
#: ships from 25k. Trial 18 scored 1348, trial 1 1185 and trial 8 1034, against the shipped config's 484; trial 8's
#: small network trains about 10× faster. In the order the paper matrix runs them: the cheapest first.
HALFCHEETAH_D32_CANDIDATES: Mapping[int, Mapping[str, Any]] = MappingProxyType(
    {
        8: MappingProxyType(
            {
                "learning_rate": 0.00043209375269405626,
                "actor_learning_rate": 0.0002148838052497101,
                "gamma": 0.9967325550385746,
                "batch_size": 128,
                "tau": 0.07061308006443641,
                "train_freq": 6,
                "gradient_steps": 6,
                "policy_delay": 3,
                "policy_delay_mode": "catch_up",
                "buffer_size": 1_000_000,
                "learning_starts": 5000,
                "n_steps": 13,
                "n_step_correction": "mixture",
                "actor_input": "forecast",
                "policy_kwargs": {"net_arch": [64, 64]},
            }
        ),
        1: MappingProxyType(
            {
                "learning_rate": 0.0002437679519894711,
                "actor_learning_rate": 2.9792428677807744e-05,
                "gamma": 0.9977118863315245,
                "batch_size": 512,
                "tau": 0.006401079286161535,
                "train_freq": 6,
                "gradient_steps": 6,
                "policy_delay": 1,
                "policy_delay_mode": "catch_up",
                "buffer_size": 1_000_000,
                "learning_starts": 5000,
                "n_steps": 16,
                "n_step_correction": "mixture",
                "actor_input": "forecast",
                "policy_kwargs": {"net_arch": [400, 300]},
            }
        ),
        18: MappingProxyType(
            {
                "learning_rate": 0.00024279308138655298,
                "actor_learning_rate": 2.46370248883468e-05,
                "gamma": 0.994095347299329,
                "batch_size": 512,
                "tau": 0.00818017764522113,
                "train_freq": 7,
                "gradient_steps": 7,
                "policy_delay": 2,
                "policy_delay_mode": "catch_up",
                "buffer_size": 1_000_000,
                "learning_starts": 5000,
                "n_steps": 15,
                "n_step_correction": "mixture",
                "actor_input": "forecast",
                "policy_kwargs": {"net_arch": [400, 300]},
            }
        ),
    }
)


def study_candidate(trial: int) -> str:
    """The method name of the ``halfcheetah-d32`` study's candidate ``trial``."""
    return f"DFBT-SAC (halfcheetah-d32 trial {trial})"


_AUGMENTED = "the augmented state x_t (flattened)"
_TRUE_STATE = "the true state s_t (no delay)"
#: Every method, in the order of ``METHODS``. ``actor_input`` is given only where the method names it.
METHOD_SPECS: Mapping[str, MethodSpec] = MappingProxyType(
    {
        spec.name: spec
        for spec in (
            _dfbt_sac("DFBT-SAC", n_steps=8),
            _dfbt_sac("DFBT-SAC (forecast)", n_steps=8, actor_input="forecast"),
            _dfbt_sac("DFBT-SAC (acted)", n_steps=8, actor_input="acted"),
            # the paper's DFBT-SAC(1): forecast 1 from s_j's window
            _dfbt_sac("DFBT-SAC(1)", n_steps=1, actor_input="forecast"),
            MethodSpec("A-SAC", SAC, "flat", inputs=(_AUGMENTED, "the same x_t, 1-step target")),
            MethodSpec("BPQL", BPQL, "dict", inputs=(_AUGMENTED, "delivered states s_j, 1-step target")),
            MethodSpec(
                "ADRL",
                ADRL,
                "dict",
                inputs=(_AUGMENTED, "delivered states s_j, 3-step target with an auxiliary actor"),
            ),
            _sac_on_belief("SAC on recursive belief", "recursive", "the MLP belief's forecast of s_t"),
            _sac_on_belief("SAC on DFBT belief", "dfbt", "the DFBT forecast of s_t"),
            MethodSpec("SAC (no delay)", SAC, "base", inputs=(_TRUE_STATE, "the true state, 1-step target")),
            _dfbt_sac("DFBT-SAC (fine-tuned)", n_steps=8, actor_input="forecast", belief_finetune=True),
            _sac_on_belief("SAC on GRU belief", "rnn", "the GRU belief's forecast of s_t"),
            _sac_on_belief("SAC on AR belief", "ar", "the AR belief's forecast of s_t"),
            # SB3's own n-step target: rewards summed over 8 behaviour steps, γ^8 on the bootstrap, as DFBT-SAC's.
            MethodSpec(
                "SAC (no delay, 8-step)",
                SAC,
                "base",
                {"n_steps": 8},
                inputs=(_TRUE_STATE, "the true state, uncorrected 8-step target"),
            ),
            _dfbt_sac("DFBT-SAC(1) (acted)", n_steps=1, actor_input="acted", target_variant=True),
            _dfbt_sac("DFBT-SAC (mixture)", n_steps=8, n_step_correction="mixture", target_variant=True),
            _dfbt_sac("DFBT-SAC (retrace)", n_steps=8, n_step_correction="retrace", target_variant=True),
            _dfbt_sac("DFBT-SAC (cut)", n_steps=8, n_step_correction="cut", target_variant=True),
            _dfbt_sac(
                "DFBT-SAC (retrace, acted)",
                n_steps=8,
                actor_input="acted",
                n_step_correction="retrace",
                target_variant=True,
            ),
            _dfbt_sac(
                "DFBT-SAC (mixture, acted)",
                n_steps=8,
                actor_input="acted",
                n_step_correction="mixture",
                target_variant=True,
            ),
            # policy_delay 2 as SB3 runs it (the actor gets half the critic's updates) and as the authors' code does.
            _dfbt_sac("DFBT-SAC(1) (acted, policy delay 2)", n_steps=1, actor_input="acted", policy_delay=2),
            _dfbt_sac(
                "DFBT-SAC(1) (acted, policy delay 2, catch-up)",
                n_steps=1,
                actor_input="acted",
                policy_delay=2,
                policy_delay_mode="catch_up",
            ),
            # Not a variant of the shared SAC settings: the tuned config brings its own (the demo runs it).
            _dfbt_sac("DFBT-SAC (tuned, Pendulum Δ16)", **PENDULUM_D16_TUNED),
            *(_dfbt_sac(study_candidate(n), **kwargs) for n, kwargs in HALFCHEETAH_D32_CANDIDATES.items()),
            # The mixture correction of DFBT-SAC's target, with no delay and no belief (issue #30's diagnostic).
            MethodSpec(
                "SAC (no delay, 8-step mixture)",
                SAC,
                "base",
                {"replay_buffer_class": MixtureNStepReplayBuffer, "replay_buffer_kwargs": {"n_steps": 8}},
                inputs=(_TRUE_STATE, "the true state, mixture of the 1..8-step targets"),
            ),
            # ... and each row cut where the current policy has become unlikely to take a behaviour action.
            MethodSpec(
                "SAC (no delay, 8-step cut)",
                CutNStepSAC,
                "base",
                {"n_steps": 8, "cut_ratio": 0.1},
                inputs=(_TRUE_STATE, "the true state, 1..8-step targets cut where π/μ < 0.1"),
            ),
        )
    }
)

# Views of METHOD_SPECS, by the names the benchmarks and tests import.
METHODS = tuple(METHOD_SPECS)
#: The variants of DFBT-SAC's target and actor input (issue #30), measured in studies of their own.
TARGET_VARIANTS = tuple(name for name, spec in METHOD_SPECS.items() if spec.target_variant)
#: The methods that learn in the base env, with no delay (``method_env`` ignores the delay for them).
NO_DELAY = tuple(name for name, spec in METHOD_SPECS.items() if spec.no_delay)
#: SB3 SAC settings per plain-SAC method, where it has any.
SAC_METHOD_KWARGS: dict[str, dict[str, Any]] = {
    name: dict(spec.kwargs) for name, spec in METHOD_SPECS.items() if spec.cls is SAC and spec.kwargs
}
#: The belief kind of each method that acts on a belief.
NEEDS_BELIEF = {name: spec.belief for name, spec in METHOD_SPECS.items() if spec.belief is not None}
#: DFBTSAC settings per method; ``actor_input`` is given only where the method names it.
DFBT_SAC_KWARGS: dict[str, dict[str, Any]] = {
    name: dict(spec.kwargs) for name, spec in METHOD_SPECS.items() if spec.cls is DFBTSAC
}


def method_spec(method: str) -> MethodSpec:
    """The registry's entry for ``method`` (``ValueError`` for a name it does not know)."""
    if method not in METHOD_SPECS:
        raise ValueError(f"unknown method {method!r}; choose from {METHODS}")
    return METHOD_SPECS[method]


def method_env(
    env_id: str,
    method: str,
    delay: DelaySpec,
    beliefs: Mapping[str, Any] | None = None,
    arrival: Arrival = "ordered",
    device: str = "cpu",
    horizon: int | None = None,
    *,
    loss: float = 0.0,
    action_delay: int = 0,
) -> gym.Env:
    """The env ``method`` learns and is scored in; ``beliefs`` maps the kinds of ``NEEDS_BELIEF``
    (``"dfbt"``, ``"recursive"``, ``"rnn"``, ``"ar"``) to checkpoints (run on ``device``).
    ``horizon`` is the delay window's length (default: the largest delay; see ``DelayedObservation``);
    ``delay`` may be any delay process (or its JSON form), and ``loss`` and ``action_delay`` go to the wrapper."""
    spec = method_spec(method)
    base = gym.make(env_id)
    if spec.observation == "base":
        return base
    delayed = functools.partial(
        DelayedObservation, base, delay, arrival=arrival, horizon=horizon, loss=loss, action_delay=action_delay
    )
    if spec.observation in ("flat", "dict"):
        return delayed(flatten=spec.observation == "flat")
    kind = spec.belief
    assert kind is not None  # MethodSpec checks that a belief method names its kind
    if not beliefs or kind not in beliefs:
        raise ValueError(f"{method} acts on a belief: pass beliefs={{{kind!r}: <checkpoint>}}")
    return BeliefObservation(delayed(), beliefs[kind], device=device)


def method_model(method: str, env: gym.Env, seed: int, **sac_kwargs: Any) -> OffPolicyAlgorithm:
    """A fresh agent for ``method``, with the same SAC settings for every method."""
    spec = method_spec(method)
    kwargs = {**copy.deepcopy(dict(spec.kwargs)), **sac_kwargs}  # SB3 writes into policy_kwargs: never the spec's
    if kwargs.get("replay_buffer_class") is MixtureNStepReplayBuffer:
        # SB3 hands its own n-step buffer the agent's gamma; a custom one gets it here, so the two never differ.
        buffer_kwargs = {"n_steps": 8, **kwargs.get("replay_buffer_kwargs", {})}
        gamma = kwargs.get("gamma", inspect.signature(spec.cls).parameters["gamma"].default)
        kwargs["replay_buffer_kwargs"] = {**buffer_kwargs, "gamma": gamma}
    return spec.cls("MlpPolicy", env, seed=seed, **kwargs)


def method_inputs(method: str) -> tuple[str, str]:
    """(what ``method``'s actor learns on, what its critic learns on): a line each, for tables.

    >>> method_inputs("DFBT-SAC(1) (acted)")
    ('the DFBT forecast it acted on', 'delivered states s_j, 1-step target')
    """
    return method_spec(method).inputs


def method_class(method: str) -> type[OffPolicyAlgorithm]:
    """The SB3 class of ``method``'s agent (what loads its saved ``.zip``)."""
    return method_spec(method).cls


def load_agent(method: str, path: str | Path, env: gym.Env | None = None) -> OffPolicyAlgorithm:
    """``method``'s agent saved at ``path`` (an SB3 ``.zip``), on the CPU, with ``env`` if given."""
    return load_agent_file(method_class(method), path, env=env, device="cpu")


def _save_buffer(model: OffPolicyAlgorithm, path: Path) -> None:
    """The replay buffer as plain arrays (never a pickle): our algorithms' own format, or SB3's ReplayBuffer rows."""
    if isinstance(model, DelayFreeCriticSAC):
        model.save_replay_buffer(path)
        return
    buf = model.replay_buffer
    assert buf is not None, "the agent has no replay buffer yet"
    size = buf.size()
    if buf.optimize_memory_usage or buf.n_envs != 1:
        raise ValueError("segments support SB3 replay buffers with one env and optimize_memory_usage=False")
    out = io.BytesIO()
    arrays = SB3_BUFFER_ARRAYS + getattr(buf, "extra_arrays", ())  # e.g. the cut buffer's behaviour log μ
    np.savez(out, pos=np.array([buf.pos, int(buf.full)]), **{k: getattr(buf, k)[:size] for k in arrays})
    write_bytes_atomic(path, out.getvalue())


def _load_buffer(model: OffPolicyAlgorithm, path: Path) -> None:
    if isinstance(model, DelayFreeCriticSAC):
        model.load_replay_buffer(path)
        return
    buf = model.replay_buffer
    assert buf is not None, "the agent has no replay buffer yet"
    with np.load(path, allow_pickle=False) as data:
        for key in SB3_BUFFER_ARRAYS + getattr(buf, "extra_arrays", ()):
            rows = data[key]
            getattr(buf, key)[: len(rows)] = rows
        buf.pos, buf.full = int(data["pos"][0]), bool(data["pos"][1])


SB3_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


# -- one process per run: the segment folder's lock ------------------------------------------------------
#: Raised when another process trains the run of a segment folder: its lock, ``<folder>.lock`` beside the
#: folder (:func:`sb3_dfbt.files.exclusive_lock`), names the holder's host and PID.
SegmentBusyError = LockHeldError

_Fn = TypeVar("_Fn", bound=Callable[..., Any])


def _holding_segment_lock(fn: _Fn) -> _Fn:
    """Run ``fn`` holding the lock of its ``resume_dir`` (when one is given), so two processes never train one run."""

    @functools.wraps(fn)
    def locked(*args: Any, resume_dir: str | os.PathLike | None = None, **kwargs: Any) -> Any:
        if resume_dir is None:
            return fn(*args, **kwargs)
        with exclusive_lock(Path(resume_dir), what="the run whose segments are in"):
            return fn(*args, resume_dir=resume_dir, **kwargs)

    return cast(_Fn, locked)


@_holding_segment_lock
def train_and_evaluate(
    env_id: str,
    method: str,
    delay: DelaySpec,
    seed: int,
    steps: int,
    *,
    beliefs: Mapping[str, str] | None = None,
    arrival: Arrival = "ordered",
    eval_every: int = 2_000,
    curve_episodes: int = 3,
    episodes: int = 10,
    on_steps: Callable[[int], None] | None = None,
    sac_kwargs: Mapping[str, Any] | None = None,
    save_path: str | None = None,
    resume_dir: str | os.PathLike | None = None,
    segment: int | None = None,
    loss: float = 0.0,
    action_delay: int = 0,
) -> dict[str, Any]:
    """Train one agent with a learning curve, then score it on the evaluation seeds.

    ``delay`` is anything ``DelayedObservation`` takes (give a delay process as its JSON form, e.g.
    ``{"gamma": {"mean": 8, "shape": 2, "max": 32}}``, so the saved settings compare equal); ``loss``
    and ``action_delay`` go to the wrapper too, and are recorded in the settings and the result when set.

    Returns ``returns`` (final, deterministic, seeds ``EVAL_SEED_OFFSET``+), ``curve``
    (``(step, mean return)`` every ``eval_every`` steps, on other evaluation seeds),
    ``seconds_per_step`` (training wall time per env step, evaluations excluded) and
    ``transitions_per_step`` (replay transitions stored per env step by the delay-free
    critic's buffer, ``model.n_transitions / model.num_timesteps``; ``None`` for plain SAC),
    ``dropped_transitions`` (``model.n_dropped_transitions``: rows dropped because every
    bootstrap state was lost; ``None`` for plain SAC) and ``stale_episodes`` (final evaluation
    episodes the delay wrapper's watchdog truncated, ``info["stale"]``). Read a saved result
    with :func:`result_counts`, which gives older results without these keys 0 / ``None``.
    ``on_steps(n)`` is called as training advances by ``n`` steps (for a progress bar);
    with ``save_path`` the trained agent is saved there (an SB3 ``.zip``).

    With ``resume_dir``, the run is saved there every ``segment`` env steps (the agent, its
    replay buffer as plain arrays, and the curve and time so far; ``state.json`` is written
    last, so a kill at any point leaves the previous segment whole). A call that finds a saved
    segment goes on from it, in a fresh episode: the interrupted episode's last steps are
    lost, as in any SB3 resume. In one process, segments change nothing: ``learn()`` simply
    goes on where it stopped. A segment records the arguments that decide the run's result, and
    one saved by a run with other arguments is refused (``read_segment``). Two processes never
    train one run: ``resume_dir`` is locked while the run trains (``<resume_dir>.lock``: host,
    PID, start time), and a second call raises :class:`SegmentBusyError`, naming the holder, before
    it reads or writes anything there. A lock left by a dead process of this host is taken over.
    """
    if segment is not None and (not isinstance(segment, int) or segment < 1):
        raise ValueError(f"segment={segment!r} must be an int >= 1 (env steps between saved segments)")
    folder = None if resume_dir is None else Path(resume_dir)
    settings = run_settings(
        env_id=env_id,
        method=method,
        delay=delay,
        seed=seed,
        steps=steps,
        arrival=arrival,
        eval_every=eval_every,
        curve_episodes=curve_episodes,
        episodes=episodes,
        sac_kwargs=dict(sac_kwargs or {}),
        beliefs={kind: Path(path).name for kind, path in (beliefs or {}).items()},
        **(realistic := {k: v for k, v in dict[str, Any](loss=loss, action_delay=action_delay).items() if v}),
    )
    state = read_segment(folder, settings)
    env = method_env(env_id, method, delay, beliefs=beliefs, arrival=arrival, loss=loss, action_delay=action_delay)
    model = _fresh_or_resumed(method, env, seed, sac_kwargs, folder, state)
    # DFBT-SAC's evaluation env acts with the agent's own belief object, so fine-tuned weights are scored.
    own_belief = getattr(model, "belief", None)
    eval_beliefs = {**(beliefs or {}), "dfbt": own_belief} if own_belief is not None else beliefs
    eval_env = method_env(env_id, method, delay, eval_beliefs, arrival, loss=loss, action_delay=action_delay)
    curve = LearningCurve(
        eval_env,
        steps=steps,
        eval_every=eval_every,
        episodes=curve_episodes,
        on_steps=on_steps,
        points=[(int(s), float(r)) for s, r in state["curve"]] if state else [],
        seconds=state["seconds"] if state else 0.0,
    )
    while model.num_timesteps < steps:
        model.learn(min(segment or steps, steps - model.num_timesteps), callback=curve, reset_num_timesteps=False)
        if folder is not None and model.num_timesteps < steps:
            save_segment(model, folder, curve.points, curve.seconds, settings)
    if save_path is not None:
        model.save(save_path)
    scores = evaluate_episodes(model, eval_env, episodes, EVAL_SEED_OFFSET)
    returns = scores.returns
    curve.points.append((steps, float(np.mean(returns))))
    if folder is not None:
        shutil.rmtree(folder, ignore_errors=True)  # finished: the segments are not needed any more
    return dict(
        env_id=env_id,
        method=method,
        seed=seed,
        steps=steps,
        arrival=arrival,
        returns=returns,
        curve=curve.points,
        seconds_per_step=curve.seconds / steps,
        **buffer_counts(model),
        stale_episodes=scores.stale_episodes,
        resumed_from=state["steps_done"] if state else None,
        **realistic,
    )


def _fresh_or_resumed(
    method: str,
    env: gym.Env,
    seed: int,
    sac_kwargs: Mapping[str, Any] | None,
    folder: Path | None,
    state: dict[str, Any] | None,
) -> OffPolicyAlgorithm:
    """A new agent, or the one (and its replay buffer) of the saved segment ``state`` in ``folder``."""
    if state is None or folder is None:
        return method_model(method, env, seed, **dict(sac_kwargs or {}))
    model = load_agent(method, folder / state["agent"], env=env)
    _load_buffer(model, folder / state["buffer"])
    return model


def buffer_counts(model: OffPolicyAlgorithm) -> dict[str, Any]:
    """``transitions_per_step`` and ``dropped_transitions`` of a delay-free critic's agent (``None`` for others)."""
    n_transitions = getattr(model, "n_transitions", None)
    per_step = None if n_transitions is None or not model.num_timesteps else int(n_transitions) / model.num_timesteps
    dropped = getattr(model, "n_dropped_transitions", None)
    return {"transitions_per_step": per_step, "dropped_transitions": None if dropped is None else int(dropped)}


def result_counts(run: Mapping[str, Any]) -> dict[str, Any]:
    """A saved :func:`train_and_evaluate` result's counts, old results included.

    Results written before lost states and the watchdog existed have no ``stale_episodes`` (none
    could go stale: 0) and no ``dropped_transitions`` (unknown: ``None``); neither had lost states.

    Example:
        >>> result_counts({"transitions_per_step": 1.0})
        {'transitions_per_step': 1.0, 'dropped_transitions': None, 'stale_episodes': 0}
    """
    return {
        "transitions_per_step": run.get("transitions_per_step"),
        "dropped_transitions": run.get("dropped_transitions"),
        "stale_episodes": int(run.get("stale_episodes") or 0),
    }


class LearningCurve(BaseCallback):
    """Mean return every ``eval_every`` steps (on evaluation seeds of its own) and the training time.

    One callback serves every ``learn()`` segment of a run: ``points`` and ``seconds`` grow
    across them (evaluations excluded from the time). ``on_steps(n)`` reports progress.
    """

    def __init__(
        self,
        eval_env: gym.Env,
        *,
        steps: int,
        eval_every: int,
        episodes: int,
        on_steps: Callable[[int], None] | None,
        points: list[tuple[int, float]],
        seconds: float,
    ) -> None:
        super().__init__()
        self.eval_env, self.steps, self.eval_every, self.episodes = eval_env, steps, eval_every, episodes
        self.on_steps, self.points, self.seconds = on_steps, points, seconds
        self.report_every = max(1, min(eval_every, 500))
        self.start = time.perf_counter()

    def _on_training_start(self) -> None:
        self.start = time.perf_counter()

    def _on_step(self) -> bool:
        if self.on_steps is not None and self.num_timesteps % self.report_every == 0:
            self.on_steps(self.report_every)
        if self.num_timesteps % self.eval_every == 0 and self.num_timesteps < self.steps:
            self.seconds += time.perf_counter() - self.start
            returns = evaluate_returns(self.model, self.eval_env, self.episodes, EVAL_SEED_OFFSET + 500)
            self.points.append((self.num_timesteps, float(np.mean(returns))))
            self.start = time.perf_counter()
        return True

    def _on_training_end(self) -> None:
        self.seconds += time.perf_counter() - self.start
        if self.on_steps is not None and self.num_timesteps >= self.steps and self.steps % self.report_every:
            self.on_steps(self.steps % self.report_every)


def run_settings(**settings: Any) -> dict[str, Any]:
    """The run's arguments as JSON gives them back (tuples become lists), so a saved copy compares equal.

    A function or class (a learning-rate schedule, an activation) is kept by its qualified name, not
    its ``repr``, whose memory address would differ in every process and refuse every resume.
    """
    return json.loads(json.dumps(settings, default=_by_name))


def _by_name(value: Any) -> str:
    name = getattr(value, "__qualname__", None)
    return repr(value) if name is None else f"{getattr(value, '__module__', '')}.{name}"


def read_segment(folder: Path | None, settings: Mapping[str, Any] | None = None) -> dict[str, Any] | None:
    """The last saved segment of a run (``state.json``), or None when there is none.

    With ``settings``, a segment saved by a run with other settings is refused (the error names
    each that differs); one saved before segments recorded their settings resumes with a warning.
    """
    if folder is None or not (folder / "state.json").is_file():
        return None
    state = json.loads((folder / "state.json").read_text())
    if settings is None:
        return state
    saved = state.get("settings")
    if saved is None:
        warnings.warn(
            f"the segment in {folder} does not record the settings of the run that saved it (an older "
            "sb3-dfbt wrote it); it is resumed as this run. Delete the folder to start the run over instead.",
            stacklevel=3,
        )
        return state
    differ = [f"{k}: saved {saved.get(k)!r}, now {v!r}" for k, v in settings.items() if saved.get(k) != v]
    differ += [f"{k}: saved {saved[k]!r}, now not given" for k in saved if k not in settings]
    if differ:
        raise ValueError(
            f"the segment in {folder} was saved by a run with other settings ({'; '.join(differ)}). "
            "Run with the saved settings to resume it, or delete the folder to start this run over."
        )
    return state


def save_segment(
    model: OffPolicyAlgorithm,
    folder: Path,
    curve: list[tuple[int, float]],
    seconds: float,
    settings: Mapping[str, Any] | None = None,
) -> None:
    """Save the run so far: the agent, its buffer, then ``state.json`` last (a kill leaves the previous one whole).

    ``settings`` (from ``run_settings``) are recorded, so that a later run with others is refused.
    """
    folder.mkdir(parents=True, exist_ok=True)
    done = model.num_timesteps
    agent, buffer = f"agent-{done}.zip", f"buffer-{done}.pkl"
    with atomic_write(folder / agent) as tmp:
        model.save(tmp)
    _save_buffer(model, folder / buffer)
    state = dict(steps_done=done, agent=agent, buffer=buffer, curve=curve, seconds=seconds, settings=settings)
    write_text_atomic(folder / "state.json", json.dumps(state))
    for old in folder.glob("*-*.*"):  # earlier segments, now superseded
        if old.name not in (agent, buffer):
            old.unlink(missing_ok=True)

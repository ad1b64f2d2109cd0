"""Causal multi-step transitions from a stream of delayed observations (one env).

The critic of DFBT-SAC and BPQL learns on *delivered* states, so its transitions can only be
built from what the delay wrapper has delivered. **Every delivered index j gives exactly one
transition**: the freshest state of its step, a state that arrived together with (or after) a
fresher one, and, at the episode's end, each state still pending. For s_j delivered at t_j
(latency t_j − j):

    n = min(N, t_j − j)          (n = 1 when the latency is 0, as for s_0 at reset)
    (s_j, a_j, Σ_{i<n} γ^i r_{j+i}, γ^n, done, s_{j+n}, u_{j+n})

The transition is emitted once s_{j+n} has been delivered too. ``done`` is True only when the
episode terminated at j + n (truncation is not termination). u_{j+n} is what the actor
learns on for the state s_{j+n}:

- ``actor_input="forecast"``: forecast n from s_j's own window (s_j and a_j..a_{j+n-1},
  r_j..r_{j+n-1}, all known at t_j). For the freshest state this is forecast n of x_t, which
  the env already computed (``info["forecast"]``); for the others the builder asks for a
  belief call (:class:`ForecastRequest`) that the algorithm batches over every state and env
  of the step.
- ``actor_input="acted"``: the input the agent acted on at time j + n.

At the end, pending states are delivered at T: their latency is at least T − j, so n =
min(N, T − j), and never more than the horizon H (only pending states of independent arrival
can be older than H; the cap keeps their forecast inside the belief's window). Over an
episode of T steps the indices 0..T−1 give exactly T transitions. Nothing here reads
simulator ground truth.

``n_step_correction`` (:data:`N_STEP_CORRECTIONS`) changes which rows a delivered s_j gives:

- ``None`` (the paper's uncorrected sums): the one row above, with n = min(N, t_j − j).
- ``"mixture"``, ``"retrace"``, ``"cut"``: one row for **each** n' = 1..n (n as above), the
  authors' published code in effect. Row n' is the tuple above with n' for n:

      (s_j, a_j, Σ_{i<n'} γ^i r_{j+i}, γ^{n'}, done at j + n', s_{j+n'}, u_{j+n'})

  and is emitted once s_{j+n'} has been delivered (each row its own bootstrap state, so the
  rows stay causal); u_{j+n'} is forecast n' from s_j's window or the input acted on at
  j + n'. Rows never cross the episode's end (j + n' ≤ T). Over an episode s_j gives n_j
  rows, so the episode gives Σ_j n_j rows in all (``n_transitions`` counts rows).
- ``"retrace"`` and ``"cut"`` also carry, per row, the intermediate actions a_{j+i}, the inputs
  v_{j+i} the agent acted on and the behaviour log-probabilities log μ(a_{j+i}|v_{j+i}) stored
  when each action was taken, i = 1..n'−1: the algorithm weighs the row's critic loss with
  them (``DelayFreeCriticSAC.critic_row_weights``).

Realistic delays (DESIGN "Realistic delays"): lost observations and action delays.

- **Loss.** A lost state is never delivered; the wrapper declares it in ``info["lost_indices"]``
  (at the first step t > index + H, and at the episode's end every lost state not declared
  yet), so over an episode arrived + pending + lost = 0..T, each once. A lost s_j starts no
  row. A row waits until its bootstrap s_{j+n} is delivered or declared lost (the builder
  knows it only then: causal). If s_{j+n} is lost, the row falls back to the largest n' < n
  whose s_{j+n'} is delivered, waiting while s_{j+n'} is still undecided (independent arrival
  can deliver it as late as the end):

      (s_j, a_j, Σ_{i<n'} γ^i r_{j+i}, γ^{n'}, done at j + n', s_{j+n'}, u_{j+n'})

  with u_{j+n'} forecast n' of s_j's window (or the acted input for j + n'). When every
  s_{j+1..j+n} is lost the transition is dropped and counted (:attr:`~DelayedTransitionBuilder.n_dropped`).
  With an ``n_step_correction`` each row n' is its own target: a row whose s_{j+n'} is lost is
  not emitted (its shorter fallbacks are rows of their own already) and counts as dropped.
  One exception, for both: a terminal s_T is never bootstrapped on (target R; the actor and α
  losses are masked by 1 − done), so a row reaching a *terminated* episode's end is kept with
  done = True even when s_T was lost; its ``next_observation`` is then s_j, a placeholder that
  the (1 − done) masks ignore. A truncated (or stale, ``info["stale"]``) end is a truncation.
- **Action delay κ** (``info["action_delay"]``, constant over an episode): the env applies at t
  the action chosen at t − κ (``initial_action`` for t < κ), and r_t follows s_t and the applied
  a_t. ``record`` takes a_t *as applied* (``action``, ``env_action``) and the action chosen at t
  (``chosen_action``, with its ``behaviour_log_prob``), so rows, forecast windows and
  intermediate steps are built from applied actions, and the decision behind the applied
  a_m is the one at time m − κ:

      "acted":           u_{j+n} = v_{j+n−κ}, the input the agent chose a_{j+n} on
                         (v_0 where j + n < κ: no decision landed there, initial_action did)
      "retrace"/"cut":   intermediate step i: a_{j+i} = c_{j+i−κ} (the chosen action),
                         v_{j+i−κ}, log μ(c_{j+i−κ}|v_{j+i−κ});
                         an initial action (j + i < κ) was applied under every policy, so it is
                         left out of the product (its mask entry is 0: weight factor 1)

  ``"forecast"`` needs no shift: the agent acts on ŝ_{t+κ}, the state its decision meets, and
  u_{j+n} = ŝ_{j+n} pairs the input with the state the same way. s_0's row keeps a_0 =
  initial_action when κ > 0: a real applied action.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch as th

from sb3_dfbt.belief.base import BeliefModel
from sb3_dfbt.wrappers.belief import forecast_batch

ActorInput = Literal["forecast", "acted"]
ACTOR_INPUTS: tuple[str, ...] = ("forecast", "acted")
NStepCorrection = Literal["mixture", "retrace", "cut"] | None
#: ``None``: the paper's uncorrected n-step row; the others: every n' = 1..n (see the module doc).
N_STEP_CORRECTIONS: tuple[str | None, ...] = (None, "mixture", "retrace", "cut")
#: The corrections that weigh rows by π/μ of their intermediate actions (the rows carry them).
BEHAVIOUR_CORRECTIONS: tuple[str, ...] = ("retrace", "cut")


def check_n_step_correction(n_step_correction: Any) -> None:
    """Refuse anything but one of :data:`N_STEP_CORRECTIONS`, naming the choices."""
    if not (
        n_step_correction is None or (isinstance(n_step_correction, str) and n_step_correction in N_STEP_CORRECTIONS)
    ):
        raise ValueError(
            f"n_step_correction={n_step_correction!r}: use one of {N_STEP_CORRECTIONS} (None: the paper's "
            "uncorrected n-step sums; 'mixture': a row for every n' = 1..n; 'retrace': those rows weighed by "
            "truncated importance ratios; 'cut': those rows dropped past an unlikely behaviour action)"
        )


@dataclass
class Transition:
    index: int  # j
    n: int
    observation: np.ndarray  # s_j
    action: np.ndarray  # a_j as applied (as the algorithm stores it)
    reward: float  # Σ_{i<n} γ^i r_{j+i}
    discount: float  # γ^n
    done: bool  # the episode terminated at j + n
    next_observation: np.ndarray  # s_{j+n} (s_j, a placeholder, for a terminal row whose s_T was lost)
    next_actor_input: np.ndarray  # u_{j+n}
    # Only for n_step_correction "retrace"/"cut": rows i = 1..n−1 (empty for n = 1).
    intermediate_actions: np.ndarray | None = None  # a_{j+i} = c_{j+i−κ}, the chosen action, as stored
    intermediate_inputs: np.ndarray | None = None  # v_{j+i−κ}: the input the agent chose it on
    intermediate_log_probs: np.ndarray | None = None  # log μ(c_{j+i−κ}|v_{j+i−κ}), when it was chosen
    intermediate_mask: np.ndarray | None = None  # 1 where a policy chose a_{j+i}; 0 for initial actions (j+i < κ)


@dataclass
class ForecastRequest:
    """The window of one delivered state whose forecast n is not in the env's info."""

    index: int  # j
    n: int
    observation: np.ndarray  # s_j
    actions: np.ndarray  # (n, act_dim): env actions a_j .. a_{j+n-1}, as applied
    rewards: np.ndarray  # (n,): r_j .. r_{j+n-1}


@dataclass(eq=False)
class _Open:
    index: int
    n: int  # decreases when s_{index+n} is declared lost (no correction)
    u: np.ndarray | None = None  # u_{j+n}, once known


Forecaster = Callable[[Sequence[ForecastRequest]], Sequence[np.ndarray]]


class DelayedTransitionBuilder:
    """Turns one env's delayed observations into causal n-step transitions (see module doc).

    Per env step, :meth:`record` takes what happened and returns the forecasts it still needs;
    :meth:`complete` takes those forecasts (in order) and returns the finished transitions.
    :meth:`step` does both for one env with a ``forecaster`` callable. :attr:`n_dropped`
    counts the transitions (rows) dropped because their bootstrap states were lost.

    Example (constant delay 2 on a counter whose state is its step index):
        >>> b = DelayedTransitionBuilder(n_steps=8, gamma=0.5, horizon=2, actor_input="acted")
        >>> b.start(np.array([0.0]), np.array([0.0]))
        >>> info = {"arrived_indices": [], "arrived_observations": [], "observed_index": 0, "delay": 1}
        >>> b.step(np.array([0.1]), 1.0, info, np.array([1.0]), False, False)  # s_1 not delivered yet
        []
        >>> info = {"arrived_indices": [1], "arrived_observations": [np.array([1.0])], "observed_index": 1, "delay": 1}
        >>> [(tr.index, tr.n, tr.reward) for tr in b.step(np.array([0.2]), 2.0, info, np.array([2.0]), False, False)]
        [(0, 1, 1.0)]

    With ``n_step_correction="mixture"``, s_1 delivered at t = 3 (latency 2) gives rows n' = 1 and 2;
    s_3 arrives with it, so row 2 is complete while row 1 waits for s_2:
        >>> b = DelayedTransitionBuilder(8, 0.5, 3, "acted", n_step_correction="mixture")
        >>> b.start(np.array([0.0]), np.array([0.0]))
        >>> none = {"arrived_indices": [], "arrived_observations": [], "observed_index": 0, "delay": 1}
        >>> b.step(np.array([0.1]), 1.0, none, np.array([1.0]), False, False)
        []
        >>> b.step(np.array([0.2]), 2.0, none, np.array([2.0]), False, False)
        []
        >>> info = {"arrived_indices": [1, 3], "arrived_observations": [np.array([1.0]), np.array([3.0])],
        ...         "observed_index": 3, "delay": 0}
        >>> rows = b.step(np.array([0.3]), 3.0, info, np.array([3.0]), False, False)
        >>> [(tr.index, tr.n, tr.reward, tr.discount) for tr in rows]  # R = r_1 + γ r_2 for row (1, 2)
        [(0, 1, 1.0, 0.5), (1, 2, 3.5, 0.25)]

    A lost bootstrap state: s_1 arrives at t = 3 (n = 2), s_3 is declared lost, so the row falls
    back to n' = 1 once s_2 arrives:
        >>> b = DelayedTransitionBuilder(8, 0.5, 2, "acted")
        >>> b.start(np.array([0.0]), np.array([0.0]))
        >>> _ = b.step(np.array([0.1]), 1.0, none, np.array([1.0]), False, False)
        >>> _ = b.step(np.array([0.2]), 2.0, none, np.array([2.0]), False, False)
        >>> one = {"arrived_indices": [1], "arrived_observations": [np.array([1.0])], "observed_index": 1}
        >>> [(tr.index, tr.n) for tr in b.step(np.array([0.3]), 3.0, one, np.array([3.0]), False, False)]
        [(0, 1)]
        >>> end = {"arrived_indices": [2], "arrived_observations": [np.array([2.0])], "observed_index": 2,
        ...        "lost_indices": [3], "pending_indices": [4], "pending_observations": [np.array([4.0])]}
        >>> [(tr.index, tr.n, tr.reward) for tr in b.step(np.array([0.4]), 4.0, end, np.array([4.0]), False, True)]
        [(1, 1, 2.0), (2, 2, 5.0)]
        >>> b.n_dropped  # s_1's row fell back to s_2 instead; s_3 (lost) started none
        0
    """

    def __init__(
        self,
        n_steps: int,
        gamma: float,
        horizon: int,
        actor_input: ActorInput = "forecast",
        n_step_correction: NStepCorrection = None,
    ):
        if n_steps < 1:
            raise ValueError(f"n_steps={n_steps} must be >= 1")
        if actor_input not in ACTOR_INPUTS:
            raise ValueError(f"actor_input={actor_input!r}: use one of {ACTOR_INPUTS}")
        check_n_step_correction(n_step_correction)
        self.n_steps, self.gamma, self.horizon, self.actor_input = n_steps, gamma, horizon, actor_input
        self.n_step_correction = n_step_correction
        #: A row for every n' = 1..n (any correction), and the rows carry their intermediate steps (retrace, cut).
        self.every_n = n_step_correction is not None
        self.keeps_behaviour = n_step_correction in BEHAVIOUR_CORRECTIONS
        self.t = -1
        #: Transitions (rows) dropped since the builder was made: every bootstrap state lost (see the module doc).
        self.n_dropped = 0
        self._requests: list[_Open] = []

    def start(self, first_state: np.ndarray, first_input: np.ndarray) -> None:
        """A new episode: s_0 is known at reset (d_0 = 0), ``first_input`` is the actor's input then."""
        self.t = 0
        self.kappa = 0  # the action delay κ, read from each step's info["action_delay"]
        self.states: dict[int, np.ndarray] = {}
        self.actions: dict[int, np.ndarray] = {}  # a_t as applied, as stored for the critic
        self.env_actions: dict[int, np.ndarray] = {}  # a_t as applied, as the env (and the belief) saw it
        self.rewards: dict[int, float] = {}
        # By decision time t: the input v_t, the action c_t chosen on it (applied at t + κ) and log μ(c_t|v_t).
        self.inputs: dict[int, np.ndarray] = {0: np.array(first_input)}
        self.chosen: dict[int, np.ndarray] = {}
        self.log_probs: dict[int, float] = {}  # kept for "retrace"/"cut"
        self.lost: set[int] = set()  # lost indices from the oldest open row on
        self.open: list[_Open] = []
        self._requests = []
        self._resolved: set[int] = set()  # delivered or lost indices from _oldest_unresolved on
        self._oldest_unresolved = 0
        self._n_delivered = self._n_lost = 0
        self._end = self._terminated = False
        self._deliver(0, first_state)

    # -- recording ------------------------------------------------------------------------------
    def _resolve(self, k: int, what: str) -> None:
        """Mark s_k delivered or lost: each index is either, once."""
        if k in self._resolved or k < self._oldest_unresolved:
            raise RuntimeError(
                f"state {k} was {what} twice, or both delivered and declared lost: the delay wrapper's "
                "bookkeeping is broken (each index is arrived, pending or lost exactly once)"
            )
        if not 0 <= k <= self.t:
            raise RuntimeError(f"state {k} was {what} at t={self.t}, before it existed: the delay wrapper is broken")
        self._resolved.add(k)

    def _deliver(self, k: int, state: np.ndarray) -> None:
        self._resolve(k, "delivered")
        self._n_delivered += 1
        self.states[k] = np.array(state)
        if k == self.t and self._end:
            return  # s_T: the last next-state, no action follows it
        latency = self.t - k
        n = 1 if latency == 0 else min(self.n_steps, latency, self.horizon)
        # None: the one n-step row; a correction: a row for each n' = 1..n, each waiting for its own s_{k+n'}
        self.open += [_Open(k, m) for m in (range(1, n + 1) if self.every_n else (n,))]

    def _lose(self, k: int) -> None:
        """s_k is declared lost: it starts nothing; rows bootstrapping on it fall back (:meth:`_fall_back`)."""
        self._resolve(k, "declared lost")
        self._n_lost += 1
        self.lost.add(k)

    def _fall_back(self) -> None:
        """Rows whose bootstrap s_{j+n} is lost: n' = n − 1, ... until s_{j+n'} is not lost (uncorrected), or drop.

        A row n' of an ``n_step_correction`` is dropped at once: its shorter fallbacks are rows of
        their own. A terminated episode's s_T is never bootstrapped on, so such a row is kept.
        """
        kept = []
        for o in self.open:
            while o.n > 0 and o.index + o.n in self.lost and not self._terminal(o.index + o.n):
                o.n, o.u = (0 if self.every_n else o.n - 1), None
            if o.n == 0:
                self.n_dropped += 1
            else:
                kept.append(o)
        self.open = kept

    def _terminal(self, k: int) -> bool:
        """s_k is the terminal state of an episode that terminated at T = k."""
        return self._terminated and k == self.t

    def record(
        self,
        action: np.ndarray,
        reward: float,
        info: dict[str, Any],
        actor_input: np.ndarray,
        terminated: bool,
        truncated: bool,
        env_action: np.ndarray | None = None,
        behaviour_log_prob: float | None = None,
        chosen_action: np.ndarray | None = None,
    ) -> list[ForecastRequest]:
        """Record a_t, r_t and what was delivered (or declared lost) at t+1; return the forecasts still needed.

        ``info`` is the step's info from the delay wrapper (with ``"forecast"`` from
        :class:`~sb3_dfbt.BeliefObservation` when available); ``action`` is a_t as the env
        applied it (``info["applied_action"]`` under an action delay), as the critic stores it;
        ``actor_input`` is the actor's input at the new time step; ``env_action`` is the
        applied a_t as the env got it (the belief's units; defaults to ``action``);
        ``chosen_action`` is the action the agent chose at t (applied at t + κ; defaults to
        ``action``, the same when κ = 0) and ``behaviour_log_prob`` its log μ(c_t|v_t) (needed
        by ``n_step_correction`` "retrace" and "cut").
        """
        if self.t < 0:
            raise RuntimeError("call start() with the episode's first state before step()")
        if self._requests:
            raise RuntimeError("call complete() with the requested forecasts before the next record()")
        if self.keeps_behaviour and behaviour_log_prob is None:
            raise ValueError(f"n_step_correction={self.n_step_correction!r} needs each action's behaviour_log_prob")
        self._check_action_delay(info, env_action, chosen_action)
        t = self.t
        if behaviour_log_prob is not None:
            self.log_probs[t] = float(behaviour_log_prob)
        self.actions[t] = np.array(action)
        self.chosen[t] = np.array(action if chosen_action is None else chosen_action)
        self.env_actions[t] = np.array(action if env_action is None else env_action, dtype=np.float32).reshape(-1)
        self.rewards[t] = float(reward)
        self.t = t = t + 1
        self.inputs[t] = np.array(actor_input)
        self._end, self._terminated = bool(terminated or truncated), bool(terminated)
        self._take_deliveries(info)
        if self.actor_input != "forecast":
            return []
        return self._request_forecasts(int(info["observed_index"]), info.get("forecast"))

    def _check_action_delay(
        self, info: dict[str, Any], env_action: np.ndarray | None, chosen_action: np.ndarray | None
    ) -> None:
        """κ = info["action_delay"] (0 without it), constant over an episode; κ > 0 needs the applied action."""
        kappa = int(info.get("action_delay", 0))
        if self.t > 0 and kappa != self.kappa:
            raise RuntimeError(
                f"info['action_delay'] changed from {self.kappa} to {kappa} within an episode: the action delay "
                "must be a constant κ (random action delays are not supported)"
            )
        self.kappa = kappa
        if kappa == 0:
            return
        if self.keeps_behaviour and chosen_action is None:
            raise ValueError(
                f"action_delay={kappa}: pass chosen_action (the action chosen at t, applied at t + κ) so that "
                f"n_step_correction={self.n_step_correction!r} weighs each applied action by the μ it was chosen with"
            )
        applied = info.get("applied_action")
        if applied is not None and env_action is not None:
            if not np.allclose(np.reshape(env_action, -1), np.reshape(applied, -1), rtol=1e-5, atol=1e-6):
                raise ValueError(
                    f"action_delay={kappa}: env_action {np.reshape(env_action, -1).tolist()} is not the applied "
                    f"action info['applied_action'] = {np.reshape(applied, -1).tolist()}: rows are built from the "
                    "actions the env applied, pass those (and the chosen one as chosen_action)"
                )

    def _take_deliveries(self, info: dict[str, Any]) -> None:
        """Deliver the arrived states (and at the end the pending ones), declare the lost ones, fall back."""
        t = self.t
        arrived = list(zip(info["arrived_indices"], info["arrived_observations"], strict=True))
        if self._end:  # the pending states are delivered at the end and give their own transitions
            arrived += list(zip(info.get("pending_indices", ()), info.get("pending_observations", ()), strict=True))
        for k, s in arrived:
            self._deliver(int(k), s)
        for k in info.get("lost_indices", ()):
            self._lose(int(k))
        self._fall_back()
        if self._end and self._n_delivered + self._n_lost != t + 1:
            missing = sorted(set(range(self._oldest_unresolved, t + 1)) - self._resolved)[:5]
            raise RuntimeError(
                f"episode ended at T={t} but states {missing}... were neither delivered (arrived or pending) nor "
                "declared lost: pass the end step's info, with its pending_indices and lost_indices"
            )

    def _request_forecasts(self, observed: int, forecasts: Sequence[np.ndarray] | None) -> list[ForecastRequest]:
        """Forecast n from s_j's window, once a_{j+n-1} is known.

        The freshest state's window is x_t's, whose forecasts the env computed (``forecasts``);
        the other windows are returned as requests.
        """
        for o in self.open:
            if o.u is not None or o.index + o.n > self.t:
                continue
            if o.index == observed and forecasts is not None and len(forecasts) >= o.n:
                o.u = np.array(forecasts[o.n - 1])
            else:
                self._requests.append(o)
        return [
            ForecastRequest(
                o.index,
                o.n,
                self.states[o.index],
                np.stack([self.env_actions[o.index + i] for i in range(o.n)]),
                np.array([self.rewards[o.index + i] for i in range(o.n)], dtype=np.float32),
            )
            for o in self._requests
        ]

    def _decision(self, m: int) -> int:
        """The decision time of the action applied at m: m − κ (0 before the first decision lands)."""
        return max(0, m - self.kappa)

    def complete(self, forecasts: Sequence[np.ndarray] = ()) -> list[Transition]:
        """Take forecast n of each request of the last :meth:`record` (in order); return the finished transitions."""
        if len(forecasts) != len(self._requests):
            raise ValueError(
                f"expected {len(self._requests)} forecasts for the requested windows, got {len(forecasts)}"
            )
        for o, forecast in zip(self._requests, forecasts, strict=True):
            o.u = np.array(forecast)
        self._requests = []
        t, done_now, still_open = self.t, [], []
        for o in self.open:
            k, n = o.index, o.n
            # "acted": the input the agent chose the action applied at k + n on (k + n − κ)
            u = self.inputs.get(self._decision(k + n)) if self.actor_input == "acted" else o.u
            if k + n > t or not (k + n in self.states or self._terminal(k + n)) or u is None:
                still_open.append(o)
                continue
            done_now.append(self._emit(k, n, u, done=self._terminated and k + n == t))
        self.open = still_open
        if self._end:
            if self.open:  # cannot happen: every state is resolved and every window known at the end
                raise RuntimeError(f"transitions {[o.index for o in self.open]} left open at the episode's end")
            self.t = -1
        else:
            self._prune()
        return done_now

    def step(
        self,
        action: np.ndarray,
        reward: float,
        info: dict[str, Any],
        actor_input: np.ndarray,
        terminated: bool,
        truncated: bool,
        env_action: np.ndarray | None = None,
        forecaster: Forecaster | None = None,
        behaviour_log_prob: float | None = None,
        chosen_action: np.ndarray | None = None,
    ) -> list[Transition]:
        """:meth:`record` then :meth:`complete` for one env; ``forecaster`` answers the requests."""
        requests = self.record(
            action, reward, info, actor_input, terminated, truncated, env_action, behaviour_log_prob, chosen_action
        )
        if not requests:
            return self.complete()
        if forecaster is None:
            raise ValueError("actor_input='forecast' needs a forecaster for states delivered beside a fresher one")
        return self.complete(forecaster(requests))

    def _emit(self, k: int, n: int, u: np.ndarray, done: bool) -> Transition:
        rewards = np.array([self.rewards[k + i] for i in range(n)])
        extra = self._intermediate_steps(k, n) if self.keeps_behaviour else {}
        return Transition(
            index=k,
            n=n,
            observation=self.states[k],
            action=self.actions[k],
            reward=float(np.sum(rewards * self.gamma ** np.arange(n))),
            discount=float(self.gamma**n),
            done=done,
            # a terminal row whose s_T was lost: s_j stands in (the target and the actor ignore it: done)
            next_observation=self.states.get(k + n, self.states[k]),
            next_actor_input=np.asarray(u),
            **extra,
        )

    def _intermediate_steps(self, k: int, n: int) -> dict[str, np.ndarray]:
        """The steps j+1..j+n−1 that "retrace"/"cut" weigh: the applied a_{j+i} was chosen at d = j+i−κ.

        For d ≥ 0: (c_d, v_d, log μ(c_d|v_d)), mask 1. For d < 0 the env applied ``initial_action``,
        which every policy would have applied too: mask 0, left out of the product (a zero input
        and log-prob stand in).
        """
        later = range(k + 1, k + n)
        act_shape, in_shape = np.shape(self.actions[k]), np.shape(self.inputs[self.t])
        decided = [(i, i - self.kappa) for i in later]
        return dict(
            intermediate_actions=np.reshape(
                [self.chosen[d] if d >= 0 else self.actions[i] for i, d in decided], (n - 1, *act_shape)
            ),
            intermediate_inputs=np.reshape(
                [self.inputs[d] if d >= 0 else np.zeros(in_shape) for _, d in decided], (n - 1, *in_shape)
            ),
            intermediate_log_probs=np.array([self.log_probs[d] if d >= 0 else 0.0 for _, d in decided], np.float64),
            intermediate_mask=np.array([float(d >= 0) for _, d in decided], dtype=np.float32),
        )

    def _prune(self) -> None:
        """Forget what no open or future transition can need (keeps long episodes bounded).

        A future transition starts at an unresolved index, an open one at its own index; both
        need only entries from there on, and the decisions from κ steps before.
        """
        while self._oldest_unresolved in self._resolved:
            self._resolved.discard(self._oldest_unresolved)
            self._oldest_unresolved += 1
        keep = min([o.index for o in self.open] + [self._oldest_unresolved])
        for store in (self.states, self.actions, self.env_actions, self.rewards):
            for key in [key for key in store if key < keep]:
                del store[key]
        self.lost = {key for key in self.lost if key >= keep}
        for by_decision in (self.inputs, self.log_probs, self.chosen):
            for key in [key for key in by_decision if key < keep - self.kappa]:
                del by_decision[key]


def forecast_requests(
    belief: BeliefModel, requests: Sequence[ForecastRequest], device: th.device | str = "cpu"
) -> list[np.ndarray]:
    """Forecast n of every request's window with ``belief``, in one batched call."""
    B, L = len(requests), max(r.n for r in requests)
    x = {
        "observation": np.stack([r.observation for r in requests]).astype(np.float32),
        "actions": np.zeros((B, L, belief.act_dim), np.float32),
        "rewards": np.zeros((B, L), np.float32),
        "mask": np.zeros((B, L), np.float32),
        "delay": np.array([[r.n] for r in requests], np.float32),
    }
    for b, r in enumerate(requests):
        x["actions"][b, : r.n], x["rewards"][b, : r.n], x["mask"][b, : r.n] = r.actions, r.rewards, 1.0
    states, _ = forecast_batch(belief, x, device)  # row b: forecast delay_b = n_b
    return list(states)

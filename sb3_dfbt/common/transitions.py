"""Causal multi-step transitions from a stream of delayed observations (one env).

The critic of DFBT-SAC and BPQL learns on *observed* states, so its transitions can only be
built from what the delay wrapper has delivered. This builder follows one env step by step.
When index k is observed for the first time, at time t = k + d_t, it registers the transition
of s_k with n = min(N, d_t) steps. It emits the transition once s_{k+n} has been delivered:

    (s_k, a_k, Σ_{i<n} γ^i r_{k+i}, γ^n, done, s_{k+n}, u_{k+n})

Here u_{k+n} is what the actor is trained on for the state s_{k+n}. With
``actor_input="forecast"`` (DFBT-SAC) it is forecast n from x_t. With ``"agent"`` (BPQL) it
is the input the agent itself had at time k+n (its augmented state). At an episode's end,
the pending states complete the open transitions, and the indices after the last observed
one get transitions that reach the end, with forecasts from the last window. Nothing here
reads simulator ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np


@dataclass
class Transition:
    index: int  # k
    n: int
    observation: np.ndarray  # s_k
    action: np.ndarray  # a_k (as the algorithm stores it)
    reward: float  # Σ_{i<n} γ^i r_{k+i}
    discount: float  # γ^n
    done: bool  # the episode terminated at k + n
    next_observation: np.ndarray  # s_{k+n}
    next_actor_input: np.ndarray  # u_{k+n}


class DelayedTransitionBuilder:
    """Turns one env's delayed observations into causal n-step transitions (see module doc)."""

    def __init__(self, n_steps: int, gamma: float, horizon: int, actor_input: Literal["forecast", "agent"] = "forecast"):
        if n_steps < 1:
            raise ValueError(f"n_steps={n_steps} must be >= 1")
        if actor_input not in ("forecast", "agent"):
            raise ValueError(f"actor_input={actor_input!r}: use 'forecast' or 'agent'")
        self.n_steps, self.gamma, self.horizon, self.actor_input = n_steps, gamma, horizon, actor_input
        self.t = -1

    def start(self, first_state: np.ndarray, first_input: np.ndarray) -> None:
        """A new episode: s_0 is known at reset (d_0 = 0), ``first_input`` is the actor's input then."""
        self.t = 0
        self.states: dict[int, np.ndarray] = {0: np.array(first_state)}
        self.actions: dict[int, np.ndarray] = {}
        self.rewards: dict[int, float] = {}
        self.inputs: dict[int, np.ndarray] = {0: np.array(first_input)}
        self.open: list[tuple[int, int, np.ndarray | None]] = []  # (k, n, u_{k+n} or None: look it up later)
        self.observed: set[int] = set()
        self._register(0, 0, None)

    def _register(self, k: int, d: int, forecasts: np.ndarray | None) -> None:
        if k in self.observed:
            return  # each observed index gives at most one transition
        self.observed.add(k)
        if d == 0 or self.actor_input == "agent":
            # No forecast of a later state exists in x_t: use what the agent will have at k + n.
            n = 1 if d == 0 else min(self.n_steps, d)
            self.open.append((k, n, None))
        else:
            n = min(self.n_steps, d)
            self.open.append((k, n, np.array(forecasts[n - 1])))

    def _emit(self, k: int, n: int, u: np.ndarray, done: bool) -> Transition:
        rewards = np.array([self.rewards[k + i] for i in range(n)])
        return Transition(
            index=k,
            n=n,
            observation=self.states[k],
            action=self.actions[k],
            reward=float(np.sum(rewards * self.gamma ** np.arange(n))),
            discount=float(self.gamma**n),
            done=done,
            next_observation=self.states[k + n],
            next_actor_input=u,
        )

    def step(
        self, action: np.ndarray, reward: float, info: dict[str, Any], actor_input: np.ndarray, terminated: bool, truncated: bool
    ) -> list[Transition]:
        """Record a_t, r_t and what arrived at t+1; return the transitions completed now.

        ``info`` is the step's info from the delay wrapper (with ``"forecast"`` from
        :class:`~sb3_dfbt.BeliefObservation` in forecast mode); ``actor_input`` is the actor's
        input at the new time step.
        """
        if self.t < 0:
            raise RuntimeError("call start() with the episode's first state before step()")
        self.actions[self.t] = np.array(action)
        self.rewards[self.t] = float(reward)
        self.t += 1
        t = self.t
        self.inputs[t] = np.array(actor_input)
        for k, s in zip(info["arrived_indices"], info["arrived_observations"]):
            self.states[int(k)] = np.array(s)
        k_obs, d = int(info["observed_index"]), int(info["delay"])
        forecasts = info.get("forecast") if self.actor_input == "forecast" else None
        if forecasts is None and self.actor_input == "forecast" and d > 0:
            raise KeyError("the info has no 'forecast': DFBT-style transitions need a BeliefObservation env")
        self._register(k_obs, d, forecasts)

        end = terminated or truncated
        if end:
            for k, s in zip(info.get("pending_indices", ()), info.get("pending_observations", ())):
                self.states[int(k)] = np.array(s)
            # The indices after the last observed one, never observed: transitions that reach the end.
            for j in range(k_obs + 1, t):
                if j in self.observed:  # independent delays: j was observed before the index went back
                    continue
                n = min(self.n_steps, t - j)
                u = None if self.actor_input == "agent" else np.array(forecasts[j + n - k_obs - 1])
                self.open.append((j, n, u))
                self.observed.add(j)

        done_now, still_open = [], []
        for k, n, u in self.open:
            if k + n > t:  # the d_t = 0 case: its next state is still in the future
                still_open.append((k, n, u))
                continue
            if k + n not in self.states or (u is None and k + n not in self.inputs):
                still_open.append((k, n, u))
                continue
            u = self.inputs[k + n] if u is None else u
            done_now.append(self._emit(k, n, u, done=bool(terminated and k + n == t)))
        self.open = [] if end else still_open
        if end:
            self.t = -1
        else:
            self._prune()
        return done_now

    def _prune(self) -> None:
        """Forget what no open or future transition can need (keeps long episodes bounded).

        Future observed indices are >= t - H (the delay never exceeds the horizon H).
        """
        keep = min([k for k, _, _ in self.open] + [self.t - self.horizon - 1])
        for store in (self.states, self.actions, self.rewards, self.inputs):
            for key in [key for key in store if key < keep]:
                del store[key]
        self.observed = {k for k in self.observed if k >= keep}

"""Check an algorithm's buffer against the rows DESIGN's rules give, from a delay wrapper's own info stream.

:class:`Recorder` sits on top of the env an algorithm trains on and keeps, per episode, what the agent
got: each step's observation (the actor's input), reward, flags and info. :func:`delivery_of` reads the
delivery from that stream alone (the step each index arrived at, the lost ones and when they were
declared, κ, the applied actions) and checks the wrapper's bookkeeping; :func:`expected_rows` restates
DESIGN "Realistic delays" for it (n = min(N, latency, H), the fallback to the largest delivered n' < n
when s_{j+n} is lost, a drop when there is none, rewards of the applied actions, γ^n, the step each row
can first be stored at); :func:`check_buffer` compares an algorithm's buffer with them, row by row.

On the counter env (s_k = [k]) delivered states are also checked against their indices (``counter=True``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from helpers import CountingBelief
from stable_baselines3.common.callbacks import BaseCallback

from sb3_dfbt.wrappers.delay import flatten_delayed_observation

#: How much each window action moves :class:`ActionTaggedBelief`'s forecasts (the counter's actions reach 1e6).
TAG = 1e-8


class ActionTaggedBelief(CountingBelief):
    """The counter's exact belief (forecast i of s_k's window is k + i), plus TAG × the sum of the window's first
    action entries up to row i: a forecast says which actions it was made from, so a window built from the chosen
    instead of the applied actions (or cut at the wrong row) shows in the row's actor input."""

    def _forecast_normalized(self, s, a, r, mask):
        return super()._forecast_normalized(s, a, r, mask) + TAG * th.cumsum(a[:, :, :1], dim=1)


def tagged_forecast(s_j: np.ndarray, m: int, applied: list[np.ndarray]) -> np.ndarray:
    """Forecast m of s_j's window under :class:`ActionTaggedBelief`; ``applied`` = a_j..a_{j+m-1} as applied."""
    return np.asarray(s_j, np.float64) + m + TAG * float(sum(np.float64(a[0]) for a in applied[:m]))


class Recorder(gym.Wrapper):
    """Keeps every episode's observations, rewards, flags and infos as the wrapped env returned them."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.episodes: list[dict[str, Any]] = []

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.episodes.append({"obs": [obs], "infos": [info], "rewards": [], "terminated": False, "truncated": False})
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        ep = self.episodes[-1]
        ep["obs"].append(obs)
        ep["infos"].append(info)
        ep["rewards"].append(float(reward))
        ep["terminated"], ep["truncated"] = bool(terminated), bool(truncated)
        return obs, reward, terminated, truncated, info

    def finished(self) -> list[dict[str, Any]]:
        """The episodes that ended (the last one may have just been reset by the VecEnv)."""
        return [ep for ep in self.episodes if ep["terminated"] or ep["truncated"]]


class StopAtEpisodeEnd(BaseCallback):
    """Stop training at the first episode end after ``min_steps`` (so every recorded episode is complete)."""

    def __init__(self, min_steps: int):
        super().__init__()
        self.min_steps = min_steps

    def _on_step(self) -> bool:
        return not (self.num_timesteps >= self.min_steps and bool(self.locals["dones"][0]))


@dataclass
class Delivery:
    T: int
    H: int
    kappa: int
    arrived_at: dict[int, int]  # index -> the step it was delivered at (T for the pending ones)
    lost_at: dict[int, int]  # index -> the step it was declared lost at
    applied: list[np.ndarray]  # a_0 .. a_{T-1} as the env applied them
    rewards: list[float]
    terminated: bool
    stale: bool
    inputs: list[Any] = field(default_factory=list)  # what the agent observed at 0..T
    states: dict[int, np.ndarray] = field(default_factory=dict)  # index -> the delivered state


def delivery_of(ep: dict[str, Any], H: int, counter: bool = True) -> Delivery:
    """The delivery an episode's info stream reports, with DESIGN's bookkeeping checked on the way.

    ``counter``: the env is the counter env, so a delivered s_k must be [k].
    """
    infos, T = ep["infos"], len(ep["rewards"])
    arrived_at: dict[int, int] = {}
    states: dict[int, np.ndarray] = {}
    lost_at: dict[int, int] = {}
    for t, info in enumerate(infos):
        idx = [int(k) for k in info["arrived_indices"]]
        assert idx == sorted(idx), f"t={t}: arrivals not in index order"
        for k, s in zip(idx, info["arrived_observations"], strict=True):
            assert 0 <= k <= t and k not in arrived_at, f"t={t}: index {k} delivered before it exists or twice"
            assert not counter or float(np.asarray(s).reshape(-1)[0]) == k, f"t={t}: state {k} is not s_{k}"
            arrived_at[k], states[k] = t, np.asarray(s, dtype=np.float32)
        for k in (int(k) for k in info.get("lost_indices", ())):
            assert k not in lost_at and k not in arrived_at, f"t={t}: index {k} declared lost twice or delivered"
            assert t == min(k + H + 1, T), f"index {k} declared lost at t={t}, not at min(k + H + 1, T)"
            lost_at[k] = t
        if t > 0:
            assert info["observed_index"] in arrived_at, f"t={t}: observed {info['observed_index']} not delivered"
            assert info["observation_delay"] == t - info["observed_index"]
            assert info["delay"] == min(info["observation_delay"], H) + info["action_delay"]
    last = infos[-1]
    delivered = dict(arrived_at)  # really arrived (not pending)
    for t in range(1, T):  # the watchdog never fires early: a state with index >= t - H had arrived
        assert max(k for k, a in delivered.items() if a <= t) >= t - H, f"t={t}: stale, but not truncated"
    for k, s in zip(last["pending_indices"], last["pending_observations"], strict=True):
        assert int(k) not in arrived_at and (not counter or float(s[0]) == int(k))
        arrived_at[int(k)], states[int(k)] = T, np.asarray(s, dtype=np.float32)
    assert sorted([*arrived_at, *lost_at]) == list(range(T + 1)), "arrived + pending + lost must be 0..T, once each"
    stale = bool(last["stale"])
    if stale:  # the watchdog fires only when no state with index >= T - H arrived
        assert ep["truncated"] and not ep["terminated"]
        assert max(delivered) < T - H, "stale, but a state with index >= T - H had arrived"
    kappa = int(last["action_delay"])
    applied = [np.asarray(info["applied_action"], dtype=np.float32).reshape(-1) for info in infos[1:]]
    return Delivery(
        T, H, kappa, arrived_at, lost_at, applied, ep["rewards"], ep["terminated"], stale, ep["obs"], states
    )


@dataclass
class Row:
    j: int
    n: int
    stored_at: int
    reward: float
    done: bool
    next_index: int  # j + n, or j where a terminated episode's s_T was lost (a placeholder)
    next_input: np.ndarray
    action: np.ndarray  # a_j as applied, env units


def expected_rows(d: Delivery, N: int, gamma: float, actor_input: str, every_n: bool = False) -> tuple[list, int]:
    """The rows DESIGN gives for a delivery, and how many are dropped.

    ``actor_input``: "forecast" (u = forecast n of s_j's window under :class:`ActionTaggedBelief`),
    "acted" (the input the agent observed at j + n − κ, as recorded) or "flat-acted" (the same,
    flattened: BPQL's and ADRL's augmented state). ``every_n``: a row for each n' = 1..n (a correction).
    """
    usable = lambda k: k in d.arrived_at or (d.terminated and k == d.T)  # noqa: E731
    rows, dropped = [], 0
    for j in sorted(k for k in d.arrived_at if k < d.T):
        latency = d.arrived_at[j] - j
        n = 1 if latency == 0 else min(N, latency, d.H)
        if every_n:  # row n' waits for its own s_{j+n'} only; a lost one is dropped
            choices = [(m, m) for m in range(1, n + 1) if usable(j + m)]
            dropped += n - len(choices)
        else:  # the largest usable n' <= n, once s_{j+n'+1..j+n} are declared lost
            best = max((m for m in range(1, n + 1) if usable(j + m)), default=0)
            choices = [(best, n)] if best else []
            dropped += int(not best)
        for m, reach in choices:
            lost = [d.lost_at[k] for k in range(j + m + 1, j + reach + 1)]
            stored_at = max([d.arrived_at[j], d.arrived_at.get(j + m, d.T), *lost])
            rows.append(_row(d, j, m, stored_at, gamma, actor_input))
    return rows, dropped


def _row(d: Delivery, j: int, m: int, stored_at: int, gamma: float, actor_input: str) -> Row:
    decided = max(0, j + m - d.kappa)
    if actor_input == "forecast":
        u = tagged_forecast(d.states[j], m, d.applied[j : j + m])
    elif actor_input == "acted":
        u = np.asarray(d.inputs[decided], dtype=np.float32)
    else:
        u = flatten_delayed_observation(d.inputs[decided])
    return Row(
        j=j,
        n=m,
        stored_at=stored_at,
        reward=sum(gamma**i * d.rewards[j + i] for i in range(m)),
        done=d.terminated and j + m == d.T,
        next_index=j + m if j + m in d.arrived_at else j,
        next_input=u,
        action=d.applied[j],
    )


def check_buffer(model, episodes: list[Delivery], N: int, actor_input: str, every_n: bool = False) -> dict[str, int]:
    """The buffer holds exactly the expected rows of every episode, in storing order; returns the counts."""
    buf, size, gamma = model.replay_buffer, model.replay_buffer.size(), model.gamma
    assert not buf.full, "the buffer wrapped around: give it more room"
    pos, total_dropped = 0, 0
    for d in episodes:
        rows, dropped = expected_rows(d, N, gamma, actor_input, every_n)
        total_dropped += dropped
        rows.sort(key=lambda r: r.stored_at)
        for at in sorted({r.stored_at for r in rows}):  # rows of one step in any order; steps in order
            group = sorted((r for r in rows if r.stored_at == at), key=lambda r: (r.j, r.n))
            index_of = {v.tobytes(): k for k, v in d.states.items()}
            got = sorted(
                range(pos, pos + len(group)),
                key=lambda p: (index_of.get(buf.observations[p].tobytes(), -1), -buf.discounts[p, 0]),
            )
            for r, p in zip(group, got, strict=True):
                _check_one(model, buf, p, r, d)
            pos += len(group)
    assert pos == size, f"the buffer holds {size} rows, the rules give {pos}"
    assert model.n_transitions == size and model.n_dropped_transitions == total_dropped
    return {"rows": size, "dropped": total_dropped}


def _check_one(model, buf, p: int, r: Row, d: Delivery) -> None:
    where, gamma = f"row (j={r.j}, n={r.n}, stored at t={r.stored_at})", model.gamma
    np.testing.assert_array_equal(buf.observations[p], d.states[r.j], err_msg=f"{where}: not s_j")
    np.testing.assert_allclose(buf.discounts[p, 0], gamma**r.n, rtol=1e-6, err_msg=where)
    np.testing.assert_allclose(buf.rewards[p, 0], r.reward, rtol=1e-6, err_msg=where)
    assert buf.dones[p, 0] == float(r.done), where
    np.testing.assert_array_equal(buf.next_observations[p], d.states[r.next_index], err_msg=where)
    np.testing.assert_allclose(buf.next_actor_inputs[p], r.next_input.reshape(-1), rtol=1e-6, err_msg=where)
    want = model.policy.scale_action(r.action)
    np.testing.assert_allclose(buf.actions[p], want, rtol=1e-5, atol=1e-6, err_msg=where)

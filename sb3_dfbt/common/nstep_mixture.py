"""SB3's n-step replay buffer with the corrections of DFBT-SAC's target, for the delay-free diagnostic.

DFBT-SAC's ``n_step_correction="mixture"`` stores one row per n' = 1..n. With no delay, the same target is
SB3's n-step return with n' drawn uniformly per sampled row, which is what :class:`MixtureNStepReplayBuffer`
does: the expected critic loss is the average of the 1..n-step losses, the mixture's, with no extra rows.
It answers issue #30's question "does the correction lift the uncorrected 8-step target back to 1-step
SAC?" without a delay or a belief in the way: ``SAC("MlpPolicy", env, replay_buffer_class=MixtureNStepReplayBuffer,
replay_buffer_kwargs=dict(n_steps=8, gamma=0.99))``.

:class:`CutNStepReplayBuffer` (with :class:`CutNStepSAC`, which gives it the actor) also cuts each row where
the current policy has become unlikely to take a behaviour action again, so that the sums stop before
rewards the policy would no longer earn: the delay-free form of ``n_step_correction="cut"``.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any, cast

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_dfbt.common.behaviour import actor_log_prob, behaviour_log_probs

#: log π(a|s) of the current actor, for observations and scaled actions in [-1, 1]^d: shape (B,).
LogProb = Callable[[th.Tensor, th.Tensor], th.Tensor]


class MixtureNStepReplayBuffer(NStepReplayBuffer):
    """An n-step buffer whose every sampled row bootstraps after its own n' ~ U{1, ..., n_steps}.

    For a row j with horizon n' (cut earlier where the episode ends at j + k, k < n')::

        y_j = Σ_{i=0}^{m-1} γ^i r_{j+i} + γ^m (1 − d_{j+m−1}) Q̄(s_{j+m}, ·),   m = min(n', k + 1)

    ``rewards`` holds the sum, ``discounts`` γ^m and ``next_observations`` s_{j+m}, so SB3's SAC trains on
    it unchanged. A time-limit truncation bootstraps (``handle_timeout_termination``), as in SB3.

    :param n_steps: the largest horizon n (n' is drawn in 1..n for each sampled row)
    :param gamma: discount factor
    """

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        env_inds = np.random.randint(0, self.n_envs, size=batch_inds.shape)
        horizons = np.random.randint(1, self.n_steps + 1, size=batch_inds.shape)  # n' per row
        offsets = np.arange(self.n_steps)[None, :]
        rows = (batch_inds[:, None] + offsets) % self.buffer_size
        dones = self.dones[rows, env_inds[:, None]].astype(bool)
        timeouts = self.timeouts[rows, env_inds[:, None]].astype(bool)
        # The newest stored step ends every window: a row must not run into the oldest data past it.
        newest = (self.pos - 1) % self.buffer_size
        ends = dones | timeouts | (rows == newest)
        # m - 1: the last step summed, the first episode end or the row's own horizon, whichever comes first.
        first_end = np.where(ends.any(axis=1), ends.argmax(axis=1), self.n_steps - 1)
        last = self._cut(rows, env_inds, np.minimum(first_end, horizons - 1), env)
        summed = offsets <= last[:, None]
        rewards = self._normalize_reward(self.rewards[rows, env_inds[:, None]], env)
        returns = (rewards * self.gamma ** offsets.astype(np.float32) * summed).sum(axis=1, keepdims=True)
        last_rows = rows[np.arange(len(rows)), last]
        # Q̄(s_{j+m}) counts unless the episode terminated (not truncated) at the last summed step.
        terminal = self.dones[last_rows, env_inds] * (1.0 - self.timeouts[last_rows, env_inds])
        # a Box buffer: SB3 types _normalize_obs for Dict spaces too
        obs = cast(np.ndarray, self._normalize_obs(self.observations[batch_inds, env_inds], env))
        next_obs = cast(np.ndarray, self._normalize_obs(self.next_observations[last_rows, env_inds], env))
        return ReplayBufferSamples(
            observations=self.to_torch(obs),
            actions=self.to_torch(self.actions[batch_inds, env_inds]),
            next_observations=self.to_torch(next_obs),
            dones=self.to_torch(terminal[:, None].astype(np.float32)),
            rewards=self.to_torch(returns.astype(np.float32)),
            discounts=self.to_torch((self.gamma ** (last + 1))[:, None].astype(np.float32)),
        )

    def _cut(self, rows: np.ndarray, env_inds: np.ndarray, last: np.ndarray, env: VecNormalize | None) -> np.ndarray:
        """The last step each row sums (m − 1); the mixture keeps ``last`` as drawn."""
        return last


class CutNStepReplayBuffer(MixtureNStepReplayBuffer):
    """The mixture buffer, each row cut at the first intermediate action the current policy has become unlikely to take.

    Each step stores log μ(a_t|s_t), the behaviour policy's log-probability of the action when it was taken
    (given by ``set_behaviour_log_prob`` before each ``add``). At sampling, with π the current actor and
    ρ_i = π(a_{j+i}|s_{j+i}) / μ(a_{j+i}|s_{j+i}) for the intermediate actions i = 1..m−1 of a mixture row of m steps::

        c = min{i ≥ 1 : ρ_i < cut_ratio}  (∞ when there is none),   m' = min(m, c)
        y_j = Σ_{i=0}^{m'-1} γ^i r_{j+i} + γ^{m'} (1 − d_{j+m'−1}) Q̄(s_{j+m'}, ·)

    The sum stops before the first reward the current policy would most likely not have earned, and
    bootstraps on the state where its own action choice takes over. a_j itself needs no weight: Q(s_j, a_j)
    conditions on it. Unlike DFBT-SAC's ``"cut"``, which drops such a row, the row is kept, shorter.

    :param n_steps: the largest horizon n (n' is drawn in 1..n for each sampled row)
    :param gamma: discount factor
    :param cut_ratio: the smallest ρ_i a row sums past, in (0, 1)
    """

    #: Arrays beyond SB3's that a saved buffer must keep (``sb3_dfbt.evaluation.methods`` segments).
    extra_arrays = ("behaviour_log_probs",)

    def __init__(self, *args: Any, cut_ratio: float = 0.1, **kwargs: Any) -> None:
        """SB3's n-step buffer arguments (``n_steps``, ``gamma`` among them), and ``cut_ratio``."""
        if not (isinstance(cut_ratio, int | float) and 0.0 < cut_ratio < 1.0):
            raise ValueError(f"cut_ratio={cut_ratio!r} must be a number in (0, 1) (the smallest π/μ a row sums past)")
        super().__init__(*args, **kwargs)
        self.cut_ratio = float(cut_ratio)
        self.behaviour_log_probs = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.log_prob: LogProb | None = None  # the current actor's, set by CutNStepSAC
        self._next_log_mu: np.ndarray | None = None

    def set_behaviour_log_prob(self, log_mu: np.ndarray) -> None:
        """log μ(a_t|s_t) of the actions the next ``add`` stores, one per env (the agent calls it before SB3 adds)."""
        self._next_log_mu = np.asarray(log_mu, dtype=np.float32).reshape(self.n_envs)

    def add(self, *args: Any, **kwargs: Any) -> None:
        """SB3's ``add``, with the behaviour log-probability given just before by ``set_behaviour_log_prob``."""
        if self._next_log_mu is None:
            raise ValueError("CutNStepReplayBuffer needs each action's log μ (set_behaviour_log_prob); use CutNStepSAC")
        self.behaviour_log_probs[self.pos] = self._next_log_mu
        self._next_log_mu = None
        super().add(*args, **kwargs)

    def _cut(self, rows: np.ndarray, env_inds: np.ndarray, last: np.ndarray, env: VecNormalize | None) -> np.ndarray:
        if self.log_prob is None:
            raise ValueError("CutNStepReplayBuffer samples with the current actor's log π; use it through CutNStepSAC")
        M = self.n_steps - 1  # intermediate actions i = 1..n−1
        if M == 0:
            return last
        inter = rows[:, 1:]  # (B, M): the steps j + i
        envs = np.broadcast_to(env_inds[:, None], inter.shape)
        obs = cast(np.ndarray, self._normalize_obs(self.observations[inter, envs], env))
        actions = self.actions[inter, envs]
        B = len(rows)
        log_pi = self.log_prob(
            self.to_torch(obs.reshape(B * M, *obs.shape[2:])), self.to_torch(actions.reshape(B * M, -1))
        )
        log_rho = log_pi.cpu().numpy().reshape(B, M) - self.behaviour_log_probs[inter, envs]
        unlikely = log_rho < np.log(self.cut_ratio)  # (B, M): entry i − 1 is ρ_i
        c = np.where(unlikely.any(axis=1), unlikely.argmax(axis=1) + 1, self.n_steps)  # the first cut i, else n
        return np.minimum(last, c - 1)


class CutNStepSAC(SAC):
    """SB3's SAC on a :class:`CutNStepReplayBuffer`: the delay-free diagnostic of the ``"cut"`` correction.

    It records log μ(a_t|s_t) of each action it takes (−d log 2 for the uniform warm-up actions before
    ``learning_starts``) and gives the buffer the current actor's log π to cut the rows with.

    :param policy: SAC's policy (``"MlpPolicy"``)
    :param env: the env, with no delay
    :param n_steps: the largest horizon n of the mixture rows
    :param cut_ratio: the smallest π/μ a row sums past, in (0, 1)
    :param kwargs: SB3 SAC's other arguments (not ``replay_buffer_class``)
    """

    def __init__(self, policy: Any, env: Any, n_steps: int = 8, cut_ratio: float = 0.1, **kwargs: Any) -> None:
        if kwargs.get("replay_buffer_class") not in (None, CutNStepReplayBuffer):
            raise ValueError("CutNStepSAC brings its own buffer (CutNStepReplayBuffer); drop replay_buffer_class")
        buffer_kwargs = dict(kwargs.pop("replay_buffer_kwargs", None) or {})
        # SB3 hands γ only to its own n-step buffer; this one gets the agent's (SAC's default where none is given).
        gamma = kwargs.get("gamma", inspect.signature(SAC).parameters["gamma"].default)
        buffer_kwargs.update(n_steps=n_steps, gamma=gamma, cut_ratio=cut_ratio)
        kwargs.update(replay_buffer_class=CutNStepReplayBuffer, replay_buffer_kwargs=buffer_kwargs)
        super().__init__(policy, env, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        assert isinstance(self.replay_buffer, CutNStepReplayBuffer)
        self.replay_buffer.log_prob = self.policy_log_prob

    def policy_log_prob(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """log π(a|s) of the current actor (:func:`~sb3_dfbt.common.behaviour.actor_log_prob`)."""
        return actor_log_prob(self.actor, obs, actions, self.device)

    def _store_transition(self, replay_buffer: ReplayBuffer, buffer_action: np.ndarray, *args: Any) -> None:
        assert isinstance(replay_buffer, CutNStepReplayBuffer)
        assert isinstance(self._last_obs, np.ndarray)  # a Box env (what the actor acted on)
        replay_buffer.set_behaviour_log_prob(behaviour_log_probs(self, self._last_obs, buffer_action))
        super()._store_transition(replay_buffer, buffer_action, *args)

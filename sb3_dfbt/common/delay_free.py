"""The delay-free critic shared by DFBT-SAC and BPQL.

Both learn Q on *delivered* states, which are delay-free once they arrive, and train the
actor on what the agent acts on: DFBT-SAC's forecasts, or BPQL's augmented state. Every
delivered state gives one transition, or one per n' = 1..n with an ``n_step_correction``
(:mod:`sb3_dfbt.common.transitions`). For a stored
transition (s_j, a_j, R, γ^n, done, s_{j+n}, u_{j+n}):

    target = R + (1 - done) γ^n [min_i Q̄_i(s_{j+n}, a') − α log π(a'|u_{j+n})],   a' ~ π(·|u_{j+n})
    critic: minimise ½ Σ_i (Q_i(s_j, a_j) − target)²
    actor:  minimise E[(1 − done) (α log π(a|u_{j+n}) − min_i Q_i(s_{j+n}, a))],    a ~ π(·|u_{j+n})
    α:      minimise E[(1 − done) (−log α (log π(a|u_{j+n}) + target entropy))]

A terminal state is never an actor input, so the actor and α losses are masked by (1 − done).
With ``n_step_correction`` "retrace" or "cut" each row's critic loss is weighted by w_b
(:meth:`DelayFreeCriticSAC.critic_row_weights`): ½ Σ_i mean_b w_b (Q_i(s_j, a_j) − target_b)².
Realistic delays (:mod:`sb3_dfbt.common.transitions`): a lost state starts no row, a row whose
bootstrap is lost falls back to a shorter delivered one or is dropped (``n_dropped_transitions``
counts them, beside ``n_transitions``), and under an action delay κ (``info["action_delay"]``) a_j
is the action the env applied (``info["applied_action"]``, scaled to [-1, 1] as SB3 stores
actions), so the critic learns Q(s_j, a_j applied); the chosen action goes with its log μ.
The paper's optimiser is available as options: ``actor_learning_rate`` (the critic and α use
``learning_rate``) and ``policy_delay`` (actor and α update every ``policy_delay`` critic
updates, as in TD3). The only difference from SB3's SAC is which tensor feeds which network,
so the algorithms subclass :class:`~stable_baselines3.SAC` and replace its buffer, its
transition storage and its ``train``. The buffer and its file format are in
:mod:`sb3_dfbt.common.buffers`, the callback shim that stores each step first in
:mod:`sb3_dfbt.common.callbacks`.
"""

from __future__ import annotations

import io
import pathlib
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, polyak_update, update_learning_rate
from stable_baselines3.sac.policies import SACPolicy
from torch.nn import functional as F

# The buffer and its file format live in buffers.py; they are named here too, where they were first.
from sb3_dfbt.common.behaviour import actor_log_prob, behaviour_log_probs
from sb3_dfbt.common.buffers import BUFFER_FORMAT, DelayFreeReplayBuffer, DelayFreeSamples  # noqa: F401
from sb3_dfbt.common.callbacks import StoreBeforeCallbacks
from sb3_dfbt.common.loading import safe_custom_objects
from sb3_dfbt.common.transitions import (
    BEHAVIOUR_CORRECTIONS,
    ActorInput,
    DelayedTransitionBuilder,
    ForecastRequest,
    NStepCorrection,
    check_n_step_correction,
)
from sb3_dfbt.files import write_bytes_atomic

SelfDelayFree = TypeVar("SelfDelayFree", bound="DelayFreeCriticSAC")
PolicyDelayMode = Literal["skip", "catch_up"]
POLICY_DELAY_MODES: tuple[str, ...] = ("skip", "catch_up")


class DelayFreeCriticSAC(SAC):
    """SAC whose critic learns on delivered states and whose actor learns on the agent's inputs.

    Subclasses set ``actor_input`` (``"forecast"`` or ``"acted"``, see
    :mod:`sb3_dfbt.common.transitions`) and implement :meth:`_critic_state` /
    :meth:`_actor_input` for one env's observation; ``"forecast"`` also needs
    :meth:`_forecast_windows`.

    :param policy: the policy model to use (``"MlpPolicy"``, ...), as in SAC.
    :param env: the environment to learn from (if registered in Gym, can be str), as in SAC.
    :param learning_rate: the critic's and the entropy coefficient's learning rate (float or
        schedule of the progress remaining, from 1 to 0); the actor's too unless
        ``actor_learning_rate`` is given.
    :param buffer_size: the replay buffer's size, in transitions (one per delivered state; one per
        delivered state and n' = 1..n with an ``n_step_correction``).
    :param learning_starts, batch_size, tau, gamma, train_freq, gradient_steps, action_noise:
        as in SAC.
    :param replay_buffer_class: refused unless ``None``: the delay-free buffer is built here.
    :param replay_buffer_kwargs: refused unless empty: the delay-free buffer has no options.
    :param optimize_memory_usage: refused unless ``False``: each row stores s_{j+n} beside s_j.
    :param n_steps: N of the multi-step target (not SB3's n-step buffer, which is never built).
    :param ent_coef, target_update_interval, target_entropy: as in SAC.
    :param actor_learning_rate: the actor's learning rate (float or schedule); ``None`` uses
        ``learning_rate``, which the critic and the entropy coefficient always use.
    :param policy_delay: update the actor and the entropy coefficient every ``policy_delay``
        critic updates (1 = SB3's SAC).
    :param policy_delay_mode: what the actor and α do on the ``policy_delay``-th critic update:
        ``"skip"`` (TD3 and SB3: one update, so they get 1/``policy_delay`` of the critic's updates) or
        ``"catch_up"`` (the DFBT authors' code: ``policy_delay`` updates in a row, each on its own batch, so
        they get as many updates as the critic).
    :param n_step_correction: ``None`` (the paper's uncorrected n-step row per delivered state),
        ``"mixture"`` (a row for each n' = 1..n), ``"retrace"`` (those rows, each critic loss
        weighted by Π_{i<n'} λ min(1, π/μ) of its intermediate actions) or ``"cut"`` (those rows,
        dropped once an intermediate action has π/μ < ``cut_ratio``); see :meth:`critic_row_weights`.
    :param retrace_lambda: λ of ``"retrace"``, in (0, 1].
    :param cut_ratio: the smallest π/μ ``"cut"`` keeps, in (0, 1).
    :param use_sde, sde_sample_freq, use_sde_at_warmup, stats_window_size, tensorboard_log,
        policy_kwargs, verbose, seed, device, _init_setup_model: as in SAC.
    """

    actor_input: ActorInput = "forecast"
    replay_buffer: DelayFreeReplayBuffer | None  # built by _setup_model, never SB3's own

    def __init__(
        self,
        policy: str | type[SACPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,  # 1e6
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 8,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        actor_learning_rate: float | Schedule | None = None,
        policy_delay: int = 1,
        policy_delay_mode: PolicyDelayMode = "skip",
        n_step_correction: NStepCorrection = None,
        retrace_lambda: float = 1.0,
        cut_ratio: float = 0.1,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        env, policy_kwargs = self._prepare_env(env, policy_kwargs)
        self._refuse_unsupported(
            replay_buffer_class, replay_buffer_kwargs, n_steps, optimize_memory_usage, policy_delay
        )
        if policy_delay_mode not in POLICY_DELAY_MODES:
            raise ValueError(
                f"policy_delay_mode={policy_delay_mode!r}: use 'skip' (one actor update every policy_delay critic "
                "updates, as SB3) or 'catch_up' (policy_delay actor updates then, as the DFBT authors' code)"
            )
        self.n_step_correction, self.retrace_lambda, self.cut_ratio = n_step_correction, retrace_lambda, cut_ratio
        self._check_correction(action_noise, use_sde)
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=DelayFreeReplayBuffer,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=False,
            # n_steps stays SAC's 1 here: SB3's n-step buffer is never built (self.n_steps is set below)
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.n_steps = int(n_steps)
        self.actor_learning_rate = actor_learning_rate
        self.policy_delay = int(policy_delay)
        self.policy_delay_mode = policy_delay_mode
        #: Transitions stored since the model was made (per env step: ``n_transitions / num_timesteps``).
        self.n_transitions = 0
        #: Transitions (rows) dropped since the model was made because their bootstrap states were lost
        #: (:mod:`sb3_dfbt.common.transitions`); 0 without observation loss.
        self.n_dropped_transitions = 0
        self._builders: list[DelayedTransitionBuilder] | None = None
        self._stored_this_step = False
        if _init_setup_model:
            self._setup_model()

    def _prepare_env(
        self, env: GymEnv | str, policy_kwargs: dict[str, Any] | None
    ) -> tuple[GymEnv | str, dict[str, Any] | None]:
        """The env and policy kwargs SAC is built with, before any other check: as given here.

        :class:`~sb3_dfbt.common.augmented.AugmentedStateSAC` flattens and checks its env here.
        """
        return env, policy_kwargs

    def _refuse_unsupported(
        self,
        replay_buffer_class: type[ReplayBuffer] | None,
        replay_buffer_kwargs: dict[str, Any] | None,
        n_steps: int,
        optimize_memory_usage: bool,
        policy_delay: int,
    ) -> None:
        """Refuse the SAC options this algorithm cannot honour, and malformed N / policy delay."""
        if replay_buffer_class not in (None, DelayFreeReplayBuffer):
            raise ValueError(
                f"{type(self).__name__} builds its own DelayFreeReplayBuffer; do not pass replay_buffer_class"
            )
        if replay_buffer_kwargs:
            # Accepting them would drop them silently: the buffer's rows are built by the transition builder.
            raise ValueError(
                f"{type(self).__name__} does not take replay_buffer_kwargs (got {sorted(replay_buffer_kwargs)}): "
                "its DelayFreeReplayBuffer has no options (truncation and the n-step sums are handled when "
                "transitions are built; N is n_steps); leave replay_buffer_kwargs out"
            )
        if not isinstance(n_steps, (int, np.integer)) or isinstance(n_steps, (bool, np.bool_)) or n_steps < 1:
            raise ValueError(f"n_steps={n_steps!r} must be an int >= 1 (the N of the multi-step target)")
        if optimize_memory_usage:
            raise ValueError(
                f"{type(self).__name__} does not support optimize_memory_usage=True: its buffer stores one row per "
                "delivered transition, with s_{j+n} beside s_j; leave it False"
            )
        if (
            not isinstance(policy_delay, (int, np.integer))
            or isinstance(policy_delay, (bool, np.bool_))
            or policy_delay < 1
        ):
            raise ValueError(
                f"policy_delay={policy_delay!r} must be an int >= 1 (1 updates the actor with every critic update)"
            )

    def _check_correction(self, action_noise: ActionNoise | None, use_sde: bool) -> None:
        """Refuse a malformed ``n_step_correction``, λ or cut ratio, and a behaviour density we cannot compute."""
        check_n_step_correction(self.n_step_correction)
        lam, cut = self.retrace_lambda, self.cut_ratio
        if isinstance(lam, bool) or not isinstance(lam, (int, float, np.floating)) or not 0.0 < lam <= 1.0:
            raise ValueError(f"retrace_lambda={lam!r} must be a number in (0, 1] (λ of the retrace traces)")
        if isinstance(cut, bool) or not isinstance(cut, (int, float, np.floating)) or not 0.0 < cut < 1.0:
            raise ValueError(f"cut_ratio={cut!r} must be a number in (0, 1) (the smallest π/μ a 'cut' row keeps)")
        if self.n_step_correction in BEHAVIOUR_CORRECTIONS and (action_noise is not None or use_sde):
            raise ValueError(
                f"n_step_correction={self.n_step_correction!r} weighs rows by π/μ with μ the policy's squashed "
                "Gaussian (or the warm-up's uniform): action_noise and use_sde change the behaviour density; "
                "leave them out, or use n_step_correction=None or 'mixture'"
            )
        self.retrace_lambda, self.cut_ratio = float(lam), float(cut)

    # -- set-up -------------------------------------------------------------------------------
    def _delay_horizon(self) -> int:
        horizons = self.env.get_attr("horizon") if self.env is not None else []
        return int(max(horizons)) if horizons else self.n_steps

    def _actor_input_space(self) -> spaces.Box:
        return _as_box(self.observation_space, "the actor's input")

    def _critic_space(self) -> spaces.Box:
        return _as_box(self.observation_space, "the critic's state")

    def _setup_model(self) -> None:
        self._check_correction(self.action_noise, self.use_sde)  # again: a loaded agent's values come from its file
        if self.replay_buffer is None:  # built here, so SAC's set-up keeps it as it is
            assert isinstance(self.action_space, spaces.Box)  # SAC supports Box action spaces only
            keeps = self.n_step_correction in BEHAVIOUR_CORRECTIONS
            self.replay_buffer = DelayFreeReplayBuffer(
                self.buffer_size,
                self._critic_space(),
                self.action_space,
                self.device,
                actor_input_space=self._actor_input_space(),
                intermediate_steps=self.n_steps - 1 if keeps else None,
            )
        # SAC's own n-step buffer must not be built: this buffer does the sums itself.
        n_steps, self.n_steps = self.n_steps, 1
        try:
            super()._setup_model()
        finally:
            self.n_steps = n_steps
        lr = self.learning_rate if self.actor_learning_rate is None else self.actor_learning_rate
        self.actor_lr_schedule = FloatSchedule(lr)
        update_learning_rate(self.actor.optimizer, self.actor_lr_schedule(1))

    def _delay_free_buffer(self) -> DelayFreeReplayBuffer:
        assert self.replay_buffer is not None, "the replay buffer is not built yet"
        return self.replay_buffer

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        reset = reset_num_timesteps or self._last_obs is None
        result = super()._setup_learn(
            total_timesteps,
            callback=callback,
            reset_num_timesteps=reset_num_timesteps,
            tb_log_name=tb_log_name,
            progress_bar=progress_bar,
        )
        if self._vec_normalize_env is not None:
            raise ValueError(
                f"{type(self).__name__} does not support VecNormalize: the critic needs raw delivered states"
            )
        if reset or self._builders is None:
            horizon = self._delay_horizon()
            self._builders = []
            for i in range(self.n_envs):
                builder = DelayedTransitionBuilder(
                    self.n_steps, self.gamma, horizon, self.actor_input, self.n_step_correction
                )
                builder.start(self._first_state(self._last_obs, i), self._actor_input(self._last_obs, i))
                self._builders.append(builder)
        return result

    def _critic_state(self, obs: Any, i: int) -> np.ndarray:
        raise NotImplementedError

    def _actor_input(self, obs: Any, i: int) -> np.ndarray:
        raise NotImplementedError

    def _first_state(self, obs: Any, i: int) -> np.ndarray:
        """s_0 of env i's new episode (delivered at reset, d_0 = 0), from the reset observation ``obs``."""
        return self._critic_state(obs, i)

    def _forecast_windows(self, requests: list[ForecastRequest]) -> list[np.ndarray]:
        """Forecast n of each request's window (one batched belief call); needed by ``actor_input="forecast"``."""
        raise NotImplementedError

    @staticmethod
    def _row(obs: np.ndarray | dict[str, np.ndarray], i: int) -> np.ndarray | dict[str, np.ndarray]:
        return {k: v[i] for k, v in obs.items()} if isinstance(obs, dict) else obs[i]

    # -- storing causal transitions -----------------------------------------------------------
    def _init_callback(self, callback: MaybeCallback = None, progress_bar: bool = False) -> BaseCallback:
        wrapper = StoreBeforeCallbacks(super()._init_callback(callback, progress_bar))
        wrapper.init_callback(self)  # the user's callbacks were initialised by SB3 already
        return wrapper

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        # SB3 calls this after the callbacks, and not at all when one stops training: the step was
        # stored already, before them (StoreBeforeCallbacks), so the builders never miss a step.
        if self._stored_this_step:
            self._stored_this_step = False
            return
        assert isinstance(replay_buffer, DelayFreeReplayBuffer)  # SB3 passes self.replay_buffer
        self._store_delivered(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    def _store_delivered(
        self,
        replay_buffer: DelayFreeReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Feed one VecEnv step to the transition builders and store the transitions they complete.

        ``buffer_action`` is what the agent chose (SB3's [-1, 1] units). Under an action delay
        κ > 0 the rows are built from the actions the env applied (:meth:`_applied_actions`),
        and the chosen ones go to the builders with their log μ for "retrace"/"cut".
        """
        assert self._builders is not None
        applied, env_actions = self._applied_actions(buffer_action, infos)
        log_mu = self._behaviour_log_probs(buffer_action)
        dropped_before = [b.n_dropped for b in self._builders]
        requests: list[list[ForecastRequest]] = []
        for i, info in enumerate(infos):
            final = bool(dones[i])
            # At an episode's end the VecEnv has already reset: the last observation is in the info.
            last = info["terminal_observation"] if final else self._row(new_obs, i)
            batch = {k: v[None] for k, v in last.items()} if isinstance(last, dict) else np.asarray(last)[None]
            truncated = bool(info.get("TimeLimit.truncated", False))  # a stale end (info["stale"]) is one too
            requests.append(
                self._builders[i].record(
                    applied[i],
                    float(reward[i]),
                    info,
                    self._actor_input(batch, 0),
                    terminated=final and not truncated,
                    truncated=final and truncated,
                    env_action=env_actions[i],
                    behaviour_log_prob=None if log_mu is None else float(log_mu[i]),
                    chosen_action=buffer_action[i],
                )
            )
        # One belief call for every state delivered beside a fresher one, over all envs.
        flat = [r for rs in requests for r in rs]
        forecasts = self._forecast_windows(flat) if flat else []
        offset = 0
        for i, rs in enumerate(requests):
            for tr in self._builders[i].complete(forecasts[offset : offset + len(rs)]):
                replay_buffer.add_transition(tr)
                self.n_transitions += 1
            offset += len(rs)
            self.n_dropped_transitions += self._builders[i].n_dropped - dropped_before[i]
            if dones[i]:
                self._builders[i].start(self._first_state(new_obs, i), self._actor_input(new_obs, i))
        self._last_obs = new_obs

    def _applied_actions(self, buffer_action: np.ndarray, infos: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
        """Each env's action as applied at this step: in SB3's [-1, 1] units (the critic's) and in the env's.

        With κ = ``info["action_delay"]`` = 0 (or absent) that is the chosen action: ``buffer_action``
        and its unscaled form, exactly as before. With κ > 0 the env applied the action chosen at
        t − κ (``initial_action`` for t < κ), reported in ``info["applied_action"]`` (env units):

            applied_env = info["applied_action"],   applied = scale_action(applied_env) = 2 (a − low) / (high − low) − 1
        """
        env_actions = np.array(self.policy.unscale_action(buffer_action), dtype=np.float32)
        applied = np.array(buffer_action, copy=True)
        for i, info in enumerate(infos):
            kappa = int(info.get("action_delay", 0))
            if kappa == 0:
                continue
            if "applied_action" not in info:
                raise ValueError(
                    f"env {i} reports info['action_delay']={kappa} but no info['applied_action']: the critic learns "
                    "on the actions the env applied; use a delay wrapper that reports them (DelayedObservation "
                    "with action_delay does)"
                )
            env_actions[i] = np.reshape(info["applied_action"], env_actions[i].shape)
            applied[i] = self.policy.scale_action(env_actions[i])
        return applied, env_actions

    def _behaviour_log_probs(self, buffer_action: np.ndarray) -> np.ndarray | None:
        """log μ(a_t|v_t) of the actions just taken, per env ("retrace"/"cut" only; else None).

        v_t is the input the builder holds for time t (what the agent acted on); see
        :func:`~sb3_dfbt.common.behaviour.behaviour_log_probs`.
        """
        if self.n_step_correction not in BEHAVIOUR_CORRECTIONS:
            return None
        assert self._builders is not None
        return behaviour_log_probs(self, np.stack([b.inputs[b.t] for b in self._builders]), buffer_action)

    def policy_log_prob(self, inputs: np.ndarray | th.Tensor, actions: np.ndarray | th.Tensor) -> th.Tensor:
        """log π(a|v) of the current actor for scaled actions a ∈ [-1, 1]^d, shape (B,)
        (:func:`~sb3_dfbt.common.behaviour.actor_log_prob`)."""
        return actor_log_prob(self.actor, inputs, actions, self.device)

    # -- the update (SB3's SAC.train with the tensors of the module docstring) ----------------------
    @th.no_grad()
    def critic_row_weights(self, data: DelayFreeSamples) -> th.Tensor | None:
        """w_b, the weight of each row's critic loss, shape (B, 1); None where every row weighs 1.

        A row (s_j, a_j, ..., s_{j+n'}) sums the rewards of the intermediate actions a_{j+i},
        i = 1..n'−1, which the behaviour policy μ took on the inputs v_{j+i}. With π the
        current actor (evaluated now, no gradient) and ρ_i = π(a_{j+i}|v_{j+i}) / μ(a_{j+i}|v_{j+i}):

            None, "mixture":  w = 1
            "retrace":        w = Π_{i=1}^{n'−1} λ min(1, ρ_i)           (= 1 for n' = 1)
            "cut":            w = 1 if ρ_i ≥ cut_ratio for every i < n', else 0

        The critic's loss is then ½ Σ_i mean_b w_b (Q_i(s_j, a_j) − target_b)²: a mean over the
        batch, not renormalised by Σ_b w_b, so down-weighted rows also shrink the step.
        """
        if self.n_step_correction not in BEHAVIOUR_CORRECTIONS:
            return None
        assert data.intermediate_actions is not None and data.intermediate_inputs is not None
        assert data.intermediate_log_probs is not None and data.intermediate_mask is not None
        mask = data.intermediate_mask  # (B, N−1): 1 for i < n'
        B, M = mask.shape
        if M == 0:  # N = 1: every row is 1-step
            return th.ones(B, 1, device=mask.device)
        # log ρ_i = log π(a_{j+i}|v_{j+i}) − log μ(a_{j+i}|v_{j+i}), one actor call for the B (N−1) entries
        log_pi = self.policy_log_prob(
            data.intermediate_inputs.reshape(B * M, *data.intermediate_inputs.shape[2:]),
            data.intermediate_actions.reshape(B * M, -1),
        ).reshape(B, M)
        log_rho = log_pi - data.intermediate_log_probs
        if self.n_step_correction == "retrace":
            # Π_i λ min(1, ρ_i) = exp Σ_i (log λ + min(0, log ρ_i)), over the valid entries only
            log_c_i = np.log(self.retrace_lambda) + th.clamp(log_rho, max=0.0)
            log_c = th.where(mask > 0, log_c_i, th.zeros_like(log_c_i)).sum(dim=1, keepdim=True)
            return th.exp(log_c)
        # cut: 1 while every valid ρ_i ≥ cut_ratio
        kept = (log_rho >= np.log(self.cut_ratio)) | (mask == 0)
        return kept.all(dim=1, keepdim=True).float()

    @th.no_grad()
    def critic_target_values(self, data: DelayFreeSamples, ent_coef: th.Tensor) -> th.Tensor:
        """R + (1 − done) γ^n [min_i Q̄_i(s_{j+n}, a') − α log π(a'|u_{j+n})],  a' ~ π(·|u_{j+n})."""
        next_actions, next_log_prob = self.actor.action_log_prob(data.next_actor_inputs)
        next_q = th.cat(self.critic_target(data.next_observations, next_actions), dim=1)
        next_q = th.min(next_q, dim=1, keepdim=True)[0] - ent_coef * next_log_prob.reshape(-1, 1)
        return data.rewards + (1 - data.dones) * data.discounts * next_q

    def _actor_optimizers(self) -> list[th.optim.Optimizer]:
        return [self.actor.optimizer]

    def _update_other_actors(self, data: DelayFreeSamples, alive: th.Tensor, n_alive: th.Tensor) -> None:
        """Called after each actor update, on the same batch: for algorithms with more than one actor (ADRL)."""

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """SAC's update on delay-free batches: per batch α and the actor (every ``policy_delay``), the critic, Q̄."""
        buffer = self._delay_free_buffer()
        if buffer.size() == 0:
            return  # nothing delivered yet: early steps of a long delay
        self.policy.set_training_mode(True)
        self._update_learning_rates()
        losses = _TrainLosses()
        for gradient_step in range(gradient_steps):
            data = buffer.sample(batch_size)
            if self.use_sde:
                self.actor.reset_noise()
            update_actor = (self._n_updates + gradient_step + 1) % self.policy_delay == 0
            self._gradient_step(data, update_actor, losses)
            if update_actor and self.policy_delay_mode == "catch_up":
                for _ in range(self.policy_delay - 1):  # the updates "skip" would have left out
                    self._actor_only_step(buffer.sample(batch_size), losses)
            if gradient_step % self.target_update_interval == 0:
                # Q̄ ← τ Q + (1 − τ) Q̄
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
        self._n_updates += gradient_steps
        self._record_train(losses, buffer.size())

    def _update_learning_rates(self) -> None:
        """The critic and α follow ``learning_rate``; the actors follow ``actor_learning_rate``."""
        optimizers: list[th.optim.Optimizer] = [self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)
        actor_lr = self.actor_lr_schedule(self._current_progress_remaining)
        for actor_optimizer in self._actor_optimizers():
            update_learning_rate(actor_optimizer, actor_lr)
        self.logger.record("train/actor_learning_rate", actor_lr)

    def _gradient_step(self, data: DelayFreeSamples, update_actor: bool, losses: _TrainLosses) -> None:
        """One batch: α and the actor (when ``update_actor``) around the critic, in SB3's SAC order."""
        # (1 − done): a terminal s_{j+n} is never an actor input.
        alive = 1.0 - data.dones
        n_alive = alive.sum().clamp(min=1.0)
        ent_coef = self._ent_coef()
        losses.ent_coefs.append(ent_coef.item())
        if update_actor:
            # a ~ π(·|u_{j+n}): the actor acts on what the agent sees (forecast / augmented state)
            actions_pi, log_prob = self.actor.action_log_prob(data.next_actor_inputs)
            log_prob = log_prob.reshape(-1, 1)
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                losses.ent_coef_losses.append(self._ent_coef_step(log_prob, alive, n_alive))
        weights = self.critic_row_weights(data)  # None, or w_b for "retrace"/"cut"
        if weights is not None:
            losses.row_weights.append(weights.mean().item())
        losses.critic_losses.append(self._critic_step(data, ent_coef, weights))
        if update_actor:
            losses.actor_losses.append(self._actor_step(data, actions_pi, log_prob, ent_coef, alive, n_alive))
            self._update_other_actors(data, alive, n_alive)

    def _actor_only_step(self, data: DelayFreeSamples, losses: _TrainLosses) -> None:
        """α and the actor on a batch of their own, with no critic update (``policy_delay_mode="catch_up"``)."""
        alive = 1.0 - data.dones
        n_alive = alive.sum().clamp(min=1.0)
        ent_coef = self._ent_coef()
        actions_pi, log_prob = self.actor.action_log_prob(data.next_actor_inputs)
        log_prob = log_prob.reshape(-1, 1)
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            losses.ent_coef_losses.append(self._ent_coef_step(log_prob, alive, n_alive))
        losses.actor_losses.append(self._actor_step(data, actions_pi, log_prob, ent_coef, alive, n_alive))
        self._update_other_actors(data, alive, n_alive)

    def _ent_coef(self) -> th.Tensor:
        """α for this batch: exp(log α) (detached) when it is learned, else the fixed coefficient."""
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            return th.exp(self.log_ent_coef.detach())
        return self.ent_coef_tensor

    def _ent_coef_step(self, log_prob: th.Tensor, alive: th.Tensor, n_alive: th.Tensor) -> float:
        """One update of log α; returns its loss."""
        assert self.ent_coef_optimizer is not None and self.log_ent_coef is not None
        assert isinstance(self.target_entropy, float)  # SAC's set-up turns "auto" into a number
        # α: −log α (log π(a|u_{j+n}) + target entropy), masked by (1 − done)
        ent_coef_loss = -(alive * self.log_ent_coef * (log_prob + self.target_entropy).detach()).sum() / n_alive
        self.ent_coef_optimizer.zero_grad()
        ent_coef_loss.backward()
        self.ent_coef_optimizer.step()
        return ent_coef_loss.item()

    def _critic_step(self, data: DelayFreeSamples, ent_coef: th.Tensor, weights: th.Tensor | None = None) -> float:
        """One update of the critics towards :meth:`critic_target_values`, rows weighted by ``weights``; the loss."""
        target_q = self.critic_target_values(data, ent_coef)
        # critic: ½ Σ_i (Q_i(s_j, a_j) − target)², on the delivered state s_j and the action actually taken, a_j
        current_q = self.critic(data.observations, data.actions)
        if weights is None:
            critic_loss = 0.5 * sum(F.mse_loss(q, target_q) for q in current_q)
        else:  # "retrace"/"cut": ½ Σ_i mean_b w_b (Q_i − target)², the mean over the batch (not over Σ w)
            critic_loss = 0.5 * sum((weights * (q - target_q) ** 2).mean() for q in current_q)
        assert isinstance(critic_loss, th.Tensor)  # a sum of tensors, for the type checker (as in SB3's SAC)
        self.critic.optimizer.zero_grad()
        critic_loss.backward()
        self.critic.optimizer.step()
        return critic_loss.item()

    def _actor_step(
        self,
        data: DelayFreeSamples,
        actions_pi: th.Tensor,
        log_prob: th.Tensor,
        ent_coef: th.Tensor,
        alive: th.Tensor,
        n_alive: th.Tensor,
    ) -> float:
        """One update of the actor on a ~ π(·|u_{j+n}) drawn before the critic's update; returns the loss."""
        # actor: (1 − done) (α log π(a|u_{j+n}) − min_i Q_i(s_{j+n}, a))
        q_pi = th.cat(self.critic(data.next_observations, actions_pi), dim=1)
        actor_loss = (alive * (ent_coef * log_prob - th.min(q_pi, dim=1, keepdim=True)[0])).sum() / n_alive
        self.actor.optimizer.zero_grad()
        actor_loss.backward()
        self.actor.optimizer.step()
        return actor_loss.item()

    def _record_train(self, losses: _TrainLosses, buffer_size: int) -> None:
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(losses.ent_coefs))
        if losses.actor_losses:
            self.logger.record("train/actor_loss", np.mean(losses.actor_losses))
        self.logger.record("train/critic_loss", np.mean(losses.critic_losses))
        self.logger.record("train/buffer_size", buffer_size)
        if losses.ent_coef_losses:
            self.logger.record("train/ent_coef_loss", np.mean(losses.ent_coef_losses))
        if losses.row_weights:
            self.logger.record("train/critic_row_weight", np.mean(losses.row_weights))

    def _excluded_save_params(self) -> list[str]:
        return super()._excluded_save_params() + ["_builders", "actor_lr_schedule", "_stored_this_step"]

    # -- agent files: nothing unpickled unless asked -----------------------------------------------
    @classmethod
    def load(
        cls: type[SelfDelayFree],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        allow_pickle: bool = False,
        **kwargs: Any,
    ) -> SelfDelayFree:
        """SB3's ``load``, except that nothing in the file is unpickled (see :mod:`sb3_dfbt.common.loading`).

        :param path: the saved agent (``.zip`` added to a path without it).
        :param env: the env to load it with (its spaces are used), or None to predict only.
        :param device: the device the agent runs on.
        :param custom_objects: objects that replace the file's entries of the same keys.
        :param print_system_info: print the system the agent was saved on, and this one.
        :param force_reset: must stay True: a loaded agent starts a new episode, because the open transitions
            of the episode it was saved in are not in the file.
        :param allow_pickle: unpickle the file's cloudpickled entries as SB3 does. Unpickling can run any code:
            pass True only for a file you made yourself.
        :param kwargs: attributes to change on the loaded model, as in SB3.
        """
        if not force_reset:
            raise ValueError(
                f"{cls.__name__}.load(force_reset=False) cannot continue the saved episode: its open transitions "
                "(states delivered, rows not yet complete) are not saved with the agent. Load with force_reset=True "
                "(the default); learn(..., reset_num_timesteps=False) then goes on from a new episode"
            )
        if not allow_pickle:
            custom_objects = safe_custom_objects(
                cls, path, env, custom_objects, buffer_classes=(DelayFreeReplayBuffer,)
            )
        return super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=True,
            **kwargs,
        )

    # -- replay buffer files: arrays only, checked against this agent's spaces ---------------------
    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Save the buffer as plain arrays (``.pkl`` is added to a path without it, as SB3 does).

        Unlike SB3's pickle, loading the file runs no code, and the file is written atomically.
        """
        buffer = self._delay_free_buffer()
        if isinstance(path, io.IOBase):
            path.write(buffer.to_bytes())
            return
        path = pathlib.Path(path)
        write_bytes_atomic(path if path.suffix == ".pkl" else path.with_name(path.name + ".pkl"), buffer.to_bytes())

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """Load a buffer saved by :meth:`save_replay_buffer` of an agent with the same spaces (else ``ValueError``)."""
        if not isinstance(path, io.IOBase):
            path = pathlib.Path(path)
            path = path if path.suffix == ".pkl" or path.is_file() else path.with_name(path.name + ".pkl")
            if not path.is_file():
                raise FileNotFoundError(f"no replay buffer at {path}; save one with model.save_replay_buffer()")
        assert isinstance(self.replay_buffer, DelayFreeReplayBuffer)
        self.replay_buffer.load_arrays(path)


@dataclass
class _TrainLosses:
    """What one call of :meth:`DelayFreeCriticSAC.train` logs, one entry per update."""

    ent_coefs: list[float] = field(default_factory=list)
    ent_coef_losses: list[float] = field(default_factory=list)
    actor_losses: list[float] = field(default_factory=list)
    critic_losses: list[float] = field(default_factory=list)
    row_weights: list[float] = field(default_factory=list)  # mean w_b per batch ("retrace"/"cut")


def _as_box(space: spaces.Space, what: str) -> spaces.Box:
    if not isinstance(space, spaces.Box):
        raise TypeError(f"{what} must be a flat Box space, got {space}")
    return space


class HasAttr(Protocol):
    """What :func:`check_delayed_env` needs of an env: a VecEnv, or BPQL's one-env stand-in."""

    def has_attr(self, attr_name: str, /) -> bool: ...


def check_delayed_env(env: HasAttr, algo: str, need_forecast: bool) -> None:
    """Refuse envs without the delay wrapper's bookkeeping, with what to do instead."""
    infos_ok = env.has_attr("delay_low")
    if not infos_ok:
        what = (
            "BeliefObservation(DelayedObservation(env, delay), belief)"
            if need_forecast
            else "DelayedObservation(env, delay)"
        )
        raise TypeError(f"{algo} learns from delivered states only: wrap the env as {what}")

"""DFBT-SAC: SAC with a critic on delivered states and an N-step target bootstrapped on DFBT forecasts.

Every delivered state s_j (delivered at t_j, so its latency is t_j − j) gives one transition,
with n = min(N, t_j − j) (see :mod:`sb3_dfbt.common.transitions`):

    Q(s_j, a_j) ← Σ_{i<n} γ^i r_{j+i} + γ^n (1 − done) [min Q̄(s_{j+n}, a') − α log π(a'|u_{j+n})],  a' ~ π(·|u_{j+n})
    actor: minimise (1 − done) (α log π(a|u_{j+n}) − min Q(s_{j+n}, a)),  a ~ π(·|u_{j+n})

u_{j+n} is ``actor_input="forecast"`` (the paper: ŝ_{j+n}, forecast n from s_j's own window,
one batched belief call per step for the states delivered beside a fresher one) or
``"acted"`` (ŝ_{j+n} from x_{j+n}, the input the agent acted on at time j+n). The env is a
:class:`~sb3_dfbt.BeliefObservation`: the policy acts on ŝ_t, the belief's forecast of the
present. Transitions are stored only once s_{j+n} has been delivered, so training never
touches simulator ground truth.

``n_step_correction`` corrects the off-policy bias of the uncorrected sums (``None``, the paper):
``"mixture"`` stores a row for each n' = 1..n (each once its own s_{j+n'} is delivered), and
``"retrace"`` / ``"cut"`` weigh those rows' critic losses by the current policy's likelihood of
the intermediate behaviour actions (:meth:`~sb3_dfbt.common.delay_free.DelayFreeCriticSAC.critic_row_weights`).

Under realistic delays (DESIGN "Realistic delays") the rows stay exact: lost states start none,
a lost bootstrap falls back to the largest delivered n' < n or the row is dropped
(``model.n_dropped_transitions``), and with an action delay κ the rows carry the actions as
applied; ``actor_input="acted"`` then uses the input the agent chose a_{j+n} on, at j + n − κ.
"""

from __future__ import annotations

import io
import json
import os
import pathlib
from typing import Any, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule, TensorDict
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv
from stable_baselines3.sac.policies import SACPolicy

from sb3_dfbt.belief.base import BeliefModel, check_finite_state
from sb3_dfbt.belief.checkpoint import belief_classes, belief_skeleton, check_belief_size
from sb3_dfbt.common.delay_free import DelayFreeCriticSAC, DelayFreeReplayBuffer, PolicyDelayMode, check_delayed_env
from sb3_dfbt.common.transitions import ACTOR_INPUTS, ActorInput, ForecastRequest, NStepCorrection, forecast_requests
from sb3_dfbt.dfbt_sac.finetune import BeliefFinetuner, EpisodeAssembler
from sb3_dfbt.wrappers.vec_belief import VecBeliefObservation

SelfDFBTSAC = TypeVar("SelfDFBTSAC", bound="DFBTSAC")


class DFBTSAC(DelayFreeCriticSAC):
    """SAC for delayed observations on a DFBT belief (Wu et al., ICML 2025).

    Paper: "Directly Forecasting Belief for Reinforcement Learning with Delays",
    https://arxiv.org/abs/2505.00546 (ICML 2025, https://proceedings.mlr.press/v267/wu25ag.html).
    The critic learns on delivered states with an N-step target bootstrapped on the belief's
    forecasts; the actor acts on ŝ_t, the belief's forecast of the present.

    :param policy: a SAC policy ("MlpPolicy", ...): actor and critic share the state space.
    :param env: ``BeliefObservation(DelayedObservation(env, delay), belief)`` (or a VecEnv of them).
    :param learning_rate: the critic's and the entropy coefficient's learning rate (float or
        schedule); the actor's too unless ``actor_learning_rate`` is given.
    :param buffer_size: the replay buffer's size, in transitions (one per delivered state; one per
        delivered state and n' = 1..n with an ``n_step_correction``).
    :param learning_starts: how many steps of the model to collect transitions for before learning starts
    :param batch_size: Minibatch size for each gradient update
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1)
    :param gamma: the discount factor
    :param train_freq: Update the model every ``train_freq`` steps. Alternatively pass a tuple of frequency and unit
        like ``(5, "step")`` or ``(2, "episode")``.
    :param gradient_steps: How many gradient steps to do after each rollout (see ``train_freq``)
        Set to ``-1`` means to do as many gradient steps as steps done in the environment
        during the rollout.
    :param action_noise: the action noise type (None by default), this can help
        for hard exploration problem. Cf common.noise for the different action noise type.
    :param replay_buffer_class: refused unless ``None`` (the delay-free buffer is built here).
    :param replay_buffer_kwargs: refused unless empty (the delay-free buffer has no options).
    :param optimize_memory_usage: refused unless ``False``.
    :param n_steps: N, the bootstrapping steps; ``n_steps=1`` is DFBT-SAC(1). This is not SAC's
        ``n_steps`` (SB3's NStepReplayBuffer is never built: the delay-aware buffer does the sums).
    :param ent_coef: Entropy regularization coefficient. (Equivalent to
        inverse of reward scale in the original SAC paper.)  Controlling exploration/exploitation trade-off.
        Set it to 'auto' to learn it automatically (and 'auto_0.1' for using 0.1 as initial value)
    :param target_update_interval: update the target network every ``target_network_update_freq``
        gradient steps.
    :param target_entropy: target entropy when learning ``ent_coef`` (``ent_coef = 'auto'``)
    :param actor_input: what the actor learns on for s_{j+n}: ``"forecast"`` (forecast n from
        s_j's window, the paper) or ``"acted"`` (the belief state the agent acted on at j+n).
    :param actor_learning_rate: the actor's learning rate (``None``: ``learning_rate``, which the
        critic and the entropy coefficient use; the paper: 3e-4 actor, 1e-3 critic).
    :param policy_delay: actor and entropy updates every ``policy_delay`` critic updates (paper: 2).
    :param policy_delay_mode: ``"skip"`` (SB3 and TD3: one actor and α update then, so 1/``policy_delay`` of
        the critic's) or ``"catch_up"`` (the authors' code: ``policy_delay`` of them then, each on its own
        batch, so as many as the critic's).
    :param n_step_correction: ``None`` (the paper's uncorrected n-step sums: one row per
        delivered state), ``"mixture"`` (one row for each n' = 1..n, as the authors' code does in
        effect: Σ_j n_j rows per episode), ``"retrace"`` (those rows, each critic loss weighted by
        Π_{i=1}^{n'−1} λ min(1, π(a_{j+i}|v_{j+i}) / μ(a_{j+i}|v_{j+i})), μ stored when the action
        was taken, π the current actor) or ``"cut"`` (those rows, weight 0 once an intermediate
        action's π/μ is below ``cut_ratio``). "retrace" and "cut" refuse ``action_noise`` and
        ``use_sde`` (μ would not be SAC's squashed Gaussian).
    :param retrace_lambda: λ of ``"retrace"``, in (0, 1].
    :param cut_ratio: the smallest π/μ a ``"cut"`` row keeps, in (0, 1).
    :param belief_finetune: fine-tune the belief online on finished episodes (off by default;
        the env must be a single-process VecEnv so the belief can be trained in place).
    :param finetune_every: env steps between fine-tuning rounds.
    :param finetune_updates: belief updates per round.
    :param finetune_lr: the belief's learning rate for fine-tuning.
    :param finetune_batch_size: windows per belief update.
    :param finetune_episodes: how many recent episodes fine-tuning draws windows from.
    :param use_sde: Whether to use generalized State Dependent Exploration (gSDE)
        instead of action noise exploration (default: False)
    :param sde_sample_freq: Sample a new noise matrix every n steps when using gSDE
        Default: -1 (only sample at the beginning of the rollout)
    :param use_sde_at_warmup: Whether to use gSDE instead of uniform sampling
        during the warm up phase (before learning starts)
    :param stats_window_size: Window size for the rollout logging, specifying the number of episodes to average
        the reported success rate, mean episode length, and mean reward over
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: Verbosity level: 0 for no output, 1 for info messages (such as device or wrappers used), 2 for
        debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
        Setting it to auto, the code will be run on the GPU if possible.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance

    ``model.n_transitions`` counts the rows stored and ``model.n_dropped_transitions`` the rows dropped
    because their bootstrap states were lost (both saved with the agent). Fine-tuning trains on the
    runs of consecutive delivered states of each finished episode (split around its lost states).

    The env's belief is saved with the agent (fine-tuned weights included). ``DFBTSAC.load``
    and ``set_env`` put those weights into the env's belief, so a loaded agent acts with the
    belief it was trained with; without an env, ``model.belief`` is rebuilt from the file.

    Example:
        >>> import gymnasium as gym
        >>> from sb3_dfbt import BeliefObservation, DelayedObservation, DFBTSAC
        >>> from sb3_dfbt.belief import DFBT
        >>> env = BeliefObservation(DelayedObservation(gym.make("Pendulum-v1"), 4), DFBT(3, 1, horizon=4))
        >>> model = DFBTSAC("MlpPolicy", env, n_steps=8, learning_starts=150).learn(200)  # one 200-step episode
        >>> model.n_steps, model.n_transitions  # one transition per delivered state
        (8, 200)
    """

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
        actor_input: ActorInput = "forecast",
        actor_learning_rate: float | Schedule | None = None,
        policy_delay: int = 1,
        policy_delay_mode: PolicyDelayMode = "skip",
        n_step_correction: NStepCorrection = None,
        retrace_lambda: float = 1.0,
        cut_ratio: float = 0.1,
        belief_finetune: bool = False,
        finetune_every: int = 1_000,
        finetune_updates: int = 50,
        finetune_lr: float = 1e-4,
        finetune_batch_size: int = 32,
        finetune_episodes: int = 100,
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
        if actor_input not in ACTOR_INPUTS:
            raise ValueError(
                f"actor_input={actor_input!r}: use 'forecast' (the paper) or 'acted' (what the agent acted on)"
            )
        self.actor_input = actor_input
        self.belief_finetune = belief_finetune
        self.finetune_every, self.finetune_updates = finetune_every, finetune_updates
        self.finetune_lr, self.finetune_batch_size, self.finetune_episodes = (
            finetune_lr,
            finetune_batch_size,
            finetune_episodes,
        )
        self._finetuner: BeliefFinetuner | None = None
        self.belief_checkpoint: str | None = None
        #: The belief's class and shape (plain data, saved with the agent) so it can be rebuilt on load.
        self.belief_spec: dict[str, Any] | None = None
        self.belief: BeliefModel | None = None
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
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            actor_learning_rate=actor_learning_rate,
            policy_delay=policy_delay,
            policy_delay_mode=policy_delay_mode,
            n_step_correction=n_step_correction,
            retrace_lambda=retrace_lambda,
            cut_ratio=cut_ratio,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=_init_setup_model,
        )

    def learn(
        self: SelfDFBTSAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "DFBTSAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDFBTSAC:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    # -- the env's belief ------------------------------------------------------------------------
    def _vec_belief(self) -> VecBeliefObservation | None:
        """The VecBeliefObservation wrapper around the envs, if that is how beliefs are run."""
        inner = self.env
        while inner is not None and hasattr(inner, "venv"):
            if isinstance(inner, VecBeliefObservation):
                return inner
            inner = inner.venv
        return None

    def _vec_env(self) -> VecEnv:
        assert self.env is not None, "this needs the agent's env (set_env)"
        return self.env

    def _env_beliefs(self) -> list[BeliefModel]:
        vec = self._vec_belief()
        return [vec.belief] if vec is not None else self._vec_env().get_attr("belief")

    def _env_device(self) -> th.device:
        vec = self._vec_belief()
        return vec.device if vec is not None else self._vec_env().get_attr("device")[0]

    def _in_process_beliefs(self) -> list[BeliefModel]:
        """The beliefs the envs act with, as objects of this process (fine-tuning trains them in place)."""
        if not self._beliefs_in_process():
            raise ValueError(
                "belief_finetune=True trains the env's belief in place: use a DummyVecEnv (not SubprocVecEnv)"
            )
        return self._env_beliefs()

    def _adopt_env_belief(self) -> None:
        """Take the env's belief as the agent's; an agent that already has weights puts them into the env."""
        env_belief = self._env_beliefs()[0]
        spec = _belief_spec(env_belief)
        if self.belief_spec is not None and spec is not None and spec != self.belief_spec:
            raise ValueError(
                f"this agent was trained with the belief {self.belief_spec}, but the env's belief is {spec}: "
                "build the env with the agent's belief (`BeliefObservation(..., model.belief)`) or the "
                "checkpoint it came from"
            )
        own = self.belief
        if own is not None and own is not env_belief:
            self._push_belief_weights(own)
            if not self._beliefs_in_process():
                env_belief = own  # the envs' copies now hold own's weights
        self.belief, self.belief_spec = env_belief, spec if self.belief_spec is None else self.belief_spec

    def _beliefs_in_process(self) -> bool:
        return self._vec_belief() is not None or isinstance(_innermost(self.env), DummyVecEnv)

    def _push_belief_weights(self, source: BeliefModel) -> None:
        """Put ``source``'s weights into every env's belief (in place here, by ``env_method`` in subprocesses)."""
        if self._beliefs_in_process():
            for belief in self._env_beliefs():
                if belief is not source:
                    belief.load_state_dict(source.state_dict())
        else:
            self._vec_env().env_method("set_belief_weights", {k: v.cpu() for k, v in source.state_dict().items()})

    def _setup_model(self) -> None:
        if self.env is not None:
            check_delayed_env(self.env, type(self).__name__, need_forecast=True)
            if not self.env.has_attr("belief") and self._vec_belief() is None:
                raise TypeError(
                    "DFBTSAC acts on forecasts: wrap the env as BeliefObservation(DelayedObservation(env, "
                    "delay), belief)"
                )
            vec = self._vec_belief()
            #: The belief checkpoint the agent was trained with (saved with the model; None if not from a file).
            if self.belief_checkpoint is None:
                self.belief_checkpoint = vec.belief_path if vec is not None else self.env.get_attr("belief_path")[0]
            self._adopt_env_belief()
        elif self.belief is None and self.belief_spec is not None:  # loading without an env
            self.belief = _build_belief(self.belief_spec)
        super()._setup_model()

    @classmethod
    def load(
        cls: type[SelfDFBTSAC],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        allow_pickle: bool = False,
        **kwargs: Any,
    ) -> SelfDFBTSAC:
        """:meth:`DelayFreeCriticSAC.load` (nothing in the file is unpickled unless ``allow_pickle``, only for a
        file you made), whose refusals of the stored belief (spec and weights) reach the caller, naming the file.

        SB3 answers any ``ValueError`` from ``set_parameters`` by trying a patch for old DQN files, which
        fails here with ``KeyError: 'policy.optimizer'``; the ``ValueError`` that caused it is raised instead.
        """
        try:
            return super().load(
                path, env, device, custom_objects, print_system_info, force_reset, allow_pickle=allow_pickle, **kwargs
            )
        except KeyError as exc:
            if not (isinstance(exc.__context__, ValueError) and exc.args == ("policy.optimizer",)):
                raise
            error = exc.__context__
        except ValueError as exc:
            error = exc
        if str(error).startswith("the saved agent's") and isinstance(path, (str, os.PathLike)):
            raise ValueError(f"{path}: {error}") from None  # _build_belief's and set_parameters' checks
        raise error

    def set_parameters(
        self, load_path_or_dict: str | TensorDict, exact_match: bool = True, device: th.device | str = "auto"
    ) -> None:
        if not isinstance(load_path_or_dict, dict):
            _, load_path_or_dict, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
        belief_state: Any = load_path_or_dict.get("belief")
        if belief_state is not None:  # untrusted like a belief checkpoint: dense, finite, std > 0
            check_finite_state(belief_state, "the saved agent's belief.pth")
        super().set_parameters(load_path_or_dict, exact_match, device)
        if self.env is not None and self.belief is not None:
            self._push_belief_weights(self.belief)  # the other envs' beliefs, and copies in subprocesses

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset)
        self._adopt_env_belief()

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return (state_dicts + ["belief"] if self.belief_spec is not None else state_dicts), variables

    def save_belief(self, path: str | os.PathLike) -> None:
        """Write the env's (possibly fine-tuned) belief as a checkpoint."""
        belief = self._env_beliefs()[0] if self.env is not None else self.belief
        if belief is None:
            raise ValueError(
                "this agent has no belief of its own (its class is not one sb3-dfbt rebuilds): "
                "set_env() with the env it acts in, then save_belief() saves that env's belief"
            )
        belief.save(path, {"finetuned_updates": getattr(self._finetuner, "updates", 0)})

    def _excluded_save_params(self) -> list[str]:
        return super()._excluded_save_params() + ["belief", "_finetuner", "_assemblers", "_forecast_source"]

    # -- forecasts for the states delivered beside a fresher one -------------------------------------
    def _forecast_windows(self, requests: list[ForecastRequest]) -> list[np.ndarray]:
        """Forecast n from each delivered state's own window: one batched call, the env's belief and device."""
        belief, device = self._forecast_source
        return forecast_requests(belief, requests, device)

    # -- optional online fine-tuning of the belief ------------------------------------------------
    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        env_reset = reset_num_timesteps or self._last_obs is None  # SB3 resets the env exactly then
        builders = self._builders
        result = super()._setup_learn(
            total_timesteps,
            callback=callback,
            reset_num_timesteps=reset_num_timesteps,
            tb_log_name=tb_log_name,
            progress_bar=progress_bar,
        )
        self._forecast_source = (self._env_beliefs()[0], self._env_device())
        if self.belief_finetune:
            beliefs = self._in_process_beliefs()
            if self._finetuner is None or self._finetuner.belief is not beliefs[0]:
                self._finetuner = BeliefFinetuner(
                    beliefs[0], self.finetune_lr, self.finetune_batch_size, self.finetune_episodes, self.seed
                )
                self._last_finetune = self.num_timesteps
            self._setup_assemblers(kept=self._builders is builders, env_reset=env_reset)
        return result

    def _setup_assemblers(self, kept: bool, env_reset: bool) -> None:
        """Keep the fine-tune collectors exactly when the transition builders are kept, else start them afresh.

        A resumed ``learn()`` goes on with the episodes under way (as the builders do). Fresh
        collectors start from the reset's s_0 (d_0 = 0, so the observation is a delivered
        state); without a reset the observation is a forecast, so they skip the episode under
        way and collect from the next reset on.
        """
        assemblers: list[EpisodeAssembler] | None = getattr(self, "_assemblers", None)
        if kept and assemblers is not None and len(assemblers) == self.n_envs:
            return
        self._assemblers = [
            EpisodeAssembler(self._first_state(self._last_obs, i) if env_reset else None) for i in range(self.n_envs)
        ]

    def _store_delivered(
        self,
        replay_buffer: DelayFreeReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        if self.belief_finetune:
            assert self._finetuner is not None  # made by _setup_learn
            _, env_actions = self._applied_actions(buffer_action, infos)  # the windows hold the applied actions
            for i, info in enumerate(infos):
                final = bool(dones[i])
                truncated = bool(info.get("TimeLimit.truncated", False))
                # the finished episode, split around its lost states (never filled with forecasts)
                for episode in self._assemblers[i].step(
                    env_actions[i], float(reward[i]), info, final, final and not truncated
                ):
                    self._finetuner.add(episode)
                if final:  # the VecEnv has reset: s_0 of the next episode was delivered with it (d_0 = 0)
                    self._assemblers[i] = EpisodeAssembler(self._first_state(new_obs, i))
        super()._store_delivered(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        super().train(gradient_steps, batch_size)
        if self.belief_finetune and self.num_timesteps - self._last_finetune >= self.finetune_every:
            self._last_finetune = self.num_timesteps
            assert self._finetuner is not None  # made by _setup_learn
            loss = self._finetuner.train(self.finetune_updates)
            if loss is not None:
                beliefs = self._in_process_beliefs()
                for other in beliefs[1:]:
                    if other is not beliefs[0]:
                        other.load_state_dict(beliefs[0].state_dict())
                self.logger.record("belief/finetune_loss", loss)
                self.logger.record("belief/finetune_updates", self._finetuner.updates)

    def _critic_state(self, obs: Any, i: int) -> np.ndarray:
        return np.asarray(obs[i])  # at reset (d_0 = 0, κ = 0) the belief state is s_0 itself

    def _first_state(self, obs: Any, i: int) -> np.ndarray:
        """s_0 of env i's new episode. With no action delay the belief state at reset is s_0 itself
        (d_0 = 0); with κ > 0 the agent observes ŝ_κ, the state its first decision meets, so s_0 comes
        from the reset's own delivery (its info's ``arrived_observations``, index 0)."""
        reset_infos = getattr(_innermost(self.env), "reset_infos", None) or []
        info = reset_infos[i] if i < len(reset_infos) else {}
        if int(info.get("action_delay", 0)) == 0:
            return self._critic_state(obs, i)
        if [int(k) for k in info.get("arrived_indices", ())] != [0]:
            raise RuntimeError(
                f"env {i} has action_delay={info['action_delay']} but its reset info does not deliver s_0 "
                "(arrived_indices [0]): DFBTSAC needs it, as its observation at reset is a forecast"
            )
        return np.asarray(info["arrived_observations"][0])

    def _actor_input(self, obs: Any, i: int) -> np.ndarray:
        return np.asarray(obs[i])


def _innermost(env: Any) -> Any:
    while hasattr(env, "venv"):
        env = env.venv
    return env


def _belief_spec(belief: BeliefModel) -> dict[str, Any] | None:
    """Plain data that rebuilds ``belief``'s architecture; None for a class sb3-dfbt does not know."""
    name = type(belief).__name__
    if belief_classes().get(name) is not type(belief):
        return None
    spec = {
        "model": name,
        "obs_dim": belief.obs_dim,
        "act_dim": belief.act_dim,
        "horizon": belief.horizon,
        "config": dict(belief.config),
    }
    return json.loads(json.dumps(spec))  # as it comes back from the saved agent


def _build_belief(spec: Any) -> BeliefModel:
    """Rebuild the agent's belief from its saved spec, checked before anything is allocated."""
    where = "the saved agent's belief_spec"
    if not isinstance(spec, dict) or not {"model", "obs_dim", "act_dim", "horizon", "config"} <= set(spec):
        raise ValueError(f"{where} must be a dict with model, obs_dim, act_dim, horizon and config; got {spec!r:.200}")
    skeleton = belief_skeleton(
        where,
        spec["model"],
        obs_dim=spec["obs_dim"],
        act_dim=spec["act_dim"],
        horizon=spec["horizon"],
        config=spec["config"],
    )
    check_belief_size(where, skeleton.state_dict(), f"it describes a {spec['model']} of")  # as load_belief does
    return type(skeleton)(skeleton.obs_dim, skeleton.act_dim, skeleton.horizon, **skeleton.config).eval()

"""The delay-free critic shared by DFBT-SAC and BPQL.

Both learn Q on *observed* states, which are delay-free once delivered, and train the actor
on what the agent acts on: DFBT-SAC's forecasts, or BPQL's augmented state. For a stored
transition (s_k, a_k, R, γ^n, done, s_{k+n}, u_{k+n}):

    target = R + (1 - done) γ^n [min_j Q̄_j(s_{k+n}, a') − α log π(a'|u_{k+n})],   a' ~ π(·|u_{k+n})
    critic: minimise ½ Σ_j (Q_j(s_k, a_k) − target)²
    actor:  minimise α log π(a|u_{k+n}) − min_j Q_j(s_{k+n}, a),                   a ~ π(·|u_{k+n})

The only difference from SB3's SAC is which tensor feeds which network, so the algorithms
subclass :class:`~stable_baselines3.SAC` and replace its buffer, its transition storage and
its ``train``.
"""

from __future__ import annotations

from typing import Any, Literal, NamedTuple

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_dfbt.common.transitions import DelayedTransitionBuilder, Transition


class DelayFreeSamples(NamedTuple):
    observations: th.Tensor  # s_k
    actions: th.Tensor  # a_k
    next_observations: th.Tensor  # s_{k+n}
    dones: th.Tensor
    rewards: th.Tensor  # Σ_{i<n} γ^i r_{k+i}
    discounts: th.Tensor  # γ^n
    next_actor_inputs: th.Tensor  # u_{k+n}


class DelayFreeReplayBuffer(ReplayBuffer):
    """Flat storage of causal n-step transitions (envs emit them at their own pace).

    A ``ReplayBuffer`` for SB3 (``save_replay_buffer``/``load_replay_buffer`` work), with its
    own storage: one row per transition, not one per env step.

    ``observation_space`` is the critic's (the observed state); ``actor_input_space`` is the
    space of u_{k+n}.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        actor_input_space: spaces.Box | None = None,
    ):
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=1)
        if optimize_memory_usage:
            raise ValueError("DelayFreeReplayBuffer does not support optimize_memory_usage")
        self.optimize_memory_usage = False
        self.handle_timeout_termination = False  # truncation is handled when transitions are built
        actor_input_space = actor_input_space or observation_space
        N = self.buffer_size
        self.observations = np.zeros((N, *self.obs_shape), dtype=np.float32)
        self.next_observations = np.zeros((N, *self.obs_shape), dtype=np.float32)
        self.next_actor_inputs = np.zeros((N, *actor_input_space.shape), dtype=np.float32)
        self.actions = np.zeros((N, self.action_dim), dtype=np.float32)
        self.rewards = np.zeros((N, 1), dtype=np.float32)
        self.discounts = np.zeros((N, 1), dtype=np.float32)
        self.dones = np.zeros((N, 1), dtype=np.float32)

    def add(self, *args, **kwargs) -> None:
        raise TypeError("DelayFreeReplayBuffer is filled with add_transition(); SB3's add() has no delay bookkeeping")

    def add_transition(self, tr: Transition) -> None:
        p = self.pos
        self.observations[p] = tr.observation
        self.next_observations[p] = tr.next_observation
        self.next_actor_inputs[p] = np.asarray(tr.next_actor_input).reshape(self.next_actor_inputs.shape[1:])
        self.actions[p] = np.asarray(tr.action).reshape(-1)
        self.rewards[p] = tr.reward
        self.discounts[p] = tr.discount
        self.dones[p] = float(tr.done)
        self.pos = (p + 1) % self.buffer_size
        self.full = self.full or self.pos == 0

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> DelayFreeSamples:
        return self._get_samples(np.random.randint(0, self.size(), size=batch_size), env)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> DelayFreeSamples:
        data = (
            self.observations[batch_inds],
            self.actions[batch_inds],
            self.next_observations[batch_inds],
            self.dones[batch_inds],
            self.rewards[batch_inds],
            self.discounts[batch_inds],
            self.next_actor_inputs[batch_inds],
        )
        return DelayFreeSamples(*(self.to_torch(x) for x in data))


class DelayFreeCriticSAC(SAC):
    """SAC whose critic learns on delivered states and whose actor learns on the agent's inputs.

    Subclasses set ``actor_input`` (``"forecast"`` or ``"agent"``) and implement
    :meth:`_critic_state` / :meth:`_actor_input` for one env's observation.
    """

    actor_input: Literal["forecast", "agent"] = "forecast"

    def __init__(self, policy, env, n_steps: int = 8, **kwargs: Any):
        if kwargs.pop("replay_buffer_class", None) not in (None, DelayFreeReplayBuffer):
            raise ValueError(f"{type(self).__name__} builds its own DelayFreeReplayBuffer; do not pass replay_buffer_class")
        if int(n_steps) < 1:
            raise ValueError(f"n_steps={n_steps} must be >= 1")
        init_setup = kwargs.pop("_init_setup_model", True)
        super().__init__(policy, env, replay_buffer_class=DelayFreeReplayBuffer, _init_setup_model=False, **kwargs)
        self.n_steps = int(n_steps)
        self._builders: list[DelayedTransitionBuilder] | None = None
        if init_setup:
            self._setup_model()

    # -- set-up -------------------------------------------------------------------------------
    def _delay_horizon(self) -> int:
        horizons = self.env.get_attr("horizon") if self.env is not None else []
        return int(max(horizons)) if horizons else self.n_steps

    def _actor_input_space(self) -> spaces.Box:
        return self.observation_space

    def _critic_space(self) -> spaces.Box:
        return self.observation_space

    def _setup_model(self) -> None:
        if self.replay_buffer is None:  # built here, so SAC's set-up keeps it as it is
            self.replay_buffer = DelayFreeReplayBuffer(
                self.buffer_size, self._critic_space(), self.action_space, self.device, actor_input_space=self._actor_input_space()
            )
        # SAC's own n-step buffer must not be built: this buffer does the sums itself.
        n_steps, self.n_steps = self.n_steps, 1
        try:
            super()._setup_model()
        finally:
            self.n_steps = n_steps

    def _setup_learn(self, total_timesteps, callback=None, reset_num_timesteps=True, tb_log_name="run", progress_bar=False):
        reset = reset_num_timesteps or self._last_obs is None
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if self._vec_normalize_env is not None:
            raise ValueError(f"{type(self).__name__} does not support VecNormalize: the critic needs raw delivered states")
        if reset or self._builders is None:
            horizon = self._delay_horizon()
            self._builders = []
            for i in range(self.n_envs):
                builder = DelayedTransitionBuilder(self.n_steps, self.gamma, horizon, self.actor_input)
                builder.start(self._critic_state(self._last_obs, i), self._actor_input(self._last_obs, i))
                self._builders.append(builder)
        return result

    def _critic_state(self, obs, i: int) -> np.ndarray:
        raise NotImplementedError

    def _actor_input(self, obs, i: int) -> np.ndarray:
        raise NotImplementedError

    @staticmethod
    def _row(obs, i: int):
        return {k: v[i] for k, v in obs.items()} if isinstance(obs, dict) else obs[i]

    # -- storing causal transitions -----------------------------------------------------------
    def _store_transition(self, replay_buffer, buffer_action, new_obs, reward, dones, infos) -> None:
        assert self._builders is not None
        for i, info in enumerate(infos):
            final = bool(dones[i])
            # At an episode's end the VecEnv has already reset: the last observation is in the info.
            last = info["terminal_observation"] if final else self._row(new_obs, i)
            batch = {k: v[None] for k, v in last.items()} if isinstance(last, dict) else np.asarray(last)[None]
            truncated = bool(info.get("TimeLimit.truncated", False))
            for tr in self._builders[i].step(buffer_action[i], float(reward[i]), info, self._actor_input(batch, 0), final and not truncated, final and truncated):
                replay_buffer.add_transition(tr)
            if final:
                self._builders[i].start(self._critic_state(new_obs, i), self._actor_input(new_obs, i))
        self._last_obs = new_obs

    # -- the update (SB3's SAC.train with the tensors of the module docstring) ----------------------
    @th.no_grad()
    def critic_target_values(self, data: DelayFreeSamples, ent_coef: th.Tensor) -> th.Tensor:
        """R + (1 − done) γ^n [min_j Q̄_j(s_{k+n}, a') − α log π(a'|u_{k+n})],  a' ~ π(·|u_{k+n})."""
        next_actions, next_log_prob = self.actor.action_log_prob(data.next_actor_inputs)
        next_q = th.cat(self.critic_target(data.next_observations, next_actions), dim=1)
        next_q = th.min(next_q, dim=1, keepdim=True)[0] - ent_coef * next_log_prob.reshape(-1, 1)
        return data.rewards + (1 - data.dones) * data.discounts * next_q

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        if self.replay_buffer.size() == 0:
            return  # nothing delivered yet: early steps of a long delay
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        ent_coef_losses, ent_coefs, actor_losses, critic_losses = [], [], [], []
        for gradient_step in range(gradient_steps):
            data: DelayFreeSamples = self.replay_buffer.sample(batch_size)
            if self.use_sde:
                self.actor.reset_noise()

            # a ~ π(·|u_{k+n}): the actor acts on what the agent sees (forecast / augmented state)
            actions_pi, log_prob = self.actor.action_log_prob(data.next_actor_inputs)
            log_prob = log_prob.reshape(-1, 1)

            ent_coef_loss = None
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                ent_coef_losses.append(ent_coef_loss.item())
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()
            else:
                ent_coef = self.ent_coef_tensor
            ent_coefs.append(ent_coef.item())

            target_q = self.critic_target_values(data, ent_coef)

            # critic on the observed state s_k and the action actually taken, a_k
            current_q = self.critic(data.observations, data.actions)
            critic_loss = 0.5 * sum(F.mse_loss(q, target_q) for q in current_q)
            critic_losses.append(critic_loss.item())
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            # actor: α log π(a|u_{k+n}) − min_j Q_j(s_{k+n}, a)
            q_pi = th.cat(self.critic(data.next_observations, actions_pi), dim=1)
            actor_loss = (ent_coef * log_prob - th.min(q_pi, dim=1, keepdim=True)[0]).mean()
            actor_losses.append(actor_loss.item())
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        self.logger.record("train/buffer_size", self.replay_buffer.size())
        if ent_coef_losses:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))

    def _excluded_save_params(self) -> list[str]:
        return super()._excluded_save_params() + ["_builders"]


def check_delayed_env(env: VecEnv, algo: str, need_forecast: bool) -> None:
    """Refuse envs without the delay wrapper's bookkeeping, with what to do instead."""
    infos_ok = env.has_attr("delay_low")
    if not infos_ok:
        what = "BeliefObservation(DelayedObservation(env, delay), belief)" if need_forecast else "DelayedObservation(env, delay)"
        raise TypeError(f"{algo} learns from delivered states only: wrap the env as {what}")

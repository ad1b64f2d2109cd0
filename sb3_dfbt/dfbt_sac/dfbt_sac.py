"""DFBT-SAC: SAC with a critic on observed states and an N-step target bootstrapped on DFBT forecasts.

For the observed state s_k (k = t − d_t) and n = min(N, d_t), with ŝ_{k+n} = forecast n from x_t:

    Q(s_k, a_k) ← Σ_{i<n} γ^i r_{k+i} + γ^n (1 − done) [min Q̄(s_{k+n}, a') − α log π(a'|ŝ_{k+n})],  a' ~ π(·|ŝ_{k+n})
    actor: minimise α log π(a|ŝ_{k+n}) − min Q(s_{k+n}, a),  a ~ π(·|ŝ_{k+n})

The env is a :class:`~sb3_dfbt.BeliefObservation`: the policy acts on ŝ_t, the belief's
forecast of the present. Transitions are stored only once s_{k+n} has been delivered, so
training never touches simulator ground truth.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_dfbt.common.delay_free import DelayFreeCriticSAC, check_delayed_env


class DFBTSAC(DelayFreeCriticSAC):
    """SAC for delayed observations on a DFBT belief (Wu et al., ICML 2025).

    :param policy: a SAC policy ("MlpPolicy", ...): actor and critic share the state space.
    :param env: ``BeliefObservation(DelayedObservation(env, delay), belief)`` (or a VecEnv of them).
    :param n_steps: N, the bootstrapping steps; ``n_steps=1`` is DFBT-SAC(1). This is not SAC's
        ``n_steps`` (SB3's NStepReplayBuffer is never built: the delay-aware buffer does the sums).
    :param belief_finetune: fine-tune the belief online on finished episodes (off by default;
        the env must be a single-process VecEnv so the belief can be trained in place).
    :param finetune_every: env steps between fine-tuning rounds.
    :param finetune_updates: belief updates per round.
    :param finetune_lr: the belief's learning rate for fine-tuning.
    :param finetune_batch_size: windows per belief update.
    :param finetune_episodes: how many recent episodes fine-tuning draws windows from.
    :param kwargs: everything else goes to :class:`~stable_baselines3.SAC`.

    Example:
        >>> import gymnasium as gym
        >>> from sb3_dfbt import BeliefObservation, DelayedObservation, DFBTSAC
        >>> from sb3_dfbt.belief import DFBT
        >>> env = BeliefObservation(DelayedObservation(gym.make("Pendulum-v1"), 4), DFBT(3, 1, horizon=4))
        >>> model = DFBTSAC("MlpPolicy", env, n_steps=8, learning_starts=50).learn(100)
        >>> model.n_steps
        8
    """

    actor_input = "forecast"

    def __init__(
        self,
        policy,
        env,
        n_steps: int = 8,
        belief_finetune: bool = False,
        finetune_every: int = 1_000,
        finetune_updates: int = 50,
        finetune_lr: float = 1e-4,
        finetune_batch_size: int = 32,
        finetune_episodes: int = 100,
        **kwargs: Any,
    ):
        self.belief_finetune = belief_finetune
        self.finetune_every, self.finetune_updates = finetune_every, finetune_updates
        self.finetune_lr, self.finetune_batch_size, self.finetune_episodes = finetune_lr, finetune_batch_size, finetune_episodes
        self._finetuner = None
        self.belief_checkpoint: str | None = None
        super().__init__(policy, env, n_steps=n_steps, **kwargs)

    # -- optional online fine-tuning of the belief ------------------------------------------------
    def _env_beliefs(self) -> list:
        from stable_baselines3.common.vec_env import DummyVecEnv

        if self._vec_belief() is not None:
            return [self._vec_belief().belief]
        inner = self.env
        while hasattr(inner, "venv"):
            inner = inner.venv
        if not isinstance(inner, DummyVecEnv):
            raise ValueError("belief_finetune=True trains the env's belief in place: use a DummyVecEnv (not SubprocVecEnv)")
        return inner.get_attr("belief")

    def _setup_learn(self, *args, **kwargs):
        result = super()._setup_learn(*args, **kwargs)
        if self.belief_finetune:
            from sb3_dfbt.dfbt_sac.finetune import BeliefFinetuner, EpisodeAssembler

            beliefs = self._env_beliefs()
            if self._finetuner is None or self._finetuner.belief is not beliefs[0]:
                self._finetuner = BeliefFinetuner(beliefs[0], self.finetune_lr, self.finetune_batch_size, self.finetune_episodes, self.seed)
                self._last_finetune = self.num_timesteps
            self._assemblers = [EpisodeAssembler(self._critic_state(self._last_obs, i)) for i in range(self.n_envs)]
        return result

    def _store_transition(self, replay_buffer, buffer_action, new_obs, reward, dones, infos) -> None:
        if self.belief_finetune:
            from sb3_dfbt.dfbt_sac.finetune import EpisodeAssembler

            env_actions = self.policy.unscale_action(buffer_action)
            for i, info in enumerate(infos):
                final = bool(dones[i])
                truncated = bool(info.get("TimeLimit.truncated", False))
                episode = self._assemblers[i].step(env_actions[i], float(reward[i]), info, final, final and not truncated)
                if episode is not None:
                    self._finetuner.add(episode)
                    self._assemblers[i] = EpisodeAssembler(self._critic_state(new_obs, i))
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        super().train(gradient_steps, batch_size)
        if self.belief_finetune and self.num_timesteps - self._last_finetune >= self.finetune_every:
            self._last_finetune = self.num_timesteps
            loss = self._finetuner.train(self.finetune_updates)
            if loss is not None:
                beliefs = self._env_beliefs()
                for other in beliefs[1:]:
                    if other is not beliefs[0]:
                        other.load_state_dict(beliefs[0].state_dict())
                self.logger.record("belief/finetune_loss", loss)
                self.logger.record("belief/finetune_updates", self._finetuner.updates)

    def save_belief(self, path) -> None:
        """Write the env's (possibly fine-tuned) belief as a checkpoint."""
        self._env_beliefs()[0].save(path, {"finetuned_updates": getattr(self._finetuner, "updates", 0)})

    def _excluded_save_params(self) -> list[str]:
        return super()._excluded_save_params() + ["_finetuner", "_assemblers"]

    def _vec_belief(self):
        """The VecBeliefObservation wrapper around the envs, if that is how beliefs are run."""
        from sb3_dfbt.wrappers.vec_belief import VecBeliefObservation

        inner = self.env
        while inner is not None and hasattr(inner, "venv"):
            if isinstance(inner, VecBeliefObservation):
                return inner
            inner = inner.venv
        return None

    def _setup_model(self) -> None:
        if self.env is not None:
            check_delayed_env(self.env, type(self).__name__, need_forecast=True)
            if not self.env.has_attr("belief") and self._vec_belief() is None:
                raise TypeError("DFBTSAC acts on forecasts: wrap the env as BeliefObservation(DelayedObservation(env, delay), belief)")
            vec = self._vec_belief()
            #: The belief checkpoint the agent was trained with (saved with the model; None if not from a file).
            self.belief_checkpoint = vec.belief_path if vec is not None else self.env.get_attr("belief_path")[0]
        super()._setup_model()

    def _critic_state(self, obs, i: int) -> np.ndarray:
        return np.asarray(obs[i])  # at reset (d_0 = 0) the belief state is s_0 itself

    def _actor_input(self, obs, i: int) -> np.ndarray:
        return np.asarray(obs[i])

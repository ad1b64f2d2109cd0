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

    def __init__(self, policy, env, n_steps: int = 8, **kwargs: Any):
        super().__init__(policy, env, n_steps=n_steps, **kwargs)

    def _setup_model(self) -> None:
        if self.env is not None:
            check_delayed_env(self.env, type(self).__name__, need_forecast=True)
            if not self.env.has_attr("belief"):
                raise TypeError("DFBTSAC acts on forecasts: wrap the env as BeliefObservation(DelayedObservation(env, delay), belief)")
        super()._setup_model()

    def _critic_state(self, obs, i: int) -> np.ndarray:
        return np.asarray(obs[i])  # at reset (d_0 = 0) the belief state is s_0 itself

    def _actor_input(self, obs, i: int) -> np.ndarray:
        return np.asarray(obs[i])

"""The behaviour policy's log-probability μ(a_t|v_t) of the actions an SB3 SAC agent takes, and its actor's π.

The off-policy corrections of the N-step target (``n_step_correction`` "retrace" and "cut", and the delay-free
``CutNStepSAC``) compare the current actor's π with the μ stored when each action was taken:

    warm-up (SB3 samples a uniformly in the action box, i.e. on [-1, 1]^d scaled):  log μ = −d log 2
    after it (SAC's squashed Gaussian):  log μ = log π_acting(a_t|v_t)
"""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.sac.policies import Actor


@th.no_grad()
def actor_log_prob(
    actor: Actor, inputs: np.ndarray | th.Tensor, actions: np.ndarray | th.Tensor, device: th.device | str
) -> th.Tensor:
    """log π(a|v) of ``actor`` for scaled actions a ∈ [-1, 1]^d, shape (B,).

    SAC's squashed Gaussian, with SB3's own formula: a clipped inside (−1 + ε, 1 − ε) for atanh,
    log π(a|v) = log N(atanh a; m(v), σ(v)) − Σ_k log(1 − a_k² + 1e−6).
    """
    inputs = th.as_tensor(inputs, dtype=th.float32, device=device)
    actions = th.as_tensor(actions, dtype=th.float32, device=device)
    mean, log_std, kwargs = actor.get_action_dist_params(inputs)
    return actor.action_dist.proba_distribution(mean, log_std, **kwargs).log_prob(actions)


def behaviour_log_probs(model: SAC, inputs: np.ndarray, buffer_action: np.ndarray) -> np.ndarray:
    """log μ(a_t|v_t) of the actions ``model`` just took on ``inputs``, one per env.

    Call it right after the env step, before any training on it, so the actor is the one that acted.
    """
    # SB3 counted this step before storing it: the action was drawn while num_timesteps − n_envs < learning_starts.
    if model.num_timesteps - model.n_envs < model.learning_starts:
        return np.full(len(buffer_action), -buffer_action.shape[1] * np.log(2.0))  # d = the action size
    return actor_log_prob(model.actor, inputs, buffer_action, model.device).cpu().numpy()

"""Optuna samplers for rl-zoo3's ``-optimize``: SAC's own search space plus DFBT-SAC's ``n_steps``."""

from __future__ import annotations

from typing import Any

N_STEPS_CAP = 16  # the paper's ablation stops at 8; beyond 16 the forecasts are long and the sums noisy
MAX_N_STEPS_ATTR = "sb3_dfbt_max_n_steps"


def sample_dfbt_sac_params(trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """rl-zoo3's SAC sampler (gamma, batch size, lr, train_freq, tau, net_arch) and N in 1..min(Δ, 16).

    n = min(N, d_t) per transition, so N above the env's largest delay Δ changes nothing: the
    range stops at Δ, which the experiment manager records on the trial before sampling.
    """
    from rl_zoo3.hyperparams_opt import sample_sac_params

    params = sample_sac_params(trial, n_actions, n_envs, additional_args)
    high = int(trial.user_attrs.get(MAX_N_STEPS_ATTR, N_STEPS_CAP))
    params["n_steps"] = trial.suggest_int("n_steps", 1, high)
    return params


def convert_dfbt_sac_params(sampled: dict[str, Any]) -> dict[str, Any]:
    """A stored trial's raw parameters back to DFBTSAC arguments (``n_steps`` passes through)."""
    from rl_zoo3.hyperparams_opt import convert_offpolicy_params

    return convert_offpolicy_params(sampled)

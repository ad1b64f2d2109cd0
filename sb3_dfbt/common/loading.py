"""Loading a saved SB3 agent, without the one warning SB3 gives wrongly on load."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import TypeVar

import gymnasium as gym
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import NStepReplayBuffer

Algorithm = TypeVar("Algorithm", bound=BaseAlgorithm)

# SB3 (2.9.2 here; the check came with DLR-RM/stable-baselines3#2275) warns on every load of an n-step agent:
# the saved model names the NStepReplayBuffer it built itself as a "custom" replay_buffer_class, although its
# saved replay_buffer_kwargs carry n_steps.
SPURIOUS_N_STEP_WARNING = r"`n_steps=\d+` is ignored because a custom `replay_buffer_class` \(`NStepReplayBuffer`\)"


def load_agent_file(
    cls: type[Algorithm], path: str | Path, env: gym.Env | None = None, device: str = "auto"
) -> Algorithm:
    """``cls.load(path, env=env, device=device)``, with the loaded n-step buffer checked, not warned about.

    >>> import tempfile
    >>> from stable_baselines3 import SAC
    >>> path = Path(tempfile.mkdtemp()) / "sac.zip"
    >>> SAC("MlpPolicy", "Pendulum-v1", n_steps=8).save(path)
    >>> load_agent_file(SAC, path).replay_buffer.n_steps
    8
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=SPURIOUS_N_STEP_WARNING)
        model = cls.load(path, env=env, device=device)
    buffer = getattr(model, "replay_buffer", None)
    n_steps, gamma = getattr(model, "n_steps", 1), getattr(model, "gamma", None)
    if isinstance(buffer, NStepReplayBuffer) and (buffer.n_steps, buffer.gamma) != (n_steps, gamma):
        raise ValueError(
            f"{path}: its replay buffer has n_steps={buffer.n_steps}, gamma={buffer.gamma}, but the agent "
            f"n_steps={n_steps}, gamma={gamma}; save the agent again with a matching buffer"
        )
    return model

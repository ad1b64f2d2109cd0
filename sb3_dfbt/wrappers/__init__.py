"""Gymnasium wrappers: delayed observations, and beliefs over them.

``VecBeliefObservation`` (an SB3 VecEnv wrapper) loads on first use, keeping this import light.
"""

from sb3_dfbt.wrappers.belief import BeliefObservation
from sb3_dfbt.wrappers.delay import DelayedObservation, flatten_delayed_observation, parse_delay


def __getattr__(name: str):
    if name == "VecBeliefObservation":
        from sb3_dfbt.wrappers.vec_belief import VecBeliefObservation

        return VecBeliefObservation
    raise AttributeError(f"module 'sb3_dfbt.wrappers' has no attribute {name!r}")


__all__ = [
    "BeliefObservation",
    "DelayedObservation",
    "VecBeliefObservation",
    "flatten_delayed_observation",
    "parse_delay",
]

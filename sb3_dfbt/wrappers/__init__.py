"""Gymnasium wrappers: delayed observations, and beliefs over them."""

from sb3_dfbt.wrappers.belief import BeliefObservation
from sb3_dfbt.wrappers.delay import DelayedObservation, flatten_delayed_observation, parse_delay

__all__ = ["BeliefObservation", "DelayedObservation", "flatten_delayed_observation", "parse_delay"]

"""Gymnasium wrappers: delayed observations (and, later, beliefs over them)."""

from sb3_dfbt.wrappers.delay import DelayedObservation, flatten_delayed_observation, parse_delay

__all__ = ["DelayedObservation", "flatten_delayed_observation", "parse_delay"]

"""sb3-dfbt: reinforcement learning with delayed observations for Stable-Baselines3.

Importing the package is cheap (numpy and gymnasium only); torch-based parts load on use.
"""

from importlib.metadata import PackageNotFoundError, version

from sb3_dfbt.wrappers import DelayedObservation, flatten_delayed_observation

try:
    __version__ = version("sb3-dfbt")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"

__all__ = ["DelayedObservation", "flatten_delayed_observation", "__version__"]

"""Helpers shared by the benchmark scripts."""

from sb3_dfbt.evaluation import machine_description as machine

__all__ = ["machine"]

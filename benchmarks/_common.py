"""Helpers shared by the benchmark scripts."""

from __future__ import annotations

import os
import platform


def machine(*extra: str) -> str:
    """CPU model, core count and the given version strings, for a results table's header."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return ", ".join([cpu, f"{os.cpu_count()} cores", f"Python {platform.python_version()}", *extra])

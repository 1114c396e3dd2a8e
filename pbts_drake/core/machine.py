"""The machine a figure was measured on, named the same way by every command that times something."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def CpuModel() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), else what platform reports."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def MachineName() -> str:
    """The CPU model and core count, e.g. ``"AMD EPYC, 2 cores"``."""
    return f"{CpuModel()}, {os.cpu_count()} cores"

"""What machine a benchmark ran on (recorded beside every result)."""
from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown cpu"


def describe() -> str:
    return f"{os.cpu_count()} cores ({cpu_model()}), no GPU, Python {platform.python_version()}"

"""The machine a measurement ran on, as the report and the benchmarks name it: timings differ between
CPUs (AVX2-only AMD Zen 3 and AVX-512 Intel Xeon both occur), so every figure carries its CPU."""

from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (``platform.processor()`` elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def describe() -> str:
    """``"<model>, <n> cores, <system> <machine>"``."""
    return f"{cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}"

"""Benchmarks (``frepd bench ...``): they print numbers and write JSON; tests never time."""

import os
import platform


def machine_description() -> str:
    """CPU model and core count of this machine, for benchmark records."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores, {platform.system()}"

"""What every benchmark's results say about the machine they were measured on."""

from __future__ import annotations

import os
import platform
import time


def processor_model() -> str:
    """The processor's model name as the kernel reports it (Linux), else the architecture."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_facts(**extra: object) -> dict:
    """CPU, its model, cores, Python and date, plus `extra` (e.g. the load average at the
    start)."""
    return {"cpu": platform.processor() or platform.machine(), "processor": processor_model(),
            "cores": os.cpu_count(), "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d"), **extra}

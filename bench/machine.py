"""What every benchmark's results say about the machine they were measured on."""

from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path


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


def commit() -> str | None:
    """The commit of the checkout the benchmark runs from (None outside a git checkout,
    e.g. a `git archive` snapshot)."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def machine_facts(**extra: object) -> dict:
    """CPU, its model, cores, Python, date and the checkout's commit, plus `extra` (e.g.
    the load average at the start)."""
    return {"cpu": platform.processor() or platform.machine(), "processor": processor_model(),
            "cores": os.cpu_count(), "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d"), "commit": commit(), **extra}

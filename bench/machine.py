"""What every benchmark's results say about the machine they were measured on."""

from __future__ import annotations

import os
import platform
import time


def machine_facts(**extra: object) -> dict:
    """CPU, cores, Python and date, plus `extra` (e.g. the load average at the start)."""
    return {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d"), **extra}

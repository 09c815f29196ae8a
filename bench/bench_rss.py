"""Memory of each process (issue 20, item 5): VmRSS of every child of a `zformation launch`
of paper_fig5 (real time), sampled AT seconds into the run, median per role.

    python bench/bench_rss.py [--python PYTHON] [--at 5] [--config configs/paper_fig5.toml]

--python: the interpreter of another checkout (its venv), to compare two versions in one
sitting; the config is read relative to the current directory.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_facts  # noqa: E402


def rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--python", default=sys.executable)
    parser.add_argument("--at", type=float, default=5.0)
    parser.add_argument("--config", default="configs/paper_fig5.toml")
    args = parser.parse_args()
    out = Path("/tmp") / f"bench-rss-{time.monotonic_ns()}.mcap"
    proc = subprocess.Popen([args.python, "-m", "zformation", "launch", args.config,
                             "--clock", "realtime", "--set", "scenario.duration=15",
                             "--out", str(out), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    pids: dict[int, str] = {}
    assert proc.stdout is not None
    started = None
    for line in proc.stdout:
        event = json.loads(line) if line.startswith("{") else {}
        if event.get("role") == "launch" and event.get("event") == "started":
            pids[event["child_pid"]] = event["child"].split()[0]
        if event.get("role") == "world" and event.get("event") == "start":
            started = time.monotonic()
            break
    assert started is not None, "the run did not start"
    time.sleep(max(0.0, started + args.at - time.monotonic()))
    sampled: dict[str, list[float]] = {}
    for pid, role in pids.items():
        value = rss_mib(pid)
        if value is not None:
            sampled.setdefault(role, []).append(value)
    proc.communicate(timeout=120)
    out.unlink(missing_ok=True)
    result = {"machine": machine_facts(), "python": args.python, "at_s": args.at,
              "vmrss_mib": {role: round(statistics.median(v), 1)
                            for role, v in sorted(sampled.items())}}
    print(json.dumps(result))


if __name__ == "__main__":
    main()

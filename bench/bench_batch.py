"""Benchmark of the batch simulation: ticks per second, real-time factor, peak memory.

Each fleet size runs in its own process (so that peak RSS is its own), logging on, on a
grid fleet (consensus law, c = 5 m, spacing 2 m) with one obstacle per 16 robots.
Usage: python bench/bench_batch.py [--sizes 4,16,64,256,1024] [--out bench/results/batch.json]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import machine_facts


def scenario(n: int, duration: float) -> str:
    cols = int(n ** 0.5 + 0.999)
    obstacles = "".join(
        f'\n[[obstacles]]\ntype = "circle"\n'
        f"center = [{4.0 + 6.0 * (k % 4)}, {-3.0 - 5.0 * (k // 4)}]\nradius = 0.5\n"
        for k in range(max(1, n // 16)))
    return f"""
[scenario]
name = "bench"
duration = {duration}
[control]
avoidance = "consensus"
goal = [{2.0 * cols + 20.0}, {-2.0 * cols}]
[world]
rate = 100.0
[fleet]
count = {n}
layout = "grid"
spacing = 2.0
{obstacles}
"""


def one(n: int, duration: float) -> dict:
    from zformation.config import load_config
    from zformation.sim.batch import run_batch

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(scenario(n, duration))
        config = load_config(path)
        start = time.perf_counter()
        run_batch(config, Path(tmp) / "run.mcap")
        elapsed = time.perf_counter() - start
        size = (Path(tmp) / "run.mcap").stat().st_size
    return {"robots": n, "ticks": config.ticks, "seconds": elapsed,
            "ticks_per_second": config.ticks / elapsed,
            "real_time_factor": config.scenario.duration / elapsed,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "log_mib": size / 2**20}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="4,16,64,256,1024")
    parser.add_argument("--out", default="bench/results/batch.json")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--duration", type=float, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.duration)))
        return
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        duration = 60.0 if n <= 64 else 20.0 if n <= 256 else 10.0
        runs = [json.loads(subprocess.check_output(
            [sys.executable, __file__, "--one", str(n), "--duration", str(duration)]))
            for _ in range(3 if n <= 64 else 1)]
        best = sorted(runs, key=lambda r: r["seconds"])[len(runs) // 2]  # the median run
        rows.append(best)
        print(f"{n:5d} robots: {best['ticks_per_second']:9.0f} ticks/s, "
              f"{best['real_time_factor']:7.1f}x real time, peak RSS "
              f"{best['peak_rss_mib']:6.0f} MiB, log {best['log_mib']:.1f} MiB", flush=True)
    machine = machine_facts()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()

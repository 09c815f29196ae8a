"""Benchmark of the batch simulation: ticks per second, real-time factor, peak memory.

Each run is its own process (so that peak RSS is its own), logging on, on a grid fleet
(consensus law, c = 5 m, spacing 2 m) with one obstacle per 16 robots, on both paths: the
vectorised fleet (perfect links) and the per-robot path as impaired sweeps run it (links
at 100 ms and 20 % loss: the cores on the in-memory bus). A figure is the median of
--repeat runs; `--baseline SRC` runs the same rows with the older code (SRC a checkout of
it, e.g. `git archive REV zformation | tar -x -C SRC`, on PYTHONPATH), alternating run by
run with the current code in the same session, and reports the ratio of the medians.
Usage: python bench/bench_batch.py [--sizes 4,16,64,256,1024] [--per-robot-sizes 4,16,64]
       [--baseline SRC] [--other SRC] [--repeat 3] [--out bench/results/batch.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import machine_facts

IMPAIRED = '\n[links]\ndelay = "100ms"\nloss = 0.2\n'


def scenario(n: int, duration: float, impaired: bool = False) -> str:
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
{obstacles}{IMPAIRED if impaired else ""}"""


def one(n: int, duration: float, impaired: bool) -> dict:
    import zformation
    from zformation.config import load_config
    from zformation.sim.batch import run_batch

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(scenario(n, duration, impaired))
        config = load_config(path)
        start, cpu = time.perf_counter(), time.process_time()
        run_batch(config, Path(tmp) / "run.mcap")
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
        size = (Path(tmp) / "run.mcap").stat().st_size
    return {"ticks": config.ticks, "seconds": elapsed, "cpu_seconds": cpu,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "log_mib": size / 2**20, "package": str(Path(zformation.__file__).parent)}


def whole(n: int, duration: float, impaired: bool, lean: bool) -> dict:
    """`zformation sim` as ``cmd_sim`` does it, timed by phase: the run, then the log read
    once and its metrics."""
    import zformation
    from zformation.analysis.metrics import compute_metrics
    from zformation.config import load_config
    from zformation.runlog import read_run_log
    from zformation.sim.batch import run_batch

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(scenario(n, duration, impaired))
        start, cpu = time.perf_counter(), time.process_time()
        config = load_config(path, ["log.lean=true"] if lean else [])
        run_batch(config, Path(tmp) / "run.mcap")
        simulated = time.perf_counter()
        metrics = compute_metrics(read_run_log(Path(tmp) / "run.mcap"))
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
        size = (Path(tmp) / "run.mcap").stat().st_size
    return {"ticks": config.ticks, "seconds": elapsed, "cpu_seconds": cpu,
            "simulation_seconds": simulated - start, "metrics_seconds": elapsed - (
                simulated - start), "shape_distortion": metrics.shape_distortion,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "log_mib": size / 2**20, "package": str(Path(zformation.__file__).parent)}


def run(n: int, duration: float, impaired: bool, src: str | None,
        mode: str | None = None) -> dict:
    """One run in its own process; `mode` "full" or "lean": `zformation sim` as a whole."""
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([src, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    argv = [sys.executable, __file__, "--one", str(n), "--duration", str(duration)]
    argv += (["--impaired"] if impaired else []) + ([f"--{mode}"] if mode else [])
    start = time.perf_counter()
    out = json.loads(subprocess.check_output(argv, env=env))
    out["process_seconds"] = time.perf_counter() - start
    return out


def summary(runs: list[dict], duration: float) -> dict:
    """The medians of the runs (and the runs)."""
    seconds = statistics.median(r["seconds"] for r in runs)
    cpu = statistics.median(r["cpu_seconds"] for r in runs)
    ticks = runs[0]["ticks"]
    phases = {key: statistics.median(r[key] for r in runs)
              for key in ("simulation_seconds", "metrics_seconds", "process_seconds")
              if key in runs[0]}
    return {"ticks": ticks, "seconds": seconds, "cpu_seconds": cpu, **phases,
            "ticks_per_second": ticks / seconds, "ticks_per_cpu_second": ticks / cpu,
            "real_time_factor": duration / seconds,
            "peak_rss_mib": statistics.median(r["peak_rss_mib"] for r in runs),
            "log_mib": runs[0]["log_mib"], "runs": runs}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="4,16,64,256,1024")
    parser.add_argument("--per-robot-sizes", default="4,16,64")
    parser.add_argument("--baseline", help="a checkout of the older code to run beside")
    parser.add_argument("--other", help="a further checkout run beside, as `other` (e.g. "
                        "the main branch's code, where --baseline is an older one)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", default="bench/results/batch.json")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--duration", type=float, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--impaired", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--whole", action="store_true",
                        help="`zformation sim` as a whole (run, log, metrics), full and lean")
    parser.add_argument("--full", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--lean", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(whole(args.one, args.duration, args.impaired, args.lean)
                         if args.full or args.lean else
                         one(args.one, args.duration, args.impaired)))
        return
    codes = {"current": None, **({"baseline": args.baseline} if args.baseline else {}),
             **({"other": args.other} if args.other else {})}
    modes = ("full", "lean") if args.whole else (None,)
    plan = [("vectorised", n, 60.0 if n <= 64 else 20.0 if n <= 256 else 10.0, mode)
            for n in map(int, filter(None, args.sizes.split(","))) for mode in modes]
    plan += [("per-robot", n, 60.0 if n <= 4 else 20.0 if n <= 16 else 5.0, mode)
             for n in map(int, filter(None, args.per_robot_sizes.split(",")))
             for mode in modes]
    machine = machine_facts(load_average=os.getloadavg()[0])
    rows = []
    for path, n, duration, mode in plan:
        runs: dict[str, list[dict]] = {code: [] for code in codes}
        for _ in range(args.repeat):  # the codes alternate: the machine's load hits both
            for code, src in codes.items():  # the older code has no lean log: its full one
                runs[code].append(run(n, duration, path == "per-robot", src,
                                      "full" if mode and code == "baseline" else mode))
        row = {"path": path, "robots": n, "duration": duration,
               **({"log": mode} if mode else {}),
               **{code: summary(r, duration) for code, r in runs.items()}}
        for code, key in (("baseline", "ratio"), ("other", "ratio_other")):
            if code in codes:
                row[key] = {"ticks_per_second": row["current"]["ticks_per_second"]
                            / row[code]["ticks_per_second"],
                            "ticks_per_cpu_second": row["current"]["ticks_per_cpu_second"]
                            / row[code]["ticks_per_cpu_second"]}
        rows.append(row)
        line = "  ".join(f"{code} {s['ticks_per_second']:8.1f} ticks/s "
                         f"({s['ticks_per_cpu_second']:8.1f} per CPU s), "
                         f"RSS {s['peak_rss_mib']:5.0f} MiB"
                         for code, s in ((c, row[c]) for c in codes))
        ratio = (f"  ratio {row['ratio']['ticks_per_second']:.2f} "
                 f"({row['ratio']['ticks_per_cpu_second']:.2f} CPU)" if args.baseline else "")
        ratio += (f"  against other {row['ratio_other']['ticks_per_second']:.2f}"
                  if args.other else "")
        print(f"{path:10s} {n:5d} robots {mode or '':4s}: {line}{ratio}", flush=True)
    machine["load_average_end"] = os.getloadavg()[0]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"machine": machine, "whole": args.whole,
                                          "rows": rows}, indent=2))


if __name__ == "__main__":
    main()

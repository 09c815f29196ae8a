"""Benchmark of the viewer channels in the batch run log: ticks/s and log MiB without and
with them, for 4, 64 and 1,024 robots (bench_batch.py's grid fleets and obstacles).

Each run is its own process, without then with the viewer channels at their default
rates, timed in CPU seconds of the process (the machine is shared; wall time is given
too). The runs are short: the cost per tick and the size per second settle within a few
seconds of simulated time, once the 10 s trails are full (for 1,024 robots after 4 s:
trails are cut to 8 points each). Medians of 3 runs up to 64 robots. Also the share of
each topic in the file (uncompressed bytes).
Usage: python bench/bench_viewer.py [--sizes 4,64,1024] [--out bench/results/viewer.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from machine import machine_facts

DURATION = {4: 30.0, 64: 15.0, 1024: 8.0}  # s simulated per run


def one(n: int, duration: float, enabled: bool) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_batch import scenario
    from mcap.reader import make_reader

    from zformation.config import load_config
    from zformation.sim.batch import run_batch

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(scenario(n, duration))
        config = load_config(path, [f"viewer.enabled={str(enabled).lower()}"])
        start, cpu = time.perf_counter(), time.process_time()
        run_batch(config, Path(tmp) / "run.mcap")
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
        size = (Path(tmp) / "run.mcap").stat().st_size
        topics: Counter[str] = Counter()
        with open(Path(tmp) / "run.mcap", "rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                raw = channel.message_encoding == "msgpack"
                topics["raw (msgpack)" if raw else channel.topic] += len(message.data)
    return {"robots": n, "viewer": enabled, "ticks": config.ticks, "seconds": elapsed,
            "ticks_per_second": config.ticks / elapsed, "cpu_seconds": cpu,
            "ticks_per_cpu_second": config.ticks / cpu, "log_mib": size / 2**20,
            "uncompressed_mib": {k: round(v / 2**20, 3) for k, v in sorted(topics.items())}}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="4,64,1024")
    parser.add_argument("--out", default="bench/results/viewer.json")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--viewer", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one, DURATION[args.one], args.viewer)))
        return
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        repeats = 3 if n <= 64 else 1  # off and on alternate; the median run of each
        runs = [[json.loads(subprocess.check_output(
            [sys.executable, __file__, "--one", str(n), *(["--viewer"] if on else [])]))
            for on in (False, True)] for _ in range(repeats)]
        pair = [sorted((r[k] for r in runs), key=lambda r: r["cpu_seconds"])[repeats // 2]
                for k in (0, 1)]
        off, on = pair
        rows += pair
        print(f"{n:5d} robots: {off['ticks_per_cpu_second']:8.1f} -> "
              f"{on['ticks_per_cpu_second']:8.1f} ticks per CPU second (wall: "
              f"{off['ticks_per_second']:.1f} -> {on['ticks_per_second']:.1f}), "
              f"log {off['log_mib']:7.2f} -> {on['log_mib']:7.2f} MiB "
              f"({on['log_mib'] / off['log_mib']:.2f}x)", flush=True)
    machine = machine_facts(note="shared with other jobs while it ran")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()

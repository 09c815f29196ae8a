"""The robot-robot collision check's two searches (zformation/physics/collisions.py) by fleet
size: every pair at every substep, against the pairs near at the last substep checked at
every substep (the same pairs). ms a call on the bench fleets of bench_batch.py moved by
five random substeps, the fastest of --repeat timeit rounds; where the first stops being
faster is ``ALL_PAIRS_LIMIT``. Usage:

    python bench/bench_collisions.py [--sizes 4,8,16,24,32,48,64,96] [--repeat 7] \\
        [--out bench/results/collisions.json]
"""

from __future__ import annotations

import argparse
import functools
import json
import tempfile
import timeit
from pathlib import Path

import numpy as np
from bench_batch import scenario
from machine import machine_facts

from zformation.config import load_config
from zformation.control.geometry import ObstacleSet
from zformation.physics.collisions import ALL_PAIRS_LIMIT, CollisionMonitor


def monitor_and_path(n: int, seed: int = 1) -> tuple[CollisionMonitor, np.ndarray]:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(scenario(n, 1.0))
        config = load_config(path)
    poses = np.array([r.pose for r in config.robots], dtype=float)
    steps = np.random.default_rng(seed).normal(0.0, 0.004, (5, n, 3))
    return CollisionMonitor(config, ObstacleSet(config.obstacles)), poses[None] + np.cumsum(
        steps, axis=0)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="4,8,16,24,32,48,64,96")
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--out", default="bench/results/collisions.json")
    args = parser.parse_args()
    rows = []
    for n in map(int, args.sizes.split(",")):
        monitor, path = monitor_and_path(n)
        times = {}
        for search, pairs in (("all_pairs", np.triu_indices(n, 1)), ("near_last", None)):
            monitor._pairs = pairs  # the search the monitor takes
            number = 200
            call = functools.partial(monitor._close_robots, path)
            times[search] = min(timeit.repeat(call, number=number, repeat=args.repeat)) / number
        rows.append({"robots": n, "all_pairs_ms": 1e3 * times["all_pairs"],
                     "near_last_ms": 1e3 * times["near_last"]})
        print(f"{n:4d} robots: every pair {1e3 * times['all_pairs']:.3f} ms, "
              f"near at the last substep {1e3 * times['near_last']:.3f} ms", flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"machine": machine_facts(),
                                          "all_pairs_limit": ALL_PAIRS_LIMIT, "rows": rows},
                                         indent=2))


if __name__ == "__main__":
    main()

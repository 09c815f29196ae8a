"""CPU per robot tick with a ROS 2 body (issue 18) beside the world body, in one run.

Each row is `zformation launch` of a grid fleet in real time at 20 Hz (bench_runtime's
launch and /proc sampling): once with the world body (the world process senses the
robots) and once with `--set body.kind=ros2` (the world is the Gazebo stand-in, each robot
process a ROS 2 node: odometry at 100 Hz in, decoded once a tick, TwistStamped and /tf
out). The two alternate, `--repeats` times per size; the JSON keeps every run and the
medians.
Usage: python bench/bench_ros2_body.py [--sizes 4,8] [--seconds 30] [--repeats 3]
       [--out bench/results/ros2_body.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
from pathlib import Path

from bench_runtime import launch, sizes
from machine import machine_facts

BODIES = {"world": (), "ros2": ("body.kind=ros2",)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="4,8", help="robot counts")
    parser.add_argument("--seconds", type=float, default=30.0, help="run length")
    parser.add_argument("--repeats", type=int, default=3, help="runs per body and size")
    parser.add_argument("--out", default="bench/results/ros2_body.json")
    args = parser.parse_args()
    load_at_start = os.getloadavg()
    rows, medians = [], []
    for n in sizes(args.sizes):
        per_body: dict[str, list[dict]] = {body: [] for body in BODIES}
        for _ in range(args.repeats):
            for body, sets in BODIES.items():  # alternated: both meet the same machine
                row = launch(n, "realtime", args.seconds, sets=sets)
                row["body"] = body
                rows.append(row)
                per_body[body].append(row)
                world = row["processes"]["world"]["cpu_percent_mean"]
                print(f"{n:3d} robots, {body:5s} body: robot CPU "
                      f"{row['robot_cpu_ms_per_tick']:.2f} ms/tick, world {world:.0f} % "
                      f"of a core", flush=True)
        for body, runs in per_body.items():
            medians.append({
                "robots": n, "body": body,
                "robot_cpu_ms_per_tick": statistics.median(
                    r["robot_cpu_ms_per_tick"] for r in runs),
                "world_cpu_percent": statistics.median(
                    r["processes"]["world"]["cpu_percent_mean"] for r in runs),
                "robot_peak_rss_mib": statistics.median(
                    r["processes"]["robot"]["peak_rss_mib_mean"] for r in runs)})
    for m in medians:
        print(f"median {m['robots']:3d} robots, {m['body']:5s}: robot "
              f"{m['robot_cpu_ms_per_tick']:.2f} ms/tick, world {m['world_cpu_percent']:.0f} %,"
              f" robot {m['robot_peak_rss_mib']:.0f} MiB")
    Path(args.out).write_text(json.dumps({
        "machine": machine_facts(load_average_at_start=load_at_start),
        "seconds": args.seconds, "medians": medians, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()

"""CPU of one robot's control tick in real time, in-process (no Zenoh): the Python side of
a robot of a compact grid fleet (2 m apart, c = 5 m), fed each tick the latest states of
the robots in its cell window and its sense, as the shell hands them over.

Each size runs twice: ticks back to back ("hot"), and paced as a 20 Hz robot is, with a
sleep of one period between ticks ("paced"): the same work then finds the CPU's caches
cold, as it does in a fleet of processes on two cores. The Zenoh side (receiving and
publishing) comes on top: see bench_runtime.py.
Each figure is the median of --repeat runs, each in a fresh interpreter; --baseline runs
the same rows with another interpreter whose zformation is an older checkout.
Usage: python bench/bench_robot_tick.py [--robots 4,16,32] [--ticks 200] [--repeat 3]
       [--baseline /path/to/old/.venv/bin/python] [--out bench/results/robot_tick.json]
       [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from machine import machine_facts

from zformation.config import parse_config
from zformation.cores.core_kit import ManualClock
from zformation.cores.robot_core import RobotCore
from zformation.net import cells
from zformation.net.messages import Event, Sense, State

PERIOD = 0.05  # s: one control period at 20 Hz
FLEET = """
[scenario]
name = "bench"
[control]
avoidance = "consensus"
goal = [30.0, -10.0]
[fleet]
count = {n}
layout = "grid"
spacing = 2.0
"""


def inputs(config, robot_id: int, ticks: int) -> list[tuple[bytes, list]]:
    """Per tick: our sense, and the latest state of every other robot in our window."""
    offset, side = config.control.offset, config.runtime.cell_side(
        config.control.interaction_range)
    poses = {r.id: r.pose for r in config.robots}
    mine = cells.pose_cell(poses[robot_id], offset, side)
    out = []
    for k in range(ticks):
        t = k / config.control.rate
        sense = Sense(robot_id, k, t, poses[robot_id], (), "realtime").encode()
        latest = []
        for j, pose in poses.items():
            cell = cells.pose_cell(pose, offset, side)
            if j != robot_id and cells.hears(mine, cell):
                latest.append((State(j, k, t, k + 1, pose, (), (0.1, 0.0), 1e9 + t).encode(),
                               cell, j))
        out.append((sense, latest))
    return out


def run(n: int, ticks: int, profile: bool, pause: float = 0.0) -> dict:
    config = parse_config(tomllib.loads(FLEET.format(n=n)))
    robot_id = config.ids[len(config.ids) // 2 - 2]  # one inside the grid
    clock = ManualClock(wall_offset=1e9)
    core = RobotCore(config, robot_id, clock)
    core.on_world(True)
    feed = inputs(config, robot_id, ticks)
    prof = cProfile.Profile() if profile else None
    start = time.process_time()
    if prof:
        prof.enable()
    for sense, latest in feed:
        if pause:
            time.sleep(pause)
        clock.now += 1.0 / config.control.rate
        core.on_states(latest)
        out = core.on_sense(sense)
        assert any(o.leaf == "cmd" for o in out)
    if prof:
        prof.disable()
        pstats.Stats(prof, stream=sys.stderr).sort_stats("tottime").print_stats(25)
    cpu = time.process_time() - start
    core.on_event(Event("end", ticks / config.control.rate).encode())
    return {"robots": n, "neighbour_states_per_tick": len(feed[0][1]),
            "cpu_us_per_tick": 1e6 * cpu / ticks}


def one(python: str, n: int, ticks: int, pause: float) -> dict:
    """`run` in a fresh interpreter `python` (its own zformation)."""
    out = subprocess.run([python, __file__, "--one", str(n), "--ticks", str(ticks),
                          "--pause", str(pause)], capture_output=True, text=True, check=True,
                         cwd=tempfile.gettempdir())  # not the checkout: it would import it
    return json.loads(out.stdout)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--robots", default="4,16,32")
    parser.add_argument("--ticks", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=3, help="runs per figure (median)")
    parser.add_argument("--baseline", help="interpreter of the older code to run beside")
    parser.add_argument("--out", default="bench/results/robot_tick.json")
    parser.add_argument("--profile", action="store_true", help="cProfile of a hot run")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--pause", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one or args.profile:
        print(json.dumps(run(args.one or 32, args.ticks, args.profile, args.pause)))
        return
    load_at_start = os.getloadavg()
    codes = {"current": sys.executable, **({"baseline": args.baseline} if args.baseline
                                           else {})}
    rows = []
    for n in (int(k) for k in args.robots.split(",")):
        for code, python in codes.items():
            row = {"robots": n, "code": code}
            for mode, pause in (("hot", 0.0), ("paced", PERIOD)):
                runs = [one(python, n, args.ticks, pause) for _ in range(args.repeat)]
                row["neighbour_states_per_tick"] = runs[0]["neighbour_states_per_tick"]
                row[f"{mode}_runs"] = [r["cpu_us_per_tick"] for r in runs]
                row[f"{mode}_cpu_us_per_tick"] = statistics.median(row[f"{mode}_runs"])
            rows.append(row)
            print(f"{code:8s} {n:3d} robots: hot {row['hot_cpu_us_per_tick']:.0f} µs, paced "
                  f"at 20 Hz {row['paced_cpu_us_per_tick']:.0f} µs of CPU per tick "
                  f"(medians of {args.repeat})", flush=True)
    machine = machine_facts(load_average_at_start=load_at_start)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"machine": machine, "ticks": args.ticks,
                                          "rows": rows}, indent=2))


if __name__ == "__main__":
    main()

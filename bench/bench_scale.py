"""States delivered per robot per tick as the fleet grows: lockstep launches of 16, 64 and
256 robot processes on a 4 m grid (grid template, c = 5 m), each checked against its batch
run. With spatial cells a robot hears its 3 × 3 cell window, so the deliveries per robot
stay flat while the fleet grows; all-to-all they would be N − 1.

Reads each robot's last /links report (`delivered`: every state that reached it, from any
cell it listens to) and compares it with the robots in its window (from the truth), and
the launched run's truth with `zformation sim`'s.
Usage: python bench/bench_scale.py [--sizes 16,64,256] [--seconds 5]
       [--out bench/results/scale.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from machine import machine_facts

from zformation.config import load_config
from zformation.net.cells import pose_cell, subscription, window
from zformation.net.messages import LinkReport, MessageError
from zformation.runlog import read_run_log

sys.path.insert(0, str(Path(__file__).parent))
from bench_runtime import free_port, scenario  # noqa: E402


def run(n: int, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        config_path = Path(tmp) / "scale.toml"
        config_path.write_text(scenario(n, seconds, free_port(), 4.0))
        config = load_config(config_path)
        started = time.monotonic()
        done = subprocess.run([sys.executable, "-m", "zformation", "launch", str(config_path),
                               "--out", f"{tmp}/launch.mcap", "--clock", "lockstep"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if done.returncode != 0:
            tail = " | ".join(done.stderr.strip().splitlines()[-4:])
            raise RuntimeError(f"launch of {n} robots: status {done.returncode}: {tail}")
        wall = time.monotonic() - started
        subprocess.run([sys.executable, "-m", "zformation", "sim", str(config_path),
                        "--out", f"{tmp}/batch.mcap"], check=True, capture_output=True)
        launched, batch = read_run_log(f"{tmp}/launch.mcap"), read_run_log(f"{tmp}/batch.mcap")
    ticks = len(launched.ticks) - 1
    delivered = {}
    for _, items in launched.topic("/links"):
        for _, data in items[-1:]:
            try:
                report = LinkReport.decode(data)
            except MessageError:
                continue
            delivered[report.id] = report.delivered
    side = config.runtime.cell_side(config.control.interaction_range)
    offset = config.control.offset
    margin = config.runtime.cell_margin
    window_sizes, subscribed = [], []  # robots (others) in each robot's window / cells, per tick
    for poses in launched.poses[:-1]:
        cell = [pose_cell(p, offset, side) for p in poses]
        count: dict = {}
        for c in cell:
            count[c] = count.get(c, 0) + 1
        window_sizes.append([sum(count.get(w, 0) for w in window(c)) - 1 for c in cell])
        points = poses[:, :2] + offset * np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], 1)
        subscribed.append([sum(count.get(w, 0) for w in subscription(x, y, side, margin)) - 1
                           for x, y in points])
    per_tick = np.array([delivered[i] for i in sorted(delivered)]) / ticks
    window_mean = np.mean(window_sizes, axis=0)
    common = min(len(launched.poses), len(batch.poses))  # a launch may end a tick short
    diff = float(np.nanmax(np.abs(launched.poses[:common, :, :2] - batch.poses[:common, :, :2])))
    return {"robots": n, "ticks": ticks, "batch_ticks": len(batch.ticks) - 1,
            "launch_stderr_tail": done.stderr.strip().splitlines()[-6:],
            "wall_s": wall, "ticks_per_second": ticks / wall,
            "reports": len(delivered),
            "delivered_per_tick_mean": float(per_tick.mean()),
            "delivered_per_tick_max": float(per_tick.max()),
            "window_robots_mean": float(window_mean.mean()),
            "window_robots_max": float(np.max(window_sizes)),
            "subscribed_robots_mean": float(np.mean(subscribed)),
            "subscribed_robots_max": float(np.max(subscribed)),
            "max_deviation_from_batch_m": diff}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="16,64,256")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--out", default="bench/results/scale.json")
    args = parser.parse_args()
    rows = []
    machine = machine_facts()
    for n in (int(s) for s in args.sizes.split(",")):
        try:
            row = run(n, args.seconds)
        except RuntimeError as exc:  # kept in the results, and the next size still runs
            print(exc, flush=True)
            rows.append({"robots": n, "error": str(exc)})
            continue
        rows.append(row)
        Path(args.out).write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))
        print(f"lockstep {n:4d} robots: states delivered per robot per tick mean "
              f"{row['delivered_per_tick_mean']:.1f}, max {row['delivered_per_tick_max']:.1f} "
              f"(robots in the 3x3 window: mean {row['window_robots_mean']:.1f}, max "
              f"{row['window_robots_max']:.0f}; in the cells subscribed: mean "
              f"{row['subscribed_robots_mean']:.1f}, max {row['subscribed_robots_max']:.0f}; "
              f"all-to-all would be {n - 1}); "
              f"{row['ticks_per_second']:.1f} ticks/s; launch vs batch max "
              f"{row['max_deviation_from_batch_m']:.2e} m over {row['ticks']} of "
              f"{row['batch_ticks']} ticks", flush=True)
    Path(args.out).write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()

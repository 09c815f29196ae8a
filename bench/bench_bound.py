"""How fast could `zformation sim` be if the law cost nothing? A bound for issue 21's targets.

`zformation sim` as a whole (``bench_batch.whole``: the run, its log, the log read back and
its metrics) at 4 robots on both paths (the vectorised one over 60 s, the per-robot one
over 20 s of links at 100 ms and 20 % loss), four codes alternating run by run, each run
its own process: the older code (SRC, e.g. `b7e7767`), the current code, the current code
with the control law's step replaced by one that costs nothing ("free_law": every robot
commanded (0, 0), by ``_Fleet.step`` on the vectorised path and ``RobotController.step`` on
the per-robot path), and with the physics free as well ("free_step": no integration, no
obstacle within sensor range, no collision check). What the free-law runs still take is
everything but the law (the physics, the cores and their messages, the log, the viewer
channels, the metrics); the free-step runs, everything but the law and the physics. If
that is more than a quarter of the older code's time, no faster law or physics (compiled
or not) gives 4× at 4 robots. The free runs' robots stand still, so their logs are smaller
(they compress better): the bound is optimistic.
Usage: python bench/bench_bound.py --baseline SRC [--robots 4] [--repeat 9] [--out F]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from machine import machine_facts


def free_law() -> None:
    """Every robot's command (0, 0), at no cost, on both batch paths."""
    import numpy as np

    from zformation.agent.robot import RobotController
    from zformation.sim import batch

    def fleet_step(self: object, poses: np.ndarray, *args: object) -> np.ndarray:
        return np.zeros((len(poses), 2))

    def robot_step(self: object, *args: object) -> np.ndarray:
        return np.zeros(2)

    batch._Fleet.step = fleet_step  # type: ignore[method-assign]
    RobotController.step = robot_step  # type: ignore[method-assign]


def free_physics() -> None:
    """The world stands still at no cost: no integration, no obstacle within sensor range
    (the bench fleet draws no pose noise), no collision check."""
    import numpy as np

    from zformation.physics.collisions import CollisionMonitor
    from zformation.physics.world import World

    def advance(self: World, duration: float, steps: int) -> np.ndarray:
        self.t += duration
        return self.poses[None, :, :]

    def visible(self: World, rows: np.ndarray | None = None) -> np.ndarray:
        return np.zeros((len(self.poses) if rows is None else len(rows),
                         len(self.obstacles)), dtype=bool)

    World.advance = advance  # type: ignore[method-assign]
    World.visible = visible  # type: ignore[method-assign]
    CollisionMonitor.check = lambda self, path, t_end: []  # type: ignore[method-assign]


def one(n: int, duration: float, impaired: bool, free: str) -> dict:
    from bench_batch import whole

    if free in ("law", "step"):
        free_law()
    if free == "step":
        free_physics()
    return whole(n, duration, impaired, lean=False)


def run(n: int, duration: float, impaired: bool, src: str | None, free: str) -> dict:
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([src, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    argv = [sys.executable, __file__, "--one", str(n), "--duration", str(duration)]
    argv += (["--impaired"] if impaired else []) + (["--free", free] if free else [])
    return json.loads(subprocess.check_output(argv, env=env))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--baseline", help="a checkout of the older code (its full log)")
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=9)
    parser.add_argument("--out", default="bench/results/bound.json")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--duration", type=float, default=60.0, help=argparse.SUPPRESS)
    parser.add_argument("--impaired", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--free", default="", choices=("", "law", "step"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.duration, args.impaired, args.free)))
        return
    codes = {"current": (None, ""), "free_law": (None, "law"), "free_step": (None, "step"),
             **({"baseline": (args.baseline, "")} if args.baseline else {})}
    machine = machine_facts(load_average=os.getloadavg()[0])
    rows = []
    for path, impaired, duration in (("vectorised", False, 60.0), ("per-robot", True, 20.0)):
        runs: dict[str, list[dict]] = {code: [] for code in codes}
        for _ in range(args.repeat):
            for code, (src, free) in codes.items():
                runs[code].append(run(args.robots, duration, impaired, src, free))
        ticks = runs["current"][0]["ticks"]
        ms = {code: 1e3 * statistics.median(r["seconds"] for r in rs) / ticks
              for code, rs in runs.items()}
        row = {"path": path, "robots": args.robots, "duration": duration,
               "ms_per_tick": ms, "runs": runs}
        if "baseline" in ms:
            row["budget_for_4x_ms"] = ms["baseline"] / 4.0
            row["ratio"] = ms["baseline"] / ms["current"]
            row["ratio_if_law_free"] = ms["baseline"] / ms["free_law"]
            row["ratio_if_law_and_physics_free"] = ms["baseline"] / ms["free_step"]
        rows.append(row)
        print(f"{path:10s} {args.robots} robots, ms a tick: " + ", ".join(
            f"{code} {value:.3f}" for code, value in ms.items())
            + (f"; 4x needs {row['budget_for_4x_ms']:.3f}: ratio {row['ratio']:.2f}, "
               f"with a free law {row['ratio_if_law_free']:.2f}, free law and physics "
               f"{row['ratio_if_law_and_physics_free']:.2f}" if "baseline" in ms else ""),
            flush=True)
    machine["load_average_end"] = os.getloadavg()[0]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()

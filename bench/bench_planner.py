"""The planner scenarios (configs/planner_*.toml) without and with the planner, batch runs.

    python bench/bench_planner.py [--starts 10] [--out bench/results/planner.json]

For every scenario: the metrics of the run without the planner (``planner.kind = "none"``)
and with it, then `--starts` random starts around the scenario's (every robot moved by up
to SPREAD m and turned by up to TURN rad, seeded), with the planner; then the VARIANTS.
Prints the README's table (markdown) and writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

from zformation.analysis.metrics import compute_metrics
from zformation.config import apply_overrides, parse_config
from zformation.runlog import read_run_log
from zformation.sim.batch import run_batch

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SCENARIOS = ("planner_fig5", "planner_dead_ahead", "planner_u_trap", "planner_unknown_u",
             "planner_door")
VARIANTS = {  # name: (scenario, overrides), run with the planner only, no random starts
    "planner_door, line": ("planner_door", ("formation.shape=line", "planner.inflation=0.6")),
    "planner_door, line, d′ 0.8 m": ("planner_door", ("formation.shape=line",
                                                        "planner.inflation=0.6",
                                                        "control.d_obstacle=0.8")),
}
SPREAD = 0.5  # m
TURN = 0.5  # rad
MIN_GAP = 1.0  # m between two random starts


def raw_config(name: str) -> dict:
    return tomllib.loads((CONFIGS / f"{name}.toml").read_text())


def random_start(raw: dict, seed: int) -> dict:
    """`raw` with every robot's start pose moved at random (seeded), no two closer than
    MIN_GAP; the scenario seed changes too (noise, if any)."""
    rng = np.random.default_rng(seed)
    raw = json.loads(json.dumps(raw))
    base = np.array([r["pose"] for r in raw["robots"]], float)
    while True:
        poses = base + rng.uniform(-1, 1, base.shape) * [SPREAD, SPREAD, TURN]
        gaps = np.linalg.norm(poses[:, None, :2] - poses[None, :, :2], axis=-1)
        if np.all(gaps[np.triu_indices(len(poses), 1)] >= MIN_GAP):
            break
    for robot, pose in zip(raw["robots"], poses, strict=True):
        robot["pose"] = pose.tolist()
    raw["scenario"]["seed"] = seed
    return raw


def run(raw: dict, sets: tuple[str, ...] = ()) -> dict:
    """Batch run of a raw config; the metrics the README table shows, and the plans."""
    config = parse_config(apply_overrides(raw, list(sets)))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.mcap"
        run_batch(config, path)
        m = compute_metrics(read_run_log(path))
    return {"barycentre_error": m.barycenter_error, "collisions": m.collisions,
            "min_clearance": m.min_obstacle_clearance, "time_to_goal": m.time_to_goal,
            "shape_distortion": m.shape_distortion, "plans": m.plans or []}


def row(name: str, kind: str, r: dict) -> str:
    arrival = "never" if r["time_to_goal"] is None else f"{r['time_to_goal']:.1f} s"
    plans = ", ".join(p.split(" (", 1)[1].split(")", 1)[0] + (" UNREACHABLE" if "UNREACHABLE"
                                                              in p else "") for p in r["plans"])
    return (f"| {name} | {kind} | {r['barycentre_error']:.2f} m | {r['collisions']} | "
            f"{r['min_clearance']:.2f} m | {arrival} | {r['shape_distortion']:.2f} m | "
            f"{plans or '—'} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("bench/results/planner.json"))
    args = parser.parse_args()
    started = time.monotonic()
    results, lines = {}, []
    for name in SCENARIOS:
        raw = raw_config(name)
        without = run(raw, ("planner.kind=none",))
        with_ = run(raw)
        starts = [run(random_start(raw, seed)) for seed in range(args.starts)]
        results[name] = {"without": without, "with": with_, "random_starts": starts}
        lines += [row(name, "none", without), row(name, "path", with_)]
        worst = max(s["barycentre_error"] for s in starts)
        print(f"{name}: {args.starts} random starts, worst barycentre error {worst:.3f} m, "
              f"collisions {sum(s['collisions'] for s in starts)}", file=sys.stderr)
    for name, (scenario, sets) in VARIANTS.items():
        results[name] = {"with": run(raw_config(scenario), sets), "overrides": list(sets)}
        lines.append(row(name, "path", results[name]["with"]))
    print("| config | planner | barycentre error | collisions | min clearance | time to goal "
          "(0.3 m) | shape distortion | plans |")
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(lines))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"starts": args.starts, "spread_m": SPREAD, "turn_rad": TURN,
                                    "seconds": time.monotonic() - started,
                                    "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

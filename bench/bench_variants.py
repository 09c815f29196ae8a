"""The runtime's design choices measured side by side, one fleet size, one run each:
topology (routed star, peer mesh), sense phases (groups of 1, 2, 4, 8, one per robot) and
the state publishers' batching. Real time, compact grid (2 m apart), `zformation launch`.

Usage: python bench/bench_variants.py [--robots 32] [--seconds 20]
       [--out bench/results/variants.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_runtime import launch  # noqa: E402
from machine import machine_facts

VARIANTS = {
    "star, 4 groups (default)": (),
    "star, together (1 group)": ('runtime.sense_phase="together"',),
    "star, 2 groups": ("runtime.phase_groups=2",),
    "star, 8 groups": ("runtime.phase_groups=8",),
    "star, staggered (1 per robot)": ('runtime.sense_phase="staggered"',),
    "peer mesh, 4 groups": ('network.mode="peer"',),
}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--robots", type=int, default=32)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--only", help="comma-separated variant names")
    parser.add_argument("--out", default="bench/results/variants.json")
    args = parser.parse_args()
    load_at_start = os.getloadavg()
    rows = []
    names = args.only.split(",") if args.only else list(VARIANTS)
    for name in names:
        row = launch(args.robots, "realtime", args.seconds, sets=VARIANTS[name])
        row["variant"] = name
        rows.append(row)
        lat, cpu = row["latency"], row["robot_cpu_ms_per_tick"]
        missed = (f"{100 * row['missed_periods'] / row['commands_expected']:.1f} %"
                  if lat else "?")
        p = row["processes"]
        print(f"{name:32s} robot CPU {cpu:.2f} ms/tick; p50 "
              f"{lat['p50'] * 1e3 if lat else float('nan'):.1f} ms, p99 "
              f"{lat['p99'] * 1e3 if lat else float('nan'):.1f} ms; missed {missed}; world "
              f"{p['world']['cpu_percent_mean']:.0f} %, router "
              f"{p.get('router', {}).get('cpu_percent_mean', 0):.0f} % of a core", flush=True)
    machine = machine_facts(load_average_at_start=load_at_start)
    Path(args.out).write_text(json.dumps({"machine": machine, "robots": args.robots,
                                          "rows": rows}, indent=2))


if __name__ == "__main__":
    main()

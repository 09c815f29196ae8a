"""Load (issue 6): a real-time run of 64 robot processes for 60 s on this machine.

Reports what the recorder received and wrote against what the world and robots say they
sent, missed control periods, latency, CPU and memory per process.
Usage: python bench/bench_load.py [--robots 64] [--duration 60] [--out bench/results/load.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench_runtime import launch  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--robots", type=int, default=64)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--out", default="bench/results/load.json")
    args = parser.parse_args()
    row = launch(args.robots, "realtime", args.duration)
    print(json.dumps(row, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(row, indent=2))


if __name__ == "__main__":
    main()

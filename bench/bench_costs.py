"""Per-message and per-step costs behind the runtime figures (median of repeated timings).

A robot's control step with 3 and 15 neighbours, decoding and encoding a state, one MCAP
message write, and one batch tick of paper_fig5. Usage: python bench/bench_costs.py
"""

from __future__ import annotations

import json
import statistics
import tempfile
import timeit
from pathlib import Path

import numpy as np

from zformation.agent.robot import NeighbourView, RobotController
from zformation.config import load_config
from zformation.net.messages import State
from zformation.runlog import RunLogWriter
from zformation.sim.batch import run_batch

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "paper_fig5.toml"


def median_us(fn, number: int, repeat: int = 7) -> float:
    return statistics.median(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def main() -> None:
    config = load_config(CONFIG)
    pose = np.zeros(3)
    out = {}
    for n in (3, 15):
        ctl = RobotController(0, config)
        views = [NeighbourView(j, (1.5 * (j % 4), 1.5 * (j // 4), 0.1), config.obstacles,
                               (0.1, 0.0), 0.0) for j in range(1, n + 1)]
        out[f"control_step_{n}_neighbours_us"] = median_us(
            lambda c=ctl, v=views: c.step(pose, config.obstacles, v, 0.0), 300)
    state = State(1, 5, 0.25, 6, (1.0, 0.5, 0.1), config.obstacles, (0.1, 0.0), 1.0)
    payload = state.encode()
    out["state_encode_us"] = median_us(state.encode, 2000)
    out["state_decode_us"] = median_us(lambda: State.decode(payload), 2000)
    with tempfile.TemporaryDirectory() as tmp:
        with RunLogWriter(Path(tmp) / "w.mcap", "{}") as log:
            out["mcap_write_us"] = median_us(lambda: log.write("zf/x/state", 1, payload), 5000)
        short = load_config(CONFIG, ["scenario.duration=20"])
        seconds = statistics.median(timeit.repeat(
            lambda: run_batch(short, Path(tmp) / "b.mcap"), number=1, repeat=3))
        out["batch_tick_4_robots_us"] = seconds / short.ticks * 1e6
    print(json.dumps({k: round(v, 1) for k, v in out.items()}, indent=2))


if __name__ == "__main__":
    main()

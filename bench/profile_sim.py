"""Where `zformation sim`'s time goes: ms per control tick by stage, for the README's table.

The bench fleet of `bench_batch.py` (`scenario()`), full log, one run in this process: the
stage functions are wrapped with `perf_counter` (the law step ``_Fleet.step``; the physics:
sensing, integration, collision check; the viewer's truth channels and their writes); the
truth and states logged and the loop are what is left of the run; then the log read back and
its metrics. Runs the older code too (PYTHONPATH=SRC, whose world has only ``sense``).
Usage: python bench/profile_sim.py N [DURATION]
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

from bench_batch import scenario

import zformation.sim.batch as batch
from zformation.analysis.metrics import compute_metrics
from zformation.config import load_config
from zformation.physics.collisions import CollisionMonitor
from zformation.physics.world import World
from zformation.runlog import RunLogWriter, read_run_log
from zformation.viz.viewer import Viewer

spent: dict[str, float] = defaultdict(float)


def timed(owner: type, name: str, stage: str) -> None:
    inner: Callable = getattr(owner, name)

    def wrapper(*args: object, **kwargs: object) -> object:
        start = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            spent[stage] += time.perf_counter() - start

    setattr(owner, name, wrapper)


def main() -> None:
    n = int(sys.argv[1])
    duration = float(sys.argv[2]) if len(sys.argv) > 2 else (
        60.0 if n <= 64 else 20.0 if n <= 256 else 10.0)
    timed(World, "sensed_poses" if hasattr(World, "sensed_poses") else "sense", "physics")
    timed(World, "advance", "physics")
    timed(CollisionMonitor, "check", "physics")
    timed(batch._Fleet, "step", "law step")
    timed(Viewer, "truth", "viewer channels")
    timed(RunLogWriter, "write_json", "viewer channels")
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "bench.toml").write_text(scenario(n, duration))
        config = load_config(Path(tmp) / "bench.toml")
        start = time.perf_counter()
        batch.run_batch(config, Path(tmp) / "run.mcap")
        simulated = time.perf_counter()
        log = read_run_log(Path(tmp) / "run.mcap")
        read = time.perf_counter()
        compute_metrics(log)
        end = time.perf_counter()
    spent["truth and states logged, the loop"] = simulated - start - sum(spent.values())
    spent["log read back"] = read - simulated
    spent["metrics"] = end - read
    spent["whole"] = end - start
    print(json.dumps({"robots": n, "ticks": config.ticks, "ms_per_tick": {
        stage: round(1e3 * seconds / config.ticks, 3) for stage, seconds in spent.items()}}))


if __name__ == "__main__":
    main()

"""`zformation sweep`: the delay/loss study the paper leaves open, as batch runs on all cores.

Each grid point (delay, loss, compensation, seed) is one batch run with every robot link
impaired the same way; its run log goes to DIR/runs/, its metrics to DIR/metrics.csv, and
the figure DIR/sweep.png plots them against delay, one curve per loss level.
"""

from __future__ import annotations

import csv
import itertools
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from zformation.analysis.metrics import compute_metrics
from zformation.config import load_config
from zformation.runlog import read_run_log
from zformation.sim.batch import run_batch

COLUMNS = ("delay_ms", "loss", "compensation", "seed", "shape_distortion", "convergence_time",
           "min_inter_robot_distance", "collisions", "barycenter_error", "formed")
FORMED_BAND = 0.1  # m: a run "formed" if its final sides are this close to the clean run's


@dataclass(frozen=True)
class Point:
    delay_ms: float
    loss: float
    compensation: str
    seed: int

    @property
    def name(self) -> str:
        return f"d{self.delay_ms:g}_l{self.loss:g}_{self.compensation}_s{self.seed}"

    def overrides(self, base_seed: int) -> list[str]:
        return [f"links.delay={self.delay_ms / 1000.0!r}", f"links.loss={self.loss!r}",
                f"control.delay_compensation={self.compensation}",
                f"scenario.seed={base_seed + self.seed}"]


def _run(config_path: str, extra: list[str], point: Point, out_dir: str,
         base_seed: int) -> dict:
    config = load_config(config_path, [*extra, *point.overrides(base_seed)])
    path = Path(out_dir) / "runs" / f"{point.name}.mcap"
    run_batch(config, path)
    m = compute_metrics(read_run_log(path))
    return {"delay_ms": point.delay_ms, "loss": point.loss, "compensation": point.compensation,
            "seed": point.seed, "shape_distortion": m.shape_distortion,
            "convergence_time": m.convergence_time,
            "min_inter_robot_distance": m.min_inter_robot_distance,
            "collisions": m.collisions, "barycenter_error": m.barycenter_error,
            "final": sorted(m.final_distances.values())}


def run_sweep(config_path: str, overrides: list[str], delays_ms: list[float],
              losses: list[float], compensations: list[str], seeds: int, out_dir: Path,
              workers: int | None = None) -> list[dict]:
    base = load_config(config_path, overrides)  # validates once, before any run
    points = [Point(d, loss, c, s) for d, loss, c, s in
              itertools.product(delays_ms, losses, compensations, range(seeds))]
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    with ProcessPoolExecutor(max_workers=workers or os.cpu_count()) as pool:
        futures = [pool.submit(_run, config_path, overrides, p, str(out_dir),
                               base.scenario.seed) for p in points]
        with tqdm(total=len(points), unit="run", file=sys.stderr,
                  disable=not sys.stderr.isatty()) as progress:
            for future in as_completed(futures):
                rows.append(future.result())
                progress.update()
    rows.sort(key=lambda r: (r["compensation"], r["loss"], r["delay_ms"], r["seed"]))
    reference = next((r["final"] for r in rows if r["delay_ms"] == 0 and r["loss"] == 0), None)
    for r in rows:
        final = r.pop("final")
        r["formed"] = (reference is not None and len(final) == len(reference)
                       and max(abs(a - b) for a, b in zip(final, reference, strict=True))
                       <= FORMED_BAND)
    with open(out_dir / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return rows


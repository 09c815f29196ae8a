"""`zformation sweep`: batch runs over a grid of any config keys, resumable.

Each run writes DIR/runs/<run>.mcap and then DIR/runs/<run>.json (its metrics), both by
an atomic rename, <run> being the hash of its resolved config and the code's version
(sim/grid.py). A run whose JSON is there is done: a sweep started again skips it, and
redoes a run a crash or Ctrl-C left half-written. metrics.csv is written from the JSON
files once every run is done, so it is the same however many times the sweep stopped.
The runs go to this machine's cores (sim/pool.py) or a Dask cluster (sim/cluster.py).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import socket
import sys
import time
from collections.abc import Callable, Generator, Iterable
from pathlib import Path
from typing import Any

from tqdm import tqdm

from zformation import __version__
from zformation.analysis.metrics import compute_metrics
from zformation.config import config_from_json
from zformation.runlog import read_run_log
from zformation.sim.batch import run_batch
from zformation.sim.grid import Point, source_version, toml_value

CODE = source_version(__version__)
METRICS = ("shape_distortion", "template_error", "convergence_time", "time_to_goal",
           "min_inter_robot_distance", "min_obstacle_clearance", "collisions",
           "barycenter_error")
FORMED_BAND = 0.1  # m: a run "formed" if its final sides are this close to its twin's

Task = tuple[str, str, tuple[str, ...], str]  # run, config JSON, overrides, out dir
Outcome = tuple[str, dict[str, Any] | None, str | None]  # run, record or None, error or None
Execute = Callable[[list[Task]], Generator[Outcome, None, None]]


class SweepError(Exception):
    """A sweep that could not finish: runs failed, or a worker could not write --out."""


def _write_atomically(path: Path, text: str) -> None:
    part = path.with_name(f"{path.name}.{socket.gethostname()}-{os.getpid()}.part")
    part.write_text(text, encoding="utf-8")
    os.replace(part, path)


def run_point(run: str, config_json: str, overrides: tuple[str, ...], out_dir: str) -> dict:
    """One grid point: its log to runs/<run>.mcap, then its result to runs/<run>.json."""
    runs = Path(out_dir) / "runs"
    host = socket.gethostname()
    part = runs / f"{run}.{host}-{os.getpid()}.partial.mcap"
    try:
        runs.mkdir(parents=True, exist_ok=True)
        part.touch()
    except OSError as exc:
        raise SweepError(f"{host} cannot write the sweep's directory {runs} ({exc}): --out "
                         f"must be a path every worker can write") from None
    started = time.perf_counter()
    try:
        run_batch(config_from_json(config_json), part)
        m = compute_metrics(read_run_log(part))
        os.replace(part, runs / f"{run}.mcap")
    finally:
        part.unlink(missing_ok=True)  # a failed, timed-out or stopped run leaves no part
    record = {"run": run, "code": CODE, "overrides": list(overrides),
              "metrics": {k: getattr(m, k) for k in METRICS},
              "final": sorted(m.final_distances.values()), "duration": m.duration,
              "host": host, "seconds": round(time.perf_counter() - started, 3)}
    _write_atomically(runs / f"{run}.json", json.dumps(record, indent=1) + "\n")
    return record


def run_point_main() -> None:
    """A child process's run (sim/cluster.py): the task as JSON on stdin, the run's record
    as JSON on stdout, a failure as its last line on stderr and exit status 1."""
    run, config_json, overrides, out_dir = json.loads(sys.stdin.read())
    try:
        record = run_point(run, config_json, tuple(overrides), out_dir)
    except SweepError as exc:
        sys.exit(str(exc))
    sys.stdout.write(json.dumps(record))


def done_record(out_dir: Path, run: str) -> dict | None:
    """The result of a finished run, or None (never run, or half-written)."""
    try:
        record = json.loads((out_dir / "runs" / f"{run}.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    ok = (record.get("run") == run and record.get("code") == CODE  # not another install's
          and (out_dir / "runs" / f"{run}.mcap").exists())
    return record if ok else None


def run_sweep(points: list[Point], out_dir: Path, execute: Execute,
              say: Callable[[str], None]) -> tuple[list[dict], int]:
    """Run the points not done yet (skipping the others) and write metrics.csv; returns
    the rows and how many runs were made. KeyboardInterrupt stops the runs on the way."""
    out_dir.mkdir(parents=True, exist_ok=True)
    records = {p.run: r for p in points if (r := done_record(out_dir, p.run)) is not None}
    tasks = list({p.run: (p.run, p.config_json, p.overrides, str(out_dir))
                  for p in points if p.run not in records}.values())
    total = len({p.run for p in points})
    say(f"{total} runs: {len(records)} done before, {len(tasks)} to run")
    failed = []
    with contextlib.closing(execute(tasks)) as outcomes, tqdm(
            total=total, initial=len(records), unit="run", file=sys.stderr,
            disable=not sys.stderr.isatty()) as progress:
        for run, record, error in outcomes:
            if record is None:
                failed.append(f"run {run} failed: {error}")
            elif record.get("code") != CODE:
                raise SweepError(f"run {run} ran code {record.get('code')}, this sweep has "
                                 f"{CODE}: install the same zformation everywhere")
            else:
                records[run] = record
            progress.update()
    if failed:
        for line in failed:
            say(line)
        raise SweepError(f"{len(failed)} of {total} runs failed (above); run the sweep "
                         f"again to retry them")
    records = {run: done_record(out_dir, run) or records[run] for run in records}  # as read
    rows = _rows(points, records)
    write_csv(rows, out_dir / "metrics.csv")
    return rows, len(tasks)


def _formed(final: list[float], twin: list[float] | None) -> bool | None:
    if twin is None:
        return None
    return len(final) == len(twin) and all(abs(a - b) <= FORMED_BAND
                                           for a, b in zip(final, twin, strict=True))


def _rows(points: list[Point], records: dict[str, dict]) -> list[dict]:
    """One row per point, in grid order; `formed` against the twin with perfect links."""
    twins = {p.twin: records[p.run]["final"] for p in points if p.unimpaired}
    rows = []
    for p in points:
        r = records[p.run]
        rows.append({**p.cells, "seed": p.seed, **r["metrics"],
                     "formed": _formed(r["final"], twins.get(p.twin)), "run": p.run})
    return rows


def _cell(value: Any) -> Any:
    if isinstance(value, list | dict):
        return toml_value(value)
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return "" if value is None else value


def write_csv(rows: Iterable[dict], path: Path) -> None:
    rows = list(rows)
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows({k: _cell(v) for k, v in r.items()} for r in rows)

"""`zformation sweep --dask ADDRESS`: the sweep's runs as tasks of a Dask distributed cluster.

Each run is one task (``retries=1``: a run that fails is tried once more, possibly on
another worker; a run whose worker dies is put on another one by the scheduler). The
task runs the grid point in a child process of its worker, so that ``--timeout`` can stop
it and a run that kills its interpreter takes no worker with it; the child writes the run
under ``--out`` like a local run (``run_point`` in sim/sweep.py), so ``--out`` must be a
path every worker can write. Needs the ``dask`` extra.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Generator

from distributed import Client, Future, as_completed

from zformation.sim.sweep import Outcome, SweepError, Task

CHILD = "from zformation.sim.sweep import run_point_main; run_point_main()"
CONNECT_TIMEOUT = "10s"


def run_task(task: Task, timeout: float | None) -> dict:
    """On a worker: the run in a child process, at most `timeout` seconds."""
    try:
        done = subprocess.run([sys.executable, "-c", CHILD], input=json.dumps(task),
                              capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise SweepError(f"timed out after {timeout:g} s") from None
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines() or [f"exit status {done.returncode}"]
        raise SweepError(lines[-1])
    return json.loads(done.stdout)


def run_on_dask(address: str, tasks: list[Task],
                timeout: float | None = None) -> Generator[Outcome, None, None]:
    """The runs on the cluster of the scheduler at `address`, as they finish; leaving
    early (Ctrl-C) cancels those not started (runs under way finish on their own)."""
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError) as exc:
        raise SweepError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    futures: dict[Future, str] = {}
    try:
        keys = [f"zformation-run-{t[0]}" for t in tasks]
        for task, future in zip(tasks, client.map(run_task, tasks, timeout=timeout, key=keys,
                                                  retries=1, pure=False), strict=True):
            futures[future] = task[0]
        for future in as_completed(futures):
            try:
                yield futures[future], future.result(), None
            except Exception as exc:  # the run's own error, after its retry
                yield futures[future], None, f"{type(exc).__name__}: {exc}"
    finally:
        client.cancel(list(futures))
        client.close()

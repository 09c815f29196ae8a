"""The sweep's runs on this machine's cores: a process pool that stops cleanly.

Workers ignore SIGINT (Ctrl-C reaches the sweep, which stops them), stop on SIGTERM with
the run under way cleaned up, die with the sweep's process (Linux: PR_SET_PDEATHSIG), and
fail a run that exceeds its timeout (SIGALRM).
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
from collections.abc import Generator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

from zformation.sim.sweep import Outcome, Task, run_point

PR_SET_PDEATHSIG = 1  # prctl(2)


class _Timeout(Exception):
    """SIGALRM in a worker: its run took longer than the timeout."""


def _alarm(signum: int, frame: object) -> None:
    raise _Timeout


class _Stopped(SystemExit):
    """SIGTERM in a worker: a run under way cleans up (run_point), an idle worker exits."""


def _stopped(signum: int, frame: object) -> None:
    raise _Stopped(1)


def _start_worker() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the sweep's process stops its workers
    signal.signal(signal.SIGTERM, _stopped)
    signal.signal(signal.SIGALRM, _alarm)
    if sys.platform == "linux":  # SIGTERM when the sweep's process dies (killed, crashed)
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _pool_task(args: tuple[Task, float | None]) -> Outcome:
    (run, config_json, overrides, out_dir), timeout = args
    if timeout:
        signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        return run, run_point(run, config_json, overrides, out_dir), None
    except _Timeout:
        return run, None, f"timed out after {timeout:g} s"
    except _Stopped:
        os._exit(1)  # not back to the pool's loop, which would take the next run
    except Exception as exc:  # one failed run must not stop the others
        return run, None, f"{type(exc).__name__}: {exc}"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)


def run_local(tasks: list[Task], workers: int | None = None,
              timeout: float | None = None) -> Generator[Outcome, None, None]:
    """The runs on this machine's cores; leaving early (Ctrl-C) stops the workers."""
    pool = ProcessPoolExecutor(workers or os.cpu_count(), initializer=_start_worker)
    try:
        futures = {pool.submit(_pool_task, (t, timeout)): t[0] for t in tasks}
        for future in as_completed(futures):
            try:
                yield future.result()
            except BrokenProcessPool as exc:  # a worker died (killed, out of memory)
                yield futures[future], None, f"its worker died ({exc})"
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
        for child in multiprocessing.active_children():  # the pool's workers
            child.terminate()
        pool.shutdown(wait=True)

"""Shared fixtures: free loopback ports, child processes that never outlive a test, and
cached batch runs of the configs."""

from __future__ import annotations

import contextlib
import json
import os
import random
import re
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from zformation.analysis.metrics import compute_metrics
from zformation.config import load_config
from zformation.net.members import SECRET_ENV
from zformation.runlog import read_run_log
from zformation.sim.batch import run_batch

# Property tests assert properties, not speed: no per-example deadline and no "too slow"
# health check, which a machine shared with other jobs trips (test_rmw.py did, twice).
settings.register_profile("shared-machine", deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("shared-machine")

# Ports below the kernel's ephemeral range (32768-60999 by default), so that an outgoing
# connection of another test cannot take the port between our check and the bind.
PORT_RANGE = (20000, 32000)
STOP_TIMEOUT = 10.0  # s for a child to exit after SIGTERM before it is killed


_handed_out: set[int] = set()


def _port_is_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def pick_free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now and that this test run
    has not handed out before (for module-scoped fixtures; tests take `free_port`)."""
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    for _ in range(200):
        port = rng.randrange(*PORT_RANGE)
        if port not in _handed_out and _port_is_free(port):
            _handed_out.add(port)
            return port
    raise RuntimeError("no free loopback port found")


@pytest.fixture(autouse=True)
def no_fleet_secret(monkeypatch):
    """No test inherits a developer's ZF_FLEET_SECRET: a test that wants one sets it."""
    monkeypatch.delenv(SECRET_ENV, raising=False)


@pytest.fixture
def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (`pick_free_port`)."""
    return pick_free_port()


@pytest.fixture
def zformation_main(capsys):
    """Run the command line in this process: ``zformation_main(*args)`` gives (exit status,
    stdout, stderr) of ``cli.main(args)``, much faster than a new interpreter. The signal
    handlers a node command installs are put back afterwards."""
    from zformation.cli import main

    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def run(*args: object) -> tuple[int, str, str]:
        capsys.readouterr()
        try:
            code = main([str(a) for a in args])
        except SystemExit as exc:  # argparse's errors
            code = exc.code
        out, err = capsys.readouterr()
        return code, out, err

    try:
        yield run
    finally:
        for signum, handler in saved.items():
            signal.signal(signum, handler)


class Proc:
    """A child process whose stdout and stderr lines are collected by reader threads.

    ``wait_line`` waits (with a timeout) for a line matching a pattern: the way tests
    synchronise with a process, instead of sleeping.
    """

    def __init__(self, args: list[str], name: str, cwd: str | Path | None = None,
                 env: dict[str, str] | None = None):
        self.name = name
        self.args = args
        self.popen = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True, bufsize=1, cwd=cwd,
                                      env=env)
        self.lines: dict[str, list[str]] = {"stdout": [], "stderr": []}
        self._closed = {"stdout": False, "stderr": False}
        self._cond = threading.Condition()
        self._threads = [threading.Thread(target=self._read, args=(stream,), daemon=True)
                         for stream in ("stdout", "stderr")]
        for t in self._threads:
            t.start()

    @property
    def pid(self) -> int:
        return self.popen.pid

    def _read(self, stream: str) -> None:
        pipe = getattr(self.popen, stream)
        for line in pipe:
            with self._cond:
                self.lines[stream].append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._closed[stream] = True
            self._cond.notify_all()

    def wait_line(self, pattern: str, timeout: float, stream: str = "stderr") -> re.Match:
        """The first line of `stream` matching regex `pattern`; fail after `timeout` s."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        seen = 0
        with self._cond:
            while True:
                lines = self.lines[stream]
                for line in lines[seen:]:
                    match = regex.search(line)
                    if match:
                        return match
                seen = len(lines)
                left = deadline - time.monotonic()
                if self._closed[stream] or left <= 0:
                    why = "closed its " + stream if self._closed[stream] else "timed out"
                    raise AssertionError(
                        f"{self.name}: no line matching {pattern!r} ({why}); "
                        f"{stream} so far:\n" + "\n".join(lines[-60:]))
                self._cond.wait(min(left, 0.5))

    def events(self) -> list[dict]:
        """The status events (``--json``: JSON lines on stdout) so far, in order."""
        with self._cond:
            return [json.loads(line) for line in self.lines["stdout"] if line.startswith("{")]

    def wait_event(self, role: str, event: str, timeout: float, **fields) -> dict:
        """The first status event of `role` named `event` whose fields include `fields`
        (a ``--json`` node; the `say` lines on stderr are for people)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for e in self.events():
                    if (e["role"] == role and e["event"] == event
                            and all(e.get(k) == v for k, v in fields.items())):
                        return e
                left = deadline - time.monotonic()
                if self._closed["stdout"] or left <= 0:
                    why = "closed its stdout" if self._closed["stdout"] else "timed out"
                    raise AssertionError(
                        f"{self.name}: no status event {role} {event} {fields} ({why}); "
                        f"events so far: {self.events()[-30:]}\nstderr:\n"
                        + "\n".join(self.lines["stderr"][-40:]))
                self._cond.wait(min(left, 0.5))

    def text(self, stream: str = "stderr") -> str:
        with self._cond:
            return "\n".join(self.lines[stream])

    def wait(self, timeout: float) -> int:
        """The exit status; fail (the process is stopped by the fixture) after `timeout` s."""
        try:
            code = self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} did not exit within {timeout:g} s; stderr:\n"
                                 + "\n".join(self.lines["stderr"][-60:])) from None
        for t in self._threads:  # the pipes may stay open in grandchildren: don't hang
            t.join(timeout=5.0)
        return code

    def stop(self) -> None:
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(STOP_TIMEOUT)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()


def pid_alive(pid: int) -> bool:
    """True while `pid` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def _is_ours(pid: int, marker: str) -> bool:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return marker.encode() in f.read()
    except OSError:
        return False


class Processes:
    """Every child a test starts, plus grandchildren it learns of (``adopt``)."""

    def __init__(self) -> None:
        self.children: list[Proc] = []
        self.adopted: list[tuple[int, str]] = []

    def start(self, args: list[str], name: str, **kw) -> Proc:
        proc = Proc(args, name, **kw)
        self.children.append(proc)
        return proc

    def adopt(self, pid: int, marker: str = "zformation") -> None:
        """Also stop `pid` at teardown (if it still runs and its cmdline holds `marker`)."""
        self.adopted.append((pid, marker))

    def cleanup(self) -> None:
        for proc in reversed(self.children):  # the last started first; a launcher stops its own
            proc.stop()
        strays = [(pid, m) for pid, m in self.adopted if pid_alive(pid) and _is_ours(pid, m)]
        for pid, _ in strays:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + STOP_TIMEOUT
        while any(pid_alive(pid) for pid, _ in strays) and time.monotonic() < deadline:
            time.sleep(0.05)
        for pid, m in strays:
            if pid_alive(pid) and _is_ours(pid, m):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)


@pytest.fixture
def processes():
    """Start child processes with ``processes.start(args, name)``; all stopped at teardown."""
    procs = Processes()
    try:
        yield procs
    finally:
        procs.cleanup()


# The batch runs of the scenario tests skip the viewer channels: they are a third to half of
# a long run's time, and what those tests read (raw channels, metrics) is the same without
# them (test_viewer.py::test_the_viewer_channels_leave_the_raw_channels_as_they_are); the
# viewer channels themselves are tested in test_viewer.py.
NO_VIEWER = "viewer.enabled=false"


@pytest.fixture(scope="session")
def run(tmp_path_factory):
    """run(name, *overrides) -> (config, log, metrics) of configs/<name>.toml (without the
    viewer channels: NO_VIEWER), each batch run done once per test session (the modules
    share them: treat them as read-only)."""
    configs = Path(__file__).resolve().parents[1] / "configs"
    cache: dict[tuple[str, ...], tuple] = {}

    def _run(name: str, *overrides: str):
        key = (name, *overrides)
        if key not in cache:
            config = load_config(configs / f"{name}.toml", [NO_VIEWER, *overrides])
            path = tmp_path_factory.mktemp(name) / "run.mcap"
            run_batch(config, path)
            log = read_run_log(path)
            cache[key] = (config, log, compute_metrics(log))
        return cache[key]

    return _run

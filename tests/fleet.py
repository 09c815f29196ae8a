"""Helpers the multi-process tests share: the paper scenario, commands, ports, logs."""

from __future__ import annotations

import contextlib
import socket
import sys
import time
from pathlib import Path

from conftest import NO_VIEWER

from zformation.config import load_config
from zformation.cores.core_kit import ManualClock
from zformation.net.messages import Event, MessageError
from zformation.runlog import RunLog, read_run_log
from zformation.sim.batch import run_batch

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
FIG5 = CONFIGS / "paper_fig5.toml"
FLEET = "paper"  # scenario.name of paper_fig5.toml
IDS = (0, 1, 2, 3)


def zf(*args: str | Path) -> list[str]:
    """argv of `python -m zformation ARGS` with this interpreter."""
    return [sys.executable, "-m", "zformation", *map(str, args)]


def launched(processes, launch, timeout: float) -> dict[str, int]:
    """{role: pid} of the six children of a `zformation launch --json` once it has started
    them all (from its status events), each adopted for teardown."""
    pids = {}
    for role in ("world", "recorder", *(f"robot {i}" for i in IDS)):
        event = launch.wait_event("launch", "started", timeout, child=role)
        assert event["pid"] == launch.pid
        pids[role] = event["child_pid"]
        processes.adopt(pids[role])
    return pids


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def net_set(port: int) -> list[str]:
    """--set making every process use the world endpoint on `port`."""
    return ["--set", f'network.world_listen=["{endpoint(port)}"]']


def wait_listening(port: int, timeout: float) -> None:
    """Poll until something accepts TCP connections on 127.0.0.1:port."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), 0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"nothing listens on 127.0.0.1:{port} after {timeout:g} s")


def batch_log(directory: Path, sets: list[str], name: str = "batch.mcap") -> RunLog:
    """The batch run of paper_fig5 with `sets` (``["--set", "KEY=VALUE", ...]``), as
    `zformation sim` runs it but in this process and without the viewer channels (the
    reference runs are compared on their raw channels: conftest.NO_VIEWER), read back."""
    assert sets[::2] == ["--set"] * (len(sets) // 2) and len(sets) % 2 == 0, sets
    out = directory / name
    run_batch(load_config(FIG5, [NO_VIEWER, *sets[1::2]]), out)
    return read_run_log(out)


def events_of(log: RunLog) -> list[Event]:
    """The decodable world events of a run log."""
    out = []
    for _, data in log.raw.messages.get(f"zf/{FLEET}/world/events", []):
        with contextlib.suppress(MessageError):
            out.append(Event.decode(data))
    return out


class FakeClock(ManualClock):
    """The time a test sets (``now``) for the pure cores, from 100 s; the wall 1e9 s ahead."""

    def __init__(self) -> None:
        super().__init__(now=100.0, wall_offset=1e9)

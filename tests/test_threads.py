"""network.zenoh_threads: a node's Zenoh session runs on one thread ("shared", the default)
or on Zenoh's own pools ("zenoh"), seen in the node's threads in /proc."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from fleet import FIG5, endpoint, net_set, wait_listening, zf


def zenoh_threads(pid: int) -> set[str]:
    """The names of a process's Zenoh threads (rx-0, tx-0, app-0, ...) without the index."""
    names = {(Path(task) / "comm").read_text().strip()
             for task in map(str, Path(f"/proc/{pid}/task").iterdir())}
    return {name.rsplit("-", 1)[0] for name in names if "-" in name}


@pytest.mark.parametrize(("kind", "expected"), [("shared", {"app"}),
                                                ("zenoh", {"app", "rx", "tx", "net"})])
def test_a_robot_runs_its_session_on_the_threads_asked_for(processes, free_port, kind,
                                                           expected, monkeypatch):
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    processes.start(zf("router", "--listen", endpoint(free_port)), "router")
    wait_listening(free_port, 15.0)
    robot = processes.start(zf("robot", FIG5, "--id", "0", *net_set(free_port),
                               "--set", f'network.zenoh_threads="{kind}"'), "robot")
    deadline = time.monotonic() + 30.0  # until its session is open (its threads named)
    while not expected <= zenoh_threads(robot.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)  # a session's runtimes all start as it opens: none comes later
    assert expected <= zenoh_threads(robot.pid)
    if kind == "shared":
        assert zenoh_threads(robot.pid) == {"app"}

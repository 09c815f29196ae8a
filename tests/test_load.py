"""Load: a real-time run of many robot processes loses nothing in the log (issue 6).

The recorder's received count must equal its written count and the sum of what the world
and every robot report they sent. (The 64-robot, 60 s version is `bench/bench_load.py`:
too long for the suite on two cores.)
"""

from __future__ import annotations

import re
import sys

import pytest

from zformation.runlog import read_raw

ROBOTS = 12


def scenario(port: int) -> str:
    return f"""
[scenario]
name = "load"
duration = 10.0
[control]
goal = [20.0, -5.0]
[world]
rate = 100.0
[fleet]
count = {ROBOTS}
layout = "grid"
spacing = 2.0
[network]
world_listen = ["tcp/127.0.0.1:{port}"]
[runtime]
join_timeout = 60.0
"""


@pytest.mark.slow
def test_realtime_run_loses_nothing(processes, free_port, tmp_path):
    config = tmp_path / "load.toml"
    config.write_text(scenario(free_port))
    out = tmp_path / "load.mcap"
    launch = processes.start([sys.executable, "-m", "zformation", "launch", str(config),
                              "--out", str(out), "--clock", "realtime", "--json"], "launch")
    assert launch.wait(240) == 0, launch.text()[-3000:]
    text = launch.text()
    # the world's count from its status event; the robots' from their exit lines (the robot
    # node has no status events yet)
    sent = [launch.wait_event("world", "end", 1)["sent"]]
    sent += [int(n) for n in re.findall(r"\[robot \d+ \d+\].*? sent (\d+) messages", text)]
    assert len(sent) == ROBOTS + 1, text[-3000:]  # the world and every robot said it
    meta = read_raw(out).metadata["zformation.recorder"]
    assert int(meta["received"]) == int(meta["written"]) == sum(sent)
    recorder = launch.wait_event("recorder", "end", 1)
    assert recorder["received"] == recorder["written"] == sum(sent)

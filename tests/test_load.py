"""Load: a real-time run of many robot processes loses nothing in the log (issue 6).

The recorder's received count must equal its written count and the sum of what the world
and every robot report they sent. (The 64-robot, 60 s version is `bench/bench_load.py`:
too long for the suite on two cores.)
"""

from __future__ import annotations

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
    # what the world and every robot say they sent, in their end status events
    ends = [e for e in launch.events() if e["event"] == "end" and e["role"] in ("world", "robot")]
    assert sorted(e.get("robot", -1) for e in ends) == [-1, *range(ROBOTS)], ends
    sent = [e["sent"] for e in ends]
    meta = read_raw(out).metadata["zformation.recorder"]
    assert int(meta["received"]) == int(meta["written"]) == sum(sent)
    recorder = launch.wait_event("recorder", "end", 1)
    assert recorder["received"] == recorder["written"] == sum(sent)

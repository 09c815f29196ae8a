"""Real-time scheduling: senses in phase groups, a world that catches up, a robot that catches up.

Each test launches the paper's Fig. 5 scenario in real time for a few seconds on its own
loopback port, and reads the recorder's log (log time = arrival at the recorder).
"""

from __future__ import annotations

import os
import signal
import time

import msgpack
import numpy as np
import pytest
from fleet import FIG5, FLEET, IDS, events_of, launched, net_set, zf

from zformation.runlog import read_run_log

PERIOD = 1 / 20.0  # s: control.rate of paper_fig5.toml
STARTUP = 30.0


def launch(processes, tmp_path, port: int, seconds: float, *sets: str):
    out = tmp_path / "rt.mcap"
    proc = processes.start(zf("launch", FIG5, "--out", out, "--clock", "realtime", "--json",
                              *net_set(port), "--set", f"scenario.duration={seconds}", *sets),
                           "launch", cwd=tmp_path)
    return proc, launched(processes, proc, STARTUP), out


def sense_offsets(out) -> np.ndarray:
    """(ticks, robots) arrival time at the recorder of each robot's sense, relative to
    robot 0's of the same tick [s]."""
    raw = read_run_log(out).raw
    at: dict[int, dict[int, float]] = {}
    for rid in IDS:
        for t_ns, data in raw.messages[f"zf/{FLEET}/robot/{rid}/sense"]:
            at.setdefault(msgpack.unpackb(data)["tick"], {})[rid] = t_ns / 1e9
    rows = [[tick[r] - tick[0] for r in IDS] for tick in at.values() if len(tick) == len(IDS)]
    return np.array(rows)


def end_detail(out) -> dict:
    ends = [e for e in events_of(read_run_log(out)) if e.kind == "end"]
    assert ends, "no end event in the log"
    return ends[-1].detail


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_senses_go_in_phase_groups_staggered_or_together(processes, free_port, tmp_path):
    # (the recorder's view of when senses went out, on a shared machine: so loosely)
    proc, _, out = launch(processes, tmp_path, free_port, 4.0,
                          "--set", "runtime.phase_groups=2")
    assert proc.wait(120) == 0, proc.text()
    # robot k of 4 in group k mod 2, at that group's half of the period
    offsets = np.median(sense_offsets(out), axis=0)
    np.testing.assert_allclose(offsets, [0, PERIOD / 2, 0, PERIOD / 2], atol=0.006)
    assert end_detail(out)["commands_expected"] > 0

    (tmp_path / "rt.mcap").unlink()
    proc, _, out = launch(processes, tmp_path, free_port, 4.0,
                          "--set", 'runtime.sense_phase="staggered"')
    assert proc.wait(120) == 0, proc.text()
    offsets = np.median(sense_offsets(out), axis=0)
    np.testing.assert_allclose(offsets, [k * PERIOD / 4 for k in range(4)], atol=0.006)

    (tmp_path / "rt.mcap").unlink()
    proc, _, out = launch(processes, tmp_path, free_port, 4.0,
                          "--set", 'runtime.sense_phase="together"')
    assert proc.wait(120) == 0, proc.text()
    assert np.abs(np.median(sense_offsets(out), axis=0)).max() < 0.006


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_paused_world_skips_ticks_and_a_paused_robot_skips_stale_senses(processes,
                                                                         free_port, tmp_path):
    seconds = 8.0
    proc, pids, out = launch(processes, tmp_path, free_port, seconds,
                             "--set", "runtime.world_timeout=0.3")
    proc.wait_event("world", "start", STARTUP, clock="realtime")
    time.sleep(2.0)
    os.kill(pids["world"], signal.SIGSTOP)  # the world falls 0.6 s (12 periods) behind
    time.sleep(0.6)
    os.kill(pids["world"], signal.SIGCONT)
    time.sleep(1.0)
    os.kill(pids["robot 2"], signal.SIGSTOP)  # robot 2's senses pile up for 0.3 s
    time.sleep(0.3)
    os.kill(pids["robot 2"], signal.SIGCONT)
    assert proc.wait(120) == 0, proc.text()

    detail = end_detail(out)
    assert detail["skipped_ticks"] >= 6, detail  # caught up, instead of a backlog of senses
    assert detail["missed_periods"] >= 6 * len(IDS), detail
    log = read_run_log(out)
    assert log.ticks[-1] == round(seconds / PERIOD)  # the physics went on through the pause
    ends = {e["robot"]: e for e in proc.events() if (e["role"], e["event"]) == ("robot", "end")}
    assert sorted(ends) == list(IDS), proc.events()
    # the robots accepted the jump in ticks (no "future_tick" rejections) ...
    assert all(e["rejected"] == {} for e in ends.values()), ends
    # ... and robot 2 acted on its newest sense only once it ran again
    stale = {rid: e["stale_senses"] for rid, e in ends.items()}
    assert stale[2] >= 3, stale
    # every robot said the world went silent, and that it came back
    for rid in IDS:
        said = [(e["silent"], e["timeout"]) for e in proc.events()
                if (e["role"], e["event"], e.get("robot")) == ("robot", "senses", rid)]
        assert said[:2] == [(True, 0.3), (False, 0.3)], (rid, said)

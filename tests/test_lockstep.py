"""Lockstep rules across processes: the world's member list is the only truth, and a
liveliness token with no robot behind it cannot stall the fleet."""

from __future__ import annotations

import pytest
from fleet import FIG5, FLEET, endpoint, events_of, net_set, wait_listening, zf

from zformation.config import NetworkConfig
from zformation.net import keys
from zformation.net.zenoh_session import Bus, NetOptions, zenoh_config
from zformation.runlog import read_run_log

STARTUP = 60.0


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_token_without_a_robot_is_left_out_after_the_lockstep_timeout(processes, free_port,
                                                                       tmp_path):
    """Robot 3's token is declared by a session that runs nothing: the world waits
    runtime.lockstep_timeout for its first command, leaves it out with an event, and
    the three real robots finish the run as a batch run of the three would."""
    sets = ["--set", "scenario.duration=3", "--set", "runtime.lockstep_timeout=1.5",
            *net_set(free_port)]
    out = tmp_path / "run.mcap"
    world = processes.start(zf("world", FIG5, "--clock", "lockstep", "--expect-recorder",
                               "--json", *sets), "world")
    wait_listening(free_port, STARTUP)
    recorder = processes.start(zf("record", FIG5, "--out", out, *sets), "recorder")
    net = NetworkConfig(world_listen=(endpoint(free_port),))
    with Bus(zenoh_config(net, NetOptions(), "impostor")) as impostor:
        impostor.token(keys.alive_key(FLEET, "robot", 3))
        robots = [processes.start(zf("robot", FIG5, "--id", i, *sets), f"robot {i}")
                  for i in (0, 1, 2)]
        world.wait_event("world", "unresponsive", STARTUP, robot=3, tick=0, waited=1.5)
        assert world.wait(STARTUP) == 0, world.text()
    for robot in robots:
        assert robot.wait(30) == 0, robot.text()
    assert recorder.wait(30) == 0, recorder.text()

    log = read_run_log(out)
    events = events_of(log)
    left_out = [e for e in events if e.kind == "unresponsive"]
    assert [(e.id, e.detail["tick"]) for e in left_out] == [(3, 0)]
    end = next(e for e in events if e.kind == "end")
    assert end.detail["completed"] is True
    # robot 3 never moved; the others drove as the law makes them without it
    assert (log.poses[-1, 3] == log.poses[0, 3]).all()
    moved = abs(log.poses[-1, :3, :2] - log.poses[0, :3, :2]).max()
    assert moved > 0.1, moved


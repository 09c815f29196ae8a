"""The Gazebo stand-in (zformation/nodes/ros2_sim.py), in this process on a real Zenoh
session on loopback: this test plays the four robot processes (their liveliness tokens)
and one robot's driver (its cmd_vel), and reads what a ROS 2 robot would publish."""

import math
import threading
import time

import numpy as np
import pytest
from fleet import CONFIGS, endpoint

from zformation.config import NetworkConfig, load_config
from zformation.config.endpoints import NetOptions
from zformation.net import keys
from zformation.net.messages import Event, RunStart, Truth
from zformation.net.zenoh_session import Bus, zenoh_config
from zformation.nodes.ros2_sim import CMD_VEL_TIMEOUT, Ros2SimNode
from zformation.ros2 import msgs, rmw

ROS2 = CONFIGS / "ros2_fig5.toml"


def key(topic: str, type_name: str) -> str:
    return rmw.topic_key(0, topic, type_name, msgs.type_hash(type_name))


@pytest.fixture
def stand_in(free_port):
    """start(*sets) -> (sim, test bus): the stand-in world running in a thread, every robot
    token up; stopped at teardown."""
    running: list[tuple[threading.Thread, threading.Event, Bus, Bus]] = []

    def start(*sets: str):
        config = load_config(ROS2, [f'network.world_listen=["{endpoint(free_port)}"]',
                                    "runtime.join_timeout=5", "scenario.duration=4", *sets])
        world_bus = Bus(zenoh_config(config.network, NetOptions(), "world"))
        bus = Bus(zenoh_config(NetworkConfig(world_listen=(endpoint(free_port),)),
                               NetOptions(), "robot"))
        stop = threading.Event()
        sim = Ros2SimNode(config, world_bus, stop)
        thread = threading.Thread(target=sim.run, daemon=True)
        running.append((thread, stop, world_bus, bus))
        thread.start()
        for rid in config.ids:
            bus.token(keys.alive_key(config.scenario.name, "robot", rid))
        return sim, bus

    yield start
    for thread, stop, world_bus, bus in running:
        stop.set()
        thread.join(10)
        bus.close()
        world_bus.close()


def latest(ring, timeout: float = 3.0):
    """The newest sample of a ring subscription, waiting for one."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = ring.drain()
        if got:
            return got[-1]
        time.sleep(0.02)
    raise AssertionError("nothing came")


def test_odometry_follows_cmd_vel_and_stops_when_commands_stop(stand_in):
    sim, bus = stand_in()
    odom0 = bus.subscribe_ring(key("/robot0/odom", msgs.ODOMETRY), 256)
    odom1 = bus.subscribe_ring(key("/robot1/odom", msgs.ODOMETRY), 1)
    events = bus.subscribe_fifo(keys.world_key("ros2", "events"), 64)
    run = RunStart.decode(wait_start(bus))
    time.sleep(max(0.0, run.t0 - time.time()))
    cmd_key = key("/robot0/cmd_vel", msgs.TWIST_STAMPED)
    odom0.drain()
    started = time.monotonic()
    while time.monotonic() - started < 1.0:
        bus.put(cmd_key, msgs.encode_cmd("TwistStamped", 0.3, 0.0, time.time_ns()))
        time.sleep(0.05)
    moving = msgs.decode_odometry(latest(odom0)[1])
    time.sleep(CMD_VEL_TIMEOUT + 0.4)
    stopped = [msgs.decode_odometry(p) for _, p in odom0.drain()]
    # ~0.3 m along the robot's own heading: odometry starts at zero in the odom frame
    assert 0.2 < moving.pose[0] < 0.4 and abs(moving.pose[1]) < 0.01
    assert moving.frame_id == "odom" and moving.twist == pytest.approx((0.3, 0.0))
    assert stopped[-1].twist == (0.0, 0.0)
    assert stopped[-1].pose[0] - stopped[-2].pose[0] == 0.0  # held still
    assert msgs.decode_odometry(latest(odom1)[1]).pose == (0.0, 0.0, 0.0)  # never commanded
    kinds = [Event.decode(p) for _, p in events.drain()]
    assert any(e.kind == "watchdog" and e.id == 0 for e in kinds)
    truth = Truth.decode(latest(bus.subscribe_ring(keys.world_key("ros2", "truth"), 1))[1])
    start = np.array(load_config(ROS2).robots[0].pose)
    along = np.array(truth.poses[0][:2]) - start[:2]
    assert np.linalg.norm(along) == pytest.approx(stopped[-1].pose[0], abs=1e-9)
    assert math.atan2(along[1], along[0]) == pytest.approx(start[2], abs=1e-6)


def wait_start(bus: Bus, timeout: float = 8.0) -> bytes:
    """The run's start, once the stand-in (which waits for the fleet's tokens) serves it."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        replies = bus.fetch(keys.run_key("ros2", "start"), 0.5)
        if replies:
            return replies[0]
        time.sleep(0.1)
    raise AssertionError("the stand-in never served the run's start")


def test_samples_carry_rmw_zenoh_attachments_with_one_gid_and_rising_sequence(stand_in):
    sim, bus = stand_in()
    seen: list[rmw.Attachment] = []
    done = threading.Event()

    def take(sample) -> None:
        seen.append(rmw.decode_attachment(sample.attachment.to_bytes()))
        if len(seen) >= 20:
            done.set()

    sub = bus._session.declare_subscriber(key("/robot2/odom", msgs.ODOMETRY), take)
    try:
        assert done.wait(10)
    finally:
        sub.undeclare()
    seqs = [a.seq for a in seen[:20]]
    assert seqs == list(range(seqs[0], seqs[0] + 20))
    assert len({a.gid for a in seen}) == 1 and len(seen[0].gid) == 16
    assert abs(seen[-1].timestamp_ns - time.time_ns()) < 5e9


def test_bad_and_stale_commands_are_counted_and_dropped(stand_in):
    sim, bus = stand_in()
    wait_start(bus)
    cmd_key = key("/robot1/cmd_vel", msgs.TWIST_STAMPED)
    bus.put(cmd_key, b"\x00\x01\x00\x00 not cdr")
    bus.put(cmd_key, msgs.encode_cmd("TwistStamped", float("nan"), 0.0, time.time_ns()))
    bus.put(cmd_key, msgs.encode_cmd("TwistStamped", 0.3, 0.0, time.time_ns() - 2 * 10**9))
    deadline = time.monotonic() + 5
    while sim.rejected.total < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert sim.rejected.to_dict() == {"cdr": 1, "non_finite": 1, "stale_cmd": 1}
    assert sim.world.inputs[1].tolist() == [0.0, 0.0]


def test_the_scan_sees_the_obstacle_where_it_stands(stand_in):
    """Robot 0 at (0, 1, 0), the obstacle a circle of radius 0.4 at (3.8, -1.8): the beam
    towards its centre returns the distance to its near side."""
    sim, bus = stand_in("body.scan=scan")
    scan = msgs.decode_scan(latest(bus.subscribe_ring(key("/robot0/scan",
                                                          msgs.LASER_SCAN), 1), 5.0)[1])
    assert len(scan.ranges) == 360 and scan.frame_id == "base_link"
    bearing = math.atan2(-2.8, 3.8)
    beam = int(np.argmin(np.abs(np.angle(np.exp(1j * (scan.angles - bearing))))))
    assert scan.ranges[beam] == pytest.approx(math.hypot(3.8, 2.8) - 0.4, abs=0.05)
    # robot 1, at (1.5, 0.4), is seen too (the body leaves its neighbours out, not the scan)
    bearing = math.atan2(0.4 - 1.0, 1.5)
    beam = int(np.argmin(np.abs(np.angle(np.exp(1j * (scan.angles - bearing))))))
    assert scan.ranges[beam] == pytest.approx(math.hypot(1.5, 0.6) - 0.3, abs=0.05)
    assert np.isinf(scan.ranges).any()  # open space: no return


def test_with_use_sim_time_the_stand_in_publishes_clock_and_stamps_on_it(stand_in):
    sim, bus = stand_in("body.use_sim_time=true")
    run = RunStart.decode(wait_start(bus))
    time.sleep(max(0.0, run.t0 - time.time()) + 0.5)
    clock = bus.subscribe_ring(key("/clock", msgs.CLOCK), 1)
    odom = bus.subscribe_ring(key("/robot3/odom", msgs.ODOMETRY), 1)
    first = msgs.decode_clock(latest(clock)[1])
    time.sleep(0.5)
    later = msgs.decode_clock(latest(clock)[1])
    stamped = msgs.decode_odometry(latest(odom)[1]).stamp_ns
    assert 0 < first < later < 10 * 10**9  # simulated seconds since the run's start
    assert 0.2e9 < later - first < 1.0e9
    assert abs(stamped - later) < 0.2e9

"""A robot process with a ROS 2 body (zformation/nodes/ros2_body.py), for real: this test
is its robot (odometry in, cmd_vel out, a unicycle integrated from the commands) and the
run's authority, over a real Zenoh router on loopback. The body's rules: commands only
from odometry, a zero command when odometry stops and on SIGTERM, malformed and non-finite
odometry counted and dropped, the node and its topics in the ROS 2 graph."""

import math
import random
import signal
import struct
import threading
import time

import pytest
from fleet import CONFIGS, endpoint, zf

from zformation.config import NetworkConfig
from zformation.config.endpoints import NetOptions
from zformation.net import keys
from zformation.net.messages import RunStart
from zformation.net.zenoh_session import Bus, zenoh_config
from zformation.ros2 import msgs, rmw

ROS2 = CONFIGS / "ros2_fig5.toml"
SILENT = "silent"  # a robot fixture's param: no odometry from the start


def key(topic: str, type_name: str) -> str:
    return rmw.topic_key(0, topic, type_name, msgs.type_hash(type_name))


class Husky:
    """Robot 0's driver: odometry at 50 Hz from a unicycle that follows cmd_vel."""

    def __init__(self, bus: Bus):
        self.bus, self.pose, self.cmd = bus, [0.0, 0.0, 0.0], (0.0, 0.0)
        self.commands: list[msgs.Cmd] = []
        self.publishing = threading.Event()
        self.publishing.set()
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.odom_key = key("/robot0/odom", msgs.ODOMETRY)
        bus.subscribe(key("/robot0/cmd_vel", msgs.TWIST_STAMPED), self._cmd)
        self.thread = threading.Thread(target=self._drive, daemon=True)
        self.thread.start()

    def _cmd(self, _key: str, payload: bytes) -> None:
        cmd = msgs.decode_cmd(payload, "TwistStamped")
        with self.lock:
            self.commands.append(cmd)
            self.cmd = (cmd.v, cmd.omega)

    def _drive(self) -> None:
        dt = 0.02
        while not self.stop.wait(dt):
            with self.lock:
                v, w = self.cmd
            x, y, th = self.pose
            self.pose = [x + v * dt * math.cos(th), y + v * dt * math.sin(th), th + w * dt]
            if self.publishing.is_set():
                self.bus.put(self.odom_key, msgs.encode_odometry(
                    time.time_ns(), "odom", "base_link", tuple(self.pose), (v, w)))

    def since(self, k: int) -> list[msgs.Cmd]:
        with self.lock:
            return list(self.commands[k:])


@pytest.fixture(params=[()])
def robot(request, free_port, processes):
    """(robot process, its Husky, the test's bus) with the run started now; the param:
    more --set arguments for the robot, and SILENT for a Husky that publishes no odometry
    until told to."""
    net = NetworkConfig(world_listen=(endpoint(free_port),))
    with Bus(zenoh_config(net, NetOptions(), "router")) as bus:
        run = RunStart(time.time() + 0.5, 60.0)
        served = bus.serve(keys.run_key("ros2", "start"))
        answering = threading.Event()

        def answer() -> None:
            while not answering.wait(0.05):
                served.acknowledge(run.encode())

        threading.Thread(target=answer, daemon=True).start()
        husky = Husky(bus)
        if SILENT in request.param:
            husky.publishing.clear()
        sets = [a for item in request.param if item != SILENT for a in ("--set", item)]
        proc = processes.start(zf("robot", ROS2, "--id", "0", "--json", "--set",
                                  f'network.world_listen=["{endpoint(free_port)}"]', *sets),
                               "robot")
        try:
            yield proc, husky, bus
        finally:
            answering.set()
            husky.stop.set()
            husky.thread.join()


def test_the_body_drives_its_robot_stops_it_without_odometry_and_on_sigterm(robot):
    proc, husky, bus = robot
    proc.wait_line(r"the run starts at", 20)
    deadline = time.monotonic() + 10
    while not any(c.v > 0.05 for c in husky.since(0)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert any(c.v > 0.05 for c in husky.since(0)), husky.since(0)[-5:]
    moved = math.hypot(*husky.pose[:2])
    stamps = [c.stamp_ns for c in husky.since(0)]
    assert all(abs(s - time.time_ns()) < 5e9 for s in stamps)  # wall-clock stamps
    # odometry stops: after runtime.world_timeout (1 s) a zero command each tick, said once
    husky.publishing.clear()
    proc.wait_event("robot", "odometry", 10, silent=True)
    k = len(husky.since(0))
    time.sleep(0.5)
    zeros = husky.since(k)
    assert len(zeros) >= 5 and all((c.v, c.omega) == (0.0, 0.0) for c in zeros)
    husky.publishing.set()
    proc.wait_event("robot", "odometry", 10, silent=False)
    assert math.hypot(*husky.pose[:2]) >= moved
    # malformed and non-finite odometry: counted and dropped
    for payload in (b"\x00\x01\x00\x00garbage", msgs.encode_odometry(
            time.time_ns(), "odom", "base_link", (math.nan, 0.0, 0.0), (0.0, 0.0))):
        husky.publishing.clear()
        time.sleep(0.1)
        bus.put(husky.odom_key, payload)
        time.sleep(0.15)
        husky.publishing.set()
    time.sleep(0.3)
    k = len(husky.since(0))
    proc.popen.send_signal(signal.SIGTERM)
    assert proc.wait(15) == 0
    end = proc.wait_event("robot", "end", 5)
    assert end["rejected"].get("cdr", 0) >= 1 and end["rejected"].get("non_finite", 0) >= 1
    last = husky.since(k)[-1]
    assert (last.v, last.omega) == (0.0, 0.0)  # the last word is a zero command


def test_the_robot_is_a_ros2_node_with_its_topics_in_the_graph(robot):
    proc, husky, bus = robot
    proc.wait_line(r"the run starts at", 20)
    tokens = [str(r.ok.key_expr) for r in bus._session.liveliness().get(
        f"{rmw.ADMIN_SPACE}/0/**", timeout=2.0) if r.ok is not None]
    parsed = [t for t in map(rmw.parse_token, tokens) if t is not None]
    nodes = {(t.namespace, t.node_name) for t in parsed if t.kind == rmw.EntityKind.NODE}
    assert nodes == {("/robot0", "zformation_robot_0")}
    topics = {(t.kind, t.topic, t.type_name) for t in parsed if t.kind != rmw.EntityKind.NODE}
    assert topics == {
        (rmw.EntityKind.PUBLISHER, "/robot0/cmd_vel", msgs.TWIST_STAMPED),
        (rmw.EntityKind.PUBLISHER, "/tf", msgs.TF_MESSAGE),
        (rmw.EntityKind.SUBSCRIPTION, "/robot0/odom", msgs.ODOMETRY)}


def corpus(valid: bytes, rng: random.Random, n: int) -> list[bytes]:
    """Malformed variants of a valid CDR payload: cut short, bits flipped, a lying length
    or count, random bytes, another encapsulation."""
    out = []
    for k in range(n):
        kind = k % 5
        data = bytearray(valid)
        if kind == 0:
            data = data[:rng.randrange(0, len(data))]
        elif kind == 1:
            for _ in range(rng.randint(1, 8)):
                data[rng.randrange(4, len(data))] ^= 1 << rng.randrange(8)
        elif kind == 2:
            at = rng.randrange(4, len(data) - 4) & ~3
            data[at:at + 4] = struct.pack("<I", rng.choice((0xFFFFFFFF, 1 << 28, 7)))
        elif kind == 3:
            data = bytearray(rng.randbytes(rng.randrange(0, 2 * len(valid))))
        else:
            data[:4] = b"\x00\x00\x00\x00"  # big-endian CDR: not rmw_zenoh's
        out.append(bytes(data))
    return out


@pytest.mark.parametrize("robot", [("body.scan=scan",)], indirect=True)
def test_a_flood_of_malformed_odometry_and_scans_is_dropped_and_the_robot_goes_on(robot):
    """Every tick decodes the latest odometry and scan only: what the flood put in front of
    a tick is neither decoded nor counted; what a tick took is counted and dropped."""
    proc, husky, bus = robot
    proc.wait_line(r"the run starts at", 20)
    rng = random.Random(18)
    odom = msgs.encode_odometry(time.time_ns(), "odom", "base_link", (0.1, 0.0, 0.0), (0, 0))
    scan = msgs.encode_scan(time.time_ns(), "base_link", -math.pi, math.tau / 360, 0.1, 10.0,
                            [2.0] * 360)
    scan_key = key("/robot0/scan", msgs.LASER_SCAN)
    husky.publishing.clear()
    for bad_odom, bad_scan in zip(corpus(odom, rng, 3000), corpus(scan, rng, 3000),
                                  strict=True):
        bus.put(husky.odom_key, bad_odom)
        bus.put(scan_key, bad_scan)
    bus.put(scan_key, b"\x00\x01\x00\x00")  # the last scan a tick takes: malformed too
    time.sleep(0.2)
    husky.publishing.set()
    k = len(husky.since(0))
    deadline = time.monotonic() + 10
    while not any(c.v != 0.0 for c in husky.since(k)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert any(c.v != 0.0 for c in husky.since(k)), "no command once good odometry is back"
    proc.popen.send_signal(signal.SIGTERM)
    assert proc.wait(15) == 0
    rejected = proc.wait_event("robot", "end", 5)["rejected"]
    assert rejected.get("cdr", 0) >= 1, rejected
    assert set(rejected) <= {"cdr", "non_finite", "bad_quaternion", "bad_scan"}, rejected


@pytest.mark.parametrize("robot", [("body.use_sim_time=true",)], indirect=True)
def test_with_use_sim_time_commands_are_stamped_on_the_robots_clock(robot):
    """Gazebo's use_sim_time: the stamps follow /clock, which here stands at 1000 s and
    goes on in steps of 10 ms (diff-drive controllers drop commands stamped too long ago)."""
    proc, husky, bus = robot
    clock_key = key("/clock", msgs.CLOCK)
    sim_ns = 1000 * 10**9
    proc.wait_line(r"the run starts at", 20)
    k = len(husky.since(0))
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and len(husky.since(k)) < 40:
        sim_ns += 10**7
        bus.put(clock_key, msgs.encode_clock(sim_ns))
        time.sleep(0.01)
    stamps = [c.stamp_ns for c in husky.since(k)][10:]  # once /clock has come
    assert stamps and all(1000 * 10**9 < s <= sim_ns for s in stamps), stamps[:5]
    assert stamps == sorted(stamps)


@pytest.mark.parametrize("robot", [(SILENT,)], indirect=True)
def test_odometry_of_another_type_hash_never_matches_and_the_robot_says_so(robot):
    """An Odometry of another ROS distribution's definition is another key: the robot
    never hears it, sends no command, and warns naming the key it listens on."""
    proc, husky, bus = robot
    other = husky.odom_key.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
    stop = threading.Event()

    def publish() -> None:
        while not stop.wait(0.02):
            bus.put(other, msgs.encode_odometry(time.time_ns(), "odom", "base_link",
                                                (0.0, 0.0, 0.0), (0.0, 0.0)))

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        line = proc.wait_line(r"no odometry on /robot0/odom after 1 s", 20).string
    finally:
        stop.set()
        thread.join()
    assert husky.odom_key in line and "type hash" in line
    assert all((c.v, c.omega) == (0.0, 0.0) for c in husky.since(0))

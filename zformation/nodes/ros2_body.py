"""A robot's ROS 2 body over rmw_zenoh: its odometry (and laser scan) in, its command out.

The robot process is then a ROS 2 node (``zformation_robot_<id>`` in the body's namespace)
on the Zenoh network, with no ROS install: it declares rmw_zenoh's liveliness tokens, so
that ``ros2 node list`` and ``ros2 topic list`` show it, and speaks CDR on rmw_zenoh's keys.
It shares its state with the fleet over the usual ``zf/`` keys, as a world-bodied robot does.

No world paces it: the run's authority (the stand-in world, or ``launch --no-world``)
serves the run's start t0 on zf/<fleet>/run/start, and tick k falls at wall time
t0 + k / control.rate (plus the robot's phase in the period), so that every robot's t, and
so its waypoints and plans, agree. At each tick the body reads the latest odometry (decoded
only then, whatever its rate), puts the pose in the fleet's frame, finds the obstacles
(the config's map within sensor range, or clusters of the laser scan), and hands the core a
sense; the core's command goes out on cmd_vel only (not on zf/.../cmd: no world reads it,
and the recorder logs cmd_vel), stamped with the wall clock or the robot's /clock. The
world-bound rules are the body's: no command before odometry comes; odometry
silent for runtime.world_timeout → a zero command every tick, said once, until it is back;
a zero command when the node leaves (end, signal or error).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from zformation.config import Config
from zformation.control.geometry import Obstacle, ObstacleSet
from zformation.control.perception import obstacles_from_scan
from zformation.cores.robot_core import Out
from zformation.net import keys
from zformation.net.messages import MessageError, RunStart, Sense
from zformation.net.zenoh_session import Pending
from zformation.nodes.common import Item, say
from zformation.nodes.robot import RobotNode
from zformation.ros2 import msgs, rmw
from zformation.ros2.frames import OdomFrame
from zformation.ros2.graph import Graph

M = TypeVar("M")
START_QUERY_EVERY = 0.5  # s between two queries of the run's start, until it is known
NEIGHBOUR_MARGIN = 0.15  # m around a neighbour's shared position that its scan points take


class Ros2Body:
    """Robot `robot_id`'s ROS 2 body (``config.body_of(robot_id)``)."""

    def __init__(self, config: Config, robot_id: int):
        self.config, self.id = config, robot_id
        self.spec = config.body_of(robot_id)
        self.rate = config.control.rate
        pose0 = next(r.pose for r in config.robots if r.id == robot_id)
        self.frame = OdomFrame(pose0) if self.spec.frame == "odom" else None
        self.map = ObstacleSet(config.obstacles)
        self.run: RunStart | None = None
        self.tick = -1  # the last tick handed to the core
        self.query_at = 0.0  # monotonic: next query of the run's start
        self.odom_at = math.nan  # monotonic: when the latest odometry came
        self.odom_pose: tuple[float, float, float] | None = None  # in the fleet's frame
        self.scan: msgs.Scan | None = None
        self.sim_ns: int | None = None  # the latest /clock, with use_sim_time
        self.silent = False  # odometry silent for runtime.world_timeout
        self.warned_no_odom = False
        order = sorted(config.ids)
        groups = max(1, min(config.runtime.phase_groups, len(order)))
        self.phase = (order.index(robot_id) % groups) / groups / self.rate

    # -- wiring ---------------------------------------------------------------------------
    def attach(self, node: RobotNode) -> None:
        self.node, self.core, self.bus = node, node.core, node.bus
        spec, domain = self.spec, self.spec.domain_id
        self.topics = {"odom": rmw.resolve(spec.namespace, spec.odom),
                       "cmd_vel": rmw.resolve(spec.namespace, spec.cmd_vel),
                       "tf": "/tf", "clock": "/clock"}
        if spec.scan:
            self.topics["scan"] = rmw.resolve(spec.namespace, spec.scan)
        cmd_type = msgs.CMD_TYPES[spec.cmd_type]
        self.types = {"odom": msgs.ODOMETRY, "cmd_vel": cmd_type, "tf": msgs.TF_MESSAGE,
                      "clock": msgs.CLOCK, "scan": msgs.LASER_SCAN}
        self.keys = {name: rmw.topic_key(domain, topic, self.types[name],
                                         msgs.type_hash(self.types[name]))
                     for name, topic in self.topics.items()}
        self.graph = Graph(domain, node.bus.zid)
        ros_node = self.graph.node(spec.namespace, f"zformation_robot_{self.id}")
        self.rings: dict[str, Pending] = {}
        listened = ["odom"] + (["scan"] if spec.scan else []) + (
            ["clock"] if spec.use_sim_time else [])
        for name in listened:
            self.rings[name] = self.bus.subscribe_ring(self.keys[name], 1)
        published = ["cmd_vel"] + (["tf"] if spec.tf else [])
        self.writers = {name: ros_node.publisher(self.topics[name], self.types[name],
                                                   msgs.type_hash(self.types[name]))
                        for name in published}
        for name in published:
            self.bus.publisher(self.keys[name])
        for name in listened:
            ros_node.subscription(self.topics[name], self.types[name],
                                  msgs.type_hash(self.types[name]))
        for token in self.graph.tokens:
            self.bus.token(token)
        self.bus.subscribe(keys.run_key(node.fleet, "start"), node.inbox.sink(self._on_start))
        say(node.role, f"ROS 2 body: {self.topics['odom']} in, {self.topics['cmd_vel']} "
                       f"({spec.cmd_type}) out, domain {domain}"
                       + (f", obstacles from {self.topics['scan']}" if spec.scan else
                          ", obstacles from the map"))

    def on_world(self, alive: bool) -> None:
        pass  # the body's own rules (odometry, the run's start) decide when it commands

    def select(self, batch: list[Item]) -> list[Item]:
        return batch

    # -- the tick -------------------------------------------------------------------------
    def next_timer(self) -> float:
        if self.run is None:
            return self.query_at
        k = max(self.tick + 1, 0)
        return self._monotonic_of(self.run.t0 + k / self.rate + self.phase)

    def timer(self) -> list[Out]:
        if self.run is None:
            self._ask_for_start()
            return []
        run, clock = self.run, self.core.clock
        tick = math.floor((clock.wall() - self.phase - run.t0) * self.rate + 1e-9)
        if tick <= self.tick:
            return []
        self.tick = tick
        if tick >= round(run.duration * self.rate):
            say(self.node.role, f"the run ended at t = {run.duration:g} s")
            self.core.done = True
            return [self.core.link_report()]
        self._take_odometry()
        silent = self._odometry_silent()  # before the first odometry too: it warns
        pose = self.odom_pose
        if silent or pose is None:
            self._send_cmd(0.0, 0.0)
            return []
        if not self.core.world_alive:
            self.core.on_world(True)  # odometry and the run's start: the body is up
        sense = Sense(self.id, tick, tick / self.rate, pose, self._obstacles(pose), "realtime")
        feed = self.node.feed
        if feed.ring:
            self.core.on_states(feed.latest())
        outs = self.core.on_reading(sense)
        if self.spec.tf:
            self._publish("tf", msgs.encode_tf([msgs.Transform(
                self._stamp_ns(), "map", self.spec.base_frame, pose)]))
        return outs

    def _take_odometry(self) -> None:
        """The latest odometry (and /clock, scan) that came since the last tick, decoded;
        what came before it in the ring is neither decoded nor counted."""
        sim_ns = self._latest("clock", msgs.decode_clock)
        self.sim_ns = sim_ns if sim_ns is not None else self.sim_ns
        self.scan = self._latest("scan", msgs.decode_scan) or self.scan
        odom = self._latest("odom", msgs.decode_odometry)
        if odom is not None:
            self.odom_at = self.core.clock.monotonic()
            self.odom_pose = self.frame.shared(odom.pose) if self.frame else odom.pose

    def _latest(self, name: str, decode: Callable[[bytes], M]) -> M | None:
        """The newest sample of ring `name` decoded, or None (none came, no such ring, or
        malformed: counted by its reason)."""
        ring = self.rings.get(name)
        latest = ring.drain()[-1:] if ring is not None else []
        if not latest:
            return None
        try:
            return decode(latest[0][1])
        except MessageError as exc:
            self.core.counts.rejected.add(exc.reason)
            return None

    def _odometry_silent(self) -> bool:
        """Odometry that has not come for runtime.world_timeout: said once, and again when
        it comes back; before the first one, a warning once (a wrong type hash never
        matches: the key differs)."""
        timeout = self.config.runtime.world_timeout
        now = self.core.clock.monotonic()
        if self.odom_pose is None:
            if not self.warned_no_odom and now - self.started_at > timeout:
                self.warned_no_odom = True
                say(self.node.role, f"no odometry on {self.topics['odom']} after {timeout:g} "
                                    f"s (key {self.keys['odom']}): check the topic, the domain "
                                    f"and the type (a different type hash never matches)")
                self.core.emit("odometry", silent=True, timeout=timeout, first=True)
            return True
        silent = now - self.odom_at > timeout
        if silent != self.silent:
            self.silent = silent
            say(self.node.role, f"no odometry for {timeout:g} s: zero command until it is back"
                if silent else "odometry again: commanding")
            self.core.emit("odometry", silent=silent, timeout=timeout)
        return silent

    def _obstacles(self, pose: tuple[float, float, float]) -> tuple[Obstacle, ...]:
        """The obstacles in view: from the laser scan (neighbours left out), or the map's
        within sensor range (the paper's known map)."""
        sensor_range = self.config.world.sensor_range
        if not self.spec.scan:
            if len(self.map) == 0:
                return ()
            near = self.map.clearance(np.array([pose[:2]]), sensor_range)[0] < sensor_range
            return tuple(o for o, seen in zip(self.config.obstacles, near, strict=True) if seen)
        if self.scan is None:
            return ()
        others = [s.pose[:2] for rid, s in self.core.receiver.latest.items() if rid != self.id]
        scan = self.scan
        return obstacles_from_scan(
            np.array(pose), scan.angles, scan.ranges, range_min=scan.range_min,
            range_max=scan.range_max, sensor_range=sensor_range,
            exclude=np.array(others, dtype=float).reshape(-1, 2),
            exclude_radius=self.config.world.robot_radius + NEIGHBOUR_MARGIN)

    # -- commands -------------------------------------------------------------------------
    def command(self, out: Out) -> None:
        """The core's command, on cmd_vel only (the recorder logs it there)."""
        if out.cmd is not None:
            self._send_cmd(*out.cmd)

    def _send_cmd(self, v: float, omega: float) -> None:
        self._publish("cmd_vel", msgs.encode_cmd(self.spec.cmd_type, v, omega,
                                                 self._stamp_ns()))

    def halt(self) -> None:
        """A zero command, whatever ends the node (a SIGKILL leaves it to the robot's own
        command timeout)."""
        if hasattr(self, "writers"):
            self._send_cmd(0.0, 0.0)

    def _publish(self, name: str, payload: bytes) -> None:
        writer = self.writers[name]
        self.bus.put(self.keys[name], payload, writer.attachment(time.time_ns()))

    def _stamp_ns(self) -> int:
        """Now, on the robot's /clock with use_sim_time, else on the wall clock."""
        if self.spec.use_sim_time and self.sim_ns is not None:
            return self.sim_ns
        return time.time_ns()

    # -- the run's start ------------------------------------------------------------------
    @property
    def started_at(self) -> float:
        """Monotonic time of tick 0 (when odometry is first expected)."""
        return self._monotonic_of(self.run.t0) if self.run else math.inf

    def _monotonic_of(self, wall: float) -> float:
        clock = self.core.clock
        return clock.monotonic() + (wall - clock.wall())

    def _ask_for_start(self) -> None:
        self.query_at = self.core.clock.monotonic() + START_QUERY_EVERY
        for payload in self.bus.fetch(keys.run_key(self.node.fleet, "start"), 0.2):
            self._take_start(payload)

    def _on_start(self, item: Item) -> list[Out]:
        self._take_start(item.payload)
        return []

    def _take_start(self, payload: bytes) -> None:
        try:
            run = RunStart.decode(payload)
        except MessageError as exc:
            self.core.counts.rejected.add(exc.reason)
            return
        if self.run is None:
            self.run = run
            at = time.strftime("%H:%M:%S", time.localtime(run.t0))
            say(self.node.role, f"the run starts at {at} and lasts {run.duration:g} s")

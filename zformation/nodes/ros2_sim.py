"""`zformation world` of a fleet with ROS 2 bodies: a Gazebo stand-in over rmw_zenoh.

The same world simulation as the world process (``zformation.physics.world``: the unicycles of
eq. 15, collisions), exposed as ROS 2 robots are: per robot, odometry
(nav_msgs/Odometry) at world.rate, in the odom frame (from zero at the start, frame "odom")
or in the shared frame ("map"); a LaserScan of 360 beams at 10 Hz when the body has a
`scan` topic (the obstacles and the other robots, ray-cast); commands taken from its
cmd_vel (TwistStamped or Twist), held until the next, and a robot stopped when they stop
for CMD_VEL_TIMEOUT, as a diff-drive controller's cmd_vel_timeout does. With use_sim_time
it publishes /clock. Real time only. It is also the run's authority (zf/<fleet>/run/start)
and writes the truth, the obstacles and the events on the usual zf/ keys, so that the run
log is judged as any other.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from zformation.config import Config
from zformation.cores.core_kit import Rejections
from zformation.net import keys
from zformation.net.messages import Event, MessageError, Truth, encode_obstacles
from zformation.net.plan_message import first_plan
from zformation.net.zenoh_session import Bus
from zformation.nodes import status
from zformation.nodes.common import Deadline, Inbox, Item, say, sync_with_recorder
from zformation.nodes.run_authority import RunAuthority
from zformation.physics.collisions import CollisionMonitor
from zformation.physics.lidar import LidarSpec, scan_ranges
from zformation.physics.world import World
from zformation.ros2 import msgs, rmw
from zformation.ros2.graph import Graph, Writer

CMD_VEL_TIMEOUT = 0.5  # s without a command before a robot is stopped (diff_drive_controller)
SCAN_RATE = 10.0  # Hz
END_GRACE = 0.3  # s between the "end" event and closing the session


class SimRobot:
    """One simulated robot's ROS 2 side: its keys, writers and the latest command's time."""

    def __init__(self, config: Config, rid: int, graph: Graph):
        self.id = rid
        self.body = body = config.body_of(rid)
        self.cmd_type = body.cmd_type
        self.node = graph.node(body.namespace, "zformation_sim")
        self.topics = {"odom": rmw.resolve(body.namespace, body.odom),
                       "cmd_vel": rmw.resolve(body.namespace, body.cmd_vel)}
        if body.scan:
            self.topics["scan"] = rmw.resolve(body.namespace, body.scan)
        types = {"odom": msgs.ODOMETRY, "scan": msgs.LASER_SCAN,
                 "cmd_vel": msgs.CMD_TYPES[body.cmd_type]}
        self.keys = {n: rmw.topic_key(body.domain_id, t, types[n], msgs.type_hash(types[n]))
                     for n, t in self.topics.items()}
        self.writers: dict[str, Writer] = {
            n: self.node.publisher(self.topics[n], types[n], msgs.type_hash(types[n]))
            for n in ("odom", "scan") if n in self.topics}
        self.node.subscription(self.topics["cmd_vel"], types["cmd_vel"],
                               msgs.type_hash(types["cmd_vel"]))
        self.last_cmd_at = -float("inf")  # monotonic
        self.stopped = True


class Ros2SimNode:
    def __init__(self, config: Config, bus: Bus, stop: threading.Event,
                 expect_recorder: bool = False):
        self.config, self.bus, self.stop = config, bus, stop
        self.expect_recorder = expect_recorder
        self.fleet = config.scenario.name
        rng = np.random.default_rng(np.random.SeedSequence(config.scenario.seed).spawn(1)[0])
        self.world = World(config, rng)
        self.monitor = CollisionMonitor(config, self.world.obstacles)
        self.start_poses = self.world.poses.copy()
        domain = config.body.domain_id
        self.graph = Graph(domain, bus.zid)
        self.robots = {rid: SimRobot(config, rid, self.graph) for rid in config.ids}
        self.lidar = LidarSpec(range_max=max(config.world.sensor_range, 10.0))
        self.sim_time = any(r.body.use_sim_time for r in self.robots.values())
        self.clock_key = rmw.topic_key(domain, "/clock", msgs.CLOCK, msgs.type_hash(msgs.CLOCK))
        self.clock_writer = self.graph.node("/", "zformation_clock").publisher(
            "/clock", msgs.CLOCK, msgs.type_hash(msgs.CLOCK))
        self.inbox = Inbox()
        self.rejected = Rejections()
        self.alive: set[int] = set()
        self.recorder_alive = False
        self.authority = RunAuthority(config, bus)
        self.tick = 0
        self.stale_commands = 0

    # -- wiring ---------------------------------------------------------------------------
    def start(self) -> None:
        for robot in self.robots.values():
            self.bus.subscribe(robot.keys["cmd_vel"], self.inbox.sink(self._cmd_of(robot)))
            for name in robot.writers:
                self.bus.publisher(robot.keys[name])
        for token in self.graph.tokens:
            self.bus.token(token)
        self.bus.watch_liveliness(keys.all_alive(self.fleet),
                                  self.inbox.liveliness_sink(self._liveliness))
        for leaf in ("truth", "obstacles", "events"):
            self.bus.publisher(keys.world_key(self.fleet, leaf))
        self.bus.token(keys.alive_key(self.fleet, "world"))

    def _cmd_of(self, robot: SimRobot) -> Callable[[Item], None]:
        return lambda item: self._cmd(robot, item)

    def _cmd(self, robot: SimRobot, item: Item) -> None:
        """A command on a robot's cmd_vel: held until the next; a stamped one older than
        CMD_VEL_TIMEOUT is dropped, as diff_drive_controller drops it."""
        try:
            cmd = msgs.decode_cmd(item.payload, robot.cmd_type)
        except MessageError as exc:
            self.rejected.add(exc.reason)
            return
        if cmd.stamp_ns is not None and self._now_ns() - cmd.stamp_ns > CMD_VEL_TIMEOUT * 1e9:
            self.stale_commands += 1
            self.rejected.add("stale_cmd")
            return
        self.world.inputs[self.world.index(robot.id)] = (cmd.v, cmd.omega)
        robot.last_cmd_at = time.monotonic()
        robot.stopped = False

    def _liveliness(self, item: Item) -> None:
        parsed, alive = keys.parse_alive(item.key), bool(item.alive)
        if parsed is None:
            return
        if parsed[0] == "recorder":
            self.recorder_alive = alive
        elif parsed[0] == "robot" and parsed[1] in self.robots:
            rid = parsed[1]
            if alive and rid not in self.alive:
                self.alive.add(rid)
                say("world", f"robot {rid} joined")
                self.publish_event("joined", rid)
            elif not alive and rid in self.alive:
                self.alive.discard(rid)
                say("world", f"robot {rid} left")
                self.publish_event("left", rid)

    def publish_event(self, kind: str, robot_id: int | None = None, **detail: object) -> None:
        event = Event(self.world.t, kind, robot_id, detail)
        if kind != "end":
            status.emit("world", kind, t=event.t, robot=robot_id, **detail)
        self.bus.put(keys.world_key(self.fleet, "events"), event.encode())

    def _now_ns(self) -> int:
        """The robots' clock: the simulated one with use_sim_time, else the wall."""
        return int(round(self.world.t * 1e9)) if self.sim_time else time.time_ns()

    # -- the run --------------------------------------------------------------------------
    def wait_for_fleet(self) -> bool:
        """Until every robot (and the recorder, if expected) is up, or join_timeout; in the
        meantime the robots' odometry goes out, as a real robot's would."""
        deadline = Deadline(self.config.runtime.join_timeout)
        want = set(self.config.ids)
        while not self.stop.is_set() and not deadline.passed():
            if self.alive >= want and (self.recorder_alive or not self.expect_recorder):
                return True
            self.publish_odometry()
            self.inbox.handle_until(Deadline(0.05))
        return bool(self.alive)

    def run(self) -> int:
        self.start()
        say("world", "ROS 2 stand-in: " + ", ".join(
            f"{r.topics['odom']} / {r.topics['cmd_vel']}" for r in self.robots.values()))
        if not self.wait_for_fleet():
            say("world", "no robot joined: nothing to run")
            return 1
        self.bus.put(keys.world_key(self.fleet, "obstacles"),
                     encode_obstacles(self.config.obstacles))
        plan = first_plan(self.config)
        if plan is not None:
            self.bus.put(keys.world_key(self.fleet, "plan"), plan.encode())
        say("world", f"realtime run of {self.config.scenario.duration:g} s with robots "
                     f"{sorted(self.alive)} (ROS 2 bodies)")
        run = self.authority.begin()
        self.publish_event("start", None, clock="realtime", robots=sorted(self.alive),
                           t0=run.t0, body="ros2")
        finished = self.run_realtime(time.monotonic() + (run.t0 - time.time()))
        self.publish_truth()
        self.publish_event("end", None, ticks=self.tick, completed=finished,
                           rejected=self.rejected.to_dict(), stale_commands=self.stale_commands)
        time.sleep(END_GRACE)
        if self.recorder_alive:
            sync_with_recorder(self.bus, self.fleet, "world")
        status.emit("world", "end", completed=finished, t=self.world.t, ticks=self.tick,
                    sent=self.bus.sent, rejected=self.rejected.to_dict())
        say("world", f"{'finished' if finished else 'stopped'} at t = {self.world.t:.2f} s; "
                     f"sent {self.bus.sent} messages; rejected {self.rejected.total} messages "
                     f"{self.rejected.to_dict()}")
        return 0

    def run_realtime(self, start: float) -> bool:
        """Physics at world.rate from monotonic `start` (the run's t0); odometry after
        every step, truth at every control tick, scans at SCAN_RATE. A step a whole control
        period late is integrated without publishing (the world catches up)."""
        steps = self.config.substeps
        dt_physics = 1.0 / self.config.world.rate
        scan_every = max(1, round(self.config.world.rate / SCAN_RATE))
        self.drain_until(start)
        for j in range(self.config.ticks * steps):
            if self.stop.is_set():
                return False
            if j % steps == 0:
                self.tick = j // steps
                self.publish_truth()
            step_end = start + (j + 1) * dt_physics
            self.drain_until(step_end)
            self.timeout_commands()
            path = self.world.advance(dt_physics, 1)
            self.world.t = (j + 1) * dt_physics
            for event in self.monitor.check(path, self.world.t):
                self.bus.put(keys.world_key(self.fleet, "events"), event.encode())
            if time.monotonic() - step_end > steps * dt_physics:
                continue  # late: no odometry for a step already gone
            self.publish_odometry()
            if (j + 1) % scan_every == 0:
                self.publish_scans()
        self.tick = self.config.ticks
        return True

    def drain_until(self, moment: float) -> None:
        self.authority.answer()
        self.inbox.handle_until(Deadline(moment - time.monotonic()))

    def timeout_commands(self) -> None:
        now = time.monotonic()
        for robot in self.robots.values():
            if not robot.stopped and now - robot.last_cmd_at > CMD_VEL_TIMEOUT:
                robot.stopped = True
                self.world.inputs[self.world.index(robot.id)] = 0.0
                say("world", f"robot {robot.id}: no cmd_vel for {CMD_VEL_TIMEOUT:g} s: stopped")
                self.publish_event("watchdog", robot.id, silence=CMD_VEL_TIMEOUT)

    def publish_truth(self) -> None:
        truth = Truth(self.tick, self.world.t, self.config.ids,
                      tuple(map(tuple, self.world.poses.tolist())))
        self.bus.put(keys.world_key(self.fleet, "truth"), truth.encode())

    def odom_pose(self, k: int) -> tuple[float, float, float]:
        """Robot k's pose in its odometry frame: from zero at its start pose ("odom"), or
        the truth ("map")."""
        pose = self.world.poses[k]
        if self.robots[self.config.ids[k]].body.frame == "map":
            return (float(pose[0]), float(pose[1]), float(pose[2]))
        x0, y0, th0 = self.start_poses[k]
        c, s = np.cos(th0), np.sin(th0)
        dx, dy = pose[0] - x0, pose[1] - y0
        return (float(c * dx + s * dy), float(-s * dx + c * dy),
                float(np.remainder(pose[2] - th0 + np.pi, 2 * np.pi) - np.pi))

    def publish_odometry(self) -> None:
        ns = self._now_ns()
        if self.sim_time:
            self._put(self.clock_key, self.clock_writer, msgs.encode_clock(ns))
        for k, rid in enumerate(self.config.ids):
            robot = self.robots[rid]
            frame = "map" if robot.body.frame == "map" else "odom"
            twist = (float(self.world.inputs[k, 0]), float(self.world.inputs[k, 1]))
            self._put(robot.keys["odom"], robot.writers["odom"],
                      msgs.encode_odometry(ns, frame, "base_link", self.odom_pose(k), twist))

    def publish_scans(self) -> None:
        ns = self._now_ns()
        poses = self.world.poses
        radius = self.config.world.robot_radius
        for k, rid in enumerate(self.config.ids):
            robot = self.robots[rid]
            if "scan" not in robot.writers:
                continue
            others = np.delete(poses[:, :2], k, axis=0)
            ranges = scan_ranges(poses[k], self.lidar, self.world.obstacles, others, radius)
            spec = self.lidar
            self._put(robot.keys["scan"], robot.writers["scan"], msgs.encode_scan(
                ns, "base_link", spec.angle_min, spec.angle_increment, spec.range_min,
                spec.range_max, ranges, 1.0 / SCAN_RATE))

    def _put(self, key: str, writer: Writer, payload: bytes) -> None:
        self.bus.put(key, payload, writer.attachment(time.time_ns()))

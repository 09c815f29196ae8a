"""Batch simulation: the world and every robot in one process, faster than real time.

Two paths give the same run. Where every robot sees what the world has (perfect links, no
obstacle noise), the fast one: per control tick k (t = k Δt) log the truth, sense, every
robot shares its state in its cell, the fleet's commands from its senses and the states of
tick k in each robot's cell window (law 18 or 20) in one vectorised ``control_update``
(the function a robot's ``RobotController`` calls on its local view), then the world
integrates Δt under the held commands. Otherwise (or ``local=True``) the lockstep
``WorldCore`` and a ``RobotCore`` per robot, the objects the processes run, exchange their
messages on the in-memory bus (``zformation.sim.memory_bus``): a lockstep run is that.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from zformation.agent.planner import Reference, fleet_view
from zformation.agent.robot import PushCache
from zformation.config import Config
from zformation.control.geometry import Obstacle, ObstacleSet
from zformation.control.laws import control_update, obstacle_push
from zformation.control.pairs import neighbour_edges
from zformation.control.unicycle import offset_point, offset_velocity_to_unicycle
from zformation.cores.core_kit import ManualClock, Published
from zformation.cores.robot_core import RobotCore
from zformation.cores.world_core import WorldCore, WorldSim
from zformation.net import keys
from zformation.net.cells import Cell, pose_cell
from zformation.net.messages import Event, Truth, encode_obstacles, encode_states
from zformation.net.plan_message import PlanMessage
from zformation.physics.world import World
from zformation.runlog import RunLogWriter
from zformation.sim.memory_bus import MemoryBus
from zformation.viz.viewer import Viewer, write_log

SMALL_FLEET = 32  # robots: at most this many, the state log's loops beat numpy passes
BATCH_CHUNK = 4 << 20  # bytes: big chunks, fewer per-channel index records (no crash to survive)


def seconds_to_ns(t: float) -> int:
    return int(round(t * 1e9))


@dataclass
class BatchResult:
    path: Path
    ticks: int
    collisions: int


class _Fleet:
    """The fleet's control state for the vectorised path: every I_i and u_i."""

    def __init__(self, config: Config):
        n = len(config.robots)
        self.config = config
        self.params = config.control.law_params()
        self.integral = np.zeros((n, 2))
        self.velocity = np.zeros((n, 2))
        self.sigma_d = config.desired_sigma_distances()
        self.reference = Reference(config) if config.planner.kind == "path" else None

    def step(self, poses: np.ndarray, visible: np.ndarray, world: World, t: float,
             seen: list[tuple] | None = None) -> np.ndarray:
        """Every robot's (v, ω); `seen`: the obstacles each sensed (for the planner)."""
        c = self.config.control
        p = offset_point(poses, c.offset)
        goal = c.goal_at(t) if self.reference is None else self.reference.update(
            t, *fleet_view(list(self.config.ids), poses, seen or [()] * len(poses), c.offset))
        push = self._push(p, visible, world.obstacles)
        i_idx, j_idx = neighbour_edges(p, c.interaction_range)
        d_alpha = None if self.sigma_d is None else self.sigma_d[i_idx, j_idx]
        u, self.integral = control_update(p, self.integral, push, i_idx, j_idx, goal,
                                          self.params, 1.0 / c.rate, d_alpha)
        self.velocity = u
        return offset_velocity_to_unicycle(u, poses[:, 2], c.offset, c.v_max, c.omega_max)


    def _push(self, p: np.ndarray, visible: np.ndarray, obstacles: ObstacleSet) -> np.ndarray:
        """Every r_i (eq. 18); a large fleet's ``obstacle_push`` only on the robots whose
        N_i^β may not be empty (each r_i is its own row's: the same values)."""
        d_obstacle = self.config.control.d_obstacle
        if len(p) <= SMALL_FLEET:
            return obstacle_push(p, obstacles.closest_points(p, d_obstacle), visible,
                                 self.params)
        push = np.zeros_like(p)
        rows = obstacles.near_rows(p, d_obstacle)
        if len(rows):
            near = p[rows]
            push[rows] = obstacle_push(near, obstacles.closest_points(near, d_obstacle),
                                       visible[rows], self.params)
        return push


def run_batch(config: Config, out: str | Path, local: bool = False,
              chunk_size: int = BATCH_CHUNK) -> BatchResult:
    """Simulate `config` and write its run log to `out` (MCAP chunks of `chunk_size`); a
    lean log (``[log] lean``) holds no robot states and no viewer channels."""
    # the cores when robots see different things (noise, links) or when asked
    per_robot = local or config.world.obstacle_noise > 0.0 or not config.links.is_perfect
    viewer = Viewer(config) if config.viewer.enabled and not config.log.lean else None
    with RunLogWriter(out, config.to_json(), chunk_size=chunk_size) as log:
        collisions = (_run_cores if per_robot else _run_fleet)(config, log, viewer)
    return BatchResult(Path(out), config.ticks, collisions)


def _run_cores(config: Config, log: RunLogWriter, viewer: Viewer | None) -> int:
    """The world's and every robot's core on the in-memory bus; the log takes what the
    recorder of a lockstep run would but the senses and commands (and, lean, the states),
    and every plan and replan of the first robot (each robot plans alike)."""
    clock = ManualClock()
    world = WorldCore(config, "lockstep", clock)
    pushes = PushCache(config)  # a state's obstacle push, once for all who hear it
    robots = [RobotCore(config, rid, clock, pushes=pushes) for rid in config.ids]
    lead = robots[0]
    lead_cmd = keys.robot_key(config.scenario.name, lead.id, "cmd")
    plan_key = keys.world_key(config.scenario.name, "plan")
    planned = 1  # the world publishes the first plan
    lean = config.log.lean

    def record(key: str, t: float, item: Published) -> None:
        nonlocal planned
        if key == lead_cmd:
            reference = lead.controller.reference
            for plan in reference.plans[planned:] if reference is not None else ():
                log.write(plan_key, seconds_to_ns(plan.t), PlanMessage.of(plan).encode())
                planned += 1
        if key.endswith(("/sense", "/cmd")) or (lean and "/state/" in key):
            return  # never encoded
        t_ns = seconds_to_ns(t)
        log.write(key, t_ns, item.payload)
        if viewer and "/state/" not in key:  # the viewer draws the truth, not the states
            truth = item.message
            write_log(log, viewer.truth(truth, t_ns) if isinstance(truth, Truth) and truth.plain()
                      else viewer.take(key, t_ns, item.payload))

    MemoryBus(world, robots, clock, record).run()
    return world.sim.monitor.count


class _StateLog:
    """Every robot's state of a tick into the log, on its cell's key (what the robots of a
    lockstep run publish), from the fleet's arrays."""

    def __init__(self, config: Config, log: RunLogWriter):
        self.log, self.config = log, config
        self.side = config.runtime.cell_side(config.control.interaction_range)
        self.ids = config.ids
        self.keys: dict[tuple[int, Cell], str] = {}
        self.seen: dict[bytes, tuple[Obstacle, ...]] = {}  # robots seeing the same obstacles
        self.cells = np.full((len(self.ids), 2), np.iinfo(np.int64).min)  # none yet
        self.topics = [""] * len(self.ids)  # each robot's key of its cell in self.cells

    def _cells(self, poses: np.ndarray) -> np.ndarray:
        """Every robot's ``pose_cell`` (N, 2); for a large fleet in one numpy pass, its
        cosines and sines checked against math's where an offset point is within 1e-9 of a
        cell's border."""
        offset, side = self.config.control.offset, self.side
        if len(poses) <= SMALL_FLEET:
            return np.array([pose_cell(pose, offset, side) for pose in poses.tolist()])
        q = np.empty((len(poses), 2))
        q[:, 0] = (poses[:, 0] + offset * np.cos(poses[:, 2])) / side
        q[:, 1] = (poses[:, 1] + offset * np.sin(poses[:, 2])) / side
        cells = np.floor(q).astype(np.int64)
        for i in np.flatnonzero((np.abs(q - np.round(q)) < 1e-9).any(axis=1)):
            cells[i] = pose_cell(poses[i].tolist(), offset, side)
        return cells

    def write(self, k: int, t: float, t_ns: int, poses: np.ndarray, visible: np.ndarray,
              velocity: np.ndarray) -> None:
        fleet, obstacles, ids, known = self.config.scenario.name, self.config.obstacles, \
            self.ids, self.keys
        cells = self._cells(poses)
        for i in np.flatnonzero((cells != self.cells).any(axis=1)).tolist():
            cell = (int(cells[i, 0]), int(cells[i, 1]))
            key = known.get((ids[i], cell))
            if key is None:
                key = known[ids[i], cell] = keys.state_key(fleet, ids[i], cell)
            self.topics[i] = key
        self.cells = cells
        seen: list[tuple[Obstacle, ...]] = [()] * len(ids)
        for i in (range(len(ids)) if len(ids) <= SMALL_FLEET
                  else np.flatnonzero(visible.any(axis=1)).tolist()):
            mask = visible[i].tobytes()
            robot_seen = self.seen.get(mask)
            if robot_seen is None:
                robot_seen = self.seen[mask] = tuple(obstacles[j]
                                                     for j in np.flatnonzero(visible[i]))
            seen[i] = robot_seen
        self.log.write_many(self.topics, t_ns, encode_states(ids, k, t, k + 1, poses, seen,
                                                             velocity, t))


def _run_fleet(config: Config, log: RunLogWriter, viewer: Viewer | None) -> int:
    """The vectorised path: the world model and ``_Fleet``, every robot hearing every
    state of its cell window at once."""
    sim = WorldSim(config)
    world, monitor, truth_key, events_key = sim.world, sim.monitor, sim.truth_key, sim.events_key
    fleet_name = config.scenario.name
    dt = 1.0 / config.control.rate
    ids = config.ids
    fleet = _Fleet(config)
    states = None if config.log.lean else _StateLog(config, log)
    plan_key, planned = keys.world_key(fleet_name, "plan"), 0  # plans logged so far
    log.write(keys.world_key(fleet_name, "obstacles"), 0, encode_obstacles(config.obstacles))
    if viewer:
        write_log(log, viewer.set_obstacles(config.obstacles, 0))
    for k in range(config.ticks + 1):
        t = k * dt
        t_ns = seconds_to_ns(t)
        truth = Truth(k, t, ids, tuple(map(tuple, world.poses.tolist())))
        log.write(truth_key, t_ns, truth.encode())
        if viewer:
            write_log(log, viewer.truth(truth, t_ns, world.poses))
        if k == config.ticks:
            break
        poses, visible = world.sensed_poses()
        if states is not None:
            states.write(k, t, t_ns, poses, visible, fleet.velocity)
        seen = None
        if fleet.reference is not None:
            seen = [tuple(config.obstacles[j] for j in np.flatnonzero(row)) for row in visible]
        world.inputs = fleet.step(poses, visible, world, t, seen)
        for plan in fleet.reference.plans[planned:] if fleet.reference is not None else ():
            log.write(plan_key, seconds_to_ns(plan.t), PlanMessage.of(plan).encode())
            planned += 1
        path = world.advance(dt, config.substeps)
        for event in monitor.check(path, t + dt):
            _event(log, viewer, events_key, event)
    _event(log, viewer, events_key, Event(t, "end", None, {"ticks": config.ticks}))
    return monitor.count


def _event(log: RunLogWriter, viewer: Viewer | None, key: str, event: Event) -> None:
    t_ns = seconds_to_ns(event.t)
    log.write(key, t_ns, event.encode())
    if viewer:
        write_log(log, [viewer.event(event, t_ns)])

"""Batch simulation: the world and every robot in one process, faster than real time.

Per control tick k (t = k Δt): log the truth, sense, every robot shares its state in its
cell, every robot computes its command from its own sense and the states of tick k that it
hears (its cell window, as a robot process; law 18 or 20),
then the world integrates Δt under the held commands. The fleet's laws are evaluated in
one vectorised ``control_update``: the same function a robot process calls on its local
view through ``RobotController`` (``local=True`` runs those controllers instead).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from zformation.agent.planner import Reference, fleet_view
from zformation.agent.robot import RobotController
from zformation.config import Config
from zformation.control.laws import control_update, obstacle_push
from zformation.control.pairs import neighbour_edges
from zformation.control.unicycle import offset_point, offset_velocity_to_unicycle
from zformation.net import keys
from zformation.net.cells import Cell, hears, pose_cell
from zformation.net.messages import Event, LinkReport, State, Truth, encode_obstacles
from zformation.net.plan_message import PlanMessage
from zformation.net.receiver import Receiver, report_due
from zformation.physics.collisions import CollisionMonitor
from zformation.physics.world import Reading, World
from zformation.runlog import RunLogWriter
from zformation.viz.viewer import Viewer, write_log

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
        closest = world.obstacles.closest_points(p, c.d_obstacle)
        push = obstacle_push(p, closest, visible, self.params)
        i_idx, j_idx = neighbour_edges(p, c.interaction_range)
        d_alpha = None if self.sigma_d is None else self.sigma_d[i_idx, j_idx]
        u, self.integral = control_update(p, self.integral, push, i_idx, j_idx, goal,
                                          self.params, 1.0 / c.rate, d_alpha)
        self.velocity = u
        return offset_velocity_to_unicycle(u, poses[:, 2], c.offset, c.v_max, c.omega_max)


def _robot_step(ctl: RobotController, receiver: Receiver, sense: Reading, states: list[State],
                payloads: list[bytes], cells: list[Cell], own: Cell, t: float) -> np.ndarray:
    """One robot's tick as its process does it: offer what it hears (the states published
    in its cell window), deliver, command."""
    heard = {state.id for state, cell in zip(states, cells, strict=True)
             if state.id != ctl.id and hears(own, cell)}
    for state, payload in zip(states, payloads, strict=True):
        if state.id in heard:
            receiver.offer(state, payload, t, sense.pose[:2])
    receiver.deliver(t)
    return ctl.step(sense.pose, sense.obstacles, receiver.views(t, heard), t)


def run_batch(config: Config, out: str | Path, local: bool = False,
              chunk_size: int = BATCH_CHUNK) -> BatchResult:
    """Simulate `config` and write its run log to `out` (MCAP chunks of `chunk_size`)."""
    rng = np.random.default_rng(np.random.SeedSequence(config.scenario.seed).spawn(1)[0])
    world = World(config, rng)
    fleet_name = config.scenario.name
    dt = 1.0 / config.control.rate
    ids = config.ids
    truth_key = keys.world_key(fleet_name, "truth")
    side = config.runtime.cell_side(config.control.interaction_range)
    events_key = keys.world_key(fleet_name, "events")
    # per-robot path when robots see different things (noise, links) or when asked
    per_robot = local or config.world.obstacle_noise > 0.0 or not config.links.is_perfect
    controllers = [RobotController(i, config) for i in ids] if per_robot else []
    receivers = [Receiver(config, i) for i in ids] if per_robot else []
    fleet = None if per_robot else _Fleet(config)
    monitor = CollisionMonitor(config, world.obstacles)
    links_keys = [keys.robot_key(fleet_name, i, "links") for i in ids]
    report_every = max(1, int(round(config.control.rate)))
    viewer = Viewer(config) if config.viewer.enabled else None
    plan_key, planned = keys.world_key(fleet_name, "plan"), 0  # plans logged so far
    with RunLogWriter(out, config.to_json(), chunk_size=chunk_size) as log:
        log.write(keys.world_key(fleet_name, "obstacles"), 0, encode_obstacles(config.obstacles))
        if viewer:
            write_log(log, viewer.set_obstacles(config.obstacles, 0))
        for k in range(config.ticks + 1):
            t = k * dt
            t_ns = seconds_to_ns(t)
            truth = Truth(k, t, ids, tuple(map(tuple, world.poses)))
            log.write(truth_key, t_ns, truth.encode())
            if viewer:
                write_log(log, viewer.truth(truth, t_ns))
            if k == config.ticks:
                break
            senses = world.sense()
            velocity = (fleet.velocity if fleet is not None
                        else np.array([ctl.velocity for ctl in controllers]))
            states = [State(rid, k, t, k + 1, tuple(s.pose.tolist()), s.obstacles,
                            (float(velocity[n, 0]), float(velocity[n, 1])), t)
                      for n, (rid, s) in enumerate(zip(ids, senses, strict=True))]
            payloads = [state.encode() for state in states]
            cells = [pose_cell(s.pose, config.control.offset, side) for s in states]
            for rid, cell, payload in zip(ids, cells, payloads, strict=True):
                log.write(keys.state_key(fleet_name, rid, cell), t_ns, payload)
            if fleet is None:
                world.inputs = np.array([
                    _robot_step(ctl, receiver, s, states, payloads, cells, own, t)
                    for ctl, receiver, s, own in zip(controllers, receivers, senses, cells,
                                                     strict=True)])
                for key, receiver in zip(links_keys, receivers, strict=True):
                    if report_due(k, receiver.id, report_every):
                        _report(log, viewer, key, t_ns,
                                LinkReport(receiver.id, t, receiver.diagnostics()))
            else:
                poses = np.array([s.pose for s in senses])
                world.inputs = fleet.step(poses, np.array([s.visible for s in senses]),
                                          world, t, [s.obstacles for s in senses])
            reference = (controllers[0].reference if per_robot
                         else fleet.reference if fleet is not None else None)
            for plan in reference.plans[planned:] if reference is not None else ():
                log.write(plan_key, seconds_to_ns(plan.t), PlanMessage.of(plan).encode())
                planned += 1
            path = world.advance(dt, config.substeps)
            for event in monitor.check(path, t + dt):
                _event(log, viewer, events_key, event)
        for key, receiver in zip(links_keys, receivers, strict=True) if per_robot else ():
            if not report_due(config.ticks - 1, receiver.id, report_every):  # a final one
                last = (config.ticks - 1) * dt  # at the last tick, as the robots send it
                _report(log, viewer, key, seconds_to_ns(last),
                        LinkReport(receiver.id, last, receiver.diagnostics()))
        _event(log, viewer, events_key, Event(t, "end", None, {"ticks": config.ticks}))
    return BatchResult(Path(out), config.ticks, monitor.count)


def _event(log: RunLogWriter, viewer: Viewer | None, key: str, event: Event) -> None:
    t_ns = seconds_to_ns(event.t)
    log.write(key, t_ns, event.encode())
    if viewer:
        write_log(log, [viewer.event(event, t_ns)])


def _report(log: RunLogWriter, viewer: Viewer | None, key: str, t_ns: int,
            report: LinkReport) -> None:
    log.write(key, t_ns, report.encode())
    if viewer:
        write_log(log, [viewer.links(report, t_ns)])

"""Batch simulation: the world and every robot in one process, faster than real time.

Per control tick k (t = k Δt): log the truth, sense, every robot shares its state, every
robot computes its command from its own sense and the states of tick k (law 18 or 20),
then the world integrates Δt under the held commands. The fleet's laws are evaluated in
one vectorised ``control_update``: the same function a robot process calls on its local
view through ``RobotController`` (``local=True`` runs those controllers instead).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from zformation.config import Config
from zformation.control.formation import desired_sigma_distances
from zformation.control.laws import control_update, neighbour_edges, obstacle_push
from zformation.control.planner import Reference, fleet_view
from zformation.control.robot import RobotController
from zformation.control.unicycle import offset_point, offset_velocity_to_unicycle
from zformation.net import keys
from zformation.net.messages import Event, LinkReport, State, Truth, encode_obstacles
from zformation.net.plan_message import PlanMessage
from zformation.net.receiver import Receiver, report_due
from zformation.runlog import RunLogWriter
from zformation.sim.collisions import CollisionMonitor
from zformation.sim.world import World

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
        self.sigma_d = desired_sigma_distances(config)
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


def _robot_step(ctl: RobotController, receiver: Receiver, sense, states: list[State],
                payloads: list[bytes], t: float) -> np.ndarray:
    """One robot's tick as its process does it: offer what arrived, deliver, command."""
    for state, payload in zip(states, payloads, strict=True):
        if state.id != ctl.id:
            receiver.offer(state, payload, t, sense.pose[:2])
    receiver.deliver(t)
    return ctl.step(sense.pose, sense.obstacles, receiver.views(t, None), t)


def run_batch(config: Config, out: str | Path, local: bool = False,
              chunk_size: int = BATCH_CHUNK) -> BatchResult:
    """Simulate `config` and write its run log to `out` (MCAP chunks of `chunk_size`)."""
    rng = np.random.default_rng(np.random.SeedSequence(config.scenario.seed).spawn(1)[0])
    world = World(config, rng)
    fleet_name = config.scenario.name
    dt = 1.0 / config.control.rate
    ids = config.ids
    truth_key = keys.world_key(fleet_name, "truth")
    state_keys = [keys.robot_key(fleet_name, i, "state") for i in ids]
    events_key = keys.world_key(fleet_name, "events")
    # per-robot path when robots see different things (noise, links) or when asked
    per_robot = local or config.world.obstacle_noise > 0.0 or not config.links.is_perfect
    controllers = [RobotController(i, config) for i in ids] if per_robot else None
    receivers = [Receiver(config, i) for i in ids] if per_robot else None
    fleet = None if per_robot else _Fleet(config)
    monitor = CollisionMonitor(config, world.obstacles)
    links_keys = [keys.robot_key(fleet_name, i, "links") for i in ids]
    report_every = max(1, int(round(config.control.rate)))
    plan_key, planned = keys.world_key(fleet_name, "plan"), 0  # plans logged so far
    with RunLogWriter(out, config.to_json(), chunk_size=chunk_size) as log:
        log.write(keys.world_key(fleet_name, "obstacles"), 0, encode_obstacles(config.obstacles))
        for k in range(config.ticks + 1):
            t = k * dt
            t_ns = seconds_to_ns(t)
            log.write(truth_key, t_ns, Truth(k, t, ids, tuple(map(tuple, world.poses))).encode())
            if k == config.ticks:
                break
            senses = world.sense()
            states = [State(rid, k, t, k + 1, tuple(s.pose.tolist()), s.obstacles,
                            tuple((controllers[n].velocity if per_robot
                                   else fleet.velocity[n]).tolist()), t)
                      for n, (rid, s) in enumerate(zip(ids, senses, strict=True))]
            payloads = [state.encode() for state in states]
            for key, payload in zip(state_keys, payloads, strict=True):
                log.write(key, t_ns, payload)
            if per_robot:
                world.inputs = np.array([
                    _robot_step(ctl, receiver, s, states, payloads, t)
                    for ctl, receiver, s in zip(controllers, receivers, senses, strict=True)])
                for key, receiver in zip(links_keys, receivers, strict=True):
                    if report_due(k, receiver.id, report_every):
                        log.write(key, t_ns, LinkReport(receiver.id, t,
                                                        receiver.diagnostics()).encode())
            else:
                poses = np.array([s.pose for s in senses])
                world.inputs = fleet.step(poses, np.array([s.visible for s in senses]),
                                          world, t, [s.obstacles for s in senses])
            reference = (controllers[0] if per_robot else fleet).reference
            for plan in reference.plans[planned:] if reference is not None else ():
                log.write(plan_key, seconds_to_ns(plan.t), PlanMessage.of(plan).encode())
                planned += 1
            path = world.advance(dt, config.substeps)
            for event in monitor.check(path, t + dt):
                log.write(events_key, seconds_to_ns(event.t), event.encode())
        for key, receiver in zip(links_keys, receivers, strict=True) if per_robot else ():
            if not report_due(config.ticks - 1, receiver.id, report_every):  # a final one
                last = (config.ticks - 1) * dt  # at the last tick, as the robots send it
                log.write(key, seconds_to_ns(last),
                          LinkReport(receiver.id, last, receiver.diagnostics()).encode())
        log.write(events_key, t_ns, Event(t, "end", None, {"ticks": config.ticks}).encode())
    return BatchResult(Path(out), config.ticks, monitor.count)

"""Robot i's controller: its integral I_i and its command from a local view (SPEC §4).

This is what a robot process runs each control tick; the batch simulation runs the same
``control_update`` on the whole fleet at once (``zformation.sim.batch``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from zformation.agent.planner import Reference, fleet_view
from zformation.config import Config
from zformation.control.geometry import Obstacle, ObstacleSet
from zformation.control.laws import obstacle_push, robot_velocity
from zformation.control.unicycle import offset_point, offset_velocity_to_unicycle


class NeighbourView(NamedTuple):
    """What robot j shared, as robot i uses it: pose, obstacles, velocity u_j, age [s] (a
    named tuple: a robot builds one per neighbour per tick)."""

    id: int
    pose: tuple[float, float, float]
    obstacles: tuple[Obstacle, ...]
    velocity: tuple[float, float] = (0.0, 0.0)
    age: float = 0.0


BEYOND_MARGIN = 1e-6  # m: obstacles at least d′ + this away are surely outside N_i^β
PUSHES_KEPT = 4096  # points whose r is remembered (then forgotten at once)


class PushCache:
    """r for (point, obstacles): obstacle sets are built once per distinct obstacle list,
    and r is remembered per point and list, so that robots sharing a cache (those of a
    batch) compute the push of a state they all hear once."""

    def __init__(self, config: Config):
        self._params = config.control.law_params()
        self._offset = config.control.offset
        self._sets: dict[tuple[Obstacle, ...], ObstacleSet] = {}
        self._known: dict[tuple[float, float, tuple[Obstacle, ...]], list[float]] = {}

    def push_each(self, p: np.ndarray, obstacles: list[tuple[Obstacle, ...]]) -> np.ndarray:
        """r_m for each point p_m (M, 2) and its own obstacle list, one call per distinct list
        of the points not known yet (each row of r depends on its point alone)."""
        out = np.zeros_like(p)
        groups: dict[tuple[Obstacle, ...], list[int]] = {}
        known = self._known
        points = p.tolist()
        for m, obs in enumerate(obstacles):
            if obs:
                r = known.get((*points[m], obs))
                if r is None:
                    groups.setdefault(obs, []).append(m)
                else:
                    out[m] = r
        if len(known) > PUSHES_KEPT:
            known.clear()
        for obs, rows in groups.items():
            pushes = self.push(p[rows], obs)
            out[rows] = pushes
            for m, r in zip(rows, pushes.tolist(), strict=True):
                known[(*points[m], obs)] = r
        return out

    def push(self, p: np.ndarray, obstacles: tuple[Obstacle, ...]) -> np.ndarray:
        """r_i of eq. (18) for offset points p (M, 2) that all see `obstacles`."""
        if not obstacles:
            return np.zeros_like(p)
        obstacle_set = self._sets.get(obstacles)
        if obstacle_set is None:
            if len(self._sets) > 4096:
                self._sets.clear()
            obstacle_set = self._sets[obstacles] = ObstacleSet(obstacles)
        if obstacle_set.surely_beyond(p, self._params.d_obstacle + BEYOND_MARGIN):
            return np.zeros_like(p)  # N_i^β is empty: what obstacle_push would sum to
        closest = obstacle_set.closest_points(p)
        return obstacle_push(p, closest, np.ones(closest.shape[:2], dtype=bool), self._params)


class RobotController:
    """Robot `robot_id`'s control state and step, from its own sense and neighbours' states."""

    def __init__(self, robot_id: int, config: Config, pushes: PushCache | None = None):
        """`pushes`: a cache to share with other robots (the batch's), else its own."""
        self.id = robot_id
        self.config = config
        self.params = config.control.law_params()
        self.dt = 1.0 / config.control.rate
        self.integral = np.zeros(2)
        self.velocity = np.zeros(2)  # u_i last commanded, shared for delay compensation
        self._pushes = pushes or PushCache(config)
        self.reference = Reference(config) if config.planner.kind == "path" else None
        sigma_d = config.desired_sigma_distances()
        row = config.ids.index(robot_id)
        self._d_alpha = (None if sigma_d is None
                         else {j: sigma_d[row, c] for c, j in enumerate(config.ids)})

    def step(self, pose: Sequence[float], obstacles: tuple[Obstacle, ...],
             neighbours: list[NeighbourView], t: float) -> np.ndarray:
        """(v_i, ω_i) for this tick (eq. 17 of u_i); updates I_i."""
        c = self.config.control
        poses = np.array([pose, *(n.pose for n in neighbours)], dtype=float)
        p = offset_point(poses, c.offset)
        push = self._pushes.push_each(p, [obstacles, *(n.obstacles for n in neighbours)])
        nbr_p, nbr_push = p[1:], push[1:]
        if neighbours and c.delay_compensation == "extrapolate":
            ages = np.array([n.age for n in neighbours])
            nbr_p = nbr_p + np.array([n.velocity for n in neighbours]) * ages[:, None]
        d_alpha = (None if self._d_alpha is None
                   else np.array([self._d_alpha[n.id] for n in neighbours], dtype=float))
        goal = c.goal_at(t) if self.reference is None else self.reference.update(
            t, *fleet_view([self.id, *(n.id for n in neighbours)], poses,
                           [obstacles, *(n.obstacles for n in neighbours)], c.offset))
        u, self.integral = robot_velocity(p[0], self.integral, push[0], nbr_p, nbr_push,
                                          goal, self.params, self.dt, d_alpha)
        self.velocity = u
        return offset_velocity_to_unicycle(u[None, :], np.array([pose[2]]), c.offset,
                                           c.v_max, c.omega_max)[0]

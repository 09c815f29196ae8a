"""Robot i's controller: its integral I_i and its command from a local view (SPEC §4).

This is what a robot process runs each control tick; the batch simulation runs the same
``control_update`` on the whole fleet at once (``zformation.sim.batch``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zformation.config import Config
from zformation.control.formation import desired_sigma_distances
from zformation.control.geometry import Obstacle, ObstacleSet
from zformation.control.laws import obstacle_push, robot_velocity
from zformation.control.unicycle import offset_point, offset_velocity_to_unicycle


@dataclass(frozen=True)
class NeighbourView:
    """What robot j shared, as robot i uses it: pose, obstacles, velocity u_j, age [s]."""

    id: int
    pose: tuple[float, float, float]
    obstacles: tuple[Obstacle, ...]
    velocity: tuple[float, float] = (0.0, 0.0)
    age: float = 0.0


class PushCache:
    """r for (pose, obstacles): obstacle sets are built once per distinct obstacle list."""

    def __init__(self, config: Config):
        self._params = config.control.law_params()
        self._offset = config.control.offset
        self._sets: dict[tuple[Obstacle, ...], ObstacleSet] = {}

    def push(self, p: np.ndarray, obstacles: tuple[Obstacle, ...]) -> np.ndarray:
        """r_i of eq. (18) for offset points p (M, 2) that all see `obstacles`."""
        if not obstacles:
            return np.zeros_like(p)
        obstacle_set = self._sets.get(obstacles)
        if obstacle_set is None:
            if len(self._sets) > 4096:
                self._sets.clear()
            obstacle_set = self._sets[obstacles] = ObstacleSet(obstacles)
        closest = obstacle_set.closest_points(p)
        return obstacle_push(p, closest, np.ones(closest.shape[:2], dtype=bool), self._params)


class RobotController:
    """Robot `robot_id`'s control state and step, from its own sense and neighbours' states."""

    def __init__(self, robot_id: int, config: Config):
        self.id = robot_id
        self.config = config
        self.params = config.control.law_params()
        self.dt = 1.0 / config.control.rate
        self.integral = np.zeros(2)
        self.velocity = np.zeros(2)  # u_i last commanded, shared for delay compensation
        self._pushes = PushCache(config)
        sigma_d = desired_sigma_distances(config)
        row = config.ids.index(robot_id)
        self._d_alpha = (None if sigma_d is None
                         else {j: sigma_d[row, c] for c, j in enumerate(config.ids)})

    def step(self, pose: np.ndarray, obstacles: tuple[Obstacle, ...],
             neighbours: list[NeighbourView], t: float) -> np.ndarray:
        """(v_i, ω_i) for this tick (eq. 17 of u_i); updates I_i."""
        c = self.config.control
        own_p = offset_point(np.asarray(pose, dtype=float)[None, :], c.offset)
        own_push = self._pushes.push(own_p, obstacles)[0]
        if neighbours:
            poses = np.array([n.pose for n in neighbours], dtype=float)
            nbr_p = offset_point(poses, c.offset)
            nbr_push = np.vstack([self._pushes.push(nbr_p[m:m + 1], n.obstacles)
                                  for m, n in enumerate(neighbours)])
            if c.delay_compensation == "extrapolate":
                nbr_p = nbr_p + np.array([n.velocity for n in neighbours]) * np.array(
                    [n.age for n in neighbours])[:, None]
            d_alpha = (None if self._d_alpha is None
                       else np.array([self._d_alpha[n.id] for n in neighbours]))
        else:
            nbr_p = nbr_push = np.zeros((0, 2))
            d_alpha = None if self._d_alpha is None else np.zeros(0)
        u, self.integral = robot_velocity(own_p[0], self.integral, own_push, nbr_p, nbr_push,
                                          c.goal_at(t), self.params, self.dt, d_alpha)
        self.velocity = u
        return offset_velocity_to_unicycle(u[None, :], np.array([pose[2]]), c.offset,
                                           c.v_max, c.omega_max)[0]

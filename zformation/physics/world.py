"""The world model: ground-truth unicycles (eq. 15), held commands and simulated sensing.

Pure: no clocks and no I/O. The world process and the batch simulation both drive it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zformation.config import Config
from zformation.control.geometry import Circle, Obstacle, ObstacleSet, Polygon, Segment, point
from zformation.control.unicycle import integrate_arc, integrate_rk4, wrap_angle


@dataclass(frozen=True)
class Reading:
    """What robot i perceives: its estimated pose and the obstacles within sensor range."""

    pose: np.ndarray  # (3,)
    obstacles: tuple[Obstacle, ...]
    visible: np.ndarray  # (K,) bool over the world's obstacles


class World:
    """Truth poses (N, 3) in ascending id order, commands (N, 2) held until replaced."""

    def __init__(self, config: Config, rng: np.random.Generator | None = None):
        self.config = config
        self.ids = np.array(config.ids)
        self._rows = {rid: row for row, rid in enumerate(config.ids)}
        self.poses = np.array([r.pose for r in config.robots], dtype=float)
        self.inputs = np.zeros((len(self.ids), 2))
        self.obstacles = ObstacleSet(config.obstacles)
        self.t = 0.0
        self._rng = rng if rng is not None else np.random.default_rng(0)
        w = config.world
        self._noisy_pose = w.pose_noise > 0.0 or w.heading_noise > 0.0
        self._noisy_obstacles = w.obstacle_noise > 0.0

    def index(self, robot_id: int) -> int:
        return self._rows[robot_id]

    def visible(self, rows: np.ndarray | None = None) -> np.ndarray:
        """(N, K): obstacle k is within sensor range of robot i's centre (of `rows` only,
        (R, K), if given)."""
        xy = self.poses[:, :2] if rows is None else self.poses[rows, :2]
        if len(self.obstacles) == 0:
            return np.zeros((len(xy), 0), dtype=bool)
        sensor_range = self.config.world.sensor_range
        return self.obstacles.clearance(xy, sensor_range) < sensor_range

    def sensed_poses(self, rows: list[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Every robot's estimated pose (N, 3) and visible obstacles (N, K), or those of
        `rows` only, as ``sense`` has them (the same seeded pose noise), as arrays: for the
        vectorised batch path."""
        index = None if rows is None else np.asarray(rows, dtype=int)
        visible = self.visible(index)
        w = self.config.world
        poses = self.poses.copy() if index is None else self.poses[index]
        if self._noisy_pose:
            poses[:, :2] += self._rng.normal(0.0, w.pose_noise, size=(len(poses), 2))
            poses[:, 2] += self._rng.normal(0.0, w.heading_noise, size=len(poses))
        return poses, visible

    def sense(self, rows: list[int] | None = None) -> list[Reading]:
        """Every robot's sense at the current time (seeded noise when configured), or
        only those of `rows` (the real-time world senses a few robots at a time)."""
        poses, visible = self.sensed_poses(rows)
        w = self.config.world
        out = []
        by_row: dict[bytes, tuple[Obstacle, ...]] = {}  # robots seeing the same obstacles
        for i in range(len(poses)):
            row = visible[i].tobytes()
            seen = by_row.get(row)
            if seen is None:
                seen = by_row[row] = tuple(self.config.obstacles[k]
                                           for k in np.flatnonzero(visible[i]))
            if self._noisy_obstacles:
                seen = tuple(perturb_obstacle(o, self._rng, w.obstacle_noise) for o in seen)
            out.append(Reading(poses[i], seen, visible[i]))
        return out

    def advance(self, duration: float, steps: int) -> np.ndarray:
        """Integrate `steps` physics steps over `duration` under the held commands.

        Returns the poses after each step (steps, N, 3); the last row is the new truth.
        """
        dt = duration / steps
        if self.config.world.integrator == "arc":
            path = integrate_arc(self.poses, self.inputs, dt * np.arange(1, steps + 1))
        else:
            path = integrate_rk4(self.poses, self.inputs, dt, steps)
        path[..., 2] = wrap_angle(path[..., 2])
        self.poses = path[-1].copy()
        self.t += duration
        return path


def perturb_obstacle(o: Obstacle, rng: np.random.Generator, sigma: float) -> Obstacle:
    """An obstacle estimate: Gaussian noise of std `sigma` on every coordinate (and radius)."""
    def jitter(p: tuple[float, float]) -> tuple[float, float]:
        return point(np.asarray(p) + rng.normal(0.0, sigma, size=2))

    if isinstance(o, Circle):
        return Circle(jitter(o.center), max(1e-3, o.radius + float(rng.normal(0.0, sigma))))
    if isinstance(o, Segment):
        return Segment(jitter(o.start), jitter(o.end))
    return Polygon(tuple(jitter(v) for v in o.vertices))

"""Collision detection on the truth at world rate (SPEC §7): robot pairs closer than two
radii, robots whose clearance to an obstacle is below one radius."""

from __future__ import annotations

import numpy as np

from zformation.config import Config
from zformation.control.geometry import ObstacleSet
from zformation.control.pairs import DENSE_NEIGHBOUR_LIMIT, close_pairs
from zformation.net.messages import Event


class CollisionMonitor:
    """Reports each collision once, when it begins."""

    def __init__(self, config: Config, obstacles: ObstacleSet):
        self.ids = config.ids
        self.radius = config.world.robot_radius
        self.obstacles = obstacles
        self.count = 0
        self._active: set[tuple] = set()
        n = len(self.ids)
        self._pairs = np.triu_indices(n, 1) if n <= DENSE_NEIGHBOUR_LIMIT else None

    def check(self, path: np.ndarray, t_end: float) -> list[Event]:
        """Events for collisions that begin along `path` (S, N, 3), stamped at t_end."""
        now: set[tuple] = set()
        steps, n = path.shape[:2]
        if self._pairs is not None:  # each pair i < j once
            first, second = self._pairs
            delta = path[:, second, :2] - path[:, first, :2]
            close = np.einsum("spk,spk->sp", delta, delta) < (2.0 * self.radius) ** 2
            for p in np.flatnonzero(close.any(axis=0)):
                now.add(("robot", self.ids[first[p]], self.ids[second[p]]))
        else:
            for poses in path:
                for i, j in close_pairs(poses[:, :2], 2.0 * self.radius):
                    now.add(("robot", self.ids[i], self.ids[j]))
        if len(self.obstacles):
            # large fleets: obstacle contact on the tick's last pose (robots move ~2 cm a tick)
            frames = path if n <= DENSE_NEIGHBOUR_LIMIT else path[-1:]
            clearance = self.obstacles.clearance(frames[..., :2].reshape(-1, 2), self.radius)
            hit = (clearance.reshape(len(frames), n, -1) < self.radius).any(axis=0)
            for i, k in np.argwhere(hit):
                now.add(("obstacle", self.ids[i], int(k)))
        if not now and not self._active:  # the usual case: nothing touches
            return []
        events = []
        for kind, a, b in sorted(now - self._active):
            detail = {"with_robot": b} if kind == "robot" else {"obstacle": b}
            events.append(Event(t_end, "collision", a, detail))
        self.count += len(events)
        self._active = now
        return events

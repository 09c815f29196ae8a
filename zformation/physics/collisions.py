"""Collision detection on the truth at world rate (SPEC §7): robot pairs closer than two
radii, robots whose clearance to an obstacle is below one radius."""

from __future__ import annotations

from itertools import repeat

import numpy as np

from zformation.config import Config
from zformation.control.geometry import ObstacleSet
from zformation.control.pairs import DENSE_NEIGHBOUR_LIMIT, close_pairs
from zformation.net.messages import Event

ALL_PAIRS_LIMIT = 24  # robots: up to this many, every pair at every substep in one pass;
# above, the same pairs found from those near at the last substep, which is faster there
# (bench/bench_collisions.py)


class CollisionMonitor:
    """Reports each collision once, when it begins."""

    def __init__(self, config: Config, obstacles: ObstacleSet):
        self.ids = config.ids
        self._id_array = np.array(self.ids, dtype=np.int64)
        self.radius = config.world.robot_radius
        self.obstacles = obstacles
        self.count = 0
        self._active: set[tuple] = set()
        n = len(self.ids)
        self._pairs = np.triu_indices(n, 1) if n <= ALL_PAIRS_LIMIT else None

    def _close_robots(self, path: np.ndarray) -> np.ndarray:
        """Pairs (P, 2), i < j, closer than two radii at some step of `path` (S, N, 3).
        A small fleet's pairs (up to ``ALL_PAIRS_LIMIT`` robots) all checked at every step
        at once; a larger fleet's (exactly the same pairs) from those of the last step
        within two radii and twice the farthest any robot was from its last position (no
        closer pair can exist), checked at every step, unless a pose is not finite."""
        contact = 2.0 * self.radius
        if self._pairs is None and np.isfinite(path[..., :2]).all():
            last = path[-1, :, :2]
            sx, sy = path[:, :, 0] - last[:, 0], path[:, :, 1] - last[:, 1]
            reach = float(np.sqrt(np.max(sx * sx + sy * sy)))
            pairs = close_pairs(last, contact + 2.0 * reach + 1e-9)
            if not len(pairs):
                return pairs
            first, second = path[:, pairs[:, 0], :2], path[:, pairs[:, 1], :2]
            dx, dy = second[..., 0] - first[..., 0], second[..., 1] - first[..., 1]
            return pairs[(dx * dx + dy * dy < contact**2).any(axis=0)]
        rows = self._pairs if self._pairs is not None else np.triu_indices(path.shape[1], 1)
        delta = path[:, rows[1], :2] - path[:, rows[0], :2]
        close = np.einsum("spk,spk->sp", delta, delta) < contact**2
        return np.stack(rows, axis=1)[close.any(axis=0)]

    def check(self, path: np.ndarray, t_end: float) -> list[Event]:
        """Events for collisions that begin along `path` (S, N, 3), stamped at t_end."""
        n = path.shape[1]
        pairs = self._close_robots(path)
        ids = self._id_array
        now: set[tuple] = set(zip(repeat("robot"), ids[pairs[:, 0]].tolist(),
                                  ids[pairs[:, 1]].tolist()))
        if len(self.obstacles):
            # over DENSE_NEIGHBOUR_LIMIT robots, obstacle contact on the tick's last pose only
            # (robots move ~2 cm a tick)
            frames = path if n <= DENSE_NEIGHBOUR_LIMIT else path[-1:]
            touch = self.obstacles.closer_than(frames[..., :2].reshape(-1, 2), self.radius)
            rows, cols = np.nonzero(touch.reshape(len(frames), n, -1).any(axis=0))
            now.update(zip(repeat("obstacle"), ids[rows].tolist(), cols.tolist()))
        if not now and not self._active:  # the usual case: nothing touches
            return []
        events = []
        for kind, a, b in sorted(now - self._active):
            detail = {"with_robot": b} if kind == "robot" else {"obstacle": b}
            events.append(Event(t_end, "collision", a, detail))
        self.count += len(events)
        self._active = now
        return events

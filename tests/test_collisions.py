"""The collision check of the physics (zformation/physics/collisions.py, SPEC §7): the robot
pairs that come within two radii at some substep, whichever of its two searches a fleet's
size takes, against every pair at every substep."""

from __future__ import annotations

import numpy as np
import pytest

from zformation.config import parse_config
from zformation.control.geometry import ObstacleSet
from zformation.physics.collisions import ALL_PAIRS_LIMIT, CollisionMonitor


def monitor_of(n: int) -> CollisionMonitor:
    config = parse_config({"scenario": {"name": "collide"}, "fleet": {"count": n}})
    return CollisionMonitor(config, ObstacleSet(config.obstacles))


def every_pair(path: np.ndarray, contact: float) -> set[tuple[int, int]]:
    """Rows (i, j), i < j, within `contact` at some substep of `path` (S, N, 3)."""
    i, j = np.triu_indices(path.shape[1], 1)
    gaps = np.hypot(*(path[:, j, :2] - path[:, i, :2]).transpose(2, 0, 1))  # (S, pairs)
    close = (gaps < contact).any(axis=0)  # a pair with a NaN pose is never close
    return set(zip(i[close].tolist(), j[close].tolist(), strict=True))


def colliding_path(n: int, seed: int) -> np.ndarray:
    """Five substeps of a fleet on a 0.6 m grid, some robots lunging far (a pair may touch
    mid-tick only)."""
    rng = np.random.default_rng(seed)
    cols = int(np.ceil(np.sqrt(n)))
    start = np.zeros((n, 3))
    start[:, 0], start[:, 1] = np.arange(n) % cols * 0.6, -(np.arange(n) // cols) * 0.6
    steps = rng.normal(0.0, 0.05, (5, n, 3))
    steps[:, rng.choice(n, 3, replace=False), :2] += rng.normal(0.0, 0.3, (1, 3, 2))
    return start[None] + np.cumsum(steps, axis=0)


def touching(monitor: CollisionMonitor, path: np.ndarray) -> set[tuple[int, int]]:
    ids = monitor.ids
    return {(ids.index(e.id), ids.index(e.detail["with_robot"]))
            for e in monitor.check(path, 0.05) if "with_robot" in e.detail}


@pytest.mark.parametrize("n", [ALL_PAIRS_LIMIT, ALL_PAIRS_LIMIT + 1, 64, 130])
@pytest.mark.parametrize("seed", range(4))
def test_the_robots_that_touch_are_those_of_every_pair_at_every_substep(n, seed):
    monitor = monitor_of(n)
    path = colliding_path(n, seed)
    expected = every_pair(path, 2.0 * monitor.radius)
    assert expected, "the fleet was built to collide"
    assert touching(monitor, path) == expected


@pytest.mark.parametrize("n", [ALL_PAIRS_LIMIT, 64, 130])
def test_a_pose_that_is_not_finite_hides_no_other_robots_collision(n):
    monitor = monitor_of(n)
    path = colliding_path(n, 0)
    path[:, 1, :2] = np.nan
    expected = every_pair(path, 2.0 * monitor.radius)
    assert expected and all(1 not in pair for pair in expected)
    assert touching(monitor, path) == expected

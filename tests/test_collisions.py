"""The collision check of the physics (zformation/physics/collisions.py, SPEC §7): the robot
pairs that come within two radii at some substep, whichever of its two searches a fleet's
size takes, against every pair at every substep."""

from __future__ import annotations

import numpy as np
import pytest

from zformation.config import parse_config
from zformation.control.geometry import ObstacleSet
from zformation.physics.collisions import ALL_PAIRS_LIMIT, CollisionMonitor


def fleet(n: int) -> CollisionMonitor:
    config = parse_config({"scenario": {"name": "collide"},
                           "fleet": {"count": n, "layout": "grid", "spacing": 0.6}})
    return CollisionMonitor(config, ObstacleSet(config.obstacles))


def every_pair(path: np.ndarray, contact: float) -> set[tuple[int, int]]:
    """Rows (i, j), i < j, within `contact` at some substep of `path` (S, N, 3)."""
    i, j = np.triu_indices(path.shape[1], 1)
    gaps = np.hypot(*(path[:, j, :2] - path[:, i, :2]).transpose(2, 0, 1))  # (S, pairs)
    close = (gaps < contact).any(axis=0)
    return set(zip(i[close].tolist(), j[close].tolist(), strict=True))


@pytest.mark.parametrize("n", [ALL_PAIRS_LIMIT, ALL_PAIRS_LIMIT + 1, 64, 130])
@pytest.mark.parametrize("seed", range(4))
def test_the_robots_that_touch_are_those_of_every_pair_at_every_substep(n, seed):
    monitor = fleet(n)
    rng = np.random.default_rng(seed)
    cols = int(np.ceil(np.sqrt(n)))
    start = np.zeros((n, 3))
    start[:, 0], start[:, 1] = np.arange(n) % cols * 0.6, -(np.arange(n) // cols) * 0.6
    # five substeps of a tick; some robots lunge far (a pair may touch mid-tick only)
    steps = rng.normal(0.0, 0.05, (5, n, 3))
    steps[:, rng.choice(n, 3, replace=False), :2] += rng.normal(0.0, 0.3, (1, 3, 2))
    path = start[None] + np.cumsum(steps, axis=0)
    events = monitor.check(path, 0.05)
    ids = monitor.ids
    found = {(ids.index(e.id), ids.index(e.detail["with_robot"])) for e in events
             if "with_robot" in e.detail}
    expected = every_pair(path, 2.0 * monitor.radius)
    assert expected, "the fleet was built to collide"
    assert found == expected
    assert monitor.count == len(events)

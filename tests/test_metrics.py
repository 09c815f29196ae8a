"""The inter-robot pass of the metrics (zformation/analysis/metrics.py): a large fleet's
k-d tree gives what every pair of every frame gives, absent robots (NaN) left out."""

from __future__ import annotations

import numpy as np
import pytest

from zformation.analysis.metrics import _inter_robot


def every_pair(xy: np.ndarray, collide: float) -> tuple[float, int]:
    """The smallest gap over all frames and pairs of present robots, and the collision
    onsets (a pair under `collide` in a frame, not in the frame before), by brute force."""
    n = xy.shape[1]
    i, j = np.triu_indices(n, 1)
    gaps = np.hypot(*(xy[:, j] - xy[:, i]).transpose(2, 0, 1))  # (T, pairs), NaN if absent
    close = np.nan_to_num(gaps, nan=np.inf) < collide
    onsets = int(np.count_nonzero(close[0]) + np.count_nonzero(close[1:] & ~close[:-1]))
    present = ~np.isnan(gaps)
    return (float(gaps[present].min()) if present.any() else float("inf")), onsets


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("spacing", [0.6, 1.5, 9.0])  # colliding, near, far apart
def test_a_large_fleets_smallest_gap_and_collisions_are_every_pairs(seed, spacing):
    rng = np.random.default_rng(seed)
    n, frames = 80, 12
    grid = np.stack(np.meshgrid(np.arange(10), np.arange(8)), -1).reshape(-1, 2) * spacing
    xy = grid[None] + np.cumsum(rng.normal(0, 0.1, (frames, n, 2)), axis=0)
    xy[:, rng.choice(n, 3, replace=False)] = np.nan  # robots that never joined
    xy[rng.integers(frames), rng.choice(n, 5, replace=False)] = np.nan  # gone for a frame
    smallest, onsets = _inter_robot(xy, 1.1)
    expected_smallest, expected_onsets = every_pair(xy, 1.1)
    assert smallest == pytest.approx(expected_smallest, rel=1e-12)
    assert onsets == expected_onsets


def test_absent_robots_never_collide_and_one_robot_has_no_gap():
    xy = np.full((4, 70, 2), np.nan)
    xy[:, 0] = [0.0, 0.0]
    assert _inter_robot(xy, 1.1) == (float("inf"), 0)
    xy[2, 1] = [30.0, 40.0]  # a second robot in one frame only, far off
    assert _inter_robot(xy, 1.1) == (50.0, 0)

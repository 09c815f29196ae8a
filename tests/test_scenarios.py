"""The paper's claims as tests, on batch runs of configs/paper_fig4.toml and paper_fig5.toml."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import NO_VIEWER
from scipy.optimize import brentq

from zformation.config import load_config
from zformation.control.sigma import phi_alpha, sigma_norm_of_distance
from zformation.control.unicycle import offset_point
from zformation.runlog import read_run_log
from zformation.sim.batch import run_batch

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def square_equilibrium(config) -> tuple[float, float]:
    """Side s of the all-to-all square where each robot's Σ_j φ_α n_ij vanishes (SPEC §6).

    At a corner, the two side neighbours' pulls project on the diagonal with weight 1/√2
    each; the diagonal neighbour's lies on it: √2 φ(s) g(s) + φ(s√2) g(s√2) = 0,
    g(s) = s/sqrt(1 + ε s²) the length of n_ij.
    """
    p = config.control.law_params()

    def phi(s):
        return phi_alpha(sigma_norm_of_distance(s, p.epsilon), p.a, p.b, p.h, p.r_alpha,
                         p.d_alpha)

    def g(s):
        return s / math.sqrt(1.0 + p.epsilon * s * s)

    side = brentq(lambda s: math.sqrt(2) * phi(s) * g(s) + phi(s * math.sqrt(2))
                  * g(s * math.sqrt(2)), 0.1, p.d)
    return side, side * math.sqrt(2)


def passing_sides(log, centre: np.ndarray) -> list[int]:
    """For each robot, the side (+1 left, −1 right of the fleet's motion) of the obstacle
    it passes: the sign of the cross product at its closest approach."""
    xy = log.poses[..., :2]
    sides = []
    for i in range(xy.shape[1]):
        k = int(np.argmin(np.linalg.norm(xy[:, i] - centre, axis=1)))
        heading = xy[min(k + 5, len(xy) - 1)].mean(0) - xy[max(k - 5, 0)].mean(0)
        rel = xy[k, i] - centre
        sides.append(int(np.sign(heading[0] * rel[1] - heading[1] * rel[0])))
    return sides


@pytest.fixture(scope="module")
def runs(run):
    return {name: run(name) for name in ("paper_fig5", "paper_fig4")}


def test_fig5_offset_points_reach_the_square_equilibrium(runs):
    config, log, _ = runs["paper_fig5"]
    side, diagonal = square_equilibrium(config)
    assert side < config.control.d < diagonal  # the paper's open limitation, SPEC §6
    h = offset_point(log.poses[-1], config.control.offset)
    dist = sorted(np.linalg.norm(h[i] - h[j]) for i in range(4) for j in range(i + 1, 4))
    np.testing.assert_allclose(dist[:4], side, atol=0.05)
    np.testing.assert_allclose(dist[4:], diagonal, atol=0.05)


def test_fig5_keeps_formation_reaches_goal_without_collision(runs):
    config, log, m = runs["paper_fig5"]
    assert m.collisions == 0
    assert m.min_obstacle_clearance > 0.0
    assert m.barycenter_error < 0.3
    # the whole fleet passes the obstacle on one side
    sides = passing_sides(log, np.array(config.obstacles[0].center))
    assert len(set(sides)) == 1
    # measured 0.34 m: the shape is kept while passing (sides ≈ 1.66 m)
    assert m.passing_distortion is not None and m.passing_distortion < 0.5


def test_fig4_splits_around_the_obstacle_and_distorts_three_times_more(runs):
    config4, log4, m4 = runs["paper_fig4"]
    _, _, m5 = runs["paper_fig5"]
    sides = passing_sides(log4, np.array(config4.obstacles[0].center))
    assert sorted([sides.count(1), sides.count(-1)]) == [1, 3]  # one robot on the other side
    assert m4.shape_distortion >= 3.0 * m5.shape_distortion


def test_same_config_and_seed_give_a_byte_identical_log(tmp_path):
    config = load_config(CONFIGS / "paper_fig5.toml",
                         ["scenario.duration=5", "world.pose_noise=0.01",
                          "world.obstacle_noise=0.02"])
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    run_batch(config, a)
    run_batch(config, b)
    assert a.read_bytes() == b.read_bytes()
    other = load_config(CONFIGS / "paper_fig5.toml",
                        ["scenario.duration=5", "world.pose_noise=0.01", "scenario.seed=2",
                         "world.obstacle_noise=0.02"])
    c = tmp_path / "c.mcap"
    run_batch(other, c)
    # another seed draws other noise: the sensed poses and so the paths differ, from the
    # same start (the stored config differs too, so bytes alone would prove nothing)
    first, second = read_run_log(a).poses, read_run_log(c).poses
    np.testing.assert_array_equal(first[0], second[0])
    assert np.linalg.norm(first[-1, :, :2] - second[-1, :, :2], axis=-1).min() > 1e-4


def test_the_cores_path_equals_the_vectorised_path(tmp_path):
    """The world's and each robot's cores on the in-memory bus (what the processes run)
    give the vectorised fleet's run."""
    config = load_config(CONFIGS / "paper_fig5.toml", [NO_VIEWER, "scenario.duration=20"])
    run_batch(config, tmp_path / "fleet.mcap")
    run_batch(config, tmp_path / "local.mcap", local=True)
    fleet = read_run_log(tmp_path / "fleet.mcap").poses
    local = read_run_log(tmp_path / "local.mcap").poses
    np.testing.assert_allclose(local[..., :2], fleet[..., :2], atol=1e-9)

"""The two control laws (zformation.control.laws), the neighbour graph (control.pairs) and
the robot controller (agent.robot)."""

import contextlib
import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zformation.agent.robot import NeighbourView, RobotController
from zformation.config import load_config
from zformation.control import pairs
from zformation.control.geometry import Circle, ObstacleSet, Segment
from zformation.control.laws import (
    LawParams,
    alpha_sum,
    control_update,
    navigation,
    obstacle_push,
    robot_velocity,
)
from zformation.control.pairs import close_pairs, neighbour_edges
from zformation.control.sigma import sigma_norm_of_distance
from zformation.physics.world import World
from zformation.sim.batch import _Fleet

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
SETTINGS = settings(max_examples=30, deadline=None)


def params(avoidance: str = "consensus", **changes) -> LawParams:
    base = dict(avoidance=avoidance, a=1.0, b=1.0, h=0.2, epsilon=0.1, kp=0.2, ki=0.05,
                c1_beta=0.3, c1_gamma=0.25, d=2.0, d_obstacle=1.5,
                interaction_range=2.5 if avoidance == "individual" else 5.0,
                sat_min=-0.3, sat_max=0.3)
    base.update(changes)
    return LawParams(**base)


def brute_force_edges(p: np.ndarray, c: float) -> set[tuple[int, int]]:
    n = len(p)
    return {(i, j) for i in range(n) for j in range(n)
            if i != j and float(np.linalg.norm(p[j] - p[i])) < c}


@st.composite
def fleet_state(draw):
    """Random offset points, integrals, pushes and a symmetric per-pair d_α matrix."""
    n = draw(st.integers(1, 9))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    spread = draw(st.floats(1.0, 6.0))
    p = rng.uniform(-spread, spread, size=(n, 2))
    integral = rng.normal(0.0, 1.0, size=(n, 2))
    push = rng.normal(0.0, 0.5, size=(n, 2))
    d = rng.uniform(1.0, 3.0, size=(n, n))
    d = 0.5 * (d + d.T)
    goal = rng.uniform(-10.0, 10.0, size=2)
    return p, integral, push, d, goal


# --- one robot's local view equals its row of the fleet update ---------------------------


@pytest.mark.parametrize("avoidance", ["individual", "consensus"])
@pytest.mark.parametrize("template", [False, True], ids=["single-d", "per-edge-d"])
@SETTINGS
@given(state=fleet_state())
def test_robot_velocity_equals_row_of_control_update(avoidance, template, state):
    p, integral, push, d, goal = state
    prm = params(avoidance)
    n, dt = len(p), 0.05
    sigma_d = sigma_norm_of_distance(d, prm.epsilon) if template else None
    i_idx, j_idx = neighbour_edges(p, prm.interaction_range)
    edge_d = None if sigma_d is None else sigma_d[i_idx, j_idx]
    u, new_integral = control_update(p, integral, push, i_idx, j_idx, goal, prm, dt, edge_d)
    for i in range(n):
        others = [j for j in range(n) if j != i]
        own_u, own_integral = robot_velocity(
            p[i], integral[i], push[i], p[others], push[others], goal, prm, dt,
            None if sigma_d is None else sigma_d[i, others])
        np.testing.assert_allclose(own_u, u[i], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(own_integral, new_integral[i], rtol=1e-12, atol=1e-14)


def test_robot_velocity_ignores_robots_out_of_range():
    prm = params("consensus", interaction_range=3.0)
    own = np.zeros(2)
    near, far = np.array([[2.0, 0.0]]), np.array([[10.0, 0.0]])
    push_near, push_far = np.array([[0.1, 0.2]]), np.array([[5.0, 5.0]])
    goal = np.array([0.0, 0.0])
    alone, _ = robot_velocity(own, own, own, near, push_near, goal, prm, 0.05)
    both, _ = robot_velocity(own, own, own, np.vstack([near, far]),
                             np.vstack([push_near, push_far]), goal, prm, 0.05)
    np.testing.assert_array_equal(alone, both)
    # the near robot's push is applied (consensus law)
    no_push, _ = robot_velocity(own, own, own, near, np.zeros((1, 2)), goal, prm, 0.05)
    np.testing.assert_allclose(alone - no_push, prm.c1_beta * push_near[0], atol=1e-15)


# --- neighbour graph (eq. 1) ---------------------------------------------------------------


@contextlib.contextmanager
def dense_path() -> Iterator[None]:
    """Force the dense neighbour search, whatever the number of points."""
    original = pairs.DENSE_NEIGHBOUR_LIMIT
    pairs.DENSE_NEIGHBOUR_LIMIT = 10**6
    try:
        yield
    finally:
        pairs.DENSE_NEIGHBOUR_LIMIT = original


@settings(max_examples=15, deadline=None)
@given(st.integers(97, 220), st.floats(0.5, 4.0), st.integers(0, 2**32 - 1))
def test_kd_tree_neighbours_match_brute_force(n, c, seed):
    p = np.random.default_rng(seed).uniform(0.0, 25.0, size=(n, 2))
    i_idx, j_idx = neighbour_edges(p, c)
    assert np.all(np.diff(i_idx) >= 0)
    assert set(zip(i_idx.tolist(), j_idx.tolist(), strict=True)) == brute_force_edges(p, c)
    assert len(i_idx) == len(set(zip(i_idx.tolist(), j_idx.tolist(), strict=True)))


@settings(max_examples=15, deadline=None)
@given(st.integers(97, 200), st.floats(0.5, 4.0), st.integers(0, 2**32 - 1))
def test_dense_and_kd_tree_paths_agree(n, c, seed):
    p = np.random.default_rng(seed).uniform(0.0, 25.0, size=(n, 2))
    kd = neighbour_edges(p, c)
    with dense_path():
        dense = neighbour_edges(p, c)
    np.testing.assert_array_equal(kd[0], dense[0])
    np.testing.assert_array_equal(kd[1], dense[1])


@settings(max_examples=15, deadline=None)
@given(st.integers(97, 200), st.floats(0.5, 4.0), st.integers(0, 2**32 - 1))
def test_close_pairs_are_the_neighbour_graph_once_each_way(n, c, seed):
    """close_pairs and neighbour_edges follow one rule; both paths give the same, in order."""
    p = np.random.default_rng(seed).uniform(0.0, 25.0, size=(n, 2))
    kd = close_pairs(p, c)
    i_idx, j_idx = neighbour_edges(p, c)
    assert kd.tolist() == sorted([i, j] for i, j in zip(i_idx.tolist(), j_idx.tolist(),
                                                         strict=True) if i < j)
    with dense_path():
        dense = close_pairs(p, c)
    np.testing.assert_array_equal(kd, dense)


@SETTINGS
@given(st.integers(2, 96), st.floats(0.5, 4.0), st.integers(0, 2**32 - 1))
def test_dense_neighbours_match_brute_force(n, c, seed):
    p = np.random.default_rng(seed).uniform(0.0, 12.0, size=(n, 2))
    i_idx, j_idx = neighbour_edges(p, c)
    assert np.all(np.diff(i_idx) >= 0)
    assert set(zip(i_idx.tolist(), j_idx.tolist(), strict=True)) == brute_force_edges(p, c)


@pytest.mark.parametrize("cols", [3, 12], ids=["dense", "kd-tree"])
def test_neighbours_strictly_closer_than_c(cols):
    """On a grid of spacing exactly c, no pair is a neighbour; a hair more range links rows."""
    c = 2.0
    k = np.arange(cols * cols)
    p = c * np.stack([k % cols, k // cols], axis=-1).astype(float)
    assert len(neighbour_edges(p, c)[0]) == 0
    i_idx, j_idx = neighbour_edges(p, c * (1 + 1e-12))
    expected = brute_force_edges(p, c * (1 + 1e-12))
    assert len(expected) == 4 * cols * (cols - 1)
    assert set(zip(i_idx.tolist(), j_idx.tolist(), strict=True)) == expected


def test_single_robot_has_no_edges():
    i_idx, j_idx = neighbour_edges(np.zeros((1, 2)), 5.0)
    assert len(i_idx) == len(j_idx) == 0


# --- the α-terms cancel; the barycentre follows the navigation term -----------------------


@SETTINGS
@given(state=fleet_state(), template=st.booleans())
def test_alpha_terms_are_antisymmetric(state, template):
    p, _, _, d, _ = state
    prm = params("consensus")
    i_idx, j_idx = neighbour_edges(p, prm.interaction_range)
    edge_d = (sigma_norm_of_distance(d, prm.epsilon)[i_idx, j_idx] if template else None)
    alpha = alpha_sum(p, i_idx, j_idx, prm, edge_d)
    scale = 1.0 + np.abs(alpha).sum()
    np.testing.assert_allclose(alpha.sum(axis=0), 0.0, atol=1e-12 * scale)


@SETTINGS
@given(state=fleet_state(), avoidance=st.sampled_from(["individual", "consensus"]))
def test_barycentre_follows_navigation_only(state, avoidance):
    """Without obstacles, starting from zero integrals, mean(u) = mean(u^γ) for many steps."""
    p, _, _, _, goal = state
    prm = params(avoidance)
    integral = np.zeros_like(p)
    push = np.zeros_like(p)
    for _ in range(5):
        i_idx, j_idx = neighbour_edges(p, prm.interaction_range)
        u, integral = control_update(p, integral, push, i_idx, j_idx, goal, prm, 0.05)
        np.testing.assert_allclose(u.mean(axis=0), navigation(p, goal, prm).mean(axis=0),
                                   atol=1e-12)
        np.testing.assert_allclose(integral.sum(axis=0), 0.0, atol=1e-12)
        p = p + 0.05 * u


def test_alpha_pushes_close_robots_apart_and_pulls_far_ones_together():
    prm = params("consensus")
    p = np.array([[0.0, 0.0], [1.0, 0.0]])
    i_idx, j_idx = neighbour_edges(p, prm.interaction_range)
    alpha = alpha_sum(p, i_idx, j_idx, prm)
    assert alpha[0, 0] < 0.0 < alpha[1, 0]
    p = np.array([[0.0, 0.0], [3.0, 0.0]])
    alpha = alpha_sum(p, *neighbour_edges(p, prm.interaction_range), prm)
    assert alpha[0, 0] > 0.0 > alpha[1, 0]
    p = np.array([[0.0, 0.0], [2.0, 0.0]])
    alpha = alpha_sum(p, *neighbour_edges(p, prm.interaction_range), prm)
    np.testing.assert_allclose(alpha, 0.0, atol=1e-15)


# --- obstacle terms ------------------------------------------------------------------------


def _pushes(p: np.ndarray, prm: LawParams) -> np.ndarray:
    obstacles = ObstacleSet([Circle((0.0, 0.0), 1.0), Segment((-3.0, 2.5), (3.0, 2.5))])
    closest = obstacles.closest_points(p)
    return obstacle_push(p, closest, np.ones(closest.shape[:2], dtype=bool), prm)


@SETTINGS
@given(st.integers(2, 7), st.integers(0, 2**32 - 1))
def test_consensus_gives_all_to_all_fleet_the_same_obstacle_term(n, seed):
    prm = params("consensus", interaction_range=50.0)
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0.0, 2.0 * np.pi, n)
    p = np.stack([np.cos(angle), np.sin(angle)], axis=-1) * rng.uniform(1.1, 2.3, (n, 1))
    push = _pushes(p, prm)
    assert np.any(np.abs(push) > 0.0)
    integral = rng.normal(size=(n, 2))
    goal = np.array([8.0, -3.0])
    i_idx, j_idx = neighbour_edges(p, prm.interaction_range)
    assert len(i_idx) == n * (n - 1)
    with_push, _ = control_update(p, integral, push, i_idx, j_idx, goal, prm, 0.05)
    without, _ = control_update(p, integral, np.zeros_like(push), i_idx, j_idx, goal, prm, 0.05)
    term = with_push - without
    np.testing.assert_allclose(term, np.broadcast_to(prm.c1_beta * push.sum(axis=0), term.shape),
                               atol=1e-14)
    # the individual law applies only each robot's own push
    ind = dataclasses.replace(prm, avoidance="individual")
    with_push, _ = control_update(p, integral, push, i_idx, j_idx, goal, ind, 0.05)
    without, _ = control_update(p, integral, np.zeros_like(push), i_idx, j_idx, goal, ind, 0.05)
    np.testing.assert_allclose(with_push - without, ind.c1_beta * push, atol=1e-14)


def test_obstacle_push_points_away_and_respects_range_and_validity():
    prm = params("individual")
    p = np.array([[2.0, 0.0], [0.0, -1.4], [5.0, -5.0]])
    obstacles = ObstacleSet([Circle((0.0, 0.0), 1.0)])
    closest = obstacles.closest_points(p)
    push = obstacle_push(p, closest, np.ones((3, 1), dtype=bool), prm)
    assert push[0, 0] > 0.0 and push[0, 1] == pytest.approx(0.0, abs=1e-15)  # away, along +x
    assert push[1, 1] < 0.0 and push[1, 0] == pytest.approx(0.0, abs=1e-15)
    np.testing.assert_array_equal(push[2], 0.0)  # farther than d′
    hidden = obstacle_push(p, closest, np.array([[False], [True], [True]]), prm)
    np.testing.assert_array_equal(hidden[0], 0.0)
    np.testing.assert_array_equal(hidden[1], push[1])
    assert obstacle_push(p, np.zeros((3, 0, 2)), np.zeros((3, 0), bool), prm).shape == (3, 2)


def test_robot_on_the_boundary_gets_a_finite_push():
    prm = params("individual")
    p = np.array([[1.0, 0.0], [0.0, 0.0]])  # on the boundary, at the centre (a collision)
    push = _pushes(p, prm)
    assert np.all(np.isfinite(push))


# --- navigation (eq. 19) -------------------------------------------------------------------


@SETTINGS
@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=1, max_size=10),
       st.floats(-0.5, -0.01), st.floats(0.01, 0.8), st.floats(0.01, 2.0))
def test_navigation_saturates_each_component(points, sat_min, sat_max, gain):
    prm = params("consensus", sat_min=sat_min, sat_max=sat_max, c1_gamma=gain)
    p = np.array(points)
    goal = np.array([8.0, -3.0])
    u = navigation(p, goal, prm)
    assert np.all((-u >= sat_min) & (-u <= sat_max))
    raw = gain * (p - goal)
    linear = (raw > sat_min) & (raw < sat_max)
    np.testing.assert_allclose(u[linear], -raw[linear], rtol=1e-14)
    assert np.all(u[raw >= sat_max] == -sat_max)
    assert np.all(u[raw <= sat_min] == -sat_min)


# --- RobotController.step equals the vectorised batch step -------------------------------


def _one_tick(config, ticks: int = 1) -> np.ndarray:
    """Compare the per-robot and vectorised paths over `ticks` ticks, within 1e-12.

    Returns the commands (v, ω) of the last tick."""
    world = World(config, np.random.default_rng(0))
    fleet = _Fleet(config)
    controllers = [RobotController(i, config) for i in config.ids]
    dt = 1.0 / config.control.rate
    for k in range(ticks):
        t = k * dt
        senses = world.sense()
        poses = np.array([s.pose for s in senses])
        batch = fleet.step(poses, np.array([s.visible for s in senses]), world, t)
        local = np.array([
            ctl.step(s.pose, s.obstacles,
                     [NeighbourView(rid, tuple(o.pose), o.obstacles)
                      for rid, o in zip(config.ids, senses, strict=True) if rid != ctl.id], t)
            for ctl, s in zip(controllers, senses, strict=True)])
        np.testing.assert_allclose(local, batch, rtol=0, atol=1e-12)
        for n, ctl in enumerate(controllers):
            np.testing.assert_allclose(ctl.integral, fleet.integral[n], rtol=0, atol=1e-12)
            np.testing.assert_allclose(ctl.velocity, fleet.velocity[n], rtol=0, atol=1e-12)
        world.inputs = batch
        world.advance(dt, config.substeps)
    return batch


def test_robot_controller_matches_batch_step_paper_fig5():
    config = load_config(CONFIGS / "paper_fig5.toml")
    commands = _one_tick(config)
    assert np.all(np.abs(commands[:, 0]) > 1e-3)  # the tick is not trivially zero


@pytest.mark.parametrize("avoidance", ["consensus", "individual"])
def test_robot_controller_matches_batch_near_the_obstacle(avoidance):
    """The same, with the fleet placed next to the obstacle so pushes are non-zero."""
    config = load_config(CONFIGS / "paper_fig5.toml",
                         [f"control.avoidance={avoidance}", "control.interaction_range=3.0"])
    moved = tuple(dataclasses.replace(r, pose=(r.pose[0] + 3.0, r.pose[1] - 1.0, r.pose[2]))
                  for r in config.robots)
    config = dataclasses.replace(config, robots=moved)
    world = World(config)
    p = np.array([r.pose[:2] for r in moved])
    assert np.any(world.obstacles.clearance(p) < config.control.d_obstacle)
    _one_tick(config, ticks=10)


def test_robot_controller_matches_batch_with_template():
    config = load_config(CONFIGS / "paper_fig5.toml", ["formation.shape=square"])
    _one_tick(config, ticks=5)


@settings(max_examples=25, deadline=None)
@given(st.integers(97, 400), st.floats(0.05, 6.0), st.floats(-1e4, 1e4),
       st.floats(0.5, 60.0), st.integers(0, 2**32 - 1))
def test_large_close_pairs_are_the_pair_rule_anywhere(n, c, offset, spread, seed):
    """Above DENSE_NEIGHBOUR_LIMIT points, close_pairs finds every pair closer than c,
    wherever the fleet is and however tight: points on a lattice of pitch c (pairs at
    about c, on either side of it by rounding) and random ones."""
    rng = np.random.default_rng(seed)
    lattice = np.stack(np.meshgrid(np.arange(20), np.arange(20)), -1).reshape(-1, 2) * c
    p = offset + np.concatenate([lattice[:n // 2], rng.uniform(0.0, spread, (n - n // 2, 2))])
    dx, dy = (p[None, :, :] - p[:, None, :]).transpose(2, 0, 1)
    expected = np.argwhere(np.triu(np.sqrt(dx * dx + dy * dy) < c, 1))  # every pair's rule
    np.testing.assert_array_equal(close_pairs(p, c), expected)

"""Closest points, inside tests and clearances of obstacles (zformation.control.geometry)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zformation.control.geometry import (
    Circle,
    ObstacleSet,
    Polygon,
    Segment,
    closest_point_on_circles,
    closest_point_on_segments,
    obstacle_from_dict,
)

SETTINGS = settings(max_examples=40, deadline=None)

coordinate = st.floats(-10.0, 10.0, allow_nan=False)
point = st.tuples(coordinate, coordinate)
points = st.lists(point, min_size=1, max_size=12)

# An L-shaped (concave) polygon: [0, 4] x [0, 1] united with [0, 1] x [0, 4].
L_SHAPE = Polygon(((0.0, 0.0), (4.0, 0.0), (4.0, 1.0), (1.0, 1.0), (1.0, 4.0), (0.0, 4.0)))
# A concave star with five points.
STAR = Polygon(tuple(
    (float((2.0 if k % 2 == 0 else 0.8) * np.cos(np.pi * k / 5.0) + 1.0),
     float((2.0 if k % 2 == 0 else 0.8) * np.sin(np.pi * k / 5.0) - 2.0))
    for k in range(10)))


def dense_boundary(vertices: np.ndarray, closed: bool, per_edge: int = 4000) -> np.ndarray:
    """Points densely sampled along a polyline (closed: back to the first vertex)."""
    v = np.asarray(vertices, dtype=float)
    ends = np.roll(v, -1, axis=0) if closed else v[1:]
    starts = v if closed else v[:-1]
    t = np.linspace(0.0, 1.0, per_edge)[:, None, None]
    return (starts[None] + t * (ends - starts)[None]).reshape(-1, 2)


def brute_force_distance(p: np.ndarray, boundary: np.ndarray) -> np.ndarray:
    return np.min(np.linalg.norm(p[:, None, :] - boundary[None, :, :], axis=-1), axis=1)


def in_l_shape(p: np.ndarray) -> np.ndarray:
    x, y = p[:, 0], p[:, 1]
    return (((x > 0) & (x < 4) & (y > 0) & (y < 1)) | ((x > 0) & (x < 1) & (y > 0) & (y < 4)))


# --- circles -------------------------------------------------------------------------------


@SETTINGS
@given(points, point, st.floats(0.1, 5.0))
def test_circle_closest_point_on_boundary_along_ray(ps, centre, radius):
    p = np.array(ps)
    y = np.array(centre)
    q = closest_point_on_circles(p, y[None], np.array([radius]))[:, 0]
    assert q.shape == p.shape
    np.testing.assert_allclose(np.linalg.norm(q - y, axis=1), radius, rtol=1e-12)
    away = np.linalg.norm(p - y, axis=1) > 1e-6
    ray, out = p[away] - y, q[away] - y
    cross = ray[:, 0] * out[:, 1] - ray[:, 1] * out[:, 0]
    np.testing.assert_allclose(cross / np.linalg.norm(ray, axis=1), 0.0, atol=1e-9)
    assert np.all(np.einsum("nk,nk->n", ray, out) > 0.0)
    # and it is the nearest boundary point (against 20000 samples of the circle)
    angle = np.linspace(0.0, 2.0 * np.pi, 20000, endpoint=False)
    boundary = y + radius * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    got = np.linalg.norm(q - p, axis=1)
    assert np.all(got <= brute_force_distance(p, boundary) + 1e-9)


def test_circle_point_at_centre_is_defined():
    centre = np.array([[1.5, -2.0]])
    q = closest_point_on_circles(centre, centre, np.array([0.7]))
    assert np.all(np.isfinite(q))
    assert np.linalg.norm(q[0, 0] - centre[0]) == pytest.approx(0.7)
    clearance = ObstacleSet([Circle((1.5, -2.0), 0.7)]).clearance(centre)
    assert clearance[0, 0] == pytest.approx(-0.7)


def test_circle_point_next_to_its_centre_lands_on_the_boundary():
    """Offsets whose squares underflow (Hypothesis found 2.1e-159) give no coarse unit
    vector: the point takes the centre's direction, exactly on the circle."""
    q = closest_point_on_circles(np.array([[0.0, 2.1071443887626553e-159]]),
                                 np.zeros((1, 2)), np.array([1.0]))
    assert np.linalg.norm(q[0, 0]) == 1.0


def test_several_circles_at_once():
    p = np.array([[0.0, 0.0], [10.0, 0.0]])
    centres = np.array([[2.0, 0.0], [0.0, 5.0], [10.0, 3.0]])
    radii = np.array([1.0, 2.0, 0.5])
    q = closest_point_on_circles(p, centres, radii)
    assert q.shape == (2, 3, 2)
    np.testing.assert_allclose(q[0, 0], [1.0, 0.0])
    np.testing.assert_allclose(q[0, 1], [0.0, 3.0])
    np.testing.assert_allclose(q[1, 2], [10.0, 2.5])


# --- segments ------------------------------------------------------------------------------


def test_segment_endpoints_and_interior():
    a, b = np.array([[0.0, 0.0]]), np.array([[4.0, 0.0]])
    p = np.array([[-3.0, 2.0], [7.0, -1.0], [1.5, 2.0], [2.0, -5.0], [4.0, 0.0]])
    q = closest_point_on_segments(p, a, b)[:, 0]
    np.testing.assert_allclose(q, [[0.0, 0.0], [4.0, 0.0], [1.5, 0.0], [2.0, 0.0], [4.0, 0.0]])


def test_degenerate_segment_gives_its_point():
    a = np.array([[1.0, 1.0]])
    q = closest_point_on_segments(np.array([[5.0, 5.0], [1.0, 1.0]]), a, a.copy())
    np.testing.assert_allclose(q[:, 0], [[1.0, 1.0], [1.0, 1.0]])


@SETTINGS
@given(points, point, point)
def test_segment_closest_point_against_dense_sampling(ps, start, end):
    if np.hypot(end[0] - start[0], end[1] - start[1]) < 1e-3:
        end = (start[0] + 1.0, start[1])
    p, a, b = np.array(ps), np.array(start), np.array(end)
    q = closest_point_on_segments(p, a[None], b[None])[:, 0]
    # q lies on the segment
    ab = b - a
    t = (q - a) @ ab / (ab @ ab)
    assert np.all((t >= -1e-12) & (t <= 1 + 1e-12))
    np.testing.assert_allclose(a + t[:, None] * ab, q, atol=1e-9)
    # and is no farther than any of 20000 samples of the segment
    samples = dense_boundary(np.array([a, b]), closed=False, per_edge=20000)
    got = np.linalg.norm(q - p, axis=1)
    best = brute_force_distance(p, samples)
    assert np.all(got <= best + 1e-9)
    step = np.linalg.norm(ab) / 20000
    assert np.all(got >= best - step)


# --- polygons ------------------------------------------------------------------------------


@pytest.mark.parametrize("polygon", [L_SHAPE, STAR], ids=["L", "star"])
@SETTINGS
@given(ps=points)
def test_polygon_closest_point_is_nearest_edge_point(polygon, ps):
    p = np.array(ps) * 0.6
    q = ObstacleSet([polygon]).closest_points(p)[:, 0]
    boundary = dense_boundary(np.array(polygon.vertices), closed=True, per_edge=3000)
    got = np.linalg.norm(q - p, axis=1)
    best = brute_force_distance(p, boundary)
    assert np.all(got <= best + 1e-9)
    assert np.all(got >= best - 3e-3)
    # q is on the boundary: its distance to the sampled boundary is tiny
    assert np.all(brute_force_distance(q, boundary) < 3e-3)


def test_polygon_concave_notch_uses_the_inner_edges():
    """In the L's notch the nearest points are on the inner edges (a convex hull would not be);
    beyond an outer corner it is that vertex."""
    p = np.array([[2.0, 1.5], [1.5, 3.0], [3.0, 1.2], [5.0, 2.0]])
    q = ObstacleSet([L_SHAPE]).closest_points(p)[:, 0]
    np.testing.assert_allclose(q, [[2.0, 1.0], [1.0, 3.0], [3.0, 1.0], [4.0, 1.0]], atol=1e-12)


# --- inside and clearance ------------------------------------------------------------------


@SETTINGS
@given(points)
def test_inside_and_clearance_sign_for_circle(ps):
    p = np.array(ps)
    circle = Circle((1.0, -1.0), 3.0)
    obstacles = ObstacleSet([circle])
    dist = np.linalg.norm(p - np.array(circle.center), axis=1)
    p = p[np.abs(dist - circle.radius) > 1e-6]
    dist = dist[np.abs(dist - circle.radius) > 1e-6]
    inside = obstacles.inside(p)[:, 0]
    clearance = obstacles.clearance(p)[:, 0]
    assert np.array_equal(inside, dist < circle.radius)
    assert np.array_equal(clearance < 0.0, inside)
    np.testing.assert_allclose(clearance, dist - circle.radius, atol=1e-9)


@SETTINGS
@given(points)
def test_inside_and_clearance_sign_for_concave_polygon(ps):
    p = np.array(ps) * 0.5 + 1.0
    obstacles = ObstacleSet([L_SHAPE])
    boundary = dense_boundary(np.array(L_SHAPE.vertices), closed=True, per_edge=2000)
    far = brute_force_distance(p, boundary) > 1e-2
    p = p[far]
    inside = obstacles.inside(p)[:, 0]
    clearance = obstacles.clearance(p)[:, 0]
    assert np.array_equal(inside, in_l_shape(p))
    assert np.array_equal(clearance < 0.0, inside)
    np.testing.assert_allclose(np.abs(clearance), brute_force_distance(p, boundary), atol=3e-3)


def test_inside_polygon_known_points():
    p = np.array([[0.5, 0.5], [3.5, 0.5], [0.5, 3.5], [2.0, 2.0], [5.0, 0.5], [-1.0, 2.0]])
    assert ObstacleSet([L_SHAPE]).inside(p)[:, 0].tolist() == [True, True, True, False, False,
                                                               False]
    clearance = ObstacleSet([L_SHAPE]).clearance(p)[:, 0]
    np.testing.assert_allclose(clearance, [-0.5, -0.5, -0.5, 1.0, 1.0, 1.0])


def test_segment_is_never_inside():
    obstacles = ObstacleSet([Segment((0.0, 0.0), (2.0, 0.0))])
    p = np.array([[1.0, 0.0], [1.0, 0.5], [1.0, -0.5]])
    assert not obstacles.inside(p).any()
    np.testing.assert_allclose(obstacles.clearance(p)[:, 0], [0.0, 0.5, 0.5])


# --- mixed sets ----------------------------------------------------------------------------


MIXED = (STAR, Circle((5.0, 5.0), 1.0), Segment((-5.0, 0.0), (-5.0, 6.0)),
         Circle((-2.0, -6.0), 0.5), L_SHAPE, Segment((8.0, -8.0), (9.0, -3.0)))


@SETTINGS
@given(points)
def test_mixed_set_keeps_obstacle_order(ps):
    p = np.array(ps)
    together = ObstacleSet(MIXED)
    assert len(together) == len(MIXED)
    closest = together.closest_points(p)
    inside = together.inside(p)
    clearance = together.clearance(p)
    assert closest.shape == (len(p), len(MIXED), 2)
    for k, obstacle in enumerate(MIXED):
        alone = ObstacleSet([obstacle])
        np.testing.assert_allclose(closest[:, k], alone.closest_points(p)[:, 0], atol=1e-12)
        assert np.array_equal(inside[:, k], alone.inside(p)[:, 0])
        np.testing.assert_allclose(clearance[:, k], alone.clearance(p)[:, 0], atol=1e-12)


def test_empty_set():
    p = np.zeros((3, 2))
    obstacles = ObstacleSet([])
    assert obstacles.closest_points(p).shape == (3, 0, 2)
    assert obstacles.inside(p).shape == (3, 0)


@pytest.mark.parametrize("obstacle", MIXED)
def test_obstacle_dict_round_trip(obstacle):
    assert obstacle_from_dict(obstacle.to_dict()) == obstacle


def test_pruned_queries_agree_with_full_ones_within_range():
    """Large sets skip far pairs (PRUNE_ABOVE): every pair nearer than `within` is exact."""
    from zformation.control import geometry

    rng = np.random.default_rng(7)
    obstacles = [Circle(tuple(rng.uniform(-20, 20, 2)), float(rng.uniform(0.2, 1.0)))
                 for _ in range(40)]
    obstacles += [Segment((0.0, 0.0), (3.0, 1.0)),
                  Polygon(((5.0, 5.0), (7.0, 5.0), (6.0, 8.0)))]
    s = ObstacleSet(obstacles)
    p = rng.uniform(-22, 22, size=(300, 2))
    assert len(p) * len(s) > geometry.PRUNE_ABOVE
    within = 1.5
    full_clear, pruned_clear = s.clearance(p), s.clearance(p, within)
    near = full_clear < within
    assert near.any() and (~near).any()
    np.testing.assert_allclose(pruned_clear[near], full_clear[near], atol=1e-12)
    assert np.all(pruned_clear[~near] >= within - 1e-12)
    full_q, pruned_q = s.closest_points(p), s.closest_points(p, within)
    np.testing.assert_allclose(pruned_q[near], full_q[near], atol=1e-12)
    far = np.linalg.norm(pruned_q - p[:, None, :], axis=-1)
    assert np.all(far[~near] >= within - 1e-12)


def test_surely_beyond_never_says_so_of_a_near_obstacle():
    """The robot's shortcut of eq. (18) (agent/robot.py): True only where every obstacle is
    farther than the distance; its bounding circles make it False near the boundary too."""
    obstacles = ObstacleSet([Circle((0.0, 0.0), 1.0), Segment((5.0, 0.0), (5.0, 4.0)),
                             Polygon(((10.0, 0.0), (12.0, 0.0), (11.0, 2.0)))])
    rng = np.random.default_rng(5)
    points = rng.uniform(-5.0, 17.0, size=(2000, 2))
    said = 0
    for p in points:
        if obstacles.surely_beyond(p[None], 1.5):
            said += 1
            assert obstacles.clearance(p[None]).min() > 1.5
    assert 0 < said < len(points)  # both answers come up
    assert not obstacles.surely_beyond(np.array([[0.0, 2.4]]), 1.5)  # 1.4 m from the circle
    assert obstacles.surely_beyond(np.array([[0.0, -2.6]]), 1.5)
    assert not ObstacleSet([]).surely_beyond(np.zeros((1, 2)), 1.0)


@pytest.mark.parametrize("count", [7, 900])  # below and above the pruning threshold
def test_closer_than_is_clearance_below_the_distance(count):
    """ObstacleSet.closer_than gives clearance(p, d) < d's booleans exactly, obstacles of
    every kind, points inside, near and far."""
    rng = np.random.default_rng(count)
    obstacles = ObstacleSet([Circle((1.0, 1.0), 0.8), Segment((-3.0, 0.0), (-1.0, 2.0)),
                             Polygon(((2.0, -3.0), (4.0, -3.0), (3.0, -1.0))),
                             Circle((-2.0, -2.0), 0.3), Circle((5.0, 5.0), 1.0)])
    p = rng.uniform(-6.0, 7.0, (count, 2))
    for d in (0.05, 0.3, 1.0):
        assert np.array_equal(obstacles.closer_than(p, d), obstacles.clearance(p, d) < d)

"""The simulated laser scanner (zformation.physics.lidar) against analytic ranges."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zformation.control.geometry import Circle, ObstacleSet, Polygon, Segment
from zformation.physics.lidar import LidarSpec, scan_ranges

SETTINGS = settings(max_examples=40, deadline=None)
SPEC = LidarSpec(range_max=10.0)
AHEAD = 180  # the beam at angle 0 of the default spec


def test_default_beams_cover_the_circle_once():
    angles = SPEC.angles
    assert angles.shape == (360,)
    assert angles[0] == pytest.approx(-np.pi)
    assert angles[-1] == pytest.approx(np.pi - 2.0 * np.pi / 360)
    assert SPEC.angle_max == pytest.approx(angles[-1])
    assert SPEC.angle_increment == pytest.approx(np.deg2rad(1.0))
    assert angles[AHEAD] == pytest.approx(0.0, abs=1e-12)
    wrapped = np.round(np.mod(angles, 2.0 * np.pi), 9)
    assert len(np.unique(wrapped)) == 360  # no duplicate beam at ±π


def test_angle_max_follows_the_beam_count():
    spec = LidarSpec(beams=720, angle_min=-1.0)
    assert spec.angle_max == pytest.approx(-1.0 + 2.0 * np.pi - 2.0 * np.pi / 720)
    assert spec.angle_increment == pytest.approx(2.0 * np.pi / 720)
    partial = LidarSpec(beams=5, angle_min=-0.5, angle_max=0.5)
    np.testing.assert_allclose(partial.angles, [-0.5, -0.25, 0.0, 0.25, 0.5])


def test_bad_specs_are_refused():
    with pytest.raises(ValueError):
        LidarSpec(beams=1)
    with pytest.raises(ValueError):
        LidarSpec(range_min=2.0, range_max=1.0)


def circle_ranges(origin, heading, centre, radius):
    """The analytic distance to a circle along every beam, inf where the ray misses."""
    phi = heading + SPEC.angles
    direction = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    to_centre = np.asarray(centre) - np.asarray(origin)
    along = direction @ to_centre
    across2 = to_centre @ to_centre - along ** 2
    hit = (across2 <= radius ** 2) & (along > 0.0)
    return np.where(hit, along - np.sqrt(np.maximum(radius ** 2 - across2, 0.0)), np.inf)


def test_circle_straight_ahead():
    ranges = scan_ranges((0.0, 0.0, 0.0), SPEC, [Circle((3.0, 0.0), 0.5)])
    assert ranges[AHEAD] == pytest.approx(2.5)
    np.testing.assert_allclose(ranges, circle_ranges((0, 0), 0.0, (3.0, 0.0), 0.5), rtol=1e-12)
    assert np.count_nonzero(np.isfinite(ranges)) == 19  # |angle| ≤ asin(0.5 / 3) = 9.6°


def test_heading_turns_the_beams():
    ranges = scan_ranges((1.0, 1.0, np.pi / 2), SPEC, [Circle((1.0, 4.0), 0.5)])
    assert ranges[AHEAD] == pytest.approx(2.5)
    assert np.isinf(ranges[AHEAD + 90]) and np.isinf(ranges[AHEAD - 90])


def test_wall_at_an_angle():
    """A long wall on the line n·p = 2 with normal n at 30°: the range along angle φ is
    2 / cos(φ − 30°) where the ray meets the wall's extent."""
    normal = np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)])
    along = np.array([-normal[1], normal[0]])
    wall = Segment(tuple(2.0 * normal - 3.0 * along), tuple(2.0 * normal + 3.0 * along))
    ranges = scan_ranges((0.0, 0.0, 0.0), SPEC, [wall])
    phi = SPEC.angles - np.pi / 6
    t = np.where(np.cos(phi) > 0, 2.0 / np.cos(phi), np.inf)
    expected = np.where(np.abs(t * np.sin(phi)) <= 3.0, t, np.inf)
    np.testing.assert_allclose(ranges, expected, rtol=1e-12)
    assert np.count_nonzero(np.isfinite(ranges)) == 113  # |φ| ≤ atan(3 / 2) = 56.3°


def test_polygon_shows_its_near_faces():
    """From (0, 2.1) the unit square at x ∈ [2.5, 3.5], y ∈ [−0.5, 0.5] shows its face
    x = 2.5 and its top y = 0.5, never a hidden face behind them."""
    square = Polygon(((2.5, -0.5), (3.5, -0.5), (3.5, 0.5), (2.5, 0.5)))
    ranges = scan_ranges((0.0, 2.1, 0.0), SPEC, [square])
    slope = np.tan(SPEC.angles)
    ahead = np.cos(SPEC.angles) > 0.0
    front = ahead & (slope >= -2.6 / 2.5) & (slope <= -1.6 / 2.5)
    top = ahead & (slope > -1.6 / 2.5) & (slope <= -1.6 / 3.5)
    assert np.count_nonzero(front) == 14 and np.count_nonzero(top) == 8
    np.testing.assert_allclose(ranges[front], 2.5 / np.cos(SPEC.angles[front]), rtol=1e-12)
    np.testing.assert_allclose(ranges[top], -1.6 / np.sin(SPEC.angles[top]), rtol=1e-12)
    assert np.all(ranges[~front & ~top] == np.inf)


def test_other_robots_are_discs():
    others = np.array([[0.0, 2.0], [-4.0, 0.0]])
    ranges = scan_ranges((0.0, 0.0, 0.0), SPEC, [], others=others, other_radius=0.3)
    assert ranges[AHEAD + 90] == pytest.approx(1.7)
    assert ranges[0] == pytest.approx(3.7)  # the beam at −π
    expected = np.minimum(circle_ranges((0, 0), 0.0, others[0], 0.3),
                          circle_ranges((0, 0), 0.0, others[1], 0.3))
    np.testing.assert_allclose(ranges, expected, rtol=1e-12)


def test_nothing_in_view_is_all_inf():
    ranges = scan_ranges((0.0, 0.0, 0.0), SPEC, [])
    assert ranges.shape == (360,)
    assert np.all(ranges == np.inf)


def test_the_nearest_hit_wins():
    scene = [Segment((5.0, -3.0), (5.0, 3.0)), Circle((3.0, 0.0), 0.5)]
    ranges = scan_ranges((0.0, 0.0, 0.0), SPEC, scene)
    assert ranges[AHEAD] == pytest.approx(2.5)
    assert ranges[AHEAD + 20] == pytest.approx(5.0 / np.cos(np.deg2rad(20)))
    same = scan_ranges((0.0, 0.0, 0.0), SPEC, ObstacleSet(scene))
    np.testing.assert_array_equal(ranges, same)


def test_range_limits():
    far = scan_ranges((0.0, 0.0, 0.0), SPEC, [Circle((10.6, 0.0), 0.5)])
    assert np.all(far == np.inf)  # 10.1 m: beyond range_max is no return
    near = scan_ranges((0.0, 0.0, 0.0), SPEC, [Circle((9.6, 0.0), 0.5)])
    assert near[AHEAD] == pytest.approx(9.1)
    close = scan_ranges((0.0, 0.0, 0.0), SPEC, [Circle((0.55, 0.0), 0.5)])
    assert close[AHEAD] == -np.inf  # 0.05 m, under range_min
    assert np.all(close[np.abs(SPEC.angles) > np.pi / 2] == np.inf)


def test_noise_is_gaussian_on_the_hits():
    wall = [Segment((2.0, -50.0), (2.0, 50.0))]
    clean = scan_ranges((0.0, 0.0, 0.0), SPEC, wall)
    noisy = scan_ranges((0.0, 0.0, 0.0), SPEC, wall, noise=0.02, rng=np.random.default_rng(3))
    hits = np.isfinite(clean)
    np.testing.assert_array_equal(hits, np.isfinite(noisy))
    error = noisy[hits] - clean[hits]
    assert abs(np.mean(error)) < 0.005
    assert np.std(error) == pytest.approx(0.02, rel=0.2)
    with pytest.raises(ValueError):
        scan_ranges((0.0, 0.0, 0.0), SPEC, wall, noise=0.02)


@SETTINGS
@given(st.floats(-8.0, 8.0), st.floats(-8.0, 8.0), st.floats(0.1, 2.0),
       st.floats(-np.pi, np.pi))
def test_any_circle_returns_lie_on_it(cx, cy, radius, heading):
    if np.hypot(cx, cy) < radius + 0.2:
        cx += np.copysign(2.0 * radius + 0.2, cx)  # away from the scanner, never onto it
    ranges = scan_ranges((0.0, 0.0, heading), SPEC, [Circle((cx, cy), radius)])
    expected = circle_ranges((0, 0), heading, (cx, cy), radius)
    expected = np.where(expected > SPEC.range_max, np.inf, expected)
    phi = heading + SPEC.angles
    direction = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    across = np.abs(direction[:, 0] * cy - direction[:, 1] * cx)
    clear = np.abs(across - radius) > 1e-6  # a tangent beam may go either way
    np.testing.assert_allclose(ranges[clear], expected[clear], rtol=1e-9)
    hit = np.isfinite(ranges)
    points = ranges[hit, None] * direction[hit]
    np.testing.assert_allclose(np.hypot(points[:, 0] - cx, points[:, 1] - cy), radius,
                               atol=1e-9)

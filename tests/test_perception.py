"""Obstacles from a laser scan (zformation.control.perception), on scans of known scenes."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zformation.control.geometry import Circle, ObstacleSet, Polygon, Segment
from zformation.control.perception import obstacles_from_scan
from zformation.physics.lidar import LidarSpec, scan_ranges

SETTINGS = settings(max_examples=40, deadline=None)
SPEC = LidarSpec(range_max=10.0)
AHEAD = 180  # the beam at angle 0
ROBOT_RADIUS = 0.3


def perceive(pose, scene, *, others=None, noise=0.0, seed=0, sensor_range=8.0,
             exclude_radius=0.0):
    """Scan a scene from pose, then read obstacles from the scan."""
    ranges = scan_ranges(pose, SPEC, scene, others=others, other_radius=ROBOT_RADIUS,
                         noise=noise, rng=np.random.default_rng(seed))
    return obstacles_from_scan(np.asarray(pose, dtype=float), SPEC.angles, ranges,
                               range_min=SPEC.range_min, range_max=SPEC.range_max,
                               sensor_range=sensor_range, exclude=others,
                               exclude_radius=exclude_radius)


def distance_to_line(p, a, b):
    """|distance| of points p (N, 2) to the infinite line through a and b."""
    a, b, p = np.asarray(a), np.asarray(b), np.atleast_2d(p)
    u = (b - a) / np.linalg.norm(b - a)
    q = p - a
    return np.abs(q[:, 0] * u[1] - q[:, 1] * u[0])


def endpoints(segments):
    return np.array([s.start for s in segments] + [s.end for s in segments])


@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), (2.0, -1.0, 0.5)])
@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_a_circle_is_recovered(pose, noise):
    found = perceive(pose, [Circle((3.8, -1.8), 0.4)], noise=noise)
    assert len(found) == 1 and isinstance(found[0], Circle)
    tolerance = 1e-9 if noise == 0.0 else 0.03
    assert np.hypot(found[0].center[0] - 3.8, found[0].center[1] + 1.8) < tolerance
    assert found[0].radius == pytest.approx(0.4, abs=tolerance)
    assert all(type(v) is float for v in (*found[0].center, found[0].radius))


def test_a_circle_across_the_scan_seam_is_one_circle():
    """Straight behind the robot the circle's returns are the scan's last and first beams."""
    found = perceive((0.0, 0.0, 0.0), [Circle((-3.0, 0.0), 0.5)])
    assert len(found) == 1 and isinstance(found[0], Circle)
    assert found[0].center == pytest.approx((-3.0, 0.0), abs=1e-9)


def test_a_partial_scan_does_not_wrap():
    """A 180° scan of two walls in a V: the returns at the scan's two ends, 2 m apart, are
    not joined (that would make a third segment) though the jump allows 2.5 m."""
    spec = LidarSpec(beams=181, angle_min=-np.pi / 2, angle_max=np.pi / 2, range_max=10.0)
    walls = [((-0.2, -0.9), (4.0, -3.0)), ((-0.2, 0.9), (4.0, 3.0))]
    ranges = scan_ranges((0.0, 0.0, 0.0), spec, [Segment(*w) for w in walls])
    found = obstacles_from_scan(np.zeros(3), spec.angles, ranges, range_min=0.1,
                                range_max=10.0, sensor_range=8.0, jump=2.5)
    assert len(found) == 2 and all(isinstance(o, Segment) for o in found)
    for o in found:
        assert min(np.max(distance_to_line(endpoints([o]), *w)) for w in walls) < 1e-9


def test_a_straight_wall_becomes_a_segment_on_it():
    found = perceive((0.0, 0.0, 0.0), [Segment((-2.0, 3.0), (4.0, 3.0))])
    assert len(found) == 1 and isinstance(found[0], Segment)
    ends = endpoints(found)
    np.testing.assert_allclose(ends[:, 1], 3.0, atol=1e-9)
    # it covers the wall to within the beams' spacing (6° at its ends) and no farther
    assert sorted(ends[:, 0]) == pytest.approx([-2.0, 4.0], abs=0.1)
    assert np.all((ends[:, 0] >= -2.0) & (ends[:, 0] <= 4.0))


@pytest.mark.parametrize("seed", range(10))
def test_a_noisy_wall_has_ends_on_its_fitted_line(seed):
    """With 1 cm range noise the ends come from the points' fitted line, within 1 cm of the
    wall (the end returns themselves stray farther)."""
    found = perceive((0.0, 0.0, 0.0), [Segment((-2.0, 3.0), (4.0, 3.0))], noise=0.01,
                     seed=seed)
    assert len(found) == 1 and isinstance(found[0], Segment)
    assert np.all(np.abs(endpoints(found)[:, 1] - 3.0) < 0.01)


def test_a_split_the_line_fit_undoes_is_merged():
    """End returns 3 cm long and a middle one 3 cm short: the chord between the ends misses
    the middle by 6 cm and splits there, yet every return is within 5 cm of one line."""
    ranges = scan_ranges((0.0, 0.0, 0.0), SPEC, [Segment((-4.0, 3.0), (4.0, 3.0))])
    hits = np.flatnonzero(np.isfinite(ranges))
    ranges[hits[[0, -1]]] *= 1.01  # on the wall y = 3 a range r(1 + ε) is 3ε off it
    ranges[AHEAD + 90] *= 0.99
    found = obstacles_from_scan(np.zeros(3), SPEC.angles, ranges, range_min=SPEC.range_min,
                                range_max=SPEC.range_max, sensor_range=8.0)
    assert len(found) == 1 and isinstance(found[0], Segment)


@SETTINGS
@given(st.floats(0.8, 2.5), st.floats(0.2, 0.6), st.floats(-np.pi, np.pi), st.integers(0, 99))
def test_a_short_noisy_wall_is_no_circle(distance, half_length, heading, seed):
    """Its points fit some circle about as well as a line, so they are a wall."""
    wall = Segment((distance, -half_length), (distance, half_length))
    found = perceive((0.0, 0.0, heading), [wall], noise=0.01, seed=seed)
    assert found and all(isinstance(o, Segment) for o in found)


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_an_l_corner_becomes_two_segments(noise):
    walls = [Segment((-1.0, 2.0), (3.0, 2.0)), Segment((3.0, 2.0), (3.0, -2.0))]
    found = perceive((0.0, 0.0, 0.0), walls, noise=noise)
    assert len(found) == 2 and all(isinstance(o, Segment) for o in found)
    top, side = sorted(found, key=lambda o: -abs(o.end[0] - o.start[0]))
    assert np.all(distance_to_line(endpoints([top]), (-1.0, 2.0), (3.0, 2.0)) < 0.03)
    assert np.all(distance_to_line(endpoints([side]), (3.0, 2.0), (3.0, -2.0)) < 0.03)
    # they meet at the corner
    corner = np.array([3.0, 2.0])
    assert np.linalg.norm(endpoints([top]) - corner, axis=1).min() < 0.05
    assert np.linalg.norm(endpoints([side]) - corner, axis=1).min() < 0.05


def test_neighbours_are_excluded():
    scene = [Circle((3.8, -1.8), 0.4)]
    others = np.array([[1.5, 0.0], [0.0, -2.0]])
    seen_all = perceive((0.0, 0.0, 0.0), scene, others=others)
    assert len(seen_all) == 3  # without exclusion the neighbours are obstacles too
    found = perceive((0.0, 0.0, 0.0), scene, others=others, exclude_radius=ROBOT_RADIUS + 0.05)
    assert len(found) == 1 and isinstance(found[0], Circle)
    assert found[0].center == pytest.approx((3.8, -1.8), abs=1e-9)


def test_points_beyond_sensor_range_are_ignored():
    scene = [Circle((6.0, 0.0), 0.5)]  # its near side at 5.5 m
    assert perceive((0.0, 0.0, 0.0), scene, sensor_range=5.0) == ()
    assert len(perceive((0.0, 0.0, 0.0), scene, sensor_range=6.0)) == 1
    wall = [Segment((-8.0, 2.0), (8.0, 2.0))]
    found = perceive((0.0, 0.0, 0.0), wall, sensor_range=4.0)
    assert np.all(np.linalg.norm(endpoints(found), axis=1) <= 4.0 + 1e-9)
    assert endpoints(found)[:, 0].max() > 3.3  # √(4² − 2²) = 3.46, one beam short


def test_a_thin_pole_is_a_small_circle():
    found = perceive((0.0, 0.0, 0.0), [Circle((4.0, 0.0), 0.03)])  # one beam hits it
    assert len(found) == 1 and isinstance(found[0], Circle)
    assert found[0].center == pytest.approx((3.97, 0.0))
    assert found[0].radius == 0.05


def test_a_pole_before_a_wall_is_kept():
    scene = [Circle((4.0, 0.0), 0.03), Segment((4.5, -2.0), (4.5, 2.0))]
    found = perceive((0.0, 0.0, 0.0), scene)
    poles = [o for o in found if isinstance(o, Circle)]
    assert len(poles) == 1
    assert poles[0].center == pytest.approx((3.97, 0.0)) and poles[0].radius == 0.05
    walls = [o for o in found if isinstance(o, Segment)]
    assert len(walls) == 2  # the pole's shadow splits the wall
    np.testing.assert_allclose(endpoints(walls)[:, 0], 4.5, atol=1e-9)


def test_a_lone_return_at_a_circles_grazing_edge_is_covered_by_it():
    """Near a tangent the returns spread past the jump; the last one is on the fitted circle
    and makes no obstacle of its own."""
    pose = (1.0, -2.0, -1.5561803849279103)
    circle = Circle((3.487303777479299, 0.7959412017589813), 1.0)
    ranges = scan_ranges(pose, SPEC, [circle])
    phi = pose[2] + SPEC.angles
    hits = ranges[:, None] * np.stack([np.cos(phi), np.sin(phi)], axis=-1) + pose[:2]
    spacing = np.linalg.norm(np.diff(hits[np.isfinite(ranges)], axis=0), axis=1)
    assert spacing.max() > 0.3  # the default jump
    found = perceive(pose, [circle])
    assert len(found) == 1 and isinstance(found[0], Circle)
    assert found[0].radius == pytest.approx(1.0)


def test_nothing_in_view_is_no_obstacle():
    assert perceive((0.0, 0.0, 0.0), []) == ()


@SETTINGS
@given(st.floats(0.3, 1.0), st.floats(0.6, 3.0), st.floats(-np.pi, np.pi),
       st.floats(-np.pi, np.pi), st.sampled_from([0.0, 0.005, 0.01]), st.integers(0, 99))
def test_any_circle_in_range_is_recovered(radius, gap, bearing, heading, noise, seed):
    centre = (radius + gap) * np.array([np.cos(bearing), np.sin(bearing)]) + (1.0, -2.0)
    found = perceive((1.0, -2.0, heading), [Circle(tuple(centre), radius)], noise=noise,
                     seed=seed)
    assert len(found) == 1 and isinstance(found[0], Circle)
    # a 0.3 m circle 3 m off shows 9 returns: with 1 cm noise the fit strays up to ~6 cm
    assert np.linalg.norm(np.array(found[0].center) - centre) < 1e-6 + 8 * noise
    assert found[0].radius == pytest.approx(radius, abs=1e-6 + 8 * noise)


SCENE = [Circle((3.8, -1.8), 0.4), Segment((-3.0, 2.5), (5.0, 2.5)),
         Polygon(((-3.0, -3.0), (-1.5, -3.0), (-1.5, -1.5), (-3.0, -1.5))),
         Segment((5.0, 2.5), (5.0, -4.0))]
NEAR_OBSTACLES = [(3.0, -1.0), (1.0, 1.5), (-1.0, -1.0), (4.2, 0.5), (-0.5, 1.8), (2.5, -2.5)]


@pytest.mark.parametrize("noise", [0.0, 0.01])
@pytest.mark.parametrize("position", NEAR_OBSTACLES)
def test_round_trip_closest_point(position, noise):
    """Scan, perceive, and the nearest perceived obstacle point is the true one."""
    found = perceive((*position, 0.7), SCENE, noise=noise, sensor_range=5.0)
    p = np.array([position])
    true = ObstacleSet(SCENE).closest_points(p)[0]
    seen = ObstacleSet(found).closest_points(p)[0]
    nearest_true = true[np.argmin(np.linalg.norm(true - p, axis=1))]
    nearest_seen = seen[np.argmin(np.linalg.norm(seen - p, axis=1))]
    assert np.linalg.norm(nearest_seen - nearest_true) < 0.05

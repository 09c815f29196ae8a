"""Unicycle kinematics (eq. 15), the offset point (16) and its velocity map (17)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zformation.control.unicycle import (
    integrate_arc,
    integrate_rk4,
    offset_point,
    offset_velocity_to_unicycle,
    unicycle_to_offset_velocity,
    wrap_angle,
)

SETTINGS = settings(max_examples=50, deadline=None)

angle = st.floats(-10.0, 10.0, allow_nan=False)
speed = st.floats(-2.0, 2.0, allow_nan=False)
offset = st.floats(0.05, 1.0)
fleet_size = st.integers(1, 6)


@st.composite
def fleet(draw, n=None):
    """Poses (N, 3) and offset-point velocities u (N, 2)."""
    n = draw(fleet_size) if n is None else n
    poses = np.array([[draw(st.floats(-5, 5)), draw(st.floats(-5, 5)), draw(angle)]
                      for _ in range(n)])
    u = np.array([[draw(speed), draw(speed)] for _ in range(n)])
    return poses, u


@SETTINGS
@given(fleet(), offset)
def test_eq17_inverts_the_offset_point_velocity(data, l_offset):
    poses, u = data
    theta = poses[:, 2]
    inputs = offset_velocity_to_unicycle(u, theta, l_offset)
    assert inputs.shape == u.shape
    np.testing.assert_allclose(unicycle_to_offset_velocity(inputs, theta, l_offset), u,
                               atol=1e-12)
    # and the other way round: (v, ω) -> ḣ -> (v, ω)
    np.testing.assert_allclose(
        offset_velocity_to_unicycle(unicycle_to_offset_velocity(u, theta, l_offset), theta,
                                    l_offset), u, atol=1e-12)


def test_eq17_known_values():
    u = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    theta = np.array([0.0, 0.0, np.pi / 2])
    inputs = offset_velocity_to_unicycle(u, theta, 0.2)
    np.testing.assert_allclose(inputs, [[1.0, 0.0], [0.0, 5.0], [1.0, 0.0]], atol=1e-15)


def test_offset_point_is_ahead_of_the_axle():
    poses = np.array([[1.0, 2.0, 0.0], [0.0, 0.0, np.pi / 2], [-1.0, 1.0, np.pi]])
    np.testing.assert_allclose(offset_point(poses, 0.5),
                               [[1.5, 2.0], [0.0, 0.5], [-1.5, 1.0]], atol=1e-15)


@SETTINGS
@given(fleet(), offset)
def test_offset_point_moves_at_the_commanded_velocity(data, l_offset):
    """d/dt h(t) along the exact arc equals u at t = 0 (central finite difference)."""
    poses, u = data
    inputs = offset_velocity_to_unicycle(u, poses[:, 2], l_offset)
    dt = 1e-5
    path = integrate_arc(poses, inputs, np.array([-dt, dt]))
    velocity = (offset_point(path[1], l_offset) - offset_point(path[0], l_offset)) / (2 * dt)
    scale = 1.0 + np.abs(inputs[:, 1:2]) ** 2
    np.testing.assert_allclose(velocity, u, atol=1e-7 * float(scale.max()) + 1e-8)


@SETTINGS
@given(fleet(), st.floats(0.05, 2.0))
def test_arc_agrees_with_rk4_at_fine_steps(data, duration):
    poses, inputs = data
    steps = 400
    dt = duration / steps
    rk4 = integrate_rk4(poses, inputs, dt, steps)
    arc = integrate_arc(poses, inputs, dt * np.arange(1, steps + 1))
    assert arc.shape == rk4.shape == (steps, len(poses), 3)
    np.testing.assert_allclose(arc, rk4, atol=1e-8, rtol=0)


@SETTINGS
@given(fleet(), st.floats(0.0, 10.0))
def test_arc_is_exact_for_straight_lines(data, t):
    poses, inputs = data
    inputs = inputs.copy()
    inputs[:, 1] = 0.0
    out = integrate_arc(poses, inputs, np.array([t]))[0]
    theta = poses[:, 2]
    expected = np.stack([poses[:, 0] + inputs[:, 0] * t * np.cos(theta),
                         poses[:, 1] + inputs[:, 0] * t * np.sin(theta), theta], axis=-1)
    np.testing.assert_allclose(out, expected, atol=1e-12)


@SETTINGS
@given(fleet(n=3), st.floats(0.2, 3.0))
def test_arc_full_circle_returns_to_start(data, omega):
    poses, inputs = data
    inputs = inputs.copy()
    inputs[:, 1] = omega
    period = 2.0 * np.pi / omega
    out = integrate_arc(poses, inputs, np.array([0.25 * period, period]))
    np.testing.assert_allclose(out[1, :, :2], poses[:, :2], atol=1e-12)
    np.testing.assert_allclose(out[1, :, 2], poses[:, 2] + 2.0 * np.pi, atol=1e-12)
    # a quarter turn: the centre of the circle is at radius v/ω to the left of the start
    radius = inputs[:, 0] / omega
    left = np.stack([-np.sin(poses[:, 2]), np.cos(poses[:, 2])], axis=-1)
    centre = poses[:, :2] + radius[:, None] * left
    np.testing.assert_allclose(np.linalg.norm(out[0, :, :2] - centre, axis=1), np.abs(radius),
                               atol=1e-12)


def test_arc_is_smooth_across_tiny_turn_rates():
    """The sinc-like form has no jump where |ωt/2| crosses its 1e-9 threshold."""
    poses = np.array([[0.0, 0.0, 0.3]])
    t = np.array([1.0])
    below = integrate_arc(poses, np.array([[1.0, 1.9e-9]]), t)
    above = integrate_arc(poses, np.array([[1.0, 2.1e-9]]), t)
    np.testing.assert_allclose(below, above, atol=1e-9)


def test_actuator_limits_clip_v_and_omega():
    theta = np.zeros(4)
    u = np.array([[3.0, 0.0], [-3.0, 0.0], [0.0, 2.0], [0.1, -2.0]])
    free = offset_velocity_to_unicycle(u, theta, 0.2)
    np.testing.assert_allclose(free, [[3.0, 0.0], [-3.0, 0.0], [0.0, 10.0], [0.1, -10.0]])
    limited = offset_velocity_to_unicycle(u, theta, 0.2, v_max=1.0, omega_max=1.5)
    np.testing.assert_allclose(limited, [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.5], [0.1, -1.5]])
    only_v = offset_velocity_to_unicycle(u, theta, 0.2, v_max=1.0)
    np.testing.assert_allclose(only_v[:, 1], free[:, 1])


@SETTINGS
@given(fleet(), st.floats(0.01, 2.0), st.floats(0.01, 5.0))
def test_actuator_limits_bound_and_keep_unsaturated_inputs(data, v_max, omega_max):
    poses, u = data
    free = offset_velocity_to_unicycle(u, poses[:, 2], 0.2)
    limited = offset_velocity_to_unicycle(u, poses[:, 2], 0.2, v_max, omega_max)
    assert np.all(np.abs(limited[:, 0]) <= v_max)
    assert np.all(np.abs(limited[:, 1]) <= omega_max)
    keep = (np.abs(free[:, 0]) <= v_max, np.abs(free[:, 1]) <= omega_max)
    assert np.array_equal(limited[keep[0], 0], free[keep[0], 0])
    assert np.array_equal(limited[keep[1], 1], free[keep[1], 1])
    assert np.all(np.sign(limited) == np.sign(free))


@pytest.mark.parametrize("theta", [0.0, np.pi, -np.pi, 3 * np.pi, 7.5, -7.5, 1e3])
def test_wrap_angle_range_and_equivalence(theta):
    wrapped = wrap_angle(np.array([theta]))[0]
    assert -np.pi < wrapped <= np.pi
    assert np.cos(wrapped) == pytest.approx(np.cos(theta), abs=1e-12)
    assert np.sin(wrapped) == pytest.approx(np.sin(theta), abs=1e-12)

"""Property tests of the flocking building blocks (zformation.control.sigma, SPEC §2)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zformation.control.sigma import (
    phi_alpha,
    phi_beta,
    rho_h,
    sigma_1,
    sigma_gradient,
    sigma_norm,
    sigma_norm_of_distance,
)

SETTINGS = settings(max_examples=60, deadline=None)

coordinate = st.floats(-20.0, 20.0, allow_nan=False)
vector = st.tuples(coordinate, coordinate)
epsilon = st.sampled_from([0.01, 0.1, 0.5, 1.0, 3.0])
threshold = st.floats(0.01, 0.99)
unit = st.floats(0.0, 1.0)


# --- σ-norm and its gradient (eqs. 4, 5) ---------------------------------------------------


@SETTINGS
@given(vector, epsilon)
def test_sigma_gradient_matches_central_differences(z, eps):
    z = np.array(z)
    step = 1e-6
    numeric = np.array([
        (sigma_norm(z + step * e, eps) - sigma_norm(z - step * e, eps)) / (2.0 * step)
        for e in np.eye(2)])
    np.testing.assert_allclose(sigma_gradient(z, eps), numeric, rtol=1e-6, atol=1e-7)


@SETTINGS
@given(vector, epsilon)
def test_sigma_gradient_two_forms_agree(z, eps):
    """σ_ε(z) = z/sqrt(1 + ε‖z‖²) = z/(1 + ε‖z‖_σ) (eq. 5)."""
    z = np.array(z)
    np.testing.assert_allclose(sigma_gradient(z, eps), z / (1.0 + eps * sigma_norm(z, eps)),
                               rtol=1e-12, atol=1e-15)


def test_sigma_norm_and_gradient_vanish_at_zero():
    for eps in (0.01, 0.1, 1.0):
        assert sigma_norm(np.zeros(2), eps) == 0.0
        assert np.array_equal(sigma_gradient(np.zeros(2), eps), np.zeros(2))
        assert sigma_norm_of_distance(0.0, eps) == 0.0


@SETTINGS
@given(st.floats(0.0, 2.0 * np.pi), st.floats(0.0, 50.0), st.floats(1e-3, 50.0), epsilon)
def test_sigma_norm_strictly_increasing_in_length(angle, r1, gap, eps):
    direction = np.array([np.cos(angle), np.sin(angle)])
    r2 = r1 + gap
    low, high = sigma_norm(r1 * direction, eps), sigma_norm(r2 * direction, eps)
    assert 0.0 <= low < high
    # the scalar form is the same map of the length
    assert sigma_norm_of_distance(r2, eps) == pytest.approx(high, rel=1e-12)


def test_sigma_norm_is_vectorised_over_the_last_axis():
    z = np.array([[3.0, 4.0], [0.0, 0.0], [-1.0, 0.0]])
    eps = 0.1
    expected = (np.sqrt(1.0 + eps * np.array([25.0, 0.0, 1.0])) - 1.0) / eps
    np.testing.assert_allclose(sigma_norm(z, eps), expected, rtol=1e-14)
    assert sigma_gradient(z, eps).shape == (3, 2)


# --- bump function ρ_h (eq. 7) -----------------------------------------------------------


@SETTINGS
@given(threshold, unit)
def test_rho_is_one_below_h(h, f):
    s = f * h * (1.0 - 1e-12)
    assert rho_h(s, h) == 1.0


@SETTINGS
@given(threshold, st.floats(1e-9, 1e3))
def test_rho_is_zero_beyond_one(h, beyond):
    assert rho_h(1.0 + beyond, h) == 0.0
    assert rho_h(1.0, h) == pytest.approx(0.0, abs=1e-15)


@SETTINGS
@given(threshold, st.lists(st.floats(0.0, 2.0), min_size=2, max_size=30))
def test_rho_in_unit_interval_and_non_increasing(h, samples):
    s = np.sort(np.array(samples))
    values = rho_h(s, h)
    assert np.all((values >= 0.0) & (values <= 1.0))
    assert np.all(np.diff(values) <= 1e-15)


@SETTINGS
@given(threshold)
def test_rho_continuous_at_h_and_at_one(h):
    delta = 1e-9
    for point in (h, 1.0):
        left, at, right = rho_h(np.array([point - delta, point, point + delta]), h)
        assert abs(left - at) < 1e-6 and abs(right - at) < 1e-6
    assert rho_h(h, h) == pytest.approx(1.0)


def test_rho_cosine_fall_midpoint():
    h = 0.2
    assert rho_h(0.6, h) == pytest.approx(0.5, abs=1e-12)  # halfway between h and 1


# --- σ₁ ------------------------------------------------------------------------------------


@SETTINGS
@given(st.floats(-1e6, 1e6))
def test_sigma_1_odd_and_bounded(s):
    assert sigma_1(-s) == -sigma_1(s)
    assert abs(sigma_1(s)) < 1.0
    assert np.sign(sigma_1(s)) == np.sign(s)


# --- φ_α (robot-robot action) ------------------------------------------------------------


@st.composite
def alpha_params(draw, equal_ab: bool | None = None):
    a = draw(st.floats(0.1, 5.0))
    b = a if equal_ab else a + draw(st.floats(0.0 if equal_ab is None else 1e-3, 5.0))
    h = draw(threshold)
    eps = draw(epsilon)
    d = draw(st.floats(0.2, 5.0))
    c = d + draw(st.floats(0.2, 5.0))
    return a, b, h, eps, float(sigma_norm_of_distance(c, eps)), float(
        sigma_norm_of_distance(d, eps))


def _phi(s, params):
    a, b, h, _, r_alpha, d_alpha = params
    return phi_alpha(np.asarray(s, dtype=float), a, b, h, r_alpha, d_alpha)


@SETTINGS
@given(alpha_params(), st.floats(0.0, 0.99))
def test_phi_alpha_negative_below_d(params, f):
    d_alpha = params[5]
    assert _phi(f * d_alpha, params) < 0.0


@SETTINGS
@given(alpha_params(), st.floats(0.01, 0.99))
def test_phi_alpha_positive_between_d_and_c(params, f):
    r_alpha, d_alpha = params[4], params[5]
    assert _phi(d_alpha + f * (r_alpha - d_alpha), params) > 0.0


@SETTINGS
@given(alpha_params(equal_ab=True))
def test_phi_alpha_zero_at_d_for_a_equal_b(params):
    assert _phi(params[5], params) == 0.0


@SETTINGS
@given(alpha_params(equal_ab=False))
def test_phi_alpha_changes_sign_exactly_at_d_for_a_below_b(params):
    """φ_α(d_α) = ½ρ[(a+b)σ₁(e) + (a−b)], and (a+b)σ₁(e) = |a−b|: zero for a < b too."""
    a, b, h, _, r_alpha, d_alpha = params
    e = abs(a - b) / np.sqrt(4.0 * a * b)
    at_d = _phi(d_alpha, params)
    formula = 0.5 * rho_h(d_alpha / r_alpha, h) * ((a + b) * sigma_1(e) + (a - b))
    assert at_d == pytest.approx(formula, abs=1e-12)
    assert abs(at_d) <= 1e-12 * (a + b)
    step = 1e-6 * max(d_alpha, 1.0)
    assert _phi(d_alpha - step, params) < 0.0 < _phi(d_alpha + step, params)


def test_phi_alpha_is_not_zero_at_d_when_a_exceeds_b():
    """Why SPEC §2 (and the config) demand a ≤ b: for a > b, φ_α(d_α) = (a−b)ρ > 0."""
    a, b, h, eps = 2.0, 1.0, 0.2, 0.1
    r_alpha, d_alpha = sigma_norm_of_distance(5.0, eps), sigma_norm_of_distance(2.0, eps)
    expected = (a - b) * rho_h(d_alpha / r_alpha, h)
    assert phi_alpha(d_alpha, a, b, h, r_alpha, d_alpha) == pytest.approx(expected, rel=1e-12)
    assert expected > 0.5


@SETTINGS
@given(alpha_params(), st.floats(0.0, 100.0))
def test_phi_alpha_zero_at_and_beyond_c(params, extra):
    r_alpha = params[4]
    assert _phi(r_alpha, params) == pytest.approx(0.0, abs=1e-15)
    assert _phi(r_alpha * (1.0 + 1e-9) + extra, params) == 0.0


def test_phi_alpha_per_pair_distances():
    """d_alpha may be one value per pair (formation templates)."""
    eps, h = 0.1, 0.2
    r_alpha = sigma_norm_of_distance(6.0, eps)
    d_alpha = sigma_norm_of_distance(np.array([2.0, 2.0 * np.sqrt(2.0)]), eps)
    s = sigma_norm_of_distance(np.array([2.0, 2.0 * np.sqrt(2.0)]), eps)
    np.testing.assert_allclose(phi_alpha(s, 1.0, 1.0, h, r_alpha, d_alpha), 0.0, atol=1e-15)
    s_short = sigma_norm_of_distance(np.array([2.0, 2.0]), eps)
    values = phi_alpha(s_short, 1.0, 1.0, h, r_alpha, d_alpha)
    assert values[0] == pytest.approx(0.0, abs=1e-15) and values[1] < 0.0


# --- φ_β (robot-obstacle action) ---------------------------------------------------------


@SETTINGS
@given(threshold, st.floats(0.05, 10.0), st.lists(st.floats(0.0, 50.0), min_size=1,
                                                   max_size=20))
def test_phi_beta_never_positive(h, d_beta, samples):
    assert np.all(phi_beta(np.array(samples), h, d_beta) <= 0.0)


@SETTINGS
@given(threshold, st.floats(0.05, 10.0), st.floats(0.0, 100.0))
def test_phi_beta_zero_at_and_beyond_d_beta(h, d_beta, extra):
    assert phi_beta(d_beta, h, d_beta) == pytest.approx(0.0, abs=1e-15)
    assert phi_beta(d_beta * (1.0 + 1e-9) + extra, h, d_beta) == 0.0


@SETTINGS
@given(threshold, st.floats(0.05, 10.0), st.floats(0.0, 0.99))
def test_phi_beta_strictly_negative_below_d_beta(h, d_beta, f):
    assert phi_beta(f * d_beta, h, d_beta) < 0.0

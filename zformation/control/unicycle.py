"""Unicycle kinematics (eq. 15), the offset point (16) and its velocity mapping (17).

Poses are arrays (N, 3) of (x, y, θ); inputs (N, 2) of (v, ω).
"""

from __future__ import annotations

import numpy as np


def offset_point(poses: np.ndarray, offset: float) -> np.ndarray:
    """h_i = (x_i, y_i) + l (cos θ_i, sin θ_i) (eq. 16): (N, 3) -> (N, 2)."""
    theta = poses[:, 2]
    h = poses[:, :2].copy()
    h[:, 0] += offset * np.cos(theta)
    h[:, 1] += offset * np.sin(theta)
    return h


def offset_velocity_to_unicycle(u: np.ndarray, theta: np.ndarray, offset: float,
                                v_max: float | None = None,
                                omega_max: float | None = None) -> np.ndarray:
    """(v_i, ω_i) from a desired offset-point velocity u_i = ḣ_i (eq. 17): (N, 2) -> (N, 2).

    Optional actuator limits clip |v| ≤ v_max and |ω| ≤ ω_max (off when None).
    """
    c, s = np.cos(theta), np.sin(theta)
    v = c * u[:, 0] + s * u[:, 1]
    omega = (-s * u[:, 0] + c * u[:, 1]) / offset
    if v_max is not None:  # np.clip's value, without its wrapper
        v = np.minimum(np.maximum(v, -v_max), v_max)
    if omega_max is not None:
        omega = np.minimum(np.maximum(omega, -omega_max), omega_max)
    out = np.empty((len(u), 2))
    out[:, 0], out[:, 1] = v, omega
    return out


def unicycle_to_offset_velocity(inputs: np.ndarray, theta: np.ndarray,
                                offset: float) -> np.ndarray:
    """ḣ_i from (v_i, ω_i): the derivative of (16) along (15), the inverse of (17)."""
    v, omega = inputs[:, 0], inputs[:, 1]
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([v * c - offset * omega * s, v * s + offset * omega * c], axis=-1)


def integrate_arc(poses: np.ndarray, inputs: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Exact solution of (15) under constant (v, ω), at each time in `times` (T,).

    Returns (T, N, 3): the poses after each duration, all from the same start.
    """
    x, y, theta = poses[:, 0], poses[:, 1], poses[:, 2]
    v, omega = inputs[:, 0], inputs[:, 1]
    t = np.asarray(times, dtype=float)[:, None]
    dtheta = omega[None, :] * t
    # v/ω (sin(θ+ωt) − sin θ) written with sinc-like factors that stay exact as ω → 0.
    half = 0.5 * dtheta
    factor = np.where(np.abs(half) > 1e-9, np.sin(half) / np.where(half == 0.0, 1.0, half), 1.0)
    chord = v[None, :] * t * factor
    mid = theta[None, :] + half
    out = np.empty((len(t), len(poses), 3))
    out[..., 0] = x[None, :] + chord * np.cos(mid)
    out[..., 1] = y[None, :] + chord * np.sin(mid)
    out[..., 2] = theta[None, :] + dtheta
    return out


def _unicycle_rate(poses: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    theta = poses[:, 2]
    return np.stack([inputs[:, 0] * np.cos(theta), inputs[:, 0] * np.sin(theta), inputs[:, 1]],
                    axis=-1)


def integrate_rk4(poses: np.ndarray, inputs: np.ndarray, dt: float, steps: int) -> np.ndarray:
    """Classical RK4 of (15) under constant inputs: `steps` steps of dt -> (steps, N, 3)."""
    out = np.empty((steps, len(poses), 3))
    q = poses
    for k in range(steps):
        k1 = _unicycle_rate(q, inputs)
        k2 = _unicycle_rate(q + 0.5 * dt * k1, inputs)
        k3 = _unicycle_rate(q + 0.5 * dt * k2, inputs)
        k4 = _unicycle_rate(q + dt * k3, inputs)
        q = q + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        out[k] = q
    return out


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Angles into (−π, π]."""
    return np.pi - np.mod(np.pi - theta, 2.0 * np.pi)

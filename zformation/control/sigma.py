"""Building blocks of the flocking law (SPEC §2): σ-norm, its gradient, ρ_h, σ₁, φ_α, φ_β.

All functions are elementwise on numpy arrays. Vectors z have their components on the
last axis.
"""

from __future__ import annotations

import numpy as np


def sigma_norm(z: np.ndarray, epsilon: float) -> np.ndarray:
    """‖z‖_σ = (sqrt(1 + ε‖z‖²) − 1)/ε over the last axis (eq. 4)."""
    z = np.asarray(z, dtype=float)
    return (np.sqrt(1.0 + epsilon * np.add.reduce(z * z, axis=-1)) - 1.0) / epsilon


def sigma_norm_of_distance(s: np.ndarray | float, epsilon: float) -> np.ndarray:
    """σ-norm of a scalar distance s ≥ 0: the same map as eq. (4) applied to ‖z‖ = s."""
    s = np.asarray(s, dtype=float)
    return (np.sqrt(1.0 + epsilon * s * s) - 1.0) / epsilon


def sigma_gradient(z: np.ndarray, epsilon: float) -> np.ndarray:
    """σ_ε(z) = z / sqrt(1 + ε‖z‖²), the gradient of ‖z‖_σ (eq. 5)."""
    z = np.asarray(z, dtype=float)
    return z / np.sqrt(1.0 + epsilon * np.add.reduce(z * z, axis=-1, keepdims=True))


def sigma_norm_and_gradient(z: np.ndarray, epsilon: float) -> tuple[np.ndarray, np.ndarray]:
    """‖z‖_σ (eq. 4) and σ_ε(z) (eq. 5) of vectors z (M, 2) sharing sqrt(1 + ε‖z‖²): the
    values of ``sigma_norm`` and ``sigma_gradient``, bit for bit, in fewer numpy calls."""
    zx, zy = z[:, 0], z[:, 1]
    root = np.sqrt(1.0 + epsilon * (zx * zx + zy * zy))
    return (root - 1.0) / epsilon, z / root[:, None]


def rho_h(s: np.ndarray | float, h: float) -> np.ndarray:
    """Bump function ρ_h (eq. 7): 1 on [0, h), a cosine fall to 0 on [h, 1], 0 beyond."""
    s = np.asarray(s, dtype=float)
    fall = 0.5 * (1.0 + np.cos(np.pi * (s - h) / (1.0 - h)))
    return np.where(s < h, 1.0, np.where(s <= 1.0, fall, 0.0)) * (s >= 0.0)


def sigma_1(s: np.ndarray | float) -> np.ndarray:
    """σ₁(s) = s / sqrt(1 + s²)."""
    s = np.asarray(s, dtype=float)
    return s / np.sqrt(1.0 + s * s)


def phi_alpha(s: np.ndarray, a: float, b: float, h: float, r_alpha: float,
              d_alpha: np.ndarray | float) -> np.ndarray:
    """Robot–robot action φ_α(s) = ½ ρ_h(s/r_α) [(a+b) σ₁(s − d_α + e) + (a − b)].

    s and d_alpha are σ-norms (d_alpha may be one per pair, for formation templates);
    r_α = ‖c‖_σ. Negative below d_α, positive above, zero beyond r_α.
    """
    e = abs(a - b) / np.sqrt(4.0 * a * b)
    return 0.5 * rho_h(s / r_alpha, h) * ((a + b) * sigma_1(s - d_alpha + e) + (a - b))


def phi_beta(s: np.ndarray, h: float, d_beta: float) -> np.ndarray:
    """Robot–obstacle action φ_β(s) = ρ_h(s/d_β)(σ₁(s − d_β) − 1) (eq. 13): never positive."""
    return rho_h(s / d_beta, h) * (sigma_1(s - d_beta) - 1.0)

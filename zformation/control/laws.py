"""The two control laws of the paper on the offset points p_i (SPEC §4).

    law (18), "individual":  u_i = u_i^α + c₁^β r_i + u_i^γ
    law (20), "consensus":   u_i = u_i^α + c₁^β (r_i + Σ_{j∈N_i^α} r_j) + u_i^γ

Everything here is vectorised over robots and works on *directed edges* (i, j) of the
neighbour graph (1): the batch simulation passes every robot and every edge, a robot
process passes itself (row 0) and what its neighbours shared, through ``robot_velocity``.
Positions are (N, 2); edges are two index arrays (E,) with i sorted ascending, as
``control/pairs.py`` finds them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from zformation.control.sigma import (
    phi_alpha,
    phi_beta,
    sigma_norm_and_gradient,
    sigma_norm_of_distance,
)

AVOIDANCE_LAWS = ("individual", "consensus")


@dataclass(frozen=True)
class LawParams:
    """Gains and distances of the laws (Table I names; SPEC §5)."""

    avoidance: str
    a: float
    b: float
    h: float
    epsilon: float
    kp: float
    ki: float
    c1_beta: float
    c1_gamma: float
    d: float
    d_obstacle: float
    interaction_range: float
    sat_min: float
    sat_max: float

    @cached_property
    def r_alpha(self) -> float:
        """r_α = ‖c‖_σ."""
        return float(sigma_norm_of_distance(self.interaction_range, self.epsilon))

    @cached_property
    def d_alpha(self) -> float:
        """d_α = ‖d‖_σ."""
        return float(sigma_norm_of_distance(self.d, self.epsilon))

    @cached_property
    def d_beta(self) -> float:
        """d_β = ‖d′‖_σ."""
        return float(sigma_norm_of_distance(self.d_obstacle, self.epsilon))


def _sum_per_robot(i_idx: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Σ over the edges leaving each robot: values (E, 2) -> (N, 2), added in edge order
    (as ``np.add.at`` would, bit for bit, at a fraction of its cost on many edges)."""
    out = np.empty((n, 2))
    out[:, 0] = np.bincount(i_idx, values[:, 0], n)
    out[:, 1] = np.bincount(i_idx, values[:, 1], n)
    return out


def alpha_sum(p: np.ndarray, i_idx: np.ndarray, j_idx: np.ndarray, params: LawParams,
              d_alpha: np.ndarray | float | None = None) -> np.ndarray:
    """Σ_{j∈N_i^α} φ_α(‖p_j − p_i‖_σ) n_ij, n_ij = σ_ε(p_j − p_i): (N, 2).

    d_alpha: ‖d_ij‖_σ per edge (formation templates), or None for the paper's single d.
    """
    z = p[j_idx] - p[i_idx]
    s, n_ij = sigma_norm_and_gradient(z, params.epsilon)
    phi = phi_alpha(s, params.a, params.b, params.h, params.r_alpha,
                    params.d_alpha if d_alpha is None else d_alpha)
    return _sum_per_robot(i_idx, phi[:, None] * n_ij, len(p))


def obstacle_push(p: np.ndarray, closest: np.ndarray, valid: np.ndarray,
                  params: LawParams) -> np.ndarray:
    """r_i = Σ_{k∈N_i^β} φ_β(‖p̂_{i,k} − p_i‖_σ) n̂_{i,k}: p (N, 2), closest (N, K, 2) -> (N, 2).

    valid (N, K) marks the obstacles robot i knows of; N_i^β keeps those nearer than d′.
    """
    if closest.shape[1] == 0:
        return np.zeros_like(p)
    z = closest - p[:, None, :]
    zx, zy = z[..., 0], z[..., 1]
    rows, cols = np.nonzero(valid & (zx * zx + zy * zy < params.d_obstacle**2))
    if not len(rows):  # N_i^β empty for all: the sums below would be exactly zero
        return np.zeros_like(p)
    z = z[rows, cols]  # the pairs of N_i^β only: a large fleet has few near an obstacle
    s, n_ik = sigma_norm_and_gradient(z, params.epsilon)
    return _sum_per_robot(rows, phi_beta(s, params.h, params.d_beta)[:, None] * n_ik, len(p))


def navigation(p: np.ndarray, goal: np.ndarray, params: LawParams) -> np.ndarray:
    """u_i^γ = −sat(c₁^γ (p_i − p_r)), sat clamping each component (eq. 19)."""
    return -np.minimum(np.maximum(params.c1_gamma * (p - goal), params.sat_min), params.sat_max)


def control_update(p: np.ndarray, integral: np.ndarray, push: np.ndarray,
                   i_idx: np.ndarray, j_idx: np.ndarray, goal: np.ndarray, params: LawParams,
                   dt: float, d_alpha: np.ndarray | float | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """One control step of law (18) or (20) for every row of p.

    p (N, 2) offset points, integral (N, 2) the I_i, push (N, 2) the r_i, edges (i, j).
    Returns (u, new_integral): I_i += (Σ_j φ_α n_ij) Δt, then u_i of SPEC §4.
    """
    alpha = alpha_sum(p, i_idx, j_idx, params, d_alpha)
    new_integral = integral + alpha * dt
    avoid = push
    if params.avoidance == "consensus":
        avoid = push + _sum_per_robot(i_idx, push[j_idx], len(p))
    u = (params.kp * alpha + params.ki * new_integral + params.c1_beta * avoid
         + navigation(p, goal, params))
    return u, new_integral


def robot_velocity(own_p: np.ndarray, own_integral: np.ndarray, own_push: np.ndarray,
                   neighbour_p: np.ndarray, neighbour_push: np.ndarray, goal: np.ndarray,
                   params: LawParams, dt: float,
                   neighbour_d_alpha: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Robot i's u_i and new I_i from its local view: its own state and what others shared.

    own_* are (2,); neighbour_p and neighbour_push (M, 2) for every robot heard from
    (the interaction range selects N_i^α here); neighbour_d_alpha (M,) per template pair.
    The same ``control_update`` as the batch simulation, on a one-robot graph.
    """
    m = len(neighbour_p)
    p, push, integral = np.empty((m + 1, 2)), np.empty((m + 1, 2)), np.zeros((m + 1, 2))
    p[0], p[1:], push[0], push[1:] = own_p, neighbour_p, own_push, neighbour_push
    integral[0] = own_integral
    gap = p[1:] - p[0]
    j_idx = np.flatnonzero(np.add.reduce(gap * gap, axis=-1) < params.interaction_range**2) + 1
    i_idx = np.zeros_like(j_idx)
    d_alpha = None if neighbour_d_alpha is None else np.asarray(neighbour_d_alpha)[j_idx - 1]
    u, new_integral = control_update(p, integral, push, i_idx, j_idx, goal, params, dt, d_alpha)
    return u[0], new_integral[0]

"""Formation templates (beyond the paper, SPEC §6): a desired distance d_ij per pair.

A template is one offset o_i per robot (ascending id order); pair (i, j) then wants
d_ij = ‖o_i − o_j‖, and φ_α uses d_α,ij = ‖d_ij‖_σ instead of the single ‖d‖_σ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from zformation.control.sigma import sigma_norm_of_distance
from zformation.errors import ConfigError

SHAPES = ("square", "line", "wedge", "circle", "grid", "hexagon")


@dataclass(frozen=True)
class FormationConfig:
    """``[formation]``: a named template with its spacing, or one offset per robot."""

    shape: str | None = None
    spacing: float = 2.0
    offsets: tuple[tuple[float, float], ...] = ()

    @property
    def is_template(self) -> bool:
        """False for the paper's law: one distance d for every pair."""
        return self.shape is not None or bool(self.offsets)


def template_offsets(shape: str, n: int, spacing: float) -> np.ndarray:
    """Offsets (n, 2) of a named template; `spacing` is the distance between neighbours."""
    k = np.arange(n)
    if shape == "square":
        if n != 4:
            raise ConfigError("formation.shape", f"square needs 4 robots, the fleet has {n}")
        return spacing * np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    if shape == "line":
        return np.stack([spacing * k, np.zeros(n)], axis=-1)
    if shape == "wedge":
        # apex first, then alternating left and right arms, each arm 45° behind the apex
        rank = (k + 1) // 2
        side = np.where(k % 2 == 1, 1.0, -1.0)
        step = spacing / math.sqrt(2.0)
        return np.stack([-step * rank, side * step * rank], axis=-1) * (k > 0)[:, None]
    if shape == "circle":
        if n < 2:
            return np.zeros((n, 2))
        radius = spacing / (2.0 * math.sin(math.pi / n))
        angle = 2.0 * math.pi * k / n
        return radius * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    if shape == "grid":
        cols = math.ceil(math.sqrt(n))
        return spacing * np.stack([k % cols, k // cols], axis=-1).astype(float)
    if shape == "hexagon":
        return spacing * _hex_lattice(n)
    raise ConfigError("formation.shape", f"unknown shape {shape!r}")


def _hex_lattice(n: int) -> np.ndarray:
    """The n points of a triangular lattice (unit spacing) nearest the origin, ring by ring."""
    points = [(0.0, 0.0)]
    ring = 1
    while len(points) < n:
        corners = [(ring * math.cos(math.pi / 3 * c), ring * math.sin(math.pi / 3 * c))
                   for c in range(7)]
        for c in range(6):
            (x0, y0), (x1, y1) = corners[c], corners[c + 1]
            points.extend((x0 + (x1 - x0) * s / ring, y0 + (y1 - y0) * s / ring)
                          for s in range(ring))
        ring += 1
    return np.array(points[:n])


def offsets_for(formation: FormationConfig, n: int) -> np.ndarray | None:
    """The template offsets (n, 2) for a fleet of n, or None for the paper's single d."""
    if formation.offsets:
        return np.array(formation.offsets, dtype=float)
    if formation.shape is not None:
        return template_offsets(formation.shape, n, formation.spacing)
    return None


def desired_distances(formation: FormationConfig, n: int, d: float) -> np.ndarray:
    """d*_ij (n, n) in ascending id order: template distances, or d everywhere off-diagonal."""
    offsets = offsets_for(formation, n)
    if offsets is None:
        return d * (1.0 - np.eye(n))
    return np.linalg.norm(offsets[:, None, :] - offsets[None, :, :], axis=-1)


def desired_sigma_distances(formation: FormationConfig, n: int, d: float, epsilon: float
                            ) -> np.ndarray | None:
    """‖d_ij‖_σ (n, n) for a template, None without one (φ_α then uses ‖d‖_σ)."""
    if not formation.is_template:
        return None
    return sigma_norm_of_distance(desired_distances(formation, n, d), epsilon)


def validate_template(formation: FormationConfig, ids: tuple[int, ...], robot_radius: float,
                      interaction_range: float) -> None:
    """One offset per robot, no two closer than two radii, held edges within range c."""
    n = len(ids)
    offsets = offsets_for(formation, n)
    if offsets is None or len(offsets) != n:
        raise ConfigError("formation.offsets", f"needs one offset per robot ({n}), "
                                               f"got {0 if offsets is None else len(offsets)}")
    dist = desired_distances(formation, n, 0.0) + np.diag(np.full(n, np.inf))
    if n > 1 and dist.min() < 2.0 * robot_radius:
        i, j = np.unravel_index(np.argmin(dist), dist.shape)
        key = "formation.offsets" if formation.offsets else "formation.spacing"
        raise ConfigError(key, f"template places robots {ids[i]} and {ids[j]} "
                               f"{dist.min():.3g} m apart, closer than two robot radii "
                               f"({2.0 * robot_radius:g} m, world.robot_radius)")
    held = dist < interaction_range
    if n > 1 and not _connected(held):
        needed = next(d for d in np.unique(dist[np.isfinite(dist)]) if _connected(dist <= d))
        raise ConfigError("control.interaction_range",
                          f"{interaction_range:g} m does not cover the "
                          f"template's edges: the graph of pairs closer than it is split "
                          f"(it needs more than {needed:.3g} m, and pairs meant to be held "
                          f"well inside it: φ_α fades out towards c)")


def _connected(adjacency: np.ndarray) -> bool:
    seen = np.zeros(len(adjacency), dtype=bool)
    stack = [0]
    while stack:
        i = stack.pop()
        if not seen[i]:
            seen[i] = True
            stack.extend(np.flatnonzero(adjacency[i] & ~seen))
    return bool(seen.all())

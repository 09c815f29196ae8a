"""Pairs of points closer than a distance: the neighbour graph N_i^α of eq. (1), and the
close pairs that collision checks, metrics and the viewer follow.

Both come from one rule, ‖p_j − p_i‖ < distance: a dense (N, N) comparison for small sets,
a k-d tree (O(N log N)) above ``DENSE_NEIGHBOUR_LIMIT`` points, with the same result.
"""

from __future__ import annotations

import numpy as np

DENSE_NEIGHBOUR_LIMIT = 96  # above this many points, the search uses a k-d tree


def _close_matrix(points: np.ndarray, distance: float) -> np.ndarray:
    """(N, N) booleans: ‖p_j − p_i‖ < distance (the diagonal included)."""
    delta = points[None, :, :] - points[:, None, :]
    return np.einsum("ijk,ijk->ij", delta, delta) < distance**2


def _tree_pairs(points: np.ndarray, distance: float) -> np.ndarray:
    """Pairs (P, 2), i < j, closer than `distance`, in no order (a k-d tree's)."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(distance, output_type="ndarray").reshape(-1, 2)
    x, y = points[:, 0], points[:, 1]
    dx, dy = x[pairs[:, 1]] - x[pairs[:, 0]], y[pairs[:, 1]] - y[pairs[:, 0]]
    return pairs[np.sqrt(dx * dx + dy * dy) < distance]  # np.linalg.norm's, bit for bit


def close_pairs(points: np.ndarray, distance: float) -> np.ndarray:
    """Pairs (P, 2), i < j, of points (N, 2) closer than `distance`, in ascending (i, j)
    order."""
    if len(points) <= DENSE_NEIGHBOUR_LIMIT:
        return np.argwhere(np.triu(_close_matrix(points, distance), 1))
    n = len(points)
    pairs = _tree_pairs(points, distance)
    key = np.sort(pairs[:, 0] * n + pairs[:, 1])  # i < j < n: keys in (i, j) order
    return np.stack([key // n, key % n], axis=1)


def neighbour_edges(p: np.ndarray, interaction_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Directed edges (i, j), j ∈ N_i^α = {j ≠ i : ‖p_j − p_i‖ < c} (eq. 1), as two index
    arrays (E,) in ascending (i, j) order."""
    n = len(p)
    if n <= DENSE_NEIGHBOUR_LIMIT:
        mask = _close_matrix(p, interaction_range)
        np.fill_diagonal(mask, False)
        i_idx, j_idx = np.nonzero(mask)
        return i_idx, j_idx
    pairs = _tree_pairs(p, interaction_range)
    i, j = pairs[:, 0], pairs[:, 1]
    key = np.sort(np.concatenate([i * n + j, j * n + i]))  # unique keys in (i, j) order
    return key // n, key % n

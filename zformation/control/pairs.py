"""Pairs of points closer than a distance: the neighbour graph N_i^α of eq. (1), and the
close pairs that collision checks, metrics and the viewer follow.

Both come from one rule, ‖p_j − p_i‖ < distance: a dense (N, N) comparison for small sets,
above ``DENSE_NEIGHBOUR_LIMIT`` points a grid of cells (O(N) for a fleet spread out), with
the same result.
"""

from __future__ import annotations

import numpy as np

DENSE_NEIGHBOUR_LIMIT = 96  # above this many points, the search uses a grid of cells
# a cell and the four neighbours after it (of eight): each pair of cells is looked at once
FORWARD = ((0, 0), (1, -1), (1, 0), (1, 1), (0, 1))
CELLS_MAX = 2**40  # cells of a grid, beyond which its keys are no longer exact: a k-d tree
REACH_CELLS = 1e6  # cells from the origin within which a point's cell is its own, not its
# neighbour's, despite rounding (the side's margin of 1e-9 against a rounding of 1e-16)


def _close_matrix(points: np.ndarray, distance: float) -> np.ndarray:
    """(N, N) booleans: ‖p_j − p_i‖ < distance (the diagonal included)."""
    delta = points[None, :, :] - points[:, None, :]
    return np.einsum("ijk,ijk->ij", delta, delta) < distance**2


def grid_candidates(points: np.ndarray, distance: float,
                    group: np.ndarray | None = None) -> np.ndarray | None:
    """Pairs (P, 2) of distinct points (of one `group`, if given) in one cell or two
    adjacent cells of a grid of side just above `distance`: every pair closer than that is
    among them (and more), in no order. None when the grid would be too large to key."""
    side = distance * (1.0 + 1e-9)  # a pair closer than `distance` is at most a cell apart
    if not np.isfinite(points).all() or not np.abs(points).max() < REACH_CELLS * side:
        return None
    cell = np.floor(points / side)
    cell -= cell.min(axis=0)
    width = cell[:, 1].max() + 3.0  # a margin of one cell on each side of the columns
    cells = (cell[:, 0].max() + 3.0) * width * (1.0 if group is None else group.max() + 1.0)
    if cells > CELLS_MAX:
        return None
    key = ((cell[:, 0] + 1.0) * width + cell[:, 1] + 1.0).astype(np.int64)
    if group is not None:
        key += group.astype(np.int64) * int((cell[:, 0].max() + 3.0) * width)
    order = np.argsort(key, kind="stable")
    ordered = key[order]
    found = []
    for dx, dy in FORWARD:
        target = key + int(dx * width + dy)
        low = np.searchsorted(ordered, target, "left")
        count = np.searchsorted(ordered, target, "right") - low
        first = np.repeat(np.arange(len(points)), count)
        start = np.repeat(low - np.cumsum(count) + count, count)
        second = order[start + np.arange(len(first))]
        keep = first < second if (dx, dy) == (0, 0) else slice(None)
        found.append(np.stack([first[keep], second[keep]], axis=1))
    return np.concatenate(found)


def _tree_pairs(points: np.ndarray, distance: float) -> np.ndarray:
    """Pairs (P, 2), i < j, closer than `distance`, in no order: from a grid of cells (a
    k-d tree's where the grid would be too large)."""
    pairs = grid_candidates(points, distance)
    if pairs is None:
        from scipy.spatial import cKDTree

        pairs = cKDTree(points).query_pairs(distance, output_type="ndarray").reshape(-1, 2)
    else:
        pairs = np.sort(pairs, axis=1)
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

"""Obstacles as β-agents (SPEC §3): circles, segments (walls) and polygons, with closest points.

Positions are arrays of shape (N, 2). For robot i and obstacle k, the closest point
p̂_{i,k} is the point of obstacle k's boundary nearest to p_i.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

CENTRE_TOLERANCE = 1e-150  # m: nearer a circle's centre, a point takes the direction +x


@dataclass(frozen=True)
class Circle:
    center: tuple[float, float]
    radius: float

    def to_dict(self) -> dict:
        return {"type": "circle", "center": list(self.center), "radius": self.radius}


@dataclass(frozen=True)
class Segment:
    start: tuple[float, float]
    end: tuple[float, float]

    def to_dict(self) -> dict:
        return {"type": "segment", "start": list(self.start), "end": list(self.end)}


@dataclass(frozen=True)
class Polygon:
    vertices: tuple[tuple[float, float], ...]

    def to_dict(self) -> dict:
        return {"type": "polygon", "vertices": [list(v) for v in self.vertices]}


Obstacle = Circle | Segment | Polygon


def point(xy: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """(x, y) as two floats."""
    x, y = xy
    return float(x), float(y)


def obstacle_from_dict(d: dict) -> Obstacle:
    """Inverse of ``to_dict``; the input is assumed validated (config or wire decoding)."""
    kind = d["type"]
    if kind == "circle":
        return Circle(point(d["center"]), float(d["radius"]))
    if kind == "segment":
        return Segment(point(d["start"]), point(d["end"]))
    if kind == "polygon":
        return Polygon(tuple(point(v) for v in d["vertices"]))
    raise ValueError(f"unknown obstacle type {kind!r}")


def closest_point_on_segments(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Closest points of segments [a_s, b_s] to points p: p (N, 2), a and b (S, 2) -> (N, S, 2)."""
    ab = b - a
    length2 = np.einsum("sk,sk->s", ab, ab)
    safe = np.where(length2 > 0.0, length2, 1.0)
    t = np.einsum("nsk,sk->ns", p[:, None, :] - a[None, :, :], ab) / safe
    t = np.clip(np.where(length2 > 0.0, t, 0.0), 0.0, 1.0)
    return a[None, :, :] + t[..., None] * ab[None, :, :]


def closest_point_on_circles(p: np.ndarray, center: np.ndarray, radius: np.ndarray,
                             paired: bool = False) -> np.ndarray:
    """y + R (p − y)/‖p − y‖ for circles (C,) and points (N, 2) -> (N, C, 2); with `paired`,
    point m and circle m only (N = C) -> (N, 2).

    A point at the centre takes the direction +x, so the result is always defined; so does
    one within 1e-150 of it, whose squared offsets would underflow to subnormals and give
    ‖p − y‖ too coarse for a unit vector (off by 2e-7 at 1e-159).
    """
    if not paired:
        p, center, radius = p[:, None, :], center[None, :, :], radius[None, :]
    dx, dy = p[..., 0] - center[..., 0], p[..., 1] - center[..., 1]
    norm = np.sqrt(dx * dx + dy * dy)  # np.linalg.norm's value, without its reduction
    away = norm > CENTRE_TOLERANCE
    safe = np.where(away, norm, 1.0)
    out = np.empty(dx.shape + (2,))
    out[..., 0] = center[..., 0] + radius * np.where(away, dx / safe, 1.0)
    out[..., 1] = center[..., 1] + radius * np.where(away, dy / safe, 0.0)
    return out


def norms(z: np.ndarray) -> np.ndarray:
    """‖z‖ of vectors z (..., 2) over the last axis: np.linalg.norm's value, bit for bit,
    without its reduction over an axis of two (some ten times slower on many vectors)."""
    x, y = z[..., 0], z[..., 1]
    return np.sqrt(x * x + y * y)


def _distances(p: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """‖p_i − c_k‖ for points (N, 2) and centres (K, 2) -> (N, K): np.linalg.norm's value,
    bit for bit, without its reduction over an axis of two."""
    dx = np.subtract.outer(np.ascontiguousarray(p[:, 0]), centres[:, 0])
    dy = np.subtract.outer(np.ascontiguousarray(p[:, 1]), centres[:, 1])
    dx *= dx  # in place: a large fleet's (N, K) temporaries cost more than the arithmetic
    dy *= dy
    dx += dy
    return np.sqrt(dx, out=dx)


def _point_in_polygon(p: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Even–odd rule: (N, 2) points, (V, 2) vertices -> (N,) bool."""
    x, y = p[:, 0:1], p[:, 1:2]
    x0, y0 = vertices[:, 0], vertices[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return np.count_nonzero(crosses & (x < x_at), axis=1) % 2 == 1


PRUNE_ABOVE = 4096  # robot–obstacle pairs above which far pairs are skipped
FAR = 1e6  # m: where a pruned pair's closest point is put


class ObstacleSet:
    """A fixed list of obstacles packed into arrays for vectorised closest points."""

    def __init__(self, obstacles: tuple[Obstacle, ...] | list[Obstacle]):
        self.obstacles = tuple(obstacles)
        circles = [(k, o) for k, o in enumerate(self.obstacles) if isinstance(o, Circle)]
        self._circle_index = np.array([k for k, _ in circles], dtype=np.intp)
        self._circle_center = np.array([o.center for _, o in circles], dtype=float).reshape(-1, 2)
        self._circle_radius = np.array([o.radius for _, o in circles], dtype=float)
        self._other_index = [k for k, o in enumerate(self.obstacles) if not isinstance(o, Circle)]
        starts, ends, owner = [], [], []
        self._polygons: list[tuple[int, np.ndarray]] = []
        for k, o in enumerate(self.obstacles):
            if isinstance(o, Segment):
                starts.append(o.start)
                ends.append(o.end)
                owner.append(k)
            elif isinstance(o, Polygon):
                v = np.array(o.vertices, dtype=float)
                starts.extend(v)
                ends.extend(np.roll(v, -1, axis=0))
                owner.extend([k] * len(v))
                self._polygons.append((k, v))
        self._seg_start = np.array(starts, dtype=float).reshape(-1, 2)
        self._seg_end = np.array(ends, dtype=float).reshape(-1, 2)
        self._seg_owner = np.array(owner, dtype=np.intp)
        self._gap_cache: tuple[bytes, tuple[int, ...], np.ndarray] | None = None  # _bound_gap

    def __len__(self) -> int:
        return len(self.obstacles)

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """A bounding circle (centre, radius) per obstacle, for pruning far pairs."""
        if not hasattr(self, "_bound_cache"):
            centres, radii = [], []
            for o in self.obstacles:
                if isinstance(o, Circle):
                    centres.append(o.center)
                    radii.append(o.radius)
                else:
                    v = np.array([o.start, o.end] if isinstance(o, Segment) else o.vertices)
                    c = v.mean(axis=0)
                    centres.append(c)
                    radii.append(float(np.max(np.linalg.norm(v - c, axis=1))))
            self._bound_cache = (np.array(centres).reshape(-1, 2), np.array(radii))
        return self._bound_cache

    def _single(self, k: int) -> ObstacleSet:
        if not hasattr(self, "_singles"):
            self._singles = [ObstacleSet([o]) for o in self.obstacles]
        return self._singles[k]

    def closest_points(self, p: np.ndarray, within: float | None = None) -> np.ndarray:
        """p̂_{i,k} for points p (N, 2) -> (N, K, 2).

        With `within`, pairs whose obstacle is surely farther than that from p_i get a
        point FAR away instead (same answer for any test `distance < within`, less work
        for large fleets).
        """
        n, k = len(p), len(self.obstacles)
        if within is not None and n * k > PRUNE_ABOVE:
            gap = self._bound_gap(p)
            out = np.repeat(p[:, None, :] + np.array([FAR, 0.0]), k, axis=1)
            rows, cols = np.nonzero(gap[:, self._circle_index] < within)
            if len(rows):  # circles, all candidate pairs at once
                circle = self._circle_index[cols]
                out[rows, circle] = closest_point_on_circles(
                    p[rows], self._circle_center[cols], self._circle_radius[cols],
                    paired=True)
            for col in self._other_index:
                rows = np.flatnonzero(gap[:, col] < within)
                if len(rows):
                    out[rows, col] = self._single(col).closest_points(p[rows])[:, 0]
            return out
        if len(self._circle_index) == k:  # circles only
            return closest_point_on_circles(p, self._circle_center, self._circle_radius)
        out = np.zeros((n, k, 2))
        if len(self._circle_index):
            out[:, self._circle_index] = closest_point_on_circles(
                p, self._circle_center, self._circle_radius)
        if len(self._seg_owner):
            q = closest_point_on_segments(p, self._seg_start, self._seg_end)
            dist2 = np.sum((q - p[:, None, :]) ** 2, axis=-1)
            for owner in np.unique(self._seg_owner):
                cols = np.flatnonzero(self._seg_owner == owner)
                best = cols[np.argmin(dist2[:, cols], axis=1)]
                out[:, owner] = q[np.arange(n), best]
        return out

    def inside(self, p: np.ndarray) -> np.ndarray:
        """(N, K) bool: point p_i lies strictly inside obstacle k (circles and polygons)."""
        res = np.zeros((len(p), len(self.obstacles)), dtype=bool)
        if len(self._circle_index):
            dist = _distances(p, self._circle_center)
            res[:, self._circle_index] = dist < self._circle_radius[None, :]
        for k, v in self._polygons:
            res[:, k] = _point_in_polygon(p, v)
        return res

    def surely_beyond(self, p: np.ndarray, distance: float) -> bool:
        """Every point p_i (N, 2) is farther than `distance` from every obstacle, by the
        obstacles' bounding circles (a cheap test; False says nothing)."""
        return bool(len(self.obstacles)) and bool(np.all(self._bound_gap(p) > distance))

    def near_rows(self, p: np.ndarray, distance: float) -> np.ndarray:
        """The rows i of points p (N, 2) that may be within `distance` of an obstacle (by
        the bounding circles; the others surely are not)."""
        if not len(self.obstacles):
            return np.zeros(0, dtype=np.intp)
        return np.flatnonzero((self._bound_gap(p) <= distance).any(axis=1))

    def closer_than(self, p: np.ndarray, distance: float) -> np.ndarray:
        """(N, K) bool: ``clearance(p, distance) < distance``, the same booleans, with the
        exact clearances of only the points whose bounding gaps come within it."""
        if len(p) * len(self.obstacles) > PRUNE_ABOVE:
            return self.clearance(p, distance) < distance
        out = np.zeros((len(p), len(self.obstacles)), dtype=bool)
        rows = self.near_rows(p, distance + 1e-9)  # bounding gaps are never farther
        if len(rows):
            out[rows] = self.clearance(p[rows]) < distance
        return out

    def _bound_gap(self, p: np.ndarray) -> np.ndarray:
        """(N, K) distance from p_i to obstacle k's bounding circle (exact for circles)."""
        key = p.tobytes()  # the world asks twice a tick of the same truth (sense, collisions)
        cached = self._gap_cache
        if cached is not None and cached[0] == key and cached[1] == p.shape:
            return cached[2]
        centres, radii = self._bounds()
        gap = _distances(p, centres)
        gap -= radii[None, :]
        gap.flags.writeable = False  # shared by the callers of the same points
        self._gap_cache = (key, p.shape, gap)
        return gap

    def clearance(self, p: np.ndarray, within: float | None = None) -> np.ndarray:
        """(N, K) signed distance from p_i to obstacle k's boundary: negative inside.

        With `within`, pairs farther than that may report any distance ≥ `within`.
        """
        if within is not None and len(p) * len(self.obstacles) > PRUNE_ABOVE:
            out = self._bound_gap(p)  # a circle's signed clearance is |p − c| − R
            if self._other_index:
                out = out.copy()
            for col in self._other_index:
                rows = np.flatnonzero(out[:, col] < within)
                if len(rows):
                    out[rows, col] = self._single(col).clearance(p[rows])[:, 0]
            return out
        closest = self.closest_points(p, within)
        dx, dy = closest[..., 0] - p[:, 0, None], closest[..., 1] - p[:, 1, None]
        dist = np.sqrt(dx * dx + dy * dy)  # np.linalg.norm's value, without its reduction
        return np.where(self.inside(p), -dist, dist)

"""Obstacles from a laser scan (sensor_msgs/LaserScan) in the shared map frame.

The returns in range become points; consecutive points (in beam order, around the seam when
the scan covers the full circle) closer than a jump form a cluster. An arc becomes a Circle
(Kasa's algebraic least-squares fit), anything else Segments (split and merge), and a cluster
of very few points a small Circle, so that a thin pole is still avoided, unless the other
clusters' obstacles already cover its points.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np

from zformation.control.geometry import (
    Circle,
    Obstacle,
    ObstacleSet,
    Segment,
    closest_point_on_segments,
    point,
)

SPLIT_TOLERANCE = 0.05  # m: a point farther than this from its segment splits it
CIRCLE_TOLERANCE = 0.02  # m: the largest RMS residual of a circle fit taken as an arc
MAX_CIRCLE_RADIUS = 3.0  # m: a larger fit is a wall
MIN_ARC_POINTS = 5  # a circle fit (three parameters) needs a few points to spare
SMALL_RADIUS = 0.05  # m: the circle a cluster of too few points becomes


def obstacles_from_scan(pose: np.ndarray, angles: np.ndarray, ranges: np.ndarray, *,
                        range_min: float, range_max: float, sensor_range: float,
                        exclude: np.ndarray | None = None, exclude_radius: float = 0.0,
                        jump: float = 0.3, min_points: int = 3) -> tuple[Obstacle, ...]:
    """The obstacles a scan from pose (x, y, θ) shows, the scanner at the robot's centre.

    Returns in [range_min, min(range_max, sensor_range)] count; points within exclude_radius
    of an `exclude` centre (M, 2) — the other robots, which the scan sees too — are dropped,
    so exclude_radius should be their radius plus a margin for range noise. A gap over
    `jump` (m) between consecutive points ends a cluster; one of fewer than `min_points`
    points is a Circle of SMALL_RADIUS at its mean, unless the obstacles of the larger
    clusters already cover it.
    """
    pose = np.asarray(pose, dtype=float)
    ranges = np.asarray(ranges, dtype=float)
    angles = np.asarray(angles, dtype=float)
    beam = np.flatnonzero(np.isfinite(ranges) & (ranges >= range_min)
                          & (ranges <= min(range_max, sensor_range)))
    heading = pose[2] + angles[beam]
    points = pose[:2] + ranges[beam, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    if exclude is not None and len(exclude):
        centres = np.asarray(exclude, dtype=float).reshape(-1, 2)
        gap = np.linalg.norm(points[:, None, :] - centres[None], axis=-1)
        far = np.all(gap > exclude_radius, axis=1)
        points, beam = points[far], beam[far]
    wraps = len(beam) > 1 and _covers_full_circle(angles)
    clusters = _clusters(points, beam, len(angles), jump, wraps)
    out: list[Obstacle] = []
    for cluster in clusters:
        if len(cluster) >= min_points:
            arc = _arc(cluster, pose[:2])
            out.extend([arc] if arc is not None else _segments(cluster))
    small = [c for c in clusters if len(c) < min_points]
    return tuple(out) + tuple(Circle(point(c.mean(axis=0)), SMALL_RADIUS)
                              for c in _uncovered(small, out))


def _uncovered(clusters: list[np.ndarray], found: list[Obstacle]) -> list[np.ndarray]:
    """The clusters not lying wholly within SPLIT_TOLERANCE of the obstacles found (such as
    the lone return a circle's grazing edge gives past a jump)."""
    if not clusters or not found:
        return clusters
    p = np.concatenate(clusters)
    gap = np.linalg.norm(ObstacleSet(found).closest_points(p) - p[:, None], axis=-1)
    near = np.split(np.min(gap, axis=1) <= SPLIT_TOLERANCE,
                    np.cumsum([len(c) for c in clusters[:-1]]))
    return [c for c, covered in zip(clusters, near, strict=True) if not np.all(covered)]


def _covers_full_circle(angles: np.ndarray) -> bool:
    """The beam after the last would be the first again (within half a beam)."""
    step = abs(angles[1] - angles[0])
    return abs(angles[-1] - angles[0]) + step >= 2.0 * np.pi - step / 2.0


def _clusters(points: np.ndarray, beam: np.ndarray, beams: int, jump: float,
              wraps: bool) -> list[np.ndarray]:
    """Runs of points (P, 2) of beam indices `beam` whose consecutive gaps are at most `jump`.

    With `wraps`, the run across the seam is one cluster: the points are rotated to start
    after a gap over `jump`, or, if there is none, after the widest angular gap.
    """
    if wraps:
        gaps = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
        over = np.flatnonzero(gaps > jump)
        start = over[-1] + 1 if len(over) else np.argmax((np.roll(beam, -1) - beam) % beams) + 1
        points = np.roll(points, -start, axis=0)
    ends = np.flatnonzero(np.linalg.norm(np.diff(points, axis=0), axis=1) > jump) + 1
    return [c for c in np.split(points, ends) if len(c)]


def _arc(points: np.ndarray, origin: np.ndarray) -> Circle | None:
    """Kasa's circle fit of the points, if they lie on an arc seen from outside: a small
    residual and much smaller than a line's, a plausible radius, the centre beyond them."""
    if len(points) < MIN_ARC_POINTS:
        return None
    mean, sxx, sxy, syy = _scatter(points)
    q = points - mean
    det = sxx * syy - sxy * sxy
    if det <= 1e-12 * (sxx + syy) ** 2:  # collinear
        return None
    # x² + y² + D x + E y + F = 0 in least squares; centred, F = −mean(x² + y²) and D, E
    # solve the scatter matrix's 2 × 2 system
    z = np.einsum("nk,nk->n", q, q)
    bx, by = -float(q[:, 0] @ z), -float(q[:, 1] @ z)
    centre = np.array([-(bx * syy - by * sxy), -(by * sxx - bx * sxy)]) / (2.0 * det)
    radius = float(np.sqrt(centre @ centre + np.mean(z)))
    residual = float(np.sqrt(np.mean((np.linalg.norm(q - centre, axis=1) - radius) ** 2)))
    centre = centre + mean
    fits = (residual <= CIRCLE_TOLERANCE and radius <= MAX_CIRCLE_RADIUS
            and residual <= _line_residual(sxx, sxy, syy, len(points)) / 2.0)
    seen, to_centre = mean - origin, centre - origin
    from_outside = np.linalg.norm(to_centre) > radius and to_centre @ seen > seen @ seen
    return Circle(point(centre), radius) if fits and from_outside else None


def _scatter(points: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """The points' mean and their scatter matrix about it: Σx², Σxy, Σy² (centred)."""
    mean = points.mean(axis=0)
    x, y = (points - mean).T
    return mean, float(x @ x), float(x @ y), float(y @ y)


def _line_residual(sxx: float, sxy: float, syy: float, n: int) -> float:
    """The RMS distance of n points to their total least-squares line, from their scatter."""
    smallest = (sxx + syy) / 2.0 - np.hypot((sxx - syy) / 2.0, sxy)
    return float(np.sqrt(max(smallest, 0.0) / n))


def _line(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The total least-squares line of the points: a point on it and its unit direction."""
    mean, sxx, sxy, syy = _scatter(points)
    angle = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    return mean, np.array([np.cos(angle), np.sin(angle)])


def _segments(points: np.ndarray) -> list[Segment]:
    """Split and merge: the polyline through the points (P, 2), each piece a Segment along
    its points' line from the first point's projection to the last's."""
    corners = _merge(points, _split(points))
    out = []
    for i, j in pairwise(corners):
        mean, direction = _line(points[i:j + 1])
        start = mean + ((points[i] - mean) @ direction) * direction
        end = mean + ((points[j] - mean) @ direction) * direction
        out.append(Segment(point(start), point(end)))
    return out


def _split(points: np.ndarray) -> list[int]:
    """Corner indices, ends included: a piece is split at its point farthest from the chord
    between its ends while that point is over SPLIT_TOLERANCE from it."""
    corners = {0, len(points) - 1}
    pending = [(0, len(points) - 1)]
    while pending:
        i, j = pending.pop()
        if j - i < 2:
            continue
        inner = points[i + 1:j]
        chord = closest_point_on_segments(inner, points[i:i + 1], points[j:j + 1])[:, 0]
        distance = np.linalg.norm(inner - chord, axis=1)
        k = int(np.argmax(distance))
        if distance[k] > SPLIT_TOLERANCE:
            corners.add(i + 1 + k)
            pending += [(i, i + 1 + k), (i + 1 + k, j)]
    return sorted(corners)


def _merge(points: np.ndarray, corners: list[int]) -> list[int]:
    """Drop a corner where the points of its two pieces all lie within SPLIT_TOLERANCE of
    one fitted line (a split a noisy end point's chord caused)."""
    kept = [corners[0]]
    for corner, after in pairwise(corners[1:]):
        piece = points[kept[-1]:after + 1]
        mean, direction = _line(piece)
        q = piece - mean
        off_line = np.abs(q[:, 0] * direction[1] - q[:, 1] * direction[0])
        if np.max(off_line) > SPLIT_TOLERANCE:
            kept.append(corner)
    kept.append(corners[-1])
    return kept

"""A simulated 2-D laser scanner: the ranges of a sensor_msgs/LaserScan, as Gazebo's gpu_lidar
gives them.

Ranges follow REP 117: +inf where a beam has no return within range_max, -inf where its return
is closer than range_min. The scanner sits at the robot's centre, beam k at heading
θ + angles[k].
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from zformation.control.geometry import (
    Circle,
    Obstacle,
    ObstacleSet,
    Polygon,
    Segment,
    closest_point_on_segments,
)


@dataclass(frozen=True)
class LidarSpec:
    """The beams and range limits of a scan (angles in rad, ranges in m).

    angle_max None (the default) is the full circle without a duplicate beam:
    angle_min + 2π (1 − 1/beams), π − 2π/beams for the default angle_min.
    """

    beams: int = 360
    angle_min: float = -np.pi
    angle_max: float | None = None
    range_min: float = 0.1
    range_max: float = 10.0

    def __post_init__(self) -> None:
        if self.angle_max is None:
            full = self.angle_min + 2.0 * np.pi * (1.0 - 1.0 / self.beams)
            object.__setattr__(self, "angle_max", full)
        if self.beams < 2:
            raise ValueError(f"a scan needs at least 2 beams, not {self.beams}")
        if not 0.0 <= self.range_min < self.range_max:
            raise ValueError(f"need 0 ≤ range_min < range_max, not {self.range_min} and "
                             f"{self.range_max}")

    @property
    def angle_increment(self) -> float:
        """The angle between consecutive beams."""
        assert self.angle_max is not None  # set by __post_init__
        return (self.angle_max - self.angle_min) / (self.beams - 1)

    @property
    def angles(self) -> np.ndarray:
        """(beams,) beam angles in the scanner's frame, angle_min to angle_max."""
        return self.angle_min + self.angle_increment * np.arange(self.beams)


def scan_ranges(pose: np.ndarray | Sequence[float], spec: LidarSpec,
                obstacles: ObstacleSet | Sequence[Obstacle],
                others: np.ndarray | None = None, other_radius: float = 0.0,
                noise: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """(beams,) ranges seen from pose (x, y, θ): the nearest hit per beam among the obstacles
    (polygons by their edges) and the other robots, discs of other_radius at `others` (M, 2).

    With `noise`, hits get Gaussian noise of that std from `rng` before the range limits apply.
    """
    pose = np.asarray(pose, dtype=float)
    origin = pose[:2]
    heading = pose[2] + spec.angles
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    items = obstacles.obstacles if isinstance(obstacles, ObstacleSet) else tuple(obstacles)
    circles = [o for o in items if isinstance(o, Circle)]
    centres = np.array([o.center for o in circles], dtype=float).reshape(-1, 2)
    radii = np.array([o.radius for o in circles], dtype=float)
    if others is not None:
        others = np.asarray(others, dtype=float).reshape(-1, 2)
        centres = np.concatenate([centres, others])
        radii = np.concatenate([radii, np.full(len(others), float(other_radius))])
    starts, ends = _edges(items)
    hit = np.minimum(_circle_hits(origin, direction, centres, radii, spec.range_max),
                     _segment_hits(origin, direction, starts, ends, spec.range_max))
    if noise > 0.0:
        if rng is None:
            raise ValueError("range noise needs a random generator (rng)")
        finite = np.isfinite(hit)
        hit[finite] += rng.normal(0.0, noise, size=int(np.count_nonzero(finite)))
    return np.where(hit > spec.range_max, np.inf, np.where(hit < spec.range_min, -np.inf, hit))


def _edges(items: Sequence[Obstacle]) -> tuple[np.ndarray, np.ndarray]:
    """Segments and polygon edges as (S, 2) start and end points."""
    starts: list[tuple[float, float]] = []
    ends: list[tuple[float, float]] = []
    for o in items:
        if isinstance(o, Segment):
            starts.append(o.start)
            ends.append(o.end)
        elif isinstance(o, Polygon):
            starts.extend(o.vertices)
            ends.extend(o.vertices[1:] + o.vertices[:1])
    return (np.array(starts, dtype=float).reshape(-1, 2),
            np.array(ends, dtype=float).reshape(-1, 2))


def _circle_hits(origin: np.ndarray, direction: np.ndarray, centres: np.ndarray,
                 radii: np.ndarray, reach: float) -> np.ndarray:
    """(B,) distance along each unit direction (B, 2) to the nearest circle boundary, inf for
    none; circles wholly beyond `reach` are skipped. From inside a circle, its far side."""
    offset = origin - centres
    near = np.linalg.norm(offset, axis=1) - radii <= reach
    offset, radii = offset[near], radii[near]
    if len(radii) == 0:
        return np.full(len(direction), np.inf)
    b = direction @ offset.T  # (B, C): |o + t d − c|² = R²  ⇔  t² + 2 b t + c₀ = 0
    c0 = np.einsum("ck,ck->c", offset, offset) - radii ** 2
    disc = b ** 2 - c0
    root = np.sqrt(np.maximum(disc, 0.0))
    t = np.where(-b - root >= 0.0, -b - root, -b + root)
    return np.min(np.where((disc >= 0.0) & (t >= 0.0), t, np.inf), axis=1)


def _segment_hits(origin: np.ndarray, direction: np.ndarray, starts: np.ndarray,
                  ends: np.ndarray, reach: float) -> np.ndarray:
    """(B,) distance along each unit direction (B, 2) to the nearest segment, inf for none;
    segments wholly beyond `reach` are skipped, and a ray parallel to a segment misses it."""
    closest = closest_point_on_segments(origin[None], starts, ends)[0]
    near = np.linalg.norm(closest - origin, axis=1) <= reach
    starts, ends = starts[near], ends[near]
    if len(starts) == 0:
        return np.full(len(direction), np.inf)
    edge = ends - starts
    to_start = starts - origin  # o + t d = a + s e:  t = (w × e)/(d × e), s = (w × d)/(d × e)
    denom = np.outer(direction[:, 0], edge[:, 1]) - np.outer(direction[:, 1], edge[:, 0])
    safe = np.where(denom != 0.0, denom, 1.0)
    t = (to_start[:, 0] * edge[:, 1] - to_start[:, 1] * edge[:, 0]) / safe
    s = (np.outer(direction[:, 1], to_start[:, 0])
         - np.outer(direction[:, 0], to_start[:, 1])) / safe
    valid = (denom != 0.0) & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
    return np.min(np.where(valid, t, np.inf), axis=1)

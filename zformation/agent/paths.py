"""The planner's geometry: shortest paths for the barycentre round the grown known map.

A visibility graph on the vertices of the obstacles, each grown by the planner's
inflation, searched with a Dijkstra of our own (scipy's would add about 24 MiB to every
process that plans). Geometry is shapely's (buffer, union, intersects); ``planner.py``
loads this module with its first plan, so that a robot without a planner never loads it.
"""

from __future__ import annotations

import heapq
import math
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, Point
from shapely.geometry import Polygon as ShapelyPolygon
from shapely.ops import nearest_points, unary_union

from zformation.control.geometry import Circle, Obstacle, Segment

QUAD_SEGS = 4  # buffer arcs: 16 vertices per circle ...
CIRCUMSCRIBE = 1.0 / math.cos(math.pi / (4 * QUAD_SEGS))  # ... grown to lie outside it
GRAZE = 1e-3  # m: a path may touch the inflated map this deep (it runs along its edges)


def _shape(o: Obstacle, grow: float) -> Any:
    if isinstance(o, Circle):
        return Point(o.center).buffer((o.radius + grow) * CIRCUMSCRIBE, quad_segs=QUAD_SEGS)
    base = LineString([o.start, o.end]) if isinstance(o, Segment) else \
        ShapelyPolygon(o.vertices).buffer(0)
    return base.buffer(grow * CIRCUMSCRIBE, quad_segs=QUAD_SEGS)


def grown(obstacles: tuple[Obstacle, ...], grow: float) -> Any:
    """The union of the obstacles each grown by `grow` (polygons circumscribing arcs)."""
    return unary_union([_shape(o, grow) for o in obstacles])


def _vertices(region: Any) -> list[tuple[float, float]]:
    polygons = getattr(region, "geoms", [region])
    out = []
    for poly in polygons:
        if poly.is_empty:
            continue
        for ring in (poly.exterior, *poly.interiors):
            out.extend(ring.coords[:-1])
    return out


def shortest_path(start: np.ndarray, goal: np.ndarray, obstacles: tuple[Obstacle, ...],
                  grow: float) -> tuple[np.ndarray, bool, str]:
    """Vertices of the shortest path start → goal clear of the obstacles grown by `grow`.

    A start inside the grown map (a fleet stopped near an obstacle) first leaves it by
    the nearest point of its boundary. Returns (points, reachable, note); when
    the goal cannot be reached, the path goes to the reachable node nearest to it.
    """
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    if not obstacles:
        return np.array([start, goal]), True, ""
    region = grown(obstacles, grow)
    core = region.buffer(-GRAZE)
    if shapely.intersects(core, Point(goal)):
        return np.array([start]), False, (
            f"goal ({goal[0]:g}, {goal[1]:g}) lies within {grow:.2f} m (the inflation) of an "
            f"obstacle: no room for the formation there")
    head = [start]
    if shapely.intersects(core, Point(start)):  # leave the grown map by the shortest way out
        exit_ = np.array(nearest_points(region.boundary, Point(start))[0].coords[0])
        away = exit_ - start
        start = exit_ + 2.0 * GRAZE * away / max(float(np.linalg.norm(away)), 1e-12)
        head.append(start)
    nodes = np.array([start, goal, *_vertices(region)])
    n = len(nodes)
    i, j = np.triu_indices(n, 1)
    lines = shapely.linestrings(np.stack([nodes[i], nodes[j]], axis=1))
    shapely.prepare(core)
    free = ~shapely.intersects(core, lines)
    length = np.linalg.norm(nodes[j] - nodes[i], axis=1)
    dist, pred = _dijkstra(n, i[free], j[free], length[free])
    end, reachable, note = 1, True, ""
    if not np.isfinite(dist[1]):
        reached = np.flatnonzero(np.isfinite(dist))
        end = int(reached[np.argmin(np.linalg.norm(nodes[reached] - goal, axis=1))])
        reachable = False
        note = (f"goal ({goal[0]:g}, {goal[1]:g}) unreachable for the formation (obstacles "
                f"grown by {grow:.2f} m close every way); holding "
                f"{np.linalg.norm(nodes[end] - goal):.2f} m from it")
    route = [end]
    while route[-1] != 0:
        route.append(int(pred[route[-1]]))
    return np.array([*head[:-1], *nodes[route[::-1]]]), reachable, note


def _dijkstra(n: int, i: np.ndarray, j: np.ndarray, length: np.ndarray
              ) -> tuple[np.ndarray, list[int]]:
    """Shortest distances from node 0 over the undirected edges (i, j) of `length`, and
    each node's predecessor on its shortest path (-1: none). Of nodes at equal distance
    the higher index goes first (heap keys (distance, -node)): on every config here this
    picks the same path as scipy's Dijkstra did among mirror-image equals."""
    adjacent: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for a, b, w in zip(i.tolist(), j.tolist(), length.tolist(), strict=True):
        adjacent[a].append((b, w))
        adjacent[b].append((a, w))
    dist, pred = [math.inf] * n, [-1] * n
    dist[0] = 0.0
    heap = [(0.0, 0)]
    while heap:
        d, negative = heapq.heappop(heap)
        a = -negative
        if d > dist[a]:
            continue
        for b, w in adjacent[a]:
            if d + w < dist[b]:
                dist[b], pred[b] = d + w, a
                heapq.heappush(heap, (d + w, -b))
    return np.array(dist), pred

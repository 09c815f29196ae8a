"""The viewer channels: what Foxglove and PlotJuggler show of a run, from its raw messages.

``Viewer.take(key, log_time_ns, payload)`` turns a raw wire message (truth, obstacles,
events, link reports) into viewer messages, each ``Out(topic, schema, log_time_ns, data)``
with ``data`` the JSON bytes of a message of the official Foxglove schema (or of the
project's plot schemas) named ``schema``. The batch simulation, the recorder and the live
view (``zformation view``) all go through here, so the three show the same thing. A
derived message takes its raw message's log time, also as its own ``timestamp``.

Topics, and when each is written (see the README's run-log section):
``/viz/tf`` one transform world → robot_<id> per robot and world → fleet (the barycentre),
every `rate` tick;
``/viz/robots`` the bodies (radius, heading arrow, offset point l, id), frame-locked to
their transforms, once and when the fleet changes; ``/viz/world`` obstacles, goal and
waypoints, once and when the goal moves; ``/viz/scene`` the neighbour graph (pairs closer
than c, coloured by |d_ij − d*_ij|, the `max_edges` shortest) and trails, at `scene_rate`;
``/viz/log`` events; ``/plot/inter_distances`` (the first `max_pairs` judged pairs) and
``/plot/formation`` at `rate`;
``/plot/links/robot_<i>`` each link report of robot i.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import numpy as np
import orjson

from zformation.analysis.metrics import judged_pairs
from zformation.config import Config
from zformation.control.geometry import Circle, Obstacle, Polygon, Segment, norms
from zformation.control.pairs import close_pairs
from zformation.net import keys
from zformation.net.messages import Event, LinkReport, MessageError, Truth
from zformation.runlog import RunLogWriter
from zformation.viz import foxglove as fg

TRANSFORMS, SCENE, LOG = "foxglove.FrameTransforms", "foxglove.SceneUpdate", "foxglove.Log"
INTER_DISTANCES, FORMATION, LINK_STATS = ("zformation.InterDistances", "zformation.Formation",
                                          "zformation.LinkStats")
FLEET_FRAME = "fleet"  # at the barycentre, heading 0: what a 3D panel follows
TRAIL_POINTS = 8192  # trail points per scene message for the whole fleet, at most
PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
           (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
           (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))  # matplotlib's tab10
OBSTACLE = (0.45, 0.45, 0.5, 0.8)
GOAL = (0.1, 0.8, 0.2, 0.9)
WAYPOINT = (0.1, 0.6, 0.9, 0.8)
LINK_COUNTS = ("received", "dropped", "duplicated", "reordered", "corrupted")
LINK_TIMES = ("delay_mean", "delay_std", "age_mean", "age_p95", "age_max")


@cache
def schema(name: str) -> bytes:
    """The JSON schema `name` as vendored in zformation/viz/schemas (bytes as published)."""
    return resources.files("zformation.viz").joinpath(f"schemas/{name}.json").read_bytes()


@dataclass(frozen=True)
class Out:
    topic: str
    schema: str
    log_time: int  # ns
    data: bytes


def write_log(log: RunLogWriter, outs: list[Out]) -> None:
    """Write viewer messages to a ``RunLogWriter``."""
    for o in outs:
        log.write_json(o.topic, o.schema, schema(o.schema), o.log_time, o.data)


def _json(obj: dict) -> bytes:
    """Compact JSON; floats in their shortest exact form (orjson: as json, 5-10x faster)."""
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)


def _stride(control_rate: float, rate: float | None) -> int:
    """Every how many control ticks a channel at `rate` Hz is written (1: every tick)."""
    return 1 if rate is None else max(1, int(round(control_rate / rate)))


def _rgba(rid: int, alpha: float = 1.0) -> fg.Color:
    return (*PALETTE[rid % len(PALETTE)], alpha)


def error_colours(error: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """(P, 4) colours: green on the desired distance, yellow 12.5 % off, red from 25 % off."""
    s = np.clip(error / np.maximum(0.25 * desired, 1e-9), 0.0, 1.0)
    return np.stack([np.minimum(1.0, 2.0 * s), np.minimum(1.0, 2.0 * (1.0 - s)),
                     np.zeros_like(s), np.ones_like(s)], axis=-1)


class Viewer:
    """The viewer state of one run: the trails, what has been drawn, the reference shape."""

    def __init__(self, config: Config):
        self.config = config
        v, c = config.viewer, config.control
        self.fleet = config.scenario.name
        self.handlers: dict[str, Callable[[Any, int], list[Out]]] = {  # by keys.TOPICS leaf
            "truth": self.truth, "obstacles": self.set_obstacles,
            "events": lambda event, log_time: [self.event(event, log_time)],
            "links": lambda report, log_time: [self.links(report, log_time)]}
        self.ids = config.ids
        self.columns = {rid: n for n, rid in enumerate(config.ids)}
        self.all_columns = np.arange(len(config.ids))
        self.frames = {rid: f"robot_{rid}" for rid in config.ids}
        self.tf_stride = _stride(c.rate, v.rate)
        self.scene_stride = _stride(c.rate, v.scene_rate)
        initial = np.array([r.pose[:2] for r in config.robots])
        self.pairs = judged_pairs(config, initial)[:v.max_pairs]
        self.names = [f"d_{config.ids[i]}_{config.ids[j]}" for i, j in self.pairs]
        self.d_star = config.desired_distances()
        template = config.formation.is_template
        self.reference = self.d_star[self.pairs[:, 0], self.pairs[:, 1]] if template else None
        scene_hz = c.rate / self.scene_stride
        per_robot = max(2, TRAIL_POINTS // len(config.ids))
        length = min(per_robot, max(2, int(v.trail * scene_hz) + 1))
        self.trails: dict[int, deque[dict]] = {rid: deque(maxlen=length)
                                               for rid in config.ids}
        self.obstacles: tuple[Obstacle, ...] = config.obstacles
        self.drawn_ids: tuple[int, ...] | None = None
        self.drawn_goal: tuple[float, float] | None = None  # None: the world not drawn yet

    # -- raw messages in --------------------------------------------------------------

    def take(self, key: str, log_time: int, payload: bytes) -> list[Out]:
        """Viewer messages from one raw message; malformed or unrelated ones give none."""
        topic = keys.parse_key(key)
        if topic is None or topic.fleet != self.fleet or topic.leaf not in self.handlers:
            return []
        try:
            return self.handlers[topic.leaf](keys.TOPICS[topic.leaf][1](payload), log_time)
        except MessageError:
            return []

    def set_obstacles(self, obstacles: tuple[Obstacle, ...], log_time: int) -> list[Out]:
        """The world's obstacles (until they come, the config's)."""
        self.obstacles = obstacles
        return [self.world(log_time)]

    def truth(self, truth: Truth, log_time: int, poses: np.ndarray | None = None) -> list[Out]:
        """What a tick's ground truth changes: transforms, plots, and at their rates the
        scene (and robots and world when the fleet or the goal changed); `poses`: the
        truth's poses as an array (N, 3), if the caller has it."""
        if truth.ids == self.ids:  # the whole fleet, in column order: no lookups
            ids, cols = truth.ids, self.all_columns
            if poses is None:
                poses = np.array(truth.poses, dtype=float).reshape(-1, 3)
        else:
            kept = [(self.columns[i], i, p) for i, p in zip(truth.ids, truth.poses, strict=True)
                    if i in self.columns]
            ids = tuple(i for _, i, _ in kept)
            cols = np.array([c for c, _, _ in kept], dtype=int)
            poses = np.array([p for _, _, p in kept], dtype=float).reshape(-1, 3)
        if cols is self.all_columns:
            xy = poses[:, :2].copy()
        else:  # the robots not in the truth as NaN
            xy = np.full((len(self.columns), 2), np.nan)
            xy[cols] = poses[:, :2]
        out = []
        if ids != self.drawn_ids:
            out.append(self.robots(ids, log_time))
        if not ids:
            return out
        goal = tuple(self.config.control.goal_at(truth.t).tolist())
        if goal != self.drawn_goal:
            out.append(self.world(log_time, goal))
        if truth.tick % self.tf_stride == 0:
            present = poses[:, :2] if cols is self.all_columns else xy[np.sort(cols)]
            centre = np.add.reduce(present, axis=0) / len(present)  # ndarray.mean's, bit for
            frames = np.zeros((len(poses) + 1, 3))  # bit, over the columns in order
            frames[:-1], frames[-1, :2] = poses, centre
            transforms = fg.frame_transforms_json(
                log_time, [*(self.frames[i] for i in ids), FLEET_FRAME], frames)
            out.append(Out("/viz/tf", TRANSFORMS, log_time, transforms))
            out += self._plots(truth, xy, centre, goal, log_time)
        if truth.tick % self.scene_stride == 0:
            for i, pt in zip(ids, fg.points(poses[:, :2], 0.01), strict=True):
                self.trails[i].append(pt)
            out.append(self._scene(xy, ids, cols, log_time))
        return out

    def event(self, event: Event, log_time: int) -> Out:
        level = {"collision": fg.LOG_ERROR, "watchdog": fg.LOG_WARNING,
                 "left": fg.LOG_WARNING}.get(event.kind, fg.LOG_INFO)
        who = "" if event.id is None else f" robot {event.id}"
        detail = f" {json.dumps(event.detail, default=str)}" if event.detail else ""
        text = f"t = {event.t:.2f} s: {event.kind}{who}{detail}"
        return Out("/viz/log", LOG, log_time, _json(fg.log(log_time, level, text, "world")))

    def links(self, report: LinkReport, log_time: int) -> Out:
        """A robot's link report as plot fields from_<j> (malformed entries left out)."""
        msg: dict = {"timestamp": fg.stamp(log_time), "t": report.t, "id": report.id}
        for sender, stats in report.links.items():
            if not (str(sender).isdigit() and isinstance(stats, dict)
                    and all(_is_int(stats.get(k)) for k in LINK_COUNTS)):
                continue
            entry = {k: stats[k] for k in LINK_COUNTS}
            entry["loss"] = stats["dropped"] / stats["received"] if stats["received"] else 0.0
            entry.update({k: float(stats[k]) for k in LINK_TIMES if _is_number(stats.get(k))})
            msg[f"from_{sender}"] = entry
        return Out(f"/plot/links/robot_{report.id}", LINK_STATS, log_time, _json(msg))

    # -- what is drawn ----------------------------------------------------------------

    def statics(self, log_time: int) -> list[Out]:
        """The robots and the world again (for a live viewer that connects late)."""
        out = [self.world(log_time, self.drawn_goal)]
        if self.drawn_ids is not None:
            out.insert(0, self.robots(self.drawn_ids, log_time))
        return out

    def robots(self, ids: tuple[int, ...], log_time: int) -> Out:
        """Each robot in its own frame: body of its radius, heading arrow, offset point, id."""
        self.drawn_ids = ids
        r, l = self.config.world.robot_radius, self.config.control.offset
        entities = [fg.entity(
            log_time, f"robot_{i}", f"robot_{i}", frame_locked=True,
            cylinders=[fg.cylinder(0.0, 0.0, 2.0 * r, 0.15, _rgba(i, 0.8))],
            arrows=[fg.arrow(max(2.0 * r, l + 0.1), 0.2 * r, 0.2, (0.1, 0.1, 0.1, 1.0))],
            spheres=[fg.sphere(l, 0.0, 0.2, 0.08, (0.0, 0.0, 0.0, 1.0))],
            texts=[fg.text(0.0, 0.0, 0.6, str(i), (1.0, 1.0, 1.0, 1.0))]) for i in ids]
        return Out("/viz/robots", SCENE, log_time,
                   _json(fg.scene_update(entities, delete_all_at=log_time)))

    def world(self, log_time: int, goal: tuple[float, float] | None = None) -> Out:
        """Obstacles as the world has them, the goal of the moment and the waypoints."""
        goal = goal or self.drawn_goal or tuple(self.config.control.goal_at(0.0).tolist())
        self.drawn_goal = goal
        entities = [_obstacle(log_time, k, o) for k, o in enumerate(self.obstacles)]
        entities.append(fg.entity(log_time, "goal", spheres=[fg.sphere(*goal, 0.1, 0.3, GOAL)],
                                  texts=[fg.text(*goal, 0.5, "goal", GOAL)]))
        waypoints = self.config.control.waypoints
        if waypoints:
            entities.append(fg.entity(
                log_time, "waypoints",
                spheres=[fg.sphere(x, y, 0.1, 0.2, WAYPOINT) for _, x, y in waypoints],
                texts=[fg.text(x, y, 0.4, f"from t = {t:g} s", WAYPOINT, 11.0)
                       for t, x, y in waypoints]))
        return Out("/viz/world", SCENE, log_time,
                   _json(fg.scene_update(entities, delete_all_at=log_time)))

    def _scene(self, xy: np.ndarray, ids: tuple[int, ...], cols: np.ndarray,
               log_time: int) -> Out:
        """The neighbour graph (pairs closer than c) coloured by |d_ij − d*_ij|, and trails."""
        pairs = cols[close_pairs(xy[cols], self.config.control.interaction_range)]
        d = norms(xy[pairs[:, 1]] - xy[pairs[:, 0]])
        keep = np.argsort(d, kind="stable")[:self.config.viewer.max_edges]
        pairs, d = pairs[keep], d[keep]
        desired = self.d_star[pairs[:, 0], pairs[:, 1]]
        colours = np.repeat(error_colours(np.abs(d - desired), desired), 2, axis=0)
        graph = fg.entity(log_time, "neighbour_graph", lines=[fg.line(
            fg.LINE_LIST, fg.points(xy[pairs], 0.02), 0.04, (0.0, 1.0, 0.0, 1.0),
            fg.colors(colours))] if len(pairs) else [])
        trails = fg.entity(log_time, "trails", lines=[
            fg.line(fg.LINE_STRIP, list(self.trails[i]), 0.03, _rgba(i, 0.7))
            for i in ids if len(self.trails[i]) >= 2])
        return Out("/viz/scene", SCENE, log_time, _json(fg.scene_update([graph, trails])))

    def _plots(self, truth: Truth, xy: np.ndarray, centre: np.ndarray,
               goal: tuple[float, float], log_time: int) -> list[Out]:
        """d_ij of the judged pairs (as ``analyze`` computes them) and the formation
        around the barycentre `centre` of the robots present."""
        head = {"timestamp": fg.stamp(log_time), "t": truth.t, "tick": truth.tick}
        gap = xy[self.pairs[:, 1]] - xy[self.pairs[:, 0]]
        d = norms(gap)
        finite = np.isfinite(d)
        distances = dict(head)
        distances.update(zip(self.names, d.tolist(), strict=True) if finite.all() else
                         ((n, v) for n, v, f in zip(self.names, d.tolist(), finite, strict=True)
                          if f))
        cx, cy = centre.tolist()
        formation = dict(head)
        formation.update(barycentre={"x": cx, "y": cy}, goal={"x": goal[0], "y": goal[1]},
                         barycentre_error=math.sqrt((cx - goal[0]) ** 2 + (cy - goal[1]) ** 2))
        if self.reference is None and truth.t >= self.config.scenario.settle_time - 1e-9:
            self.reference = d.copy()  # without a template: the shape at the settle time
        if finite.any():
            formation["min_distance"] = float(d[finite].min())
            if self.reference is not None:
                formation["shape_distortion"] = float(
                    np.max(np.abs(d - self.reference)[finite]))
        return [Out("/plot/inter_distances", INTER_DISTANCES, log_time, _json(distances)),
                Out("/plot/formation", FORMATION, log_time, _json(formation))]


def _obstacle(log_time: int, k: int, o: Obstacle) -> dict:
    name = f"obstacle_{k}"
    if isinstance(o, Circle):
        return fg.entity(log_time, name, cylinders=[
            fg.cylinder(o.center[0], o.center[1], 2.0 * o.radius, 0.5, OBSTACLE)])
    if isinstance(o, Segment):
        return fg.entity(log_time, name, lines=[
            fg.line(fg.LINE_STRIP, _exact_points((o.start, o.end)), 0.08, OBSTACLE)])
    assert isinstance(o, Polygon)
    return fg.entity(log_time, name, lines=[
        fg.line(fg.LINE_LOOP, _exact_points(o.vertices), 0.08, OBSTACLE)])


def _exact_points(xy: Iterable[Sequence[float]]) -> list[dict]:
    return [fg.point(float(x), float(y), 0.25) for x, y in xy]


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and np.isfinite(value)

"""`zformation export RUN.mcap --rosbag2 DIR`: a run log as a rosbag2 for ROS 2 tools.

A rosbag2 directory (rosbags' writer: MCAP storage, metadata.yaml of version 9, as Jazzy
writes) that ``ros2 bag play DIR`` replays into ROS 2 and rviz2 shows with fixed frame
``map``:

* ``/tf`` (tf2_msgs/TFMessage): each tick, one transform ``map`` → ``<namespace>/base_link``
  per robot (its [body] namespace: ``robot<id>/base_link`` by default), the log's poses
  (the world's truth, or the robots' shared states in a log without truth:
  ``RunLog.source``); no ``/tf_static``, as nothing in the run is fixed to a robot;
* ``/zformation/world`` (visualization_msgs/MarkerArray): the obstacles (circles as
  cylinders, segments and polygons as line strips), the goal of the moment and the
  waypoints; ``/zformation/graph``: the neighbour graph, a LINE_LIST between the robots
  closer than c (control.interaction_range), each line coloured by |d_ij − d*_ij| as the
  viewer's is (green on d*, red from 25 % off), the ``viewer.max_edges`` shortest;
  ``/zformation/robots``: each robot's body and id, locked to its frame. Markers at
  ``viewer.scene_rate`` (2 Hz by default), each array complete (a late subscriber misses
  nothing for long);
* every ROS 2 topic the recorder recorded with its type (cdr channels with a ``ros2msg``
  schema), copied as it is, under its topic, with its definition and that definition's
  hash. A recorded topic the export writes itself (``/tf``: the robots' own, from the
  shared poses the export also has) is left out rather than doubled; untyped channels
  (unknown type or hash) are left out. Both are listed in the summary.

Times: a message's bag time and its header stamp are the log time of what it comes from
(for a batch run, simulated time from 0, hence ``ros2 bag play --clock`` and rviz2 with
``use_sim_time``; for a recorded run, the recorder's wall clock).
"""

from __future__ import annotations

import contextlib
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from zformation.config import Config, config_from_json
from zformation.control.geometry import Circle, Obstacle, Polygon, Segment
from zformation.errors import ConfigError
from zformation.ros2 import msgs
from zformation.runlog import CONFIG_METADATA, ROS2_SCHEMA_ENCODING, RunLog

MAP_FRAME = "map"
TF_TOPIC = "/tf"
WORLD_TOPIC, GRAPH_TOPIC, ROBOTS_TOPIC = "/zformation/world", "/zformation/graph", \
    "/zformation/robots"
BAG_VERSION: Literal[9] = 9  # as Jazzy writes
OBSTACLE_HEIGHT = 0.5  # m: the cylinders and walls drawn for obstacles
OBSTACLE, GOAL, WAYPOINT = (0.45, 0.45, 0.45, 0.9), (1.0, 0.84, 0.0, 1.0), (0.6, 0.3, 0.9, 1.0)
PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
           (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
           (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))  # matplotlib's tab10


def base_frame(config: Config, robot_id: int) -> str:
    """A robot's frame in /tf: ``<its body's namespace without the leading />/base_link``
    (``robot<id>/base_link`` by default), the frame its ROS 2 body publishes."""
    return config.body_of(robot_id).base_frame


@dataclass
class ExportSummary:
    path: Path
    source: str  # "truth" or "states"
    messages: dict[str, int] = field(default_factory=dict)  # topic -> messages written
    left_out: dict[str, str] = field(default_factory=dict)  # recorded topic -> why

    def lines(self) -> list[str]:
        total = sum(self.messages.values())
        out = [f"wrote {self.path}: rosbag2 (mcap) of {total} messages, /tf from the "
               + ("truth" if self.source == "truth" else "robots' shared states (no truth)"),
               "  " + ", ".join(f"{t} {n}" for t, n in self.messages.items())]
        out += [f"  left out recorded {t}: {why}" for t, why in self.left_out.items()]
        out.append(f"replay: ros2 bag play {self.path} --clock (rviz2: fixed frame "
                   f"{MAP_FRAME}, use_sim_time true)")
        return out


def check_target(out: Path) -> None:
    """A bag is written into a new or empty directory only (ConfigError otherwise)."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        what = "is not a directory" if not out.is_dir() else "exists and is not empty"
        raise ConfigError("--rosbag2", f"{out} {what}: give a new directory")


def export_rosbag2(log: RunLog, out: str | Path) -> ExportSummary:
    """Write `log` (read with ``keep_cdr=True`` to copy its ROS 2 topics) as a rosbag2
    directory `out`, which must be new or empty; nothing is left of it if writing fails."""
    out = Path(out)
    check_target(out)
    config = config_from_json(log.raw.metadata[CONFIG_METADATA]["json"])
    summary = ExportSummary(out, log.source)
    derived = _derived(log, config)
    if out.exists():
        out.rmdir()  # empty: rosbags' writer makes the directory itself
    try:
        with Writer(out, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP) as bag:
            connections = {topic: bag.add_connection(topic, type_name, typestore=msgs.STORE)
                           for topic, type_name in ((TF_TOPIC, msgs.TF_MESSAGE),
                                                    (WORLD_TOPIC, msgs.MARKER_ARRAY),
                                                    (GRAPH_TOPIC, msgs.MARKER_ARRAY),
                                                    (ROBOTS_TOPIC, msgs.MARKER_ARRAY))}
            messages = [(t, topic, data) for topic, items in derived.items()
                        for t, data in items]
            for channel in log.raw.cdr:
                why = _left_out(channel.topic, channel.schema_encoding, set(connections))
                if why:
                    summary.left_out[channel.topic] = why
                    continue
                definition = channel.schema_data.decode()
                key = f"{channel.topic} {channel.schema_name}"
                connections[key] = bag.add_connection(
                    channel.topic, channel.schema_name, msgdef=definition,
                    rihs01=msgs.definition_hash(channel.schema_name, definition))
                messages += [(t, key, data) for t, data in channel.messages]
            messages.sort(key=lambda m: m[0])  # stable: a tick's messages in their order
            for t, key, data in messages:
                bag.write(connections[key], t, data)
                topic = connections[key].topic
                summary.messages[topic] = summary.messages.get(topic, 0) + 1
            bag.set_custom_data("zformation.source", log.source)
            bag.set_custom_data("zformation.config", log.raw.metadata[CONFIG_METADATA]["json"])
    except BaseException:
        with contextlib.suppress(OSError):
            shutil.rmtree(out)
        raise
    return summary


def _left_out(topic: str, schema_encoding: str, exported: set[str]) -> str | None:
    if schema_encoding != ROS2_SCHEMA_ENCODING:
        return "no known ROS 2 type (recorded untyped)"
    if topic in exported:
        return f"the export writes its own {topic}, from the poses of the log"
    return None


def _derived(log: RunLog, config: Config) -> dict[str, list[tuple[int, bytes]]]:
    """(bag time, CDR) of /tf every tick and of the marker topics every scene period."""
    stride = max(1, int(round(config.control.rate / config.viewer.scene_rate)))
    out: dict[str, list[tuple[int, bytes]]] = {TF_TOPIC: [], WORLD_TOPIC: [], GRAPH_TOPIC: [],
                                               ROBOTS_TOPIC: []}
    obstacles = log.obstacles or config.obstacles
    d_star = config.desired_distances()
    columns = np.array([config.ids.index(i) if i in config.ids else -1 for i in log.ids])
    frames = [base_frame(config, rid) for rid in log.ids]
    for row, ns in enumerate(int(t) for t in log.log_times):
        poses = log.poses[row]
        present = [n for n in range(len(log.ids)) if np.isfinite(poses[n]).all()]
        out[TF_TOPIC].append((ns, msgs.encode_tf([
            msgs.Transform(ns, MAP_FRAME, frames[n], tuple(poses[n].tolist()))
            for n in present])))
        if row % stride == 0 or row == len(log.log_times) - 1:
            t = float(log.times[row])
            out[WORLD_TOPIC].append((ns, msgs.encode_markers(
                _world_markers(config, obstacles, ns, t))))
            out[GRAPH_TOPIC].append((ns, msgs.encode_markers([_graph_marker(
                config, poses, present, columns, d_star, ns)])))
            out[ROBOTS_TOPIC].append((ns, msgs.encode_markers(
                _robot_markers(config, [log.ids[n] for n in present], ns))))
    return out


def _world_markers(config: Config, obstacles: tuple[Obstacle, ...], ns: int, t: float
                   ) -> list[msgs.Marker]:
    markers = [_obstacle_marker(k, o, ns) for k, o in enumerate(obstacles)]
    gx, gy = (float(v) for v in config.control.goal_at(t))
    markers.append(msgs.Marker("goal", 0, "sphere", MAP_FRAME, ns, (gx, gy, 0.0), 0.15,
                               (0.3, 0.3, 0.3), GOAL))
    markers.append(msgs.Marker("goal", 1, "text", MAP_FRAME, ns, (gx, gy, 0.0), 0.5,
                               (0.3, 0.3, 0.3), GOAL, text="goal"))
    for k, (t_w, x, y) in enumerate(config.control.waypoints):
        markers.append(msgs.Marker("waypoints", 2 * k, "sphere", MAP_FRAME, ns, (x, y, 0.0),
                                   0.1, (0.2, 0.2, 0.2), WAYPOINT))
        markers.append(msgs.Marker("waypoints", 2 * k + 1, "text", MAP_FRAME, ns,
                                   (x, y, 0.0), 0.4, (0.25, 0.25, 0.25), WAYPOINT,
                                   text=f"from t = {t_w:g} s"))
    return markers


def _obstacle_marker(k: int, o: Obstacle, ns: int) -> msgs.Marker:
    if isinstance(o, Circle):
        return msgs.Marker("obstacles", k, "cylinder", MAP_FRAME, ns,
                           (float(o.center[0]), float(o.center[1]), 0.0), OBSTACLE_HEIGHT / 2,
                           (2.0 * o.radius, 2.0 * o.radius, OBSTACLE_HEIGHT), OBSTACLE)
    if isinstance(o, Segment):
        points = [o.start, o.end]
    elif isinstance(o, Polygon):
        points = [*o.vertices, o.vertices[0]]  # closed
    else:  # pragma: no cover - the three kinds of control/geometry.py
        raise TypeError(f"unknown obstacle {o!r}")
    return msgs.Marker("obstacles", k, "line_strip", MAP_FRAME, ns, scale=(0.1, 0.0, 0.0),
                       color=OBSTACLE, points=tuple((float(x), float(y), 0.05) for x, y in points))


def _graph_marker(config: Config, poses: np.ndarray, present: list[int], columns: np.ndarray,
                  d_star: np.ndarray, ns: int) -> msgs.Marker:
    """One LINE_LIST of the pairs closer than c (DELETE when there is none: rviz2 refuses
    a line list without points)."""
    idx = np.array(present, dtype=int)
    xy = poses[idx, :2]
    i, j = np.triu_indices(len(idx), 1)
    d = np.linalg.norm(xy[j] - xy[i], axis=-1)
    close = np.flatnonzero(d < config.control.interaction_range)
    close = close[np.argsort(d[close], kind="stable")][:config.viewer.max_edges]
    if not len(close):
        return msgs.Marker("neighbour_graph", 0, "line_list", MAP_FRAME, ns, action="delete")
    a, b = idx[i[close]], idx[j[close]]
    known = (columns[a] >= 0) & (columns[b] >= 0)
    desired = np.where(known, d_star[columns[a], columns[b]], config.control.d)
    error = np.clip(np.abs(d[close] - desired) / np.maximum(0.25 * desired, 1e-9), 0.0, 1.0)
    points, colors = [], []
    for p, q, s in zip(a, b, error, strict=True):
        colour = (min(1.0, 2.0 * s), min(1.0, 2.0 * (1.0 - s)), 0.0, 1.0)
        points += [(float(poses[p, 0]), float(poses[p, 1]), 0.02),
                   (float(poses[q, 0]), float(poses[q, 1]), 0.02)]
        colors += [colour, colour]
    return msgs.Marker("neighbour_graph", 0, "line_list", MAP_FRAME, ns, scale=(0.04, 0.0, 0.0),
                       color=(0.0, 1.0, 0.0, 1.0), points=tuple(points), colors=tuple(colors))


def _robot_markers(config: Config, ids: list[int], ns: int) -> list[msgs.Marker]:
    """Each robot's body (a cylinder of its radius), heading and id, in its own frame."""
    r = config.world.robot_radius
    markers = []
    for rid in ids:
        rgb = PALETTE[rid % len(PALETTE)]
        frame = base_frame(config, rid)
        markers += [
            msgs.Marker("robots", 3 * rid, "cylinder", frame, ns, z=0.075,
                        scale=(2.0 * r, 2.0 * r, 0.15), color=(*rgb, 0.8), frame_locked=True),
            msgs.Marker("robots", 3 * rid + 1, "arrow", frame, ns, z=0.2,
                        scale=(max(2.0 * r, config.control.offset + 0.1), 0.05, 0.05),
                        color=(0.1, 0.1, 0.1, 1.0), frame_locked=True),
            msgs.Marker("robots", 3 * rid + 2, "text", frame, ns, z=0.6,
                        scale=(0.3, 0.3, 0.3), color=(1.0, 1.0, 1.0, 1.0), text=str(rid),
                        frame_locked=True)]
    return markers


"""Foxglove message builders: plain dicts shaped as the official JSON schemas say.

Only the fields and defaults of ``schemas/foxglove.*.json`` (every field is required
there); the viewer (viewer.py) decides what to draw. Pure: no I/O, no foxglove package.
"""

from __future__ import annotations

import math

import numpy as np
import orjson

Color = tuple[float, float, float, float]

LINE_STRIP, LINE_LOOP, LINE_LIST = 0, 1, 2  # foxglove.LineType
LOG_INFO, LOG_WARNING, LOG_ERROR = 2, 3, 4  # foxglove.LogLevel
DELETE_ALL = 1  # foxglove.SceneEntityDeletionType
WORLD = "world"


def stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def color(c: Color) -> dict:
    return {"r": round(c[0], 3), "g": round(c[1], 3), "b": round(c[2], 3), "a": c[3]}


def point(x: float, y: float, z: float = 0.0) -> dict:
    return {"x": x, "y": y, "z": z}


def yaw_quaternion(theta: float) -> dict:
    """A rotation by θ about z: (0, 0, sin θ/2, cos θ/2), to 1e-9 (a shorter text)."""
    return {"x": 0, "y": 0, "z": round(math.sin(0.5 * theta), 9),
            "w": round(math.cos(0.5 * theta), 9)}


def pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, theta: float = 0.0) -> dict:
    return {"position": point(x, y, z), "orientation": yaw_quaternion(theta)}


IDENTITY = pose()  # shared by every line: its points are in the entity's frame


def frame_transforms_json(ns: int, children: list[str], poses: np.ndarray) -> bytes:
    """The compact JSON of {"transforms": [foxglove.FrameTransform world → child of each
    unicycle pose (x, y, θ) row of `poses` (z = 0), rotations to 1e-9]}, as orjson writes
    those dicts, byte for byte: the floats formatted by orjson in one call, the rest from a
    template (one transform per robot per tick is the largest part of a big fleet's viewer
    channels)."""
    at = orjson.dumps(stamp(ns))
    half = 0.5 * poses[:, 2]
    values = np.empty((len(poses), 4))
    values[:, 0], values[:, 1] = poses[:, 0], poses[:, 1]
    values[:, 2], values[:, 3] = np.round(np.sin(half), 9), np.round(np.cos(half), 9)
    numbers = orjson.dumps(values.ravel().tolist())[1:-1].split(b",")
    head = b'{"timestamp":' + at + b',"parent_frame_id":' + orjson.dumps(WORLD) + \
        b',"child_frame_id":'
    items = [b"".join((head, orjson.dumps(child), b',"translation":{"x":', x, b',"y":', y,
                       b',"z":0.0},"rotation":{"x":0,"y":0,"z":', qz, b',"w":', qw, b"}}"))
             for child, x, y, qz, qw in zip(children, numbers[0::4], numbers[1::4],
                                            numbers[2::4], numbers[3::4], strict=True)]
    return b'{"transforms":[' + b",".join(items) + b"]}"


def entity(ns: int, entity_id: str, frame_id: str = WORLD, frame_locked: bool = False,
           **primitives: list) -> dict:
    """foxglove.SceneEntity that stays until replaced (lifetime 0)."""
    out = {"timestamp": stamp(ns), "frame_id": frame_id, "id": entity_id,
           "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": frame_locked, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
                 "models"):
        out[kind] = primitives.pop(kind, [])
    if primitives:
        raise TypeError(f"not a SceneEntity primitive: {sorted(primitives)}")
    return out


def scene_update(entities: list[dict], delete_all_at: int | None = None) -> dict:
    """foxglove.SceneUpdate; with `delete_all_at`, every earlier entity of the topic goes."""
    deletions = [] if delete_all_at is None else [
        {"timestamp": stamp(delete_all_at), "type": DELETE_ALL, "id": ""}]
    return {"deletions": deletions, "entities": entities}


def cylinder(x: float, y: float, diameter: float, height: float, c: Color) -> dict:
    """An upright cylinder standing on z = 0."""
    return {"pose": pose(x, y, 0.5 * height), "size": point(diameter, diameter, height),
            "bottom_scale": 1.0, "top_scale": 1.0, "color": color(c)}


def sphere(x: float, y: float, z: float, diameter: float, c: Color) -> dict:
    return {"pose": pose(x, y, z), "size": point(diameter, diameter, diameter),
            "color": color(c)}


def arrow(length: float, diameter: float, z: float, c: Color) -> dict:
    """An arrow along the frame's +x axis (the robot's heading)."""
    return {"pose": pose(0.0, 0.0, z), "shaft_length": 0.7 * length,
            "shaft_diameter": diameter, "head_length": 0.3 * length,
            "head_diameter": 2.0 * diameter, "color": color(c)}


def text(x: float, y: float, z: float, label: str, c: Color, size: float = 14.0) -> dict:
    """A label that faces the camera, `size` pixels high."""
    return {"pose": pose(x, y, z), "billboard": True, "font_size": size,
            "scale_invariant": True, "color": color(c), "text": label}


def points(xy: np.ndarray, z: float) -> list[dict]:
    """foxglove.Point3 of points (N, 2) at height z, to the mm (a shorter text)."""
    return [{"x": x, "y": y, "z": z} for x, y in np.round(xy, 3).reshape(-1, 2).tolist()]


def colors(rgba: np.ndarray) -> list[dict]:
    """foxglove.Color of colours (N, 4) in [0, 1], to 1e-3."""
    return [{"r": r, "g": g, "b": b, "a": a}
            for r, g, b, a in np.round(rgba, 3).reshape(-1, 4).tolist()]


def line(kind: int, pts: list[dict], thickness: float, c: Color,
         per_point: list[dict] | None = None) -> dict:
    """A line primitive through `pts` (see ``points``); `per_point` colours, if any."""
    return {"type": kind, "pose": IDENTITY, "thickness": thickness, "scale_invariant": False,
            "points": pts, "color": color(c), "colors": per_point or [], "indices": []}


def log(ns: int, level: int, message: str, name: str) -> dict:
    """foxglove.Log."""
    return {"timestamp": stamp(ns), "level": level, "message": message, "name": name,
            "file": "", "line": 0}

"""The ROS 2 messages a body exchanges, in CDR through `rosbags` (no ROS install needed).

Types are those of ROS 2 Jazzy (rosbags' typestore); each has its RIHS01 type hash, which
is part of every rmw_zenoh key, and its ``ros2msg`` definition, which an MCAP channel
needs as its schema. Decoders raise ``MessageError`` (counted and dropped by the caller)
for a payload that is not the type's CDR, and for non-finite poses and twists.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from zformation.net.messages import MessageError

STORE = get_typestore(Stores.ROS2_JAZZY)
T = STORE.types

ODOMETRY = "nav_msgs/msg/Odometry"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
LASER_SCAN = "sensor_msgs/msg/LaserScan"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
CLOCK = "rosgraph_msgs/msg/Clock"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
CMD_TYPES = {"TwistStamped": TWIST_STAMPED, "Twist": TWIST}


@cache
def type_hash(type_name: str) -> str:
    """The type's RIHS01 hash, ``RIHS01_<64 hex>`` (REP 2011), as rmw_zenoh keys carry it."""
    return STORE.hash_rihs01(type_name)


@cache
def msgdef(type_name: str) -> str:
    """The type's ``ros2msg`` definition with its dependencies (an MCAP schema's data)."""
    return STORE.generate_msgdef(type_name, ros_version=2)[0]


def encode(msg: Any, type_name: str) -> bytes:
    return bytes(STORE.serialize_cdr(msg, type_name))


def decode(payload: bytes, type_name: str) -> Any:
    """The message, or MessageError("cdr") for bytes that are not its CDR."""
    try:
        return STORE.deserialize_cdr(payload, type_name)
    except Exception as exc:  # rosbags raises struct, index, unicode and its own errors
        raise MessageError("cdr", f"{type_name}: {exc}") from None


def stamp(ns: int) -> Any:
    """builtin_interfaces/Time of nanoseconds since the epoch (or of a /clock)."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def stamp_ns(time: Any) -> int:
    return int(time.sec) * 1_000_000_000 + int(time.nanosec)


def header(ns: int, frame_id: str) -> Any:
    return T["std_msgs/msg/Header"](stamp=stamp(ns), frame_id=frame_id)


def _vector3(x: float, y: float, z: float) -> Any:
    return T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))


def _yaw_quaternion(yaw: float) -> Any:
    return T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2.0),
                                             w=math.cos(yaw / 2.0))


def yaw_of(q: Any) -> float:
    """The heading of a quaternion (rotation about z; roll and pitch ignored)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _finite(values: tuple[float, ...], what: str) -> tuple[float, ...]:
    if not all(math.isfinite(v) for v in values):
        raise MessageError("non_finite", f"{what}: {values}")
    return values


# -- geometry_msgs/Twist(Stamped): the command ------------------------------------------------
def _twist(v: float, omega: float) -> Any:
    return T[TWIST](linear=_vector3(v, 0.0, 0.0), angular=_vector3(0.0, 0.0, omega))


def encode_cmd(cmd_type: str, v: float, omega: float, ns: int, frame_id: str = "base_link"
               ) -> bytes:
    """A command of `cmd_type` ("TwistStamped" or "Twist"): forward speed v, turn rate ω."""
    if cmd_type == "Twist":
        return encode(_twist(v, omega), TWIST)
    return encode(T[TWIST_STAMPED](header=header(ns, frame_id), twist=_twist(v, omega)),
                  TWIST_STAMPED)


@dataclass(frozen=True)
class Cmd:
    v: float
    omega: float
    stamp_ns: int | None  # None for a plain Twist


def decode_cmd(payload: bytes, cmd_type: str) -> Cmd:
    if cmd_type == "Twist":
        twist, ns = decode(payload, TWIST), None
    else:
        msg = decode(payload, TWIST_STAMPED)
        twist, ns = msg.twist, stamp_ns(msg.header.stamp)
    v, omega = _finite((twist.linear.x, twist.angular.z), "twist")
    return Cmd(v, omega, ns)


# -- nav_msgs/Odometry: the pose --------------------------------------------------------------
@dataclass(frozen=True)
class Odom:
    stamp_ns: int
    frame_id: str
    pose: tuple[float, float, float]  # x, y, heading in frame_id
    twist: tuple[float, float]  # forward speed, turn rate (child frame)


def encode_odometry(ns: int, frame_id: str, child_frame_id: str,
                    pose: tuple[float, float, float], twist: tuple[float, float]) -> bytes:
    x, y, yaw = pose
    point = T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)
    covariance = np.zeros(36)
    msg = T[ODOMETRY](
        header=header(ns, frame_id), child_frame_id=child_frame_id,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](position=point, orientation=_yaw_quaternion(yaw)),
            covariance=covariance),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=_twist(*twist),
                                                         covariance=covariance))
    return encode(msg, ODOMETRY)


def decode_odometry(payload: bytes) -> Odom:
    msg = decode(payload, ODOMETRY)
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    x, y, qx, qy, qz, qw = _finite((p.x, p.y, q.x, q.y, q.z, q.w), "odometry pose")
    if qx * qx + qy * qy + qz * qz + qw * qw < 1e-12:
        raise MessageError("bad_quaternion", "odometry orientation is zero")
    t = msg.twist.twist
    return Odom(stamp_ns(msg.header.stamp), msg.header.frame_id, (x, y, yaw_of(q)),
                (float(t.linear.x), float(t.angular.z)))


# -- sensor_msgs/LaserScan ---------------------------------------------------------------------
@dataclass(frozen=True)
class Scan:
    stamp_ns: int
    frame_id: str
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray  # (beams,) float32; inf: no return (REP 117)

    @property
    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges))


def encode_scan(ns: int, frame_id: str, angle_min: float, angle_increment: float,
                range_min: float, range_max: float, ranges: np.ndarray,
                scan_time: float = 0.0) -> bytes:
    ranges = np.asarray(ranges, dtype=np.float32)
    msg = T[LASER_SCAN](
        header=header(ns, frame_id), angle_min=float(angle_min),
        angle_max=float(angle_min + angle_increment * (len(ranges) - 1)),
        angle_increment=float(angle_increment), time_increment=0.0,
        scan_time=float(scan_time), range_min=float(range_min), range_max=float(range_max),
        ranges=ranges, intensities=np.zeros(0, dtype=np.float32))
    return encode(msg, LASER_SCAN)


def decode_scan(payload: bytes) -> Scan:
    msg = decode(payload, LASER_SCAN)
    angle_min, increment, range_min, range_max = _finite(
        (msg.angle_min, msg.angle_increment, msg.range_min, msg.range_max), "scan geometry")
    if increment == 0.0 or not 0.0 <= range_min < range_max:
        raise MessageError("bad_scan", f"angle_increment {increment}, range_min {range_min}, "
                                       f"range_max {range_max}")
    return Scan(stamp_ns(msg.header.stamp), msg.header.frame_id, angle_min, increment,
                range_min, range_max, np.asarray(msg.ranges, dtype=np.float32))


# -- tf2_msgs/TFMessage ------------------------------------------------------------------------
@dataclass(frozen=True)
class Transform:
    stamp_ns: int
    parent: str
    child: str
    pose: tuple[float, float, float]  # x, y, heading of child in parent


def encode_tf(transforms: list[Transform]) -> bytes:
    stamped = [T["geometry_msgs/msg/TransformStamped"](
        header=header(tr.stamp_ns, tr.parent), child_frame_id=tr.child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=_vector3(tr.pose[0], tr.pose[1], 0.0),
            rotation=_yaw_quaternion(tr.pose[2])))
        for tr in transforms]
    return encode(T[TF_MESSAGE](transforms=stamped), TF_MESSAGE)


def decode_tf(payload: bytes) -> list[Transform]:
    msg = decode(payload, TF_MESSAGE)
    return [Transform(stamp_ns(ts.header.stamp), ts.header.frame_id, ts.child_frame_id,
                      (ts.transform.translation.x, ts.transform.translation.y,
                       yaw_of(ts.transform.rotation)))
            for ts in msg.transforms]


# -- rosgraph_msgs/Clock -----------------------------------------------------------------------
def encode_clock(ns: int) -> bytes:
    return encode(T[CLOCK](clock=stamp(ns)), CLOCK)


def decode_clock(payload: bytes) -> int:
    return stamp_ns(decode(payload, CLOCK).clock)


# -- visualization_msgs/MarkerArray: what rviz2 draws ------------------------------------------
MARKER_KINDS = {"arrow": 0, "cube": 1, "sphere": 2, "cylinder": 3, "line_strip": 4,
                "line_list": 5, "text": 9}
MARKER_ACTIONS = {"add": 0, "delete": 2, "deleteall": 3}
MARKER = "visualization_msgs/msg/Marker"


@dataclass(frozen=True)
class Marker:
    """One visualization_msgs/Marker, in the plane: `pose` is x, y and heading in
    `frame_id` at height `z`; `points` (x, y, z) for line strips and lists, with one colour
    each in `colors` or none (then `color`); scale x is a line's width (REP/rviz2 usage)."""

    ns: str
    id: int
    kind: str  # a key of MARKER_KINDS
    frame_id: str = "map"
    stamp_ns: int = 0
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    z: float = 0.0
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    points: tuple[tuple[float, float, float], ...] = ()
    colors: tuple[tuple[float, float, float, float], ...] = ()
    text: str = ""
    frame_locked: bool = False
    action: str = "add"  # a key of MARKER_ACTIONS


def _color(rgba: tuple[float, float, float, float]) -> Any:
    r, g, b, a = (float(v) for v in rgba)
    return T["std_msgs/msg/ColorRGBA"](r=r, g=g, b=b, a=a)


def _marker(m: Marker) -> Any:
    x, y, yaw = m.pose
    empty = np.zeros(0, dtype=np.uint8)
    return T[MARKER](
        header=header(m.stamp_ns, m.frame_id), ns=m.ns, id=int(m.id),
        type=MARKER_KINDS[m.kind], action=MARKER_ACTIONS[m.action],
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(m.z)),
            orientation=_yaw_quaternion(yaw)),
        scale=_vector3(*m.scale), color=_color(m.color),
        lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),  # 0: for good
        frame_locked=m.frame_locked,
        points=[T["geometry_msgs/msg/Point"](x=float(px), y=float(py), z=float(pz))
                for px, py, pz in m.points],
        colors=[_color(c) for c in m.colors], texture_resource="",
        texture=T["sensor_msgs/msg/CompressedImage"](header=header(0, ""), format="",
                                                     data=empty),
        uv_coordinates=[], text=m.text, mesh_resource="",
        mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=empty),
        mesh_use_embedded_materials=False)


def encode_markers(markers: list[Marker]) -> bytes:
    """A visualization_msgs/MarkerArray of `markers`."""
    return encode(T[MARKER_ARRAY](markers=[_marker(m) for m in markers]), MARKER_ARRAY)


def decode_markers(payload: bytes) -> list[Marker]:
    kinds = {v: k for k, v in MARKER_KINDS.items()}
    actions = {v: k for k, v in MARKER_ACTIONS.items()}
    out = []
    for m in decode(payload, MARKER_ARRAY).markers:
        p, q = m.pose.position, m.pose.orientation
        out.append(Marker(
            m.ns, m.id, kinds.get(m.type, str(m.type)), m.header.frame_id,
            stamp_ns(m.header.stamp), (p.x, p.y, yaw_of(q)), p.z,
            (m.scale.x, m.scale.y, m.scale.z), (m.color.r, m.color.g, m.color.b, m.color.a),
            tuple((pt.x, pt.y, pt.z) for pt in m.points),
            tuple((c.r, c.g, c.b, c.a) for c in m.colors), m.text, bool(m.frame_locked),
            actions.get(m.action, str(m.action))))
    return out


def definition_hash(type_name: str, definition: str) -> str:
    """The RIHS01 hash of `type_name` as `definition` (a ``ros2msg`` text with its
    dependencies, as an MCAP schema record holds it) defines it, not as this typestore
    does: the digest of a definition copied from a log."""
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(definition, type_name))
    return store.hash_rihs01(type_name)

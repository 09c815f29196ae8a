"""Wire messages: msgpack maps with string keys and "v": 1, one encode/decode pair each.

Decoding validates shape, types and finiteness and raises ``MessageError`` with a short
reason, which receivers count and drop (never a crash); the ``read_*`` field readers are
every decoder's (plan_message.py's too). Pure: no zenoh here.
"""

from __future__ import annotations

import itertools
import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, cast

import msgpack
import numpy as np

from zformation.control.geometry import Circle, Obstacle, Polygon, Segment, obstacle_from_dict

VERSION = 1
MAX_OBSTACLES = 1024
MAX_ROBOTS = 65536
MAX_VERTICES = 256


class MessageError(ValueError):
    """A malformed message; ``reason`` is a short tag used to count rejections."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


def pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def unpack(data: bytes) -> dict:
    """msgpack bytes to a dict with a supported version, else MessageError."""
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, max_array_len=1 << 20,
                              max_map_len=1 << 16, max_str_len=1 << 20, max_bin_len=1 << 20)
    except Exception as exc:  # msgpack raises many types on garbage
        raise MessageError("undecodable", type(exc).__name__) from None
    if not isinstance(obj, dict):
        raise MessageError("not_a_map")
    if obj.get("v") != VERSION:
        raise MessageError("bad_version", repr(obj.get("v"))[:20])
    return obj


def read_number(obj: dict, key: str) -> float:
    """The finite number (not a bool) at `key` of a decoded map, as a float."""
    value = obj.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MessageError("bad_field", key)
    if not math.isfinite(value):
        raise MessageError("non_finite", key)
    return float(value)


def read_integer(obj: dict, key: str, low: int = 0) -> int:
    """The integer (not a bool) ≥ `low` at `key` of a decoded map."""
    value = obj.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise MessageError("bad_field", key)
    return value


def read_vector(value: Any, length: int, key: str) -> tuple[float, ...]:
    """`value` as `length` finite floats; errors name the field `key`."""
    if not isinstance(value, list | tuple) or len(value) != length:
        raise MessageError("bad_field", key)
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise MessageError("bad_field", key)
        if not math.isfinite(v):
            raise MessageError("non_finite", key)
        out.append(float(v))
    return tuple(out)


def _vec2(value: Any, key: str) -> tuple[float, float]:
    return cast(tuple[float, float], read_vector(value, 2, key))


def _vec3(value: Any, key: str) -> tuple[float, float, float]:
    return cast(tuple[float, float, float], read_vector(value, 3, key))


def decode_obstacle(d: Any) -> Obstacle:
    if not isinstance(d, dict):
        raise MessageError("bad_obstacle")
    kind = d.get("type")
    if kind == "circle":
        read_vector(d.get("center"), 2, "center")
        if read_number(d, "radius") <= 0.0:
            raise MessageError("bad_obstacle", "radius")
    elif kind == "segment":
        read_vector(d.get("start"), 2, "start")
        read_vector(d.get("end"), 2, "end")
    elif kind == "polygon":
        vertices = d.get("vertices")
        if not isinstance(vertices, list) or not 3 <= len(vertices) <= MAX_VERTICES:
            raise MessageError("bad_obstacle", "vertices")
        for v in vertices:
            read_vector(v, 2, "vertices")
    else:
        raise MessageError("bad_obstacle", "type")
    return obstacle_from_dict(d)


def read_obstacles(obj: dict) -> tuple[Obstacle, ...]:
    """The obstacles list of a decoded map, each one validated."""
    items = obj.get("obstacles")
    if not isinstance(items, list) or len(items) > MAX_OBSTACLES:
        raise MessageError("bad_field", "obstacles")
    return tuple(decode_obstacle(o) for o in items)


# -- fast paths: a message as the project's senders write it (floats where floats go),
# built as the full validation would from what has the right shape, then checked in a few
# operations (``Sense.plain`` ...: what an in-process receiver may also take as it was
# made, without its bytes); None sends anything else through that validation, which says
# why it is rejected or accepts it all the same.
def _finite_floats(values: tuple[Any, ...]) -> bool:
    return set(map(type, values)) == {float} and math.isfinite(sum(values))


def _naturals(values: tuple[Any, ...]) -> bool:
    return not values or (set(map(type, values)) == {int} and min(values) >= 0)


def _pair(value: Any) -> bool:
    return type(value) is tuple and len(value) == 2


def _plain_obstacle(o: Obstacle) -> bool:
    """A circle, segment or polygon of finite float coordinates (a positive radius; 3 to
    MAX_VERTICES vertices)."""
    if type(o) is Circle:
        center = o.center
        return (type(center) is tuple and len(center) == 2
                and _finite_floats((*center, o.radius)) and o.radius > 0.0)
    if type(o) is Segment:
        return _pair(o.start) and _pair(o.end) and _finite_floats((*o.start, *o.end))
    vertices = o.vertices if type(o) is Polygon else None
    return (type(vertices) is tuple and 3 <= len(vertices) <= MAX_VERTICES
            and all(map(_pair, vertices))
            and _finite_floats(tuple(itertools.chain.from_iterable(vertices))))


def _shaped_obstacles(items: Any) -> tuple[Obstacle, ...] | None:
    if type(items) is not list or len(items) > MAX_OBSTACLES:
        return None
    out: list[Obstacle] = []
    for d in items:
        kind = d.get("type") if type(d) is dict else None
        if kind == "circle":
            center = d.get("center")
            if type(center) is not list or len(center) != 2:
                return None
            o: Obstacle = Circle((center[0], center[1]), d.get("radius"))
        elif kind == "segment":
            start, end = d.get("start"), d.get("end")
            if type(start) is not list or type(end) is not list or len(start) != 2 \
                    or len(end) != 2:
                return None
            o = Segment((start[0], start[1]), (end[0], end[1]))
        elif kind == "polygon":
            vertices = d.get("vertices")
            if type(vertices) is not list or not set(map(type, vertices)) <= {list} \
                    or not set(map(len, vertices)) <= {2}:
                return None
            o = Polygon(tuple((v[0], v[1]) for v in vertices))
        else:
            return None
        out.append(o)
    return tuple(out)


def _plain_sense(o: Any) -> Sense | None:
    pose, members = o.get("pose"), o.get("members")
    if type(pose) is not list or len(pose) != 3 or type(members) is not list \
            or len(members) > MAX_ROBOTS:
        return None
    obstacles = _shaped_obstacles(o.get("obstacles"))
    if obstacles is None:
        return None
    sense = Sense(o.get("id"), o.get("tick"), o.get("t"), (pose[0], pose[1], pose[2]),
                  obstacles, o.get("clock"), tuple(members))
    return sense if sense.plain() else None


def _plain_state(o: Any) -> State | None:
    pose, velocity = o.get("pose"), o.get("velocity")
    if type(pose) is not list or len(pose) != 3 or type(velocity) is not list \
            or len(velocity) != 2:
        return None
    obstacles = _shaped_obstacles(o.get("obstacles"))
    if obstacles is None:
        return None
    state = State(o.get("id"), o.get("tick"), o.get("t"), o.get("seq"),
                  (pose[0], pose[1], pose[2]), obstacles, (velocity[0], velocity[1]),
                  o.get("stamp"))
    return state if state.plain() else None


def _plain_truth(o: Any) -> Truth | None:
    ids, poses = o.get("ids"), o.get("poses")
    if type(ids) is not list or type(poses) is not list or not set(map(type, poses)) <= {list}:
        return None
    truth = Truth(o.get("tick"), o.get("t"), tuple(ids), tuple(map(tuple, poses)))
    return truth if truth.plain() else None


def _plain_command(o: Any) -> Command | None:
    cmd = o.get("cmd")
    if type(cmd) is not list or len(cmd) != 2:
        return None
    command = Command(o.get("id"), o.get("tick"), o.get("t"), (cmd[0], cmd[1]))
    return command if command.plain() else None


@dataclass(frozen=True)
class Sense:
    """World → robot i, once per control tick: its estimated pose and detected obstacles."""

    id: int
    tick: int
    t: float
    pose: tuple[float, float, float]
    obstacles: tuple[Obstacle, ...]
    clock: str = "lockstep"
    members: tuple[int, ...] = ()  # lockstep: the robots taking part in this tick

    def encode(self) -> bytes:
        return pack({"v": VERSION, "id": self.id, "tick": self.tick, "t": self.t,
                     "pose": list(self.pose), "obstacles": [o.to_dict() for o in self.obstacles],
                     "clock": self.clock, "members": list(self.members)})

    def plain(self) -> bool:
        """Whether it is as the project's senders write it (``_plain_sense``): then its bytes
        decode to it again, every field of the same type, and an in-process receiver may
        take it as it is."""
        pose, members = self.pose, self.members
        return (type(self.id) is int and self.id >= 0 and type(self.tick) is int
                and self.tick >= 0 and type(pose) is tuple and len(pose) == 3
                and _finite_floats((self.t, *pose)) and self.clock in ("lockstep", "realtime")
                and type(members) is tuple and len(members) <= MAX_ROBOTS
                and _naturals(members) and all(map(_plain_obstacle, self.obstacles)))

    @classmethod
    def decode(cls, data: bytes) -> Sense:
        o = unpack(data)
        fast = _plain_sense(o)
        if fast is not None:
            return fast
        clock, members = o.get("clock"), o.get("members")
        if clock not in ("lockstep", "realtime"):
            raise MessageError("bad_field", "clock")
        if not isinstance(members, list) or len(members) > MAX_ROBOTS or not all(
                isinstance(m, int) and not isinstance(m, bool) and m >= 0 for m in members):
            raise MessageError("bad_field", "members")
        return cls(read_integer(o, "id"), read_integer(o, "tick"), read_number(o, "t"),
                   _vec3(o.get("pose"), "pose"), read_obstacles(o), clock, tuple(members))


CRC_TAIL = b"\xa3crc\xc4\x04"  # msgpack of the key "crc" and a 4-byte bin header


@dataclass(frozen=True)
class State:
    """Robot i → the robots near it: what the paper's robots share (pose and obstacles).

    velocity: the offset-point velocity u_i last commanded (for delay compensation);
    stamp: the sender's wall clock (s) when published; crc: the last field, 4 bytes
    (big-endian CRC-32 of every byte of the payload before the "crc" key), so that a
    corrupted state is rejected without packing it again.
    """

    id: int
    tick: int
    t: float
    seq: int
    pose: tuple[float, float, float]
    obstacles: tuple[Obstacle, ...]
    velocity: tuple[float, float] = (0.0, 0.0)
    stamp: float = 0.0

    def encode(self) -> bytes:
        data = pack({"v": VERSION, "id": self.id, "tick": self.tick, "t": self.t,
                     "seq": self.seq, "pose": list(self.pose),
                     "obstacles": [o.to_dict() for o in self.obstacles],
                     "velocity": list(self.velocity), "stamp": self.stamp,
                     "crc": b"\0\0\0\0"})
        body = data[:-len(CRC_TAIL) - 4]
        return body + CRC_TAIL + zlib.crc32(body).to_bytes(4, "big")

    def plain(self) -> bool:
        """As ``Sense.plain``, for a state."""
        pose, velocity = self.pose, self.velocity
        return (type(self.id) is int and self.id >= 0 and type(self.tick) is int
                and self.tick >= 0 and type(self.seq) is int and self.seq >= 0
                and type(pose) is tuple and len(pose) == 3 and type(velocity) is tuple
                and len(velocity) == 2
                and _finite_floats((self.t, self.stamp, *pose, *velocity))
                and all(map(_plain_obstacle, self.obstacles)))

    @classmethod
    def decode(cls, data: bytes) -> State:
        if data[-len(CRC_TAIL) - 4:-4] != CRC_TAIL:
            unpack(data)  # says why if it is not even a message
            raise MessageError("no_crc")
        if zlib.crc32(data[:-len(CRC_TAIL) - 4]) != int.from_bytes(data[-4:], "big"):
            raise MessageError("bad_crc")
        o = unpack(data)
        fast = _plain_state(o)
        if fast is not None:
            return fast
        return cls(read_integer(o, "id"), read_integer(o, "tick"), read_number(o, "t"),
                   read_integer(o, "seq"), _vec3(o.get("pose"), "pose"), read_obstacles(o),
                   _vec2(o.get("velocity"), "velocity"), read_number(o, "stamp"))


@lru_cache(maxsize=1 << 16)
def _state_head(robot_id: int) -> bytes:
    """A state's map header and its "v" and "id" fields, as ``State.encode`` packs them."""
    return b"\x8a" + pack_items("v", VERSION, "id", robot_id)


def pack_items(*items: object) -> bytes:
    """msgpack of each item in turn: the bytes of a map's fields, the header apart."""
    return b"".join(map(msgpack.Packer(use_bin_type=True).pack, items))


def encode_states(ids: Sequence[int], tick: int, t: float, seq: int, poses: np.ndarray,
                  obstacles: Sequence[tuple[Obstacle, ...]], velocity: np.ndarray,
                  stamp: float) -> list[bytes]:
    """``State(ids[m], tick, t, seq, poses[m], obstacles[m], velocity[m], stamp).encode()``
    for every m, the same bytes, built from the arrays poses (M, 3) and velocity (M, 2):
    a batch run's states of a tick. Robots sharing an obstacle tuple share its packing."""
    m = len(ids)
    floats = np.empty((m, 5, 9), dtype=np.uint8)  # msgpack float 64: 0xcb, big-endian
    floats[:, :, 0] = 0xCB
    values = np.concatenate((poses, velocity), axis=1).astype(">f8")
    floats[:, :, 1:] = values.view(np.uint8).reshape(m, 5, 8)
    blob = floats.tobytes()
    mid = pack_items("tick", tick, "t", t, "seq", seq, "pose") + b"\x93"
    tail = pack_items("stamp", stamp)
    packed: dict[int, bytes] = {}  # id of an obstacle tuple -> its field, "velocity" after
    out = []
    for row, (robot_id, seen) in enumerate(zip(ids, obstacles, strict=True)):
        middle = packed.get(id(seen))
        if middle is None:
            middle = packed[id(seen)] = pack_items(
                "obstacles", [o.to_dict() for o in seen], "velocity") + b"\x92"
        at = 45 * row
        body = b"".join((_state_head(robot_id), mid, blob[at:at + 27], middle,
                         blob[at + 27:at + 45], tail))
        out.append(body + CRC_TAIL + zlib.crc32(body).to_bytes(4, "big"))
    return out


@dataclass(frozen=True)
class Command:
    """Robot i → world: unicycle inputs (v [m/s], ω [rad/s]) for a control tick."""

    id: int
    tick: int
    t: float
    cmd: tuple[float, float]

    def encode(self) -> bytes:
        return pack({"v": VERSION, "id": self.id, "tick": self.tick, "t": self.t,
                     "cmd": list(self.cmd)})

    def plain(self) -> bool:
        """As ``Sense.plain``, for a command."""
        return (type(self.id) is int and self.id >= 0 and type(self.tick) is int
                and self.tick >= 0 and type(self.cmd) is tuple and len(self.cmd) == 2
                and _finite_floats((self.t, *self.cmd)))

    @classmethod
    def decode(cls, data: bytes) -> Command:
        o = unpack(data)
        fast = _plain_command(o)
        if fast is not None:
            return fast
        return cls(read_integer(o, "id"), read_integer(o, "tick"), read_number(o, "t"),
                   _vec2(o.get("cmd"), "cmd"))


@dataclass(frozen=True)
class Truth:
    """World → log: the ground truth at a control tick."""

    tick: int
    t: float
    ids: tuple[int, ...]
    poses: tuple[tuple[float, float, float], ...]

    def encode(self) -> bytes:
        return pack({"v": VERSION, "t": self.t, "tick": self.tick, "ids": list(self.ids),
                     "poses": [list(p) for p in self.poses]})

    def plain(self) -> bool:
        """As ``Sense.plain``, for a truth."""
        ids, poses = self.ids, self.poses
        return (type(self.tick) is int and self.tick >= 0 and type(ids) is tuple
                and type(poses) is tuple and len(ids) == len(poses) and len(ids) <= MAX_ROBOTS
                and set(map(type, ids)) <= {int} and set(map(type, poses)) <= {tuple}
                and set(map(len, poses)) <= {3}
                and _finite_floats((self.t, *itertools.chain.from_iterable(poses))))

    @classmethod
    def decode(cls, data: bytes) -> Truth:
        o = unpack(data)
        fast = _plain_truth(o)
        if fast is not None:
            return fast
        ids, poses = o.get("ids"), o.get("poses")
        if (not isinstance(ids, list) or not isinstance(poses, list)
                or len(ids) != len(poses) or len(ids) > MAX_ROBOTS):
            raise MessageError("bad_field", "ids/poses")
        for i in ids:
            if isinstance(i, bool) or not isinstance(i, int):
                raise MessageError("bad_field", "ids")
        return cls(read_integer(o, "tick"), read_number(o, "t"), tuple(ids),
                   tuple(_vec3(p, "poses") for p in poses))


def encode_obstacles(obstacles: tuple[Obstacle, ...]) -> bytes:
    """World → log, once: {"v": 1, "obstacles": [...]}."""
    return pack({"v": VERSION, "obstacles": [o.to_dict() for o in obstacles]})


def decode_obstacles(data: bytes) -> tuple[Obstacle, ...]:
    return read_obstacles(unpack(data))


@dataclass(frozen=True)
class Event:
    """Something that happened: kind in joined, left, watchdog, collision, impair, ..."""

    t: float
    kind: str
    id: int | None = None
    detail: dict = field(default_factory=dict)

    def encode(self) -> bytes:
        obj = {"v": VERSION, "t": self.t, "kind": self.kind, "detail": self.detail}
        if self.id is not None:
            obj["id"] = self.id
        return pack(obj)

    @classmethod
    def decode(cls, data: bytes) -> Event:
        o = unpack(data)
        kind, detail = o.get("kind"), o.get("detail", {})
        if not isinstance(kind, str) or not isinstance(detail, dict):
            raise MessageError("bad_field", "kind/detail")
        rid = o.get("id")
        if rid is not None:
            rid = read_integer(o, "id")
        return cls(read_number(o, "t"), kind, rid, detail)


@dataclass(frozen=True)
class RunStart:
    """The run's authority → robots with a ROS 2 body: tick k of the run falls at wall time
    t0 + k / control.rate (s since the epoch), until t0 + duration."""

    t0: float
    duration: float

    def encode(self) -> bytes:
        return pack({"v": VERSION, "t0": self.t0, "duration": self.duration})

    @classmethod
    def decode(cls, data: bytes) -> RunStart:
        o = unpack(data)
        run = cls(read_number(o, "t0"), read_number(o, "duration"))
        if run.t0 <= 0.0 or run.duration <= 0.0:
            raise MessageError("bad_field", "t0/duration")
        return run


@dataclass(frozen=True)
class LinkReport:
    """Robot i → log, about once a second: cumulative diagnostics of its links j → i, the
    messages it rejected so far, by reason, and how many states reached it in all (from
    every cell it listens to, re-sends included)."""

    id: int
    t: float
    links: dict
    rejected: dict = field(default_factory=dict)
    delivered: int | None = None

    def encode(self) -> bytes:
        body = {"v": VERSION, "id": self.id, "t": self.t, "links": self.links,
                "rejected": self.rejected}
        if self.delivered is not None:
            body["delivered"] = self.delivered
        return pack(body)

    @classmethod
    def decode(cls, data: bytes) -> LinkReport:
        o = unpack(data)
        links = o.get("links")
        if not isinstance(links, dict):
            raise MessageError("bad_field", "links")
        rejected = o.get("rejected", {})
        if not is_counts(rejected):
            raise MessageError("bad_field", "rejected")
        delivered = read_integer(o, "delivered") if "delivered" in o else None
        return cls(read_integer(o, "id"), read_number(o, "t"), links, rejected, delivered)


def is_counts(value: Any) -> bool:
    """A map of reason (str) → count (int ≥ 0)."""
    return isinstance(value, dict) and all(
        isinstance(k, str) and isinstance(n, int) and not isinstance(n, bool) and n >= 0
        for k, n in value.items())


@dataclass(frozen=True)
class Impair:
    """Operator → robots: change the links `links` ([[from, to], ...], or None for all)."""

    change: dict
    links: list | None = None

    def encode(self) -> bytes:
        return pack({"v": VERSION, "links": self.links, "change": self.change})

    @classmethod
    def decode(cls, data: bytes) -> Impair:
        o = unpack(data)
        change, links = o.get("change"), o.get("links")
        if not isinstance(change, dict):
            raise MessageError("bad_field", "change")
        if links is not None and (not isinstance(links, list) or not all(
                isinstance(pair, list) and len(pair) == 2
                and all(isinstance(x, int) and not isinstance(x, bool) for x in pair)
                for pair in links)):
            raise MessageError("bad_field", "links")
        return cls(change, links)

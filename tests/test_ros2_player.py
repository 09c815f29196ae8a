"""A ROS 2 robot played from rmw_zenoh's documentation alone, against `zformation launch
--no-world` with configs/ros2_fig5.toml.

Nothing here comes from the project's modules (no `zformation` import, no rosbags): the data
keys, the attachment, the liveliness tokens and the CDR layouts are written from rmw_zenoh's
own documentation and sources and from the CDR conventions of ROS 2, and the type hashes are
golden values from public sources. Four unicycles play the robots' drivers (as a diff-drive
controller would): each decodes its robot's geometry_msgs/TwistStamped by hand, integrates it,
and publishes nav_msgs/Odometry, encoded by hand, with an rmw_zenoh attachment of its own. The
test checks what a ROS 2 machine on the same Zenoh network would see, and that the fleet,
driven only by what it decoded, moves towards its goal without collisions.

Sources (ros2/rmw_zenoh as the stored copies of 2025 have it; a fetched snapshot of the
repository dates from 2024-10 and predates the positional attachment, so it was not used):

* ros2/rmw_zenoh `docs/design.md` (commit 2feea92b2e42, the zenoh-cpp 1.x version with the
  advanced publisher): "Topic and Service name mapping to Zenoh key expressions" (the data key
  `<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>`, the type name "as declared in
  DDS", e.g. `std_msgs::msg::dds_::String_`, and the examples
  `0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...`); "Graph Cache" (the node
  and entity liveliness tokens, `%` mangling, `NN`/`MP`/`MS`, the examples used in
  `test_the_players_parsers_read_rmw_zenohs_own_examples`); "Publishers" (the attachment:
  8 bytes sequence number int64 LE, 8 bytes source timestamp ns since the epoch int64 LE,
  1 byte GID length, "currently always 16", 16 bytes GID).
* ros2/rmw_zenoh `rmw_zenoh_cpp/src/detail/liveliness_utils.cpp` (commit 3411fdec149f):
  `TopicInfo` (the key's topic is the name with its leading and trailing `/` stripped),
  `Entity::make` (a token ROS 2 accepts: at least 9 chunks, none empty, `@ros2_lv`, a known
  entity kind, 13 chunks for a publisher or subscription, a QoS chunk `keyexpr_to_qos` reads),
  `qos_to_keyexpr`/`keyexpr_to_qos` (6 `:`-separated fields; history, deadline and lifespan
  `,`-pairs; liveliness a `,`-triple; an empty field means rmw_zenoh's default; enum values
  those of `str_to_qos_*`).
* ros2/rmw_zenoh `rmw_zenoh_cpp/src/detail/attachment_helpers.cpp` (commit 534747dca92a):
  `zenoh::ext::Serializer` of int64, int64 and `std::array<uint8_t, 16>`, whose length goes
  first as a varint (one byte, 0x10): 33 bytes.
* ros2/rmw_zenoh `rmw_zenoh_cpp/src/detail/rmw_publisher_data.cpp` (commit 3e19ec730c52):
  `sequence_number_(1)` and `sequence_number_++` per publisher, the timestamp from
  `get_system_time_in_ns()`; `rmw_subscription_data.cpp` (commit a72659a6a654): a sample
  without an attachment is dropped ("Unable to obtain attachment"), and a sequence number
  jump per GID counts as lost messages.
* ros2/rmw `rmw/include/rmw/types.h`: the QoS enum values (reliability 0-3, durability 0-3,
  history 0-3, liveliness 0, 1, 3, 4 and 5 = BEST_AVAILABLE).
* CDR: the 4-byte encapsulation header 00 01 00 00 (CDR_LE), each primitive aligned to its
  size counting from the byte after that header, a string as uint32 length (counting the
  NUL), its bytes and the NUL (OMG CDR as Fast-CDR writes it for ROS 2).
* eclipse-zenoh 1.10.2 (zenoh-python), its API as its own stubs (`zenoh/__init__.pyi`) give
  it: `zenoh.Config.insert_json5`, `zenoh.open`, `Session.declare_subscriber(...,
  allowed_origin=Locality.REMOTE)`, `Session.declare_publisher`, `Publisher.put(payload,
  attachment=...)`, `Session.liveliness().declare_token/get(..., timeout=...)`, `Reply.ok`,
  `Sample.payload/attachment/key_expr`, `ZBytes.to_bytes()`.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
import socket
import struct
import sys
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import zenoh

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "ros2_fig5.toml"
DURATION = 10.0  # s of run (scenario.duration)
JOIN_TIMEOUT = 10.0  # s (runtime.join_timeout)

# Golden RIHS01 type hashes (REP-2016), as rosidl_generator_type_description computes them
# for Jazzy (and as `ros2 topic info -v` shows them against real robots):
# * geometry_msgs/msg/TwistStamped: ZettaScaleLabs/ros-z
#   crates/ros-z-codegen/tests/hash_regression.rs (commit 0dee7ae8def6),
#   `test_expected_hash_twist_stamped`, "verified against rmw_zenoh_cpp interop tests"; the
#   same value in rmw_zenoh keys of public teleop code whose comment says it came from
#   `ros2 topic info /joy_teleop/cmd_vel --verbose` against the robot, and in a
#   `ros2 topic info /cmd_vel -v` capture of ros_gz_bridge ("Topic type hash: RIHS01_5f0f...").
# * nav_msgs/msg/Odometry: ZettaScaleLabs/ros-z crates/ros-z-codegen/tests/hash_regression.rs
#   (same commit), `test_expected_hash_odometry`; the same value in public tokens "captured
#   from a ROS 2 Jazzy TurtleBot3 + Nav2 simulation on rmw_zenoh".
TWIST_STAMPED_HASH = "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
ODOMETRY_HASH = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
# The DDS type names, `<pkg>::msg::dds_::<Name>_` (design.md).
TWIST_STAMPED = "geometry_msgs::msg::dds_::TwistStamped_"
ODOMETRY = "nav_msgs::msg::dds_::Odometry_"

CDR_LE = b"\x00\x01\x00\x00"  # the encapsulation header of little-endian CDR
GID_SIZE = 16  # RMW_GID_STORAGE_SIZE
ATTACHMENT = struct.Struct("<qqB16s")  # seq, source timestamp (ns), GID length, GID: 33 bytes

STEP = 0.01  # s between two integrations of the unicycles
ODOM_EVERY = 2  # steps between two odometry messages (50 Hz)
NEAR_NOW = 2.0  # s: how far a stamp may be from the clock of the receiver
MIN_PROGRESS = 0.5  # m the fleet's barycentre must have come closer to the goal


# --- CDR, by hand --------------------------------------------------------------------------

class CdrWriter:
    """Little-endian CDR: each primitive aligned to its size from the byte after the
    encapsulation header; a string as uint32 length (counting the NUL), bytes, NUL."""

    def __init__(self) -> None:
        self.body = bytearray()

    def prim(self, fmt: str, *values: float) -> None:
        size = struct.calcsize("<" + fmt.lstrip("0123456789"))
        self.body += b"\0" * (-len(self.body) % size)
        self.body += struct.pack("<" + fmt, *values)

    def string(self, text: str) -> None:
        data = text.encode() + b"\0"
        self.prim("I", len(data))
        self.body += data

    def payload(self) -> bytes:
        return CDR_LE + bytes(self.body)


class CdrReader:
    def __init__(self, payload: bytes) -> None:
        assert payload[:4] == CDR_LE, f"not little-endian CDR: header {payload[:4].hex()}"
        self.body = payload[4:]
        self.pos = 0

    def prim(self, fmt: str) -> tuple:
        size = struct.calcsize("<" + fmt.lstrip("0123456789"))
        self.pos += -self.pos % size
        values = struct.unpack_from("<" + fmt, self.body, self.pos)
        self.pos += struct.calcsize("<" + fmt)
        return values

    def string(self) -> str:
        (n,) = self.prim("I")
        data = self.body[self.pos:self.pos + n]
        assert n >= 1 and len(data) == n and data[-1] == 0, f"bad CDR string at {self.pos}"
        self.pos += n
        return data[:-1].decode()

    def end(self) -> None:
        assert self.pos == len(self.body), f"{len(self.body) - self.pos} bytes left over"


@dataclass(frozen=True)
class Twist:
    stamp_ns: int
    frame_id: str
    linear: tuple[float, float, float]
    angular: tuple[float, float, float]

    @property
    def zero(self) -> bool:
        return not any(self.linear) and not any(self.angular)


def decode_twist_stamped(payload: bytes) -> Twist:
    """geometry_msgs/TwistStamped: std_msgs/Header (builtin_interfaces/Time stamp: int32 sec,
    uint32 nanosec; string frame_id), Twist (Vector3 linear, Vector3 angular: float64 x, y, z)."""
    r = CdrReader(payload)
    sec, nanosec = r.prim("iI")
    assert nanosec < 1_000_000_000, f"header.stamp.nanosec {nanosec}"
    frame_id = r.string()
    linear = r.prim("3d")
    angular = r.prim("3d")
    r.end()
    return Twist(sec * 1_000_000_000 + nanosec, frame_id, linear, angular)


def odometry_covariance(*diagonal: float) -> list[float]:
    return [diagonal[i // 6] if i // 6 == i % 6 else 0.0 for i in range(36)]


POSE_COVARIANCE = odometry_covariance(1e-3, 1e-3, 1e6, 1e6, 1e6, 1e-2)
TWIST_COVARIANCE = odometry_covariance(1e-3, 1e-3, 1e6, 1e6, 1e6, 1e-2)


def encode_odometry(stamp_ns: int, x: float, y: float, theta: float, v: float,
                    w: float) -> bytes:
    """nav_msgs/Odometry: Header header, string child_frame_id, PoseWithCovariance pose
    (Pose: Point position, Quaternion orientation; float64[36] covariance),
    TwistWithCovariance twist (Twist; float64[36] covariance)."""
    c = CdrWriter()
    c.prim("iI", stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
    c.string("odom")
    c.string("base_link")
    c.prim("3d", x, y, 0.0)
    c.prim("4d", 0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2))
    c.prim("36d", *POSE_COVARIANCE)
    c.prim("6d", v, 0.0, 0.0, 0.0, 0.0, w)
    c.prim("36d", *TWIST_COVARIANCE)
    return c.payload()


# --- rmw_zenoh's graph, by hand -----------------------------------------------------------

def mangle(name: str) -> str:
    return name.replace("/", "%")


def data_key(domain: int, topic: str, type_name: str, type_hash: str) -> str:
    return f"{domain}/{topic.strip('/')}/{type_name}/{type_hash}"


@dataclass(frozen=True)
class Token:
    key: str
    domain: int
    zid: str
    nid: str
    eid: str
    kind: str
    enclave: str
    namespace: str
    node: str
    topic: str | None = None
    type_name: str | None = None
    type_hash: str | None = None
    qos: str | None = None


QOS_RELIABILITY = {"0", "1", "2", "3"}  # str_to_qos_reliability
QOS_DURABILITY = {"0", "1", "2", "3"}  # str_to_qos_durability
QOS_HISTORY = {"0", "1", "2", "3"}  # str_to_qos_history
QOS_LIVELINESS = {"0", "1", "3", "4", "5"}  # str_to_qos_liveliness
NUMBER = re.compile(r"[0-9]*")  # std::to_string of an unsigned, or empty for the default


def qos_problems(qos: str) -> list[str]:
    """What keyexpr_to_qos would refuse in a QoS chunk, or what qos_to_keyexpr would not
    have written (empty: well-formed)."""
    parts = qos.split(":")
    if len(parts) != 6:
        return [f"{len(parts)} ':'-fields, not 6"]
    reliability, durability, history, deadline, lifespan, liveliness = parts
    problems = []
    pairs = {"history": history.split(","), "deadline": deadline.split(","),
             "lifespan": lifespan.split(","), "liveliness": liveliness.split(",")}
    for name, fields in pairs.items():
        want = 3 if name == "liveliness" else 2
        if len(fields) != want:
            problems.append(f"{name} has {len(fields)} ','-fields, not {want}")
    if problems:
        return problems
    enums = ((reliability, QOS_RELIABILITY, "reliability"),
             (durability, QOS_DURABILITY, "durability"),
             (pairs["history"][0], QOS_HISTORY, "history"),
             (pairs["liveliness"][0], QOS_LIVELINESS, "liveliness"))
    for value, allowed, name in enums:
        if value and value not in allowed:
            problems.append(f"{name} {value!r} not one of {sorted(allowed)}")
    numbers = (("depth", pairs["history"][1]), ("deadline.sec", pairs["deadline"][0]),
               ("deadline.nsec", pairs["deadline"][1]), ("lifespan.sec", pairs["lifespan"][0]),
               ("lifespan.nsec", pairs["lifespan"][1]),
               ("liveliness_lease.sec", pairs["liveliness"][1]),
               ("liveliness_lease.nsec", pairs["liveliness"][2]))
    for name, value in numbers:
        if not NUMBER.fullmatch(value):
            problems.append(f"{name} {value!r} not a decimal number")
    return problems


def parse_token(key: str) -> Token:
    """A liveliness token read as rmw_zenoh's Entity::make reads it, stricter where
    rmw_zenoh's writer leaves no choice (exactly 9 chunks for a node, 13 for a topic)."""
    chunks = key.split("/")
    assert len(chunks) >= 9, f"{key}: {len(chunks)} chunks, fewer than 9"
    assert all(chunks), f"{key}: an empty chunk"
    assert chunks[0] == "@ros2_lv", f"{key}: not in @ros2_lv"
    assert chunks[1].isdigit(), f"{key}: domain {chunks[1]!r}"
    kind = chunks[5]
    assert kind in ("NN", "MP", "MS", "SS", "SC"), f"{key}: entity kind {kind!r}"
    assert re.fullmatch(r"[0-9a-f]{1,32}", chunks[2]), f"{key}: zid {chunks[2]!r}"
    common = dict(key=key, domain=int(chunks[1]), zid=chunks[2], nid=chunks[3], eid=chunks[4],
                  kind=kind, enclave=chunks[6], namespace=chunks[7], node=chunks[8])
    if kind == "NN":
        assert len(chunks) == 9, f"{key}: a node token of {len(chunks)} chunks, not 9"
        assert chunks[3] == chunks[4], f"{key}: node id {chunks[3]} != {chunks[4]}"
        return Token(**common)
    assert len(chunks) == 13, f"{key}: a {kind} token of {len(chunks)} chunks, not 13"
    problems = qos_problems(chunks[12])
    assert not problems, f"{key}: QoS chunk {chunks[12]!r}: {problems}"
    return Token(**common, topic=chunks[9], type_name=chunks[10], type_hash=chunks[11],
                 qos=chunks[12])


# --- the four drivers ---------------------------------------------------------------------

@dataclass
class Command:
    seq: int
    source_ns: int
    gid: bytes
    twist: Twist
    received_ns: int


class Player:
    """The robots' drivers: a unicycle per robot, in its odom frame from zero, driven by the
    latest TwistStamped decoded from its cmd_vel, publishing its odometry at 50 Hz."""

    def __init__(self, session: zenoh.Session, config: dict) -> None:
        body = config["body"]
        self.domain = body["domain_id"]
        self.ids = [r["id"] for r in config["robots"]]
        self.starts = {r["id"]: tuple(r["pose"]) for r in config["robots"]}
        self.namespaces = {i: body["namespace"].format(id=i) for i in self.ids}
        self.cmd_topics = {i: f"{self.namespaces[i]}/{body['cmd_vel']}" for i in self.ids}
        self.odom_topics = {i: f"{self.namespaces[i]}/{body['odom']}" for i in self.ids}
        self.cmd_keys = {data_key(self.domain, self.cmd_topics[i], TWIST_STAMPED,
                                  TWIST_STAMPED_HASH): i for i in self.ids}
        self.session = session
        self.zid = str(session.zid())
        self.cond = threading.Condition()
        self.commands: dict[int, list[Command]] = {i: [] for i in self.ids}
        self.refused: list[str] = []  # cmd_vel samples a ROS 2 subscription would not take
        self.other_keys: dict[str, int] = {}
        self.velocity = {i: (0.0, 0.0) for i in self.ids}
        self.odom = {i: [0.0, 0.0, 0.0] for i in self.ids}
        self.min_gap = (math.inf, None, 0.0)  # (distance, pair, t)
        self.stop = threading.Event()
        self.failure: BaseException | None = None
        self.tokens = []
        self.publishers = {}
        self.gids = {}
        ids = itertools.count()
        for i in self.ids:
            self.declare_node(i, next(ids), ids)
        self.subscriber = session.declare_subscriber(f"{self.domain}/**", self.on_sample,
                                                     allowed_origin=zenoh.Locality.REMOTE)
        self.thread = threading.Thread(target=self.run, name="player", daemon=True)

    def declare_node(self, i: int, nid: int, ids) -> None:
        """A ROS 2 node of our own per robot (its driver), with its odometry publisher and its
        cmd_vel subscription in the graph, as rmw_zenoh would declare them."""
        ns, node, qos = mangle(self.namespaces[i]), "diff_drive_controller", "::,10:,:,:,,"
        base = f"@ros2_lv/{self.domain}/{self.zid}/{nid}"
        liveliness = self.session.liveliness()
        self.tokens.append(liveliness.declare_token(f"{base}/{nid}/NN/%/{ns}/{node}"))
        self.tokens.append(liveliness.declare_token(
            f"{base}/{next(ids)}/MP/%/{ns}/{node}/{mangle(self.odom_topics[i])}/{ODOMETRY}/"
            f"{ODOMETRY_HASH}/{qos}"))
        self.tokens.append(liveliness.declare_token(
            f"{base}/{next(ids)}/MS/%/{ns}/{node}/{mangle(self.cmd_topics[i])}/{TWIST_STAMPED}/"
            f"{TWIST_STAMPED_HASH}/{qos}"))
        self.publishers[i] = self.session.declare_publisher(
            data_key(self.domain, self.odom_topics[i], ODOMETRY, ODOMETRY_HASH))
        self.gids[i] = hashlib.md5(f"player {self.odom_topics[i]}".encode()).digest()

    def on_sample(self, sample: zenoh.Sample) -> None:
        received_ns = time.time_ns()
        key = str(sample.key_expr)
        if "cmd_vel" not in key:
            with self.cond:
                self.other_keys[key] = self.other_keys.get(key, 0) + 1
            return
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        payload = sample.payload.to_bytes()
        i = self.cmd_keys.get(key)
        try:
            assert i is not None, "not the key of a robot's cmd_vel"
            assert attachment is not None, "no attachment"
            assert len(attachment) == ATTACHMENT.size, f"attachment of {len(attachment)} bytes"
            seq, source_ns, gid_size, gid = ATTACHMENT.unpack(attachment)
            assert gid_size == GID_SIZE, f"GID length byte {gid_size}"
            twist = decode_twist_stamped(payload)
        except (AssertionError, struct.error, UnicodeDecodeError) as exc:
            with self.cond:
                self.refused.append(f"{key}: {exc} (attachment {attachment!r}, payload "
                                    f"{payload.hex()})")
                self.cond.notify_all()
            return
        with self.cond:
            self.commands[i].append(Command(seq, source_ns, gid, twist, received_ns))
            self.velocity[i] = (twist.linear[0], twist.angular[2])
            self.cond.notify_all()

    def shared(self, i: int) -> tuple[float, float]:
        """Robot i's position in the fleet's frame: its configured start pose composed with
        its odometry."""
        x0, y0, t0 = self.starts[i]
        x, y, _ = self.odom[i]
        return (x0 + math.cos(t0) * x - math.sin(t0) * y,
                y0 + math.sin(t0) * x + math.cos(t0) * y)

    def barycentre(self) -> tuple[float, float]:
        with self.cond:
            points = [self.shared(i) for i in self.ids]
        return (sum(p[0] for p in points) / len(points), sum(p[1] for p in points) / len(points))

    def run(self) -> None:
        try:
            self.drive()
        except BaseException as exc:
            with self.cond:
                self.failure = exc
                self.cond.notify_all()
            raise

    def drive(self) -> None:
        seq = 0
        last = time.monotonic()
        for step in itertools.count():
            if self.stop.wait(max(0.0, last + STEP - time.monotonic())):
                return
            now = time.monotonic()
            dt, last = now - last, now
            with self.cond:
                for i in self.ids:
                    v, w = self.velocity[i]
                    x, y, theta = self.odom[i]
                    mid = theta + w * dt / 2
                    self.odom[i] = [x + v * math.cos(mid) * dt, y + v * math.sin(mid) * dt,
                                    theta + w * dt]
                points = {i: self.shared(i) for i in self.ids}
                for a, b in itertools.combinations(self.ids, 2):
                    gap = math.dist(points[a], points[b])
                    if gap < self.min_gap[0]:
                        self.min_gap = (gap, (a, b), now)
                odom = {i: (*self.odom[i], *self.velocity[i]) for i in self.ids}
            if step % ODOM_EVERY:
                continue
            seq += 1
            for i in self.ids:
                stamp = time.time_ns()
                self.publishers[i].put(encode_odometry(stamp, *odom[i]),
                                       attachment=ATTACHMENT.pack(seq, stamp, GID_SIZE,
                                                                  self.gids[i]))

    def wait(self, predicate, timeout: float, what: str) -> None:
        with self.cond:
            if not self.cond.wait_for(lambda: self.failure is not None or predicate(), timeout):
                raise AssertionError(f"{what} within {timeout:g} s; commands so far "
                                     f"{ {i: len(c) for i, c in self.commands.items()} }, "
                                     f"refused {self.refused[:3]}, other keys "
                                     f"{sorted(self.other_keys)[:10]}")
            assert self.failure is None, f"the drivers failed: {self.failure!r}"

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join(5.0)
        self.subscriber.undeclare()
        for token in self.tokens:
            token.undeclare()
        for publisher in self.publishers.values():
            publisher.undeclare()


def wait_listening(port: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), 0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise AssertionError(f"nothing listens on 127.0.0.1:{port}") from None
            time.sleep(0.05)


def open_client(endpoint: str) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def graph(session: zenoh.Session, domain: int, own_zid: str) -> list[Token]:
    replies = session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=5.0)
    keys = sorted({str(reply.ok.key_expr) for reply in replies if reply.ok is not None})
    return [parse_token(k) for k in keys if k.split("/")[2] != own_zid]


# --- the tests ----------------------------------------------------------------------------

def test_the_players_parsers_read_rmw_zenohs_own_examples():
    """The hand-written codecs against rmw_zenoh's design.md examples and the CDR rules."""
    listener = parse_token("@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener")
    assert (listener.domain, listener.kind, listener.namespace, listener.node) == (
        2, "NN", "%", "listener")
    talker = parse_token(
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        "std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db12880217435"
        "03259e948f6b1a18/::,7:,:,:,,")
    assert (talker.kind, talker.eid, talker.topic, talker.qos) == ("MP", "10", "%chatter",
                                                                     "::,7:,:,:,,")
    assert data_key(0, "/robot1/chatter", "std_msgs::msg::dds_::String_", "RIHS01_x") == (
        "0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_x")
    for good in ("::,10:,:,:,,", "2::,1:,:,:,,", "1:2:1,5:1,500:3,4:3,1,0"):
        assert qos_problems(good) == [], good
    for bad in ("::,10:,:,", ":::,:,:,,", "9::,10:,:,:,,", "::,ten:,:,:,,", "::,10:,:,:2,,"):
        assert qos_problems(bad), bad

    # TwistStamped with frame_id "base_link": the string ends at 12 + 10 = 22, the twist
    # starts at 24 (aligned to 8 after the header), 76 bytes in all.
    body = struct.pack("<iII", 1_700_000_000, 5, 10) + b"base_link\0" + b"\0\0"
    body += struct.pack("<6d", 0.5, 0.0, 0.0, 0.0, 0.0, -0.25)
    twist = decode_twist_stamped(CDR_LE + body)
    assert len(CDR_LE + body) == 76
    assert (twist.stamp_ns, twist.frame_id, twist.linear[0], twist.angular[2]) == (
        1_700_000_000_000_000_005, "base_link", 0.5, -0.25)
    empty = CDR_LE + struct.pack("<iII", 0, 0, 1) + b"\0" + b"\0" * 3 + bytes(48)
    assert decode_twist_stamped(empty).zero and len(empty) == 68

    # Odometry: "odom\0" at 12..17, child_frame_id's length at 20, "base_link\0" at 24..34,
    # the pose from 40, then 7 + 36 + 6 + 36 doubles: 720 bytes after the header.
    odom = encode_odometry(1_700_000_000_123_456_789, 1.0, 2.0, math.pi / 2, 0.3, 0.1)
    assert odom[:4] == CDR_LE and len(odom) == 4 + 720
    b = odom[4:]
    assert struct.unpack_from("<iII", b, 0) == (1_700_000_000, 123_456_789, 5)
    assert b[12:17] == b"odom\0" and b[17:20] == bytes(3)
    assert struct.unpack_from("<I", b, 20) == (10,) and b[24:34] == b"base_link\0"
    assert struct.unpack_from("<3d", b, 40) == (1.0, 2.0, 0.0)
    qz, qw = struct.unpack_from("<2d", b, 80)
    assert math.isclose(qz, math.sqrt(0.5)) and math.isclose(qw, math.sqrt(0.5))
    assert struct.unpack_from("<d", b, 96 + 288)[0] == 0.3
    assert struct.unpack_from("<d", b, 96 + 288 + 40)[0] == 0.1
    assert len(ATTACHMENT.pack(1, 2, GID_SIZE, bytes(16))) == 33


def test_a_ros2_robot_from_rmw_zenohs_documentation_drives_with_the_fleet(tmp_path, free_port,
                                                                          processes):
    config = tomllib.loads(CONFIG.read_text())
    body = config["body"]
    assert body["kind"] == "ros2" and body["cmd_type"] == "TwistStamped"
    assert body["frame"] == "odom"
    endpoint = f"tcp/127.0.0.1:{free_port}"
    launch = processes.start(
        [sys.executable, "-m", "zformation", "launch", str(CONFIG), "--no-world",
         "--out", str(tmp_path / "run.mcap"), "--set", f'network.world_listen=["{endpoint}"]',
         "--set", f"scenario.duration={DURATION:g}",
         "--set", f"runtime.join_timeout={JOIN_TIMEOUT:g}", "--json"], "launch")
    started = time.monotonic()
    launch.wait_event("launch", "started", 30.0, child="router")
    wait_listening(free_port, 20.0)
    session = open_client(endpoint)
    player = None
    try:
        player = Player(session, config)
        ids = player.ids
        goal = tuple(config["control"]["goal"])
        initial = math.dist(player.barycentre(), goal)
        player.thread.start()

        # Every robot commands its unicycle; then the graph, while they run.
        player.wait(lambda: all(len(player.commands[i]) >= 5 for i in ids),
                    JOIN_TIMEOUT + 30.0, "every robot commanding")
        tokens = graph(session, player.domain, player.zid)

        assert launch.wait(DURATION + JOIN_TIMEOUT + 40.0) == 0, launch.text()[-3000:]
        # The last command of each robot is its zero on exit: it came before the launch
        # ended, give our session a moment to hand it over.
        player.wait(lambda: all(player.commands[i] and player.commands[i][-1].twist.zero
                                for i in ids), 3.0, "a zero command last from every robot")
        final = math.dist(player.barycentre(), goal)
        run_time = time.monotonic() - started
    finally:
        if player is not None:
            player.close()
        session.close()
        for event in launch.events():
            if event.get("event") == "started" and "child_pid" in event:
                processes.adopt(event["child_pid"])

    # cmd_vel: only on the documented keys, every sample one a ROS 2 subscription takes.
    with player.cond:
        commands = {i: list(c) for i, c in player.commands.items()}
        refused = list(player.refused)
    assert not refused, refused[:5]
    assert player.cmd_keys == {
        f"0/robot{i}/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/{TWIST_STAMPED_HASH}": i
        for i in ids}

    # Attachments: a sequence from 1, one by one, a timestamp of now, one GID per publisher.
    gids = {}
    for i in ids:
        cmds = commands[i]
        seqs = [c.seq for c in cmds]
        assert seqs == list(range(1, len(cmds) + 1)), f"robot {i}: sequence numbers {seqs[:20]}"
        assert {c.gid for c in cmds} == {cmds[0].gid}, f"robot {i}: several GIDs"
        assert len(cmds[0].gid) == GID_SIZE
        gids[i] = cmds[0].gid
        for c in cmds:
            assert abs(c.source_ns - c.received_ns) < NEAR_NOW * 1e9, (i, c)
            assert abs(c.twist.stamp_ns - c.received_ns) < NEAR_NOW * 1e9, (i, c)
            assert c.twist.linear[1:] == (0.0, 0.0) and c.twist.angular[:2] == (0.0, 0.0), (i, c)
        assert any(not c.twist.zero for c in cmds), f"robot {i} never moved its robot"
        assert cmds[-1].twist.zero, f"robot {i}: last command {cmds[-1].twist}"
    assert len(set(gids.values())) == len(ids), f"GIDs shared between robots: {gids}"

    # The graph: a node per robot in its namespace, its cmd_vel publisher and its odometry
    # subscription, with the types and hashes a ROS 2 machine expects.
    for i in ids:
        ns = mangle(player.namespaces[i])
        name = f"zformation_robot_{i}"
        nodes = [t for t in tokens if t.kind == "NN" and (t.namespace, t.node) == (ns, name)]
        assert len(nodes) == 1, (i, [t.key for t in tokens])
        node = nodes[0]
        assert (node.domain, node.enclave) == (player.domain, "%"), node.key
        mine = [t for t in tokens if (t.zid, t.nid) == (node.zid, node.nid) and t.kind != "NN"]
        assert all((t.namespace, t.node) == (ns, name) for t in mine), [t.key for t in mine]
        cmd = [(t.type_name, t.type_hash) for t in mine
               if t.kind == "MP" and t.topic == mangle(player.cmd_topics[i])]
        odom = [(t.type_name, t.type_hash) for t in mine
                if t.kind == "MS" and t.topic == mangle(player.odom_topics[i])]
        assert cmd == [(TWIST_STAMPED, TWIST_STAMPED_HASH)], (i, [t.key for t in mine])
        assert odom == [(ODOMETRY, ODOMETRY_HASH)], (i, [t.key for t in mine])
        assert len({t.eid for t in mine}) == len(mine), [t.key for t in mine]
    assert len({(t.zid, t.nid) for t in tokens if t.kind == "NN"
                and t.node.startswith("zformation_robot_")}) == len(ids)

    # The unicycles, driven only by what they decoded, took the fleet towards its goal
    # without two of them meeting.
    gap, pair, _ = player.min_gap
    assert gap >= 2 * config["world"]["robot_radius"], f"robots {pair} came within {gap:.3f} m"
    assert final < initial - MIN_PROGRESS, f"barycentre {initial:.2f} m -> {final:.2f} m"
    print(f"ros2 player: {sum(map(len, commands.values()))} commands, barycentre "
          f"{initial:.2f} -> {final:.2f} m from the goal, closest pair {pair} {gap:.2f} m, "
          f"{len(tokens)} tokens, {run_time:.1f} s")

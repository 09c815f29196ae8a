"""The rmw_zenoh wire format (ROS 2 Jazzy 0.2.4+, Kilted, Rolling): data keys, the sample
attachment, the graph's liveliness tokens and the GIDs. Pure: strings and bytes, no zenoh.

Sources, all in ros2/rmw_zenoh (rmw_zenoh_cpp/src/detail/ unless said): docs/design.md,
liveliness_utils.cpp (TopicInfo, Entity, qos_to_keyexpr, mangle_name), qos.cpp (the
defaults an empty QoS field stands for), attachment_helpers.cpp, rmw_publisher_data.cpp.

What a ROS 2 tool on the same Zenoh network needs to list our nodes and topics
(``ros2 node list``, ``ros2 topic list -t``): one liveliness token per node and per
publisher or subscription under ``@ros2_lv/<domain>/`` (rmw_zenoh subscribes to
``graph_keyexpr(domain)`` and queries it at start-up); the admin space plays no part.
rmw_zenoh's default session (rmw_zenoh_cpp/config/DEFAULT_RMW_ZENOH_SESSION_CONFIG.json5) is a
peer that connects to the router at ``tcp/localhost:7447`` (``rmw_zenohd`` listens on
``tcp/[::]:7447``), listens on ``tcp/localhost:0``, has multicast scouting off and gossip
scouting on (peers gossip to the router only), and timestamping on (needed by the
publication cache of TRANSIENT_LOCAL publishers); ``ZENOH_SESSION_CONFIG_URI``,
``ZENOH_CONFIG_OVERRIDE`` and ``ZENOH_ROUTER_CHECK_ATTEMPTS`` change it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, replace
from enum import IntEnum, StrEnum
from typing import NamedTuple

ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16  # RMW_GID_STORAGE_SIZE since Iron


# --- names -------------------------------------------------------------------------------


def dds_type_name(type_name: str) -> str:
    """'geometry_msgs/msg/Twist' -> 'geometry_msgs::msg::dds_::Twist_'."""
    pkg, kind, name = type_name.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def ros_type_name(dds_name: str) -> str | None:
    """Inverse of ``dds_type_name``; None if `dds_name` is not one."""
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or len(parts[3]) < 2 or parts[3][-1] != "_":
        return None
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def resolve(namespace: str, name: str) -> str:
    """A topic's fully qualified name: `name` as is if it starts with "/", else under
    `namespace` ("/robot1" and "odom" -> "/robot1/odom")."""
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}"


def _is_decimal(text: str) -> bool:
    return text.isascii() and text.isdigit()


def mangle(name: str) -> str:
    """A name as one key chunk: every "/" becomes "%" (liveliness_utils.cpp mangle_name)."""
    return name.replace("/", "%")


def demangle(chunk: str) -> str:
    """Inverse of ``mangle``."""
    return chunk.replace("%", "/")


# --- data keys ---------------------------------------------------------------------------


def topic_key(domain_id: int, topic: str, type_name: str, type_hash: str) -> str:
    """The data key of a topic or service: <domain>/<name without its leading />/<dds type>/
    <hash>. The name's inner "/" stay (TopicInfo: strip_slashes, not mangle_name)."""
    name = topic.removeprefix("/").removesuffix("/")
    return f"{domain_id}/{name}/{dds_type_name(type_name)}/{type_hash}"


@dataclass(frozen=True)
class TopicKey:
    domain_id: int
    topic: str  # fully qualified, with its leading "/"
    type_name: str  # "nav_msgs/msg/Odometry"
    type_hash: str  # "RIHS01_<64 hex>"


def parse_topic_key(key: str) -> TopicKey | None:
    """The parts of a data key written by ``topic_key``; None for any other key."""
    parts = key.split("/")
    if len(parts) < 4 or not _is_decimal(parts[0]) or not parts[-1].startswith("RIHS01_"):
        return None
    type_name = ros_type_name(parts[-2])
    if type_name is None:
        return None
    return TopicKey(int(parts[0]), "/" + "/".join(parts[1:-2]), type_name, parts[-1])


# --- the attachment of every sample, request and reply -------------------------------------

_SEQ_AND_TIME = struct.Struct("<qq")
ATTACHMENT_SIZE = _SEQ_AND_TIME.size + 1 + GID_SIZE


@dataclass(frozen=True)
class Attachment:
    seq: int  # the publisher's (or client's) sequence number, 1 for its first sample
    timestamp_ns: int  # source timestamp, ns since the Unix epoch
    gid: bytes  # the publisher's (or client's) 16-byte GID


def encode_attachment(seq: int, timestamp_ns: int, gid: bytes) -> bytes:
    """The attachment rmw_zenoh puts on every sample (attachment_helpers.cpp, a zenoh-ext
    serialization; docs/design.md): int64 sequence number and int64 source timestamp,
    little-endian, then the GID as a sequence, its length a varint (one byte, 16) and its 16
    bytes: 33 bytes in all."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, not {len(gid)}")
    try:
        head = _SEQ_AND_TIME.pack(seq, timestamp_ns)
    except struct.error:
        raise ValueError("sequence number and timestamp are int64") from None
    return head + bytes([GID_SIZE]) + bytes(gid)


def decode_attachment(data: bytes) -> Attachment:
    """Inverse of ``encode_attachment``; ValueError for anything but its 33 bytes. The
    labelled attachment of older releases (a map of "sequence_number", "source_timestamp" and
    "source_gid" entries, before Jazzy 0.2.4 and Rolling 0.6.0, rmw_zenoh PR 601 and 605) is
    not supported."""
    if len(data) != ATTACHMENT_SIZE:
        raise ValueError(f"an attachment has {ATTACHMENT_SIZE} bytes, not {len(data)}")
    if data[_SEQ_AND_TIME.size] != GID_SIZE:
        raise ValueError(f"the GID's length is {GID_SIZE}, not {data[_SEQ_AND_TIME.size]}")
    seq, timestamp_ns = _SEQ_AND_TIME.unpack_from(data)
    return Attachment(seq, timestamp_ns, bytes(data[_SEQ_AND_TIME.size + 1:]))


# --- QoS ---------------------------------------------------------------------------------
# The enums' values are rmw's (rmw/types.h); the keyexpr writes them as numbers.


class Reliability(IntEnum):
    SYSTEM_DEFAULT = 0
    RELIABLE = 1
    BEST_EFFORT = 2
    UNKNOWN = 3
    BEST_AVAILABLE = 4


class Durability(IntEnum):
    SYSTEM_DEFAULT = 0
    TRANSIENT_LOCAL = 1
    VOLATILE = 2
    UNKNOWN = 3
    BEST_AVAILABLE = 4


class History(IntEnum):
    SYSTEM_DEFAULT = 0
    KEEP_LAST = 1
    KEEP_ALL = 2
    UNKNOWN = 3


class Liveliness(IntEnum):
    SYSTEM_DEFAULT = 0
    AUTOMATIC = 1
    MANUAL_BY_NODE = 2  # deprecated in rmw
    MANUAL_BY_TOPIC = 3
    UNKNOWN = 4
    BEST_AVAILABLE = 5


class Duration(NamedTuple):
    """rmw_time_t."""

    sec: int
    nsec: int


DURATION_INFINITE = Duration(9223372036, 854775807)  # RMW_DURATION_INFINITE


@dataclass(frozen=True)
class QoS:
    """A QoS profile as rmw_zenoh writes it in a token, after its best_available_qos
    (qos.cpp): no SYSTEM_DEFAULT, a depth of 0 made 42, unset durations made infinite. The
    default is rmw_qos_profile_default: reliable, volatile, keep last 10."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 10
    deadline: Duration = DURATION_INFINITE
    lifespan: Duration = DURATION_INFINITE
    liveliness: Liveliness = Liveliness.AUTOMATIC
    liveliness_lease: Duration = DURATION_INFINITE


QOS_DEFAULT = QoS()  # rmw_qos_profile_default
QOS_SENSOR_DATA = QoS(reliability=Reliability.BEST_EFFORT, depth=5)  # rmw_qos_profile_sensor_data
# What an empty field of the keyexpr stands for: rmw_zenoh's defaults (qos.cpp), depth 42.
_RMW_ZENOH_DEFAULT = QoS(depth=42)


def qos_to_keyexpr(qos: QoS) -> str:
    """The QoS chunk of a token (liveliness_utils.cpp qos_to_keyexpr):
    ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:
    <liveliness>,<lease s>,<ns>``, each field empty where it equals rmw_zenoh's default;
    QOS_DEFAULT is "::,10:,:,:,,"."""
    d = _RMW_ZENOH_DEFAULT

    def written(value: int, default: int) -> str:
        return "" if value == default else str(int(value))

    def duration(value: Duration, default: Duration) -> str:
        return f"{written(value.sec, default.sec)},{written(value.nsec, default.nsec)}"

    return ":".join([
        written(qos.reliability, d.reliability),
        written(qos.durability, d.durability),
        written(qos.history, d.history) + "," + written(qos.depth, d.depth),
        duration(qos.deadline, d.deadline),
        duration(qos.lifespan, d.lifespan),
        written(qos.liveliness, d.liveliness) + ","
        + duration(qos.liveliness_lease, d.liveliness_lease),
    ])


def keyexpr_to_qos(keyexpr: str) -> QoS:
    """Inverse of ``qos_to_keyexpr``, as liveliness_utils.cpp keyexpr_to_qos reads it
    (further fields and components are ignored); ValueError where it fails."""
    d = _RMW_ZENOH_DEFAULT
    parts = keyexpr.split(":")
    if len(parts) < 6:
        raise ValueError(f"QoS keyexpr {keyexpr!r}: {len(parts)} fields, not 6")
    history, deadline, lifespan, liveliness = (
        _components(parts[i], n, keyexpr) for i, n in ((2, 2), (3, 2), (4, 2), (5, 3)))
    return QoS(
        reliability=Reliability(_number(parts[0], d.reliability, keyexpr)),
        durability=Durability(_number(parts[1], d.durability, keyexpr)),
        history=History(_number(history[0], d.history, keyexpr)),
        depth=_number(history[1], d.depth, keyexpr),
        deadline=_duration(deadline, d.deadline, keyexpr),
        lifespan=_duration(lifespan, d.lifespan, keyexpr),
        liveliness=Liveliness(_number(liveliness[0], d.liveliness, keyexpr)),
        liveliness_lease=_duration(liveliness[1:], d.liveliness_lease, keyexpr),
    )


def _components(part: str, count: int, keyexpr: str) -> list[str]:
    components = part.split(",")
    if len(components) < count:
        raise ValueError(f"QoS keyexpr {keyexpr!r}: {part!r} has fewer than {count} components")
    return components


def _number(text: str, default: int, keyexpr: str) -> int:
    """An unsigned decimal, or `default` for an empty field (str_to_size_t)."""
    if not text:
        return int(default)
    if not _is_decimal(text) or int(text) >= 1 << 64:
        raise ValueError(f"QoS keyexpr {keyexpr!r}: {text!r} is not an unsigned 64-bit number")
    return int(text)


def _duration(components: list[str], default: Duration, keyexpr: str) -> Duration:
    return Duration(_number(components[0], default.sec, keyexpr),
                    _number(components[1], default.nsec, keyexpr))


# --- the graph: liveliness tokens ----------------------------------------------------------


class EntityKind(StrEnum):
    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"  # a service server
    CLIENT = "SC"  # a service client


def graph_keyexpr(domain_id: int) -> str:
    """What rmw_zenoh subscribes to, and queries at start-up, for its graph cache."""
    return f"{ADMIN_SPACE}/{domain_id}/**"


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, name: str,
               enclave: str = "/") -> str:
    """A node's liveliness token (docs/design.md, "Graph Cache"):
    ``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<name>``, names
    mangled, the root namespace and enclave ("/", or "") written "%". `zid` is the session's
    Zenoh id as Zenoh prints it (``str(session.zid())``, as rmw_zenoh's ``zid.to_string()``);
    rmw_zenoh numbers nodes and entities with one counter per session, from 0."""
    return "/".join(_node_chunks(domain_id, zid, node_id, node_id, EntityKind.NODE,
                                 enclave, namespace, name))


def entity_token(kind: EntityKind, domain_id: int, zid: str, node_id: int, entity_id: int,
                 namespace: str, node_name: str, topic: str, type_name: str, type_hash: str,
                 qos: QoS, enclave: str = "/") -> str:
    """A publisher's, subscription's, service server's or client's liveliness token: the
    node's chunks with the entity's id and kind, then the mangled fully qualified topic (or
    service) name, the DDS type name, the type hash and ``qos_to_keyexpr(qos)``:
    ``@ros2_lv/0/<zid>/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/RIHS01_…/
    ::,10:,:,:,,``."""
    if kind is EntityKind.NODE:
        raise ValueError("a node's token is node_token's")
    if not topic.startswith("/"):
        raise ValueError(f"topic {topic!r} is not fully qualified")
    chunks = _node_chunks(domain_id, zid, node_id, entity_id, kind, enclave, namespace,
                          node_name)
    chunks += [mangle(topic), mangle(dds_type_name(type_name)), mangle(type_hash),
               qos_to_keyexpr(qos)]
    return "/".join(chunks)


def _node_chunks(domain_id: int, zid: str, node_id: int, entity_id: int, kind: EntityKind,
                 enclave: str, namespace: str, name: str) -> list[str]:
    if not zid or "/" in zid:
        raise ValueError(f"zid {zid!r} is not one key chunk")
    if not name or "/" in name:
        raise ValueError(f"node name {name!r} is not a base name")
    for label, value in (("namespace", namespace), ("enclave", enclave)):
        if value and not value.startswith("/"):
            raise ValueError(f"{label} {value!r} is not absolute")
    return [ADMIN_SPACE, str(domain_id), zid, str(node_id), str(entity_id), str(kind),
            mangle(enclave or "/"), mangle(namespace or "/"), name]


@dataclass(frozen=True)
class Token:
    """A liveliness token's parts, names in their ROS form ("/" for the root namespace)."""

    kind: EntityKind
    domain_id: int
    zid: str
    node_id: str
    entity_id: str
    enclave: str
    namespace: str
    node_name: str
    topic: str | None = None  # the topic or service name; None for a node
    type_name: str | None = None  # "std_msgs/msg/String" (the DDS name if it is not one)
    type_hash: str | None = None
    qos: QoS | None = None


_NODE_CHUNKS = 9
_ENTITY_CHUNKS = 13


def parse_token(key: str) -> Token | None:
    """The parts of a liveliness token as rmw_zenoh's Entity::make(keyexpr) reads it; None
    where it would refuse it (too few or empty chunks, another admin space, an unknown kind,
    a bad QoS). Further chunks, such as the ``backends:…`` of Rolling's buffer-aware
    endpoints (rmw_zenoh PR 930), are ignored."""
    parts = key.split("/")
    if (len(parts) < _NODE_CHUNKS or "" in parts or parts[0] != ADMIN_SPACE
            or not _is_decimal(parts[1])):
        return None
    try:
        kind = EntityKind(parts[5])
    except ValueError:
        return None
    node = Token(kind, int(parts[1]), parts[2], parts[3], parts[4], demangle(parts[6]),
                 demangle(parts[7]), demangle(parts[8]))
    if kind is EntityKind.NODE:
        return node
    if len(parts) < _ENTITY_CHUNKS:
        return None
    try:
        qos = keyexpr_to_qos(parts[12])
    except ValueError:
        return None
    dds_name = demangle(parts[10])
    return replace(node, topic=demangle(parts[9]), type_name=ros_type_name(dds_name) or dds_name,
                   type_hash=demangle(parts[11]), qos=qos)


# --- GIDs ----------------------------------------------------------------------------------


def make_gid(token: str) -> bytes:
    """The 16-byte GID rmw_zenoh gives the entity of liveliness token `token` (Entity::Entity
    in liveliness_utils.cpp): the XXH3 128-bit hash of the token, its low then its high
    64-bit half, each little-endian (a memcpy on a little-endian host)."""
    low, high = _xxh3_128(token.encode())
    return low.to_bytes(8, "little") + high.to_bytes(8, "little")


# XXH3 128-bit, seed 0 and the default secret, after the XXH3 algorithm of xxHash
# (Cyan4973/xxHash, doc/xxhash_spec.md), as rmw_zenoh's simplified_xxhash3.cpp carries it.

_M64 = (1 << 64) - 1
_P32_1, _P32_2, _P32_3 = 0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D
_P64_1, _P64_2 = 0x9E3779B185EBCA87, 0xC2B2AE3D27D4EB4F
_P64_3, _P64_4, _P64_5 = 0x165667B19E3779F9, 0x85EBCA77C2B2AE63, 0x27D4EB2F165667C5
_PRIME_MX1, _PRIME_MX2 = 0x165667919E3779F9, 0x9FB21C651E98DF25
_SECRET = bytes.fromhex(
    "b8fe6c3923a44bbe7c01812cf721ad1cded46de9839097db7240a4a4b7b3671f"
    "cb79e64eccc0e578825ad07dccff7221b8084674f743248ee03590e6813a264c"
    "3c2852bb91c300cb88d0658b1b532ea371644897a20df94e3819ef46a9deacd8"
    "a8fa763fe39c343ff9dcbbc7c70b4f1d8a51e04bcdb45931c89f7ec9d9787364"
    "eac5ac8334d3ebc3c581a0fffa1363eb170ddd51b7f0da49d316552629d4689e"
    "2b16be587d47a1fc8ff8b8d17ad031ce45cb3a8f95160428afd7fbcabb4b407e")
_STRIPE = 64
_STRIPES_PER_BLOCK = (len(_SECRET) - _STRIPE) // 8
_ACC_INIT = (_P32_3, _P64_1, _P64_2, _P64_3, _P64_4, _P32_2, _P64_5, _P32_1)


def _le64(data: bytes, offset: int) -> int:
    return int.from_bytes(data[offset:offset + 8], "little")


def _le32(data: bytes, offset: int) -> int:
    return int.from_bytes(data[offset:offset + 4], "little")


def _fold(a: int, b: int) -> int:
    product = a * b
    return (product & _M64) ^ (product >> 64)


def _avalanche(h: int) -> int:
    h ^= h >> 37
    h = (h * _PRIME_MX1) & _M64
    return h ^ (h >> 32)


def _avalanche64(h: int) -> int:
    h ^= h >> 33
    h = (h * _P64_2) & _M64
    h ^= h >> 29
    h = (h * _P64_3) & _M64
    return h ^ (h >> 32)


def _mix16(data: bytes, offset: int, secret_offset: int) -> int:
    return _fold(_le64(data, offset) ^ _le64(_SECRET, secret_offset),
                 _le64(data, offset + 8) ^ _le64(_SECRET, secret_offset + 8))


def _mix32(acc: tuple[int, int], data: bytes, first: int, second: int,
           secret_offset: int) -> tuple[int, int]:
    low, high = acc
    low = ((low + _mix16(data, first, secret_offset)) & _M64)
    low ^= (_le64(data, second) + _le64(data, second + 8)) & _M64
    high = ((high + _mix16(data, second, secret_offset + 16)) & _M64)
    high ^= (_le64(data, first) + _le64(data, first + 8)) & _M64
    return low, high


def _xxh3_128(data: bytes) -> tuple[int, int]:
    """(low64, high64) of XXH3_128bits(data)."""
    n = len(data)
    if n <= 16:
        return _xxh3_128_upto16(data)
    if n <= 240:
        return _xxh3_128_upto240(data)
    return _xxh3_128_long(data)


def _xxh3_128_upto16(data: bytes) -> tuple[int, int]:
    n = len(data)
    if n == 0:
        return (_avalanche64(_le64(_SECRET, 64) ^ _le64(_SECRET, 72)),
                _avalanche64(_le64(_SECRET, 80) ^ _le64(_SECRET, 88)))
    if n <= 3:
        low32 = (data[0] << 16) | (data[n >> 1] << 24) | data[n - 1] | (n << 8)
        swapped = int.from_bytes(low32.to_bytes(4, "little"), "big")
        high32 = ((swapped << 13) | (swapped >> 19)) & 0xFFFFFFFF
        return (_avalanche64(low32 ^ (_le32(_SECRET, 0) ^ _le32(_SECRET, 4))),
                _avalanche64(high32 ^ (_le32(_SECRET, 8) ^ _le32(_SECRET, 12))))
    if n <= 8:
        keyed = (_le32(data, 0) + (_le32(data, n - 4) << 32)) ^ (
            _le64(_SECRET, 16) ^ _le64(_SECRET, 24))
        product = keyed * ((_P64_1 + (n << 2)) & _M64)
        low, high = product & _M64, product >> 64
        high = (high + (low << 1)) & _M64
        low ^= high >> 3
        low ^= low >> 35
        low = (low * _PRIME_MX2) & _M64
        low ^= low >> 28
        return low, _avalanche(high)
    input_high = _le64(data, n - 8)
    product = (_le64(data, 0) ^ input_high ^ _le64(_SECRET, 32) ^ _le64(_SECRET, 40)) * _P64_1
    low, high = product & _M64, product >> 64
    low = (low + ((n - 1) << 54)) & _M64
    input_high ^= _le64(_SECRET, 48) ^ _le64(_SECRET, 56)
    high = (high + input_high + (input_high & 0xFFFFFFFF) * (_P32_2 - 1)) & _M64
    low ^= int.from_bytes(high.to_bytes(8, "little"), "big")
    product = low * _P64_2
    low, high = product & _M64, ((product >> 64) + high * _P64_2) & _M64
    return _avalanche(low), _avalanche(high)


def _xxh3_128_upto240(data: bytes) -> tuple[int, int]:
    n = len(data)
    acc = ((n * _P64_1) & _M64, 0)
    if n <= 128:
        for i in range((n - 1) // 32, -1, -1):  # the pairs of 16-byte blocks, inner first
            acc = _mix32(acc, data, 16 * i, n - 16 * (i + 1), 32 * i)
    else:
        for i in range(4):
            acc = _mix32(acc, data, 32 * i, 32 * i + 16, 32 * i)
        acc = (_avalanche(acc[0]), _avalanche(acc[1]))
        for i in range(160, n + 1, 32):
            acc = _mix32(acc, data, i - 32, i - 16, 3 + i - 160)
        acc = _mix32(acc, data, n - 16, n - 32, 136 - 17 - 16)
    low, high = acc
    return (_avalanche((low + high) & _M64),
            (-_avalanche((low * _P64_1 + high * _P64_4 + n * _P64_2) & _M64)) & _M64)


def _xxh3_128_long(data: bytes) -> tuple[int, int]:
    n = len(data)
    acc = list(_ACC_INIT)

    def accumulate(offset: int, secret_offset: int) -> None:
        for lane in range(8):
            value = _le64(data, offset + 8 * lane)
            key = value ^ _le64(_SECRET, secret_offset + 8 * lane)
            acc[lane ^ 1] = (acc[lane ^ 1] + value) & _M64
            acc[lane] = (acc[lane] + (key & 0xFFFFFFFF) * (key >> 32)) & _M64

    block = _STRIPE * _STRIPES_PER_BLOCK
    blocks = (n - 1) // block
    for b in range(blocks):
        for s in range(_STRIPES_PER_BLOCK):
            accumulate(b * block + s * _STRIPE, 8 * s)
        for lane in range(8):  # scramble
            a = acc[lane] ^ (acc[lane] >> 47) ^ _le64(_SECRET, len(_SECRET) - _STRIPE + 8 * lane)
            acc[lane] = (a * _P32_1) & _M64
    for s in range(((n - 1) - block * blocks) // _STRIPE):
        accumulate(blocks * block + s * _STRIPE, 8 * s)
    accumulate(n - _STRIPE, len(_SECRET) - _STRIPE - 7)

    def merge(secret_offset: int, start: int) -> int:
        total = start
        for i in range(4):
            total += _fold(acc[2 * i] ^ _le64(_SECRET, secret_offset + 16 * i),
                           acc[2 * i + 1] ^ _le64(_SECRET, secret_offset + 16 * i + 8))
        return _avalanche(total & _M64)

    return (merge(11, (n * _P64_1) & _M64),
            merge(len(_SECRET) - 64 - 11, ~(n * _P64_2) & _M64))

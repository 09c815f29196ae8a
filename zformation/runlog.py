"""The MCAP run log: one channel per Zenoh key, msgpack payloads, the config as metadata.

Beside them, the viewer channels (zformation/viz/viewer.py): JSON messages with a
``jsonschema`` schema record each, which Foxglove and PlotJuggler open, and the ROS 2
topics the recorder saw on rmw_zenoh keys: CDR payloads on channels named by their ROS 2
topic, with a ``ros2msg`` schema record (see ``RunLogWriter.typed_channel``). ``read_raw``
and the analysis read only the msgpack ones; ``read_raw(keep_cdr=True)`` also keeps the
cdr channels (for the rosbag2 export). The only module that imports mcap. Writing is
chunked and zstd-compressed; reading is sequential and tolerant, so a file cut short by a
crash still yields every complete chunk (``RunLog.truncated`` says so).
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from zformation.control.geometry import Obstacle
from zformation.errors import RunLogError
from zformation.net import keys
from zformation.net.messages import MessageError, State, Truth, decode_obstacles, unpack

CONFIG_METADATA = "zformation.config"
LIBRARY = "zformation"
ENCODING = "msgpack"
VIEWER_ENCODING, SCHEMA_ENCODING = "json", "jsonschema"
CDR_ENCODING, ROS2_SCHEMA_ENCODING = "cdr", "ros2msg"


@dataclass(frozen=True)
class ChannelSchema:
    """An MCAP schema record: its name (e.g. a ROS 2 type "nav_msgs/msg/Odometry"), its
    encoding ("ros2msg", "jsonschema") and its data (the definition)."""

    name: str
    encoding: str
    data: bytes


class RunLogWriter:
    """Writes a run log; a context manager that finalises the file on exit."""

    def __init__(self, path: str | Path, config_json: str, chunk_size: int = 256 * 1024):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=LIBRARY)
        self._writer.add_metadata(CONFIG_METADATA, {"json": config_json})
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._typed_schemas: dict[ChannelSchema, int] = {}
        self._typed: dict[tuple[str, str, ChannelSchema | None], int] = {}
        self._typed_sequence: dict[int, int] = {}
        self.written = 0  # messages as they came: msgpack, and the ROS 2 ones (cdr)
        self.derived = 0  # viewer (json) messages
        self._closed = False

    def channel(self, topic: str) -> int:
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(topic, ENCODING, 0)
            self._sequence[topic] = 0
        return self._channels[topic]

    def write_json(self, topic: str, schema_name: str, schema: bytes, log_time_ns: int,
                   data: bytes) -> None:
        """A viewer message: JSON on a channel whose schema record is `schema` (JSON Schema
        text named `schema_name`), registered on first use."""
        if topic not in self._channels:
            if schema_name not in self._schemas:
                self._schemas[schema_name] = self._writer.register_schema(
                    schema_name, SCHEMA_ENCODING, schema)
            self._channels[topic] = self._writer.register_channel(
                topic, VIEWER_ENCODING, self._schemas[schema_name])
            self._sequence[topic] = 0
        self._sequence[topic] += 1
        self._writer.add_message(self._channels[topic], log_time_ns, data, log_time_ns,
                                 self._sequence[topic])
        self.derived += 1

    def write(self, topic: str, log_time_ns: int, data: bytes,
              publish_time_ns: int | None = None) -> None:
        channel = self.channel(topic)
        self._sequence[topic] += 1
        self._writer.add_message(channel, log_time_ns, data,
                                 log_time_ns if publish_time_ns is None else publish_time_ns,
                                 self._sequence[topic])
        self.written += 1

    def typed_channel(self, topic: str, message_encoding: str,
                      schema: ChannelSchema | None) -> int:
        """A channel of any encoding, with its schema record (None: no schema, id 0),
        registered once per (topic, encoding, schema); for ``write_typed``. Beside the
        msgpack channels of ``write``: a ROS 2 topic seen on an rmw_zenoh key is one
        ("/robot1/odom", "cdr", a ``ros2msg`` schema named "nav_msgs/msg/Odometry")."""
        key = (topic, message_encoding, schema)
        channel = self._typed.get(key)
        if channel is None:
            schema_id = 0
            if schema is not None:
                if schema not in self._typed_schemas:
                    self._typed_schemas[schema] = self._writer.register_schema(
                        schema.name, schema.encoding, schema.data)
                schema_id = self._typed_schemas[schema]
            channel = self._writer.register_channel(topic, message_encoding, schema_id)
            self._typed[key] = channel
            self._typed_sequence[channel] = 0
        return channel

    def write_typed(self, channel: int, log_time_ns: int, data: bytes,
                    publish_time_ns: int | None = None) -> None:
        """A message as it came, on a channel of ``typed_channel`` (counted as written)."""
        self._typed_sequence[channel] += 1
        self._writer.add_message(channel, log_time_ns, data,
                                 log_time_ns if publish_time_ns is None else publish_time_ns,
                                 self._typed_sequence[channel])
        self.written += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def flush(self) -> None:
        """Finish the chunk in progress and push it to the file."""
        self._writer.flush()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class CdrChannel:
    """A ROS 2 topic of the log (message encoding "cdr"), with its schema record (name "" and
    data b"" for a channel written without one) and, if asked for, its messages."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    messages: list[tuple[int, bytes]] = field(default_factory=list)


@dataclass
class RawLog:
    """Every message of a file by topic, its metadata, and whether it was cut short; the
    cdr channels (ROS 2 topics) apart, their messages only when ``read_raw`` keeps them."""

    messages: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    cdr: list[CdrChannel] = field(default_factory=list)


def read_raw(path: str | Path, keep_cdr: bool = False) -> RawLog:
    """All raw messages (log_time_ns, payload) by topic, tolerating a truncated tail; the
    cdr channels are listed, and with `keep_cdr` their messages kept."""
    path = Path(path)
    if not path.is_file():
        raise RunLogError(f"{path}: no such file")
    out = RawLog()
    topics: dict[int, str] = {}
    schemas: dict[int, Schema] = {}
    cdr: dict[int, CdrChannel] = {}
    with open(path, "rb") as f:
        records = StreamReader(f, validate_crcs=True).records
        try:
            first = True
            for record in records:
                first = False
                if isinstance(record, Channel):
                    if record.message_encoding == ENCODING:  # not the viewer's
                        topics[record.id] = record.topic
                    elif record.message_encoding == CDR_ENCODING and record.id not in cdr:
                        schema = schemas.get(record.schema_id)
                        cdr[record.id] = CdrChannel(
                            record.topic, schema.name if schema else "",
                            schema.encoding if schema else "", schema.data if schema else b"")
                        out.cdr.append(cdr[record.id])
                elif isinstance(record, Message):
                    topic = topics.get(record.channel_id)
                    if topic is not None:
                        out.messages.setdefault(topic, []).append((record.log_time, record.data))
                    elif keep_cdr and record.channel_id in cdr:
                        cdr[record.channel_id].messages.append((record.log_time, record.data))
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Metadata):
                    out.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    break
            else:
                out.truncated = True
        except (McapError, EOFError, ValueError, OSError, KeyError) as exc:
            if first and not out.metadata:
                raise RunLogError(f"{path}: not an MCAP file ({type(exc).__name__})") from None
            out.truncated = True
        except Exception as exc:  # zstd and struct errors on a torn chunk
            if first:
                raise RunLogError(f"{path}: not an MCAP file ({type(exc).__name__})") from None
            out.truncated = True
    return out


TRUTH, STATES = "truth", "states"  # RunLog.source: where its poses come from


@dataclass
class RunLog:
    """A run log decoded for analysis: the trajectory, obstacles, config, everything else.

    The trajectory is the world's ground truth (``source`` "truth"), or, in a log with no
    truth (robots with ROS 2 bodies and no world process), the poses the robots shared in
    their states, aligned by tick (``source`` "states", see ``states_trajectory``)."""

    config: dict
    ticks: np.ndarray  # (T,)
    times: np.ndarray  # (T,) simulated seconds
    ids: tuple[int, ...]
    poses: np.ndarray  # (T, N, 3)
    obstacles: tuple[Obstacle, ...]
    raw: RawLog
    log_times: np.ndarray  # (T,) ns: when the recorder took each tick's first message
    source: str = TRUTH

    @property
    def fleet(self) -> str:
        return self.config["scenario"]["name"]

    @property
    def truncated(self) -> bool:
        return self.raw.truncated

    def topic(self, suffix: str) -> Iterator[tuple[str, list[tuple[int, bytes]]]]:
        """(topic, messages) for every topic ending in `suffix`, e.g. "/state"."""
        for topic in sorted(self.raw.messages):
            if topic.endswith(suffix):
                yield topic, self.raw.messages[topic]

    def decoded(self, suffix: str) -> Iterator[tuple[str, dict]]:
        """Decoded maps of every topic ending in `suffix`, malformed ones skipped."""
        for topic, items in self.topic(suffix):
            for _, data in items:
                try:
                    yield topic, unpack(data)
                except MessageError:
                    continue


Trajectory = tuple[list[int], list[float], list[int], tuple[int, ...], np.ndarray]


def truth_trajectory(raw: RawLog, fleet: str, last_tick: int) -> Trajectory | None:
    """(ticks, times, log times, ids, poses (T, N, 3)) of the ground truth, None if none."""
    by_tick: dict[int, tuple[int, Truth]] = {}
    for log_time, data in raw.messages.get(keys.world_key(fleet, "truth"), []):
        try:
            truth = Truth.decode(data)
        except MessageError:
            continue
        if truth.tick <= last_tick:  # a tick after the run's end is not the run's
            by_tick.setdefault(truth.tick, (log_time, truth))
    if not by_tick:
        return None
    ticks = sorted(by_tick)
    ids = tuple(sorted(set().union(*(by_tick[k][1].ids for k in ticks))))
    column = {rid: n for n, rid in enumerate(ids)}
    poses = np.full((len(ticks), len(ids), 3), np.nan)
    for row, k in enumerate(ticks):
        truth = by_tick[k][1]
        cols = [column[i] for i in truth.ids]
        poses[row, cols] = np.array(truth.poses).reshape(-1, 3)
    return (ticks, [by_tick[k][1].t for k in ticks], [by_tick[k][0] for k in ticks], ids,
            poses)


def states_trajectory(raw: RawLog, fleet: str, last_tick: int) -> Trajectory | None:
    """The same from the robots' shared states (zf/<fleet>/robot/<id>/state/<cx>/<cy>),
    None if there are none. Row k holds each robot's pose of its state of tick k (its
    first, for a re-sent one); a tick's time is the mean of its states' t (one t in
    lockstep). A robot that shared no state of a tick between its first and its last
    holds the pose of its previous one (as its neighbours would); before its first and
    after its last it is NaN, as a robot absent from the truth. A state that fails its
    CRC, is on another robot's key or has a non-finite pose is skipped."""
    seen: dict[tuple[int, int], tuple[int, State]] = {}
    for key, items in raw.messages.items():
        topic = keys.parse_key(key)
        if topic is None or (topic.fleet, topic.leaf) != (fleet, "state"):
            continue
        for log_time, data in items:
            try:
                state = State.decode(data)
            except MessageError:
                continue
            if (state.id == topic.robot and 0 <= state.tick <= last_tick
                    and all(math.isfinite(v) for v in (*state.pose, state.t))):
                seen.setdefault((state.tick, state.id), (log_time, state))
    if not seen:
        return None
    ticks = sorted({k for k, _ in seen})
    ids = tuple(sorted({i for _, i in seen}))
    row_of = {k: n for n, k in enumerate(ticks)}
    column = {rid: n for n, rid in enumerate(ids)}
    poses = np.full((len(ticks), len(ids), 3), np.nan)
    times = np.zeros(len(ticks))
    count = np.zeros(len(ticks))
    log_times = np.full(len(ticks), np.iinfo(np.int64).max, dtype=np.int64)
    for (k, rid), (log_time, state) in seen.items():
        row = row_of[k]
        poses[row, column[rid]] = state.pose
        times[row] += state.t
        count[row] += 1
        log_times[row] = min(log_times[row], log_time)
    for col in range(len(ids)):  # gaps inside a robot's span: its last shared pose
        rows = np.flatnonzero(~np.isnan(poses[:, col, 0]))
        for row in range(rows[0] + 1, rows[-1]):
            if np.isnan(poses[row, col, 0]):
                poses[row, col] = poses[row - 1, col]
    return ticks, (times / count).tolist(), log_times.tolist(), ids, poses


def read_run_log(path: str | Path, keep_cdr: bool = False) -> RunLog:
    """Decode a zformation run log, or raise RunLogError saying why it is not one. Its
    poses are the truth, or the robots' shared states in a log with no truth."""
    raw = read_raw(path, keep_cdr)
    meta = raw.metadata.get(CONFIG_METADATA)
    if meta is None or "json" not in meta:
        raise RunLogError(f"{path}: not a zformation run log (no {CONFIG_METADATA} metadata)")
    try:
        config = json.loads(meta["json"])
        fleet = config["scenario"]["name"]
        last_tick = int(round(config["scenario"]["duration"] * config["control"]["rate"]))
    except (ValueError, KeyError, TypeError):
        raise RunLogError(f"{path}: unreadable {CONFIG_METADATA} metadata") from None
    source = TRUTH
    trajectory = truth_trajectory(raw, fleet, last_tick)
    if trajectory is None:
        source = STATES
        trajectory = states_trajectory(raw, fleet, last_tick)
    if trajectory is None:
        raise RunLogError(f"{path}: no ground truth and no robot states in the log"
                          + (" (the file is truncated)" if raw.truncated else ""))
    ticks, times, log_times, ids, poses = trajectory
    obstacles: tuple[Obstacle, ...] = ()
    for _, data in raw.messages.get(keys.world_key(fleet, "obstacles"), [])[:1]:
        with contextlib.suppress(MessageError):
            obstacles = decode_obstacles(data)
    return RunLog(config=config, ticks=np.array(ticks), times=np.array(times), ids=ids,
                  poses=poses, obstacles=obstacles, raw=raw,
                  log_times=np.array(log_times, dtype=np.int64), source=source)

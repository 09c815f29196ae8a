"""The MCAP run log: one channel per Zenoh key, msgpack payloads, the config as metadata.

Beside them, the viewer channels (zformation/viz/viewer.py): JSON messages with a
``jsonschema`` schema record each, which Foxglove and PlotJuggler open, and the ROS 2
topics the recorder saw on rmw_zenoh keys: CDR payloads on channels named by their ROS 2
topic, with a ``ros2msg`` schema record (see ``RunLogWriter.typed_channel``). ``read_raw``
and the analysis read only the msgpack ones; ``read_raw(keep_cdr=True)`` also keeps the
cdr channels (for the rosbag2 export). The only module that imports mcap (whose record
classes write every record but the messages, which go in one ``struct.pack`` each).
Writing is chunked and zstd-compressed; reading is sequential and tolerant, so a file cut
short by a crash still yields every complete chunk (``RunLog.truncated`` says so).
"""

from __future__ import annotations

import contextlib
import json
import math
import mmap
import struct
import tempfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from zformation.control.geometry import Obstacle
from zformation.errors import RunLogError
from zformation.net import keys
from zformation.net.messages import MessageError, State, Truth, decode_obstacles, unpack

CONFIG_METADATA = "zformation.config"
LIBRARY = "zformation"
ENCODING = "msgpack"
VIEWER_ENCODING, SCHEMA_ENCODING = "json", "jsonschema"
CDR_ENCODING, ROS2_SCHEMA_ENCODING = "cdr", "ros2msg"


_MAGIC = b"\x89MCAP0\r\n"
_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log and publish time
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel, byte length of its entries


class _McapWriter:
    """A chunked, zstd-compressed MCAP file as the mcap package's Writer lays it out (the
    same records, indexes and summary, written with its record classes), but for the
    message path: one ``struct.pack`` a message into the chunk in progress."""

    def __init__(self, file: BinaryIO, chunk_size: int, library: str):
        self._file, self._chunk_size = file, chunk_size
        self._zstd = zstandard.ZstdCompressor()
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._counts: dict[int, int] = {}
        # the chunk indexes wait for the summary in a temporary file, not in memory: a
        # recording's index grows with its length (some 120 chunks a minute at 16 robots)
        self._chunk_indexes: BinaryIO = tempfile.TemporaryFile()  # noqa: SIM115 - finish()
        self._chunk_count = 0
        self._metadata_indexes: list[MetadataIndex] = []
        self._messages = 0
        self._start, self._end = 0, 0  # the file's first and last log time
        self._new_chunk()
        self._out(_MAGIC)
        self._records(Header("", library))

    def _new_chunk(self) -> None:
        self._parts: list[bytes] = []
        self._size = 0
        self._index: dict[int, list[int]] = {}  # channel -> log time, offset, log time, ...
        self._chunk_start, self._chunk_end = 1 << 64, 0

    def _out(self, data: bytes) -> int:
        """Append to the file; its offset there."""
        offset = self._file.tell()
        self._file.write(data)
        return offset

    def _records(self, *records: Any) -> int:
        builder = RecordBuilder()
        for record in records:
            record.write(builder)
        return self._out(builder.end())

    def _in_chunk(self, record: Any) -> None:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        self._parts.append(data)
        self._size += len(data)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(schema)
        self._in_chunk(schema)
        return schema.id

    def register_channel(self, topic: str, encoding: str, schema_id: int) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=encoding,
                          schema_id=schema_id, metadata={})
        self._channels.append(channel)
        self._counts[channel.id] = 0
        self._in_chunk(channel)
        return channel.id

    def add_message(self, channel: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int) -> None:
        index = self._index.get(channel)
        if index is None:
            index = self._index[channel] = []
        index += (log_time, self._size)
        self._parts += (_MESSAGE.pack(5, 22 + len(data), channel, sequence, log_time,
                                      publish_time), data)
        self._size += 31 + len(data)
        self._chunk_start = min(self._chunk_start, log_time)
        self._chunk_end = max(self._chunk_end, log_time)
        self._counts[channel] += 1
        self._messages += 1
        if self._size > self._chunk_size:
            self.flush()

    def add_messages(self, channels: list[int], sequences: list[int], log_time: int,
                     datas: list[bytes]) -> None:
        """``add_message`` for each of several messages of one log time (the same bytes)."""
        pack, parts, index, counts = _MESSAGE.pack, self._parts, self._index, self._counts
        size, limit, pending = self._size, self._chunk_size, False
        for channel, sequence, data in zip(channels, sequences, datas, strict=True):
            entries = index.get(channel)
            if entries is None:
                entries = index[channel] = []
            entries += (log_time, size)
            parts += (pack(5, 22 + len(data), channel, sequence, log_time, log_time), data)
            size += 31 + len(data)
            counts[channel] += 1
            pending = True
            if size > limit:
                self._size = size
                self._chunk_start = min(self._chunk_start, log_time)
                self._chunk_end = max(self._chunk_end, log_time)
                self.flush()
                parts, index, size, pending = self._parts, self._index, 0, False
        self._size = size
        if pending:
            self._chunk_start = min(self._chunk_start, log_time)
            self._chunk_end = max(self._chunk_end, log_time)
        self._messages += len(datas)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        builder = RecordBuilder()
        Metadata(name=name, metadata=data).write(builder)
        record = builder.end()
        self._metadata_indexes.append(MetadataIndex(self._out(record), len(record), name))

    def flush(self) -> None:
        """Write the chunk in progress (if it holds a message) and its message indexes."""
        if not self._index:
            return
        data = b"".join(self._parts)
        compressed = self._zstd.compress(data)
        self._start = (min(self._start, self._chunk_start) if self._chunk_count
                       else self._chunk_start)
        self._end = max(self._end, self._chunk_end)
        chunk = self._records(Chunk(compression="zstd", data=compressed,
                                    message_start_time=self._chunk_start,
                                    message_end_time=self._chunk_end,
                                    uncompressed_crc=zlib.crc32(data),
                                    uncompressed_size=len(data)))
        indexes_start = self._file.tell()
        parts, offsets, at = [], {}, indexes_start
        for channel, flat in self._index.items():  # MessageIndex records, packed at once
            offsets[channel] = at
            parts.append(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 8 * len(flat), channel,
                                          8 * len(flat)))
            parts.append(struct.pack(f"<{len(flat)}Q", *flat))
            at += 15 + 8 * len(flat)
        indexes = b"".join(parts)
        self._out(indexes)
        builder = RecordBuilder()
        ChunkIndex(
            message_start_time=self._chunk_start, message_end_time=self._chunk_end,
            chunk_start_offset=chunk, chunk_length=indexes_start - chunk,
            message_index_offsets=offsets, message_index_length=len(indexes),
            compression="zstd", compressed_size=len(compressed), uncompressed_size=len(data),
        ).write(builder)
        self._chunk_indexes.write(builder.end())
        self._chunk_count += 1
        self._new_chunk()

    def finish(self) -> None:
        """The last chunk, the summary (schemas, channels, statistics, indexes) and footer."""
        self.flush()
        self._records(DataEnd(0))
        summary_start = self._file.tell()
        builder, offsets = RecordBuilder(), []
        statistics = Statistics(
            attachment_count=0, channel_count=len(self._channels),
            channel_message_counts={c: n for c, n in self._counts.items() if n},
            chunk_count=self._chunk_count, message_count=self._messages,
            message_end_time=self._end, message_start_time=self._start,
            metadata_count=len(self._metadata_indexes), schema_count=len(self._schemas))
        self._chunk_indexes.seek(0)
        chunk_indexes = self._chunk_indexes.read()  # records, as flush() wrote them
        self._chunk_indexes.close()
        groups: list[tuple[int, list[Any]]] = [
            (Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
            (Opcode.STATISTICS, [statistics]), (Opcode.CHUNK_INDEX, [chunk_indexes]),
            (Opcode.ATTACHMENT_INDEX, []), (Opcode.METADATA_INDEX, self._metadata_indexes)]
        for opcode, records in groups:
            start = builder.count
            for record in records:
                if isinstance(record, bytes):
                    builder.write(record)
                else:
                    record.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=builder.count - start))
        offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start),
                         zlib.crc32(summary))
        self._out(summary)
        self._records(Footer(summary_start=summary_start, summary_offset_start=offset_start,
                             summary_crc=crc))
        self._out(_MAGIC)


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
        self._writer = _McapWriter(self._file, chunk_size, LIBRARY)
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

    def write_many(self, topics: list[str], log_time_ns: int, payloads: list[bytes]) -> None:
        """``write`` of each (topic, payload) in turn, at one log time: the same file."""
        known, sequence = self._channels, self._sequence
        channels: list[int] = []
        sequences: list[int] = []
        datas: list[bytes] = []
        for topic, data in zip(topics, payloads, strict=True):
            channel = known.get(topic)
            if channel is None:  # its channel record goes before its message
                self._writer.add_messages(channels, sequences, log_time_ns, datas)
                channels, sequences, datas = [], [], []
                channel = self.channel(topic)
            sequence[topic] = number = sequence[topic] + 1
            channels.append(channel)
            sequences.append(number)
            datas.append(data)
        self._writer.add_messages(channels, sequences, log_time_ns, datas)
        self.written += len(payloads)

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
        self._file.flush()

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


_RECORD = struct.Struct("<BQ")
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_MESSAGE_HEAD = struct.Struct("<HIQ")  # channel, sequence, log time
_CHUNK_HEAD = struct.Struct("<QI")  # uncompressed size and CRC


class _Torn(Exception):
    """A record that runs past the end of what holds it."""


def _string(data: bytes | mmap.mmap, at: int) -> tuple[str, int]:
    """The length-prefixed string at `at` and the offset after it."""
    end = at + 4 + _U32.unpack_from(data, at)[0]
    if end > len(data):
        raise _Torn
    return data[at + 4:end].decode(), end


def _string_map(data: bytes | mmap.mmap, at: int) -> dict[str, str]:
    end = at + 4 + _U32.unpack_from(data, at)[0]
    at, out = at + 4, {}
    while at < end:
        key, at = _string(data, at)
        out[key], at = _string(data, at)
    return out


def _unchunk(data: bytes | mmap.mmap, at: int) -> bytes:
    """The records of the chunk whose content starts at `at`, CRC-checked."""
    size, crc = _CHUNK_HEAD.unpack_from(data, at + 16)
    compression, at = _string(data, at + 28)
    end = at + 8 + _U64.unpack_from(data, at)[0]
    if end > len(data):
        raise _Torn
    blob = data[at + 8:end]
    if compression == "zstd":
        records = zstandard.ZstdDecompressor().decompress(blob, max_output_size=size)
    elif compression == "lz4":
        records = lz4.frame.decompress(blob)
    elif compression == "":
        records = blob
    else:
        raise _Torn
    if crc and zlib.crc32(records) != crc:
        raise _Torn
    return records


class _RawReader:
    """Walks an MCAP file's records (and its chunks' records) into a ``RawLog``: one
    ``struct`` unpack a message, and none for a message of a channel nobody reads (the
    viewer's)."""

    def __init__(self, out: RawLog, keep_cdr: bool):
        self.out, self.keep_cdr = out, keep_cdr
        self.wanted: dict[int, list[tuple[int, bytes]]] = {}  # channel id -> its messages
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.cdr: set[int] = set()
        self.records = 0  # complete records read

    def walk(self, data: bytes | mmap.mmap, at: int) -> bool:
        """Every record from `at` on; True at the footer, _Torn on a cut record."""
        wanted, size = self.wanted, len(data)
        while at + 9 <= size:
            opcode, length = _RECORD.unpack_from(data, at)
            start, at = at + 9, at + 9 + length
            if at > size:
                raise _Torn
            if opcode == 5:
                channel, _, log_time = _MESSAGE_HEAD.unpack_from(data, start)
                messages = wanted.get(channel)
                if messages is not None:
                    messages.append((log_time, data[start + 22:at]))
            elif opcode == 6:
                self.walk(_unchunk(data, start), 0)
            elif opcode == 4:
                self._channel(data, start)
            elif opcode == 3:
                schema_id = _U16.unpack_from(data, start)[0]
                name, pos = _string(data, start + 2)
                encoding, pos = _string(data, pos)
                self.schemas[schema_id] = (name, encoding,
                                           data[pos + 4:pos + 4 + _U32.unpack_from(data, pos)[0]])
            elif opcode == 12:
                name, pos = _string(data, start)
                self.out.metadata[name] = _string_map(data, pos)
            elif opcode == 2:
                return True
            self.records += 1
        if at != size:
            raise _Torn
        return False

    def _channel(self, data: bytes | mmap.mmap, at: int) -> None:
        channel, schema_id = struct.unpack_from("<HH", data, at)
        topic, at = _string(data, at + 4)
        encoding, _ = _string(data, at)
        if channel in self.wanted or channel in self.cdr:
            return
        if encoding == ENCODING:  # not the viewer's
            self.wanted[channel] = self.out.messages.setdefault(topic, [])
        elif encoding == CDR_ENCODING:
            name, schema_encoding, schema_data = self.schemas.get(schema_id, ("", "", b""))
            cdr = CdrChannel(topic, name, schema_encoding, schema_data)
            self.out.cdr.append(cdr)
            self.cdr.add(channel)
            if self.keep_cdr:
                self.wanted[channel] = cdr.messages


def read_raw(path: str | Path, keep_cdr: bool = False) -> RawLog:
    """All raw messages (log_time_ns, payload) by topic, tolerating a truncated tail (a cut
    or corrupt chunk and all after it are dropped); the cdr channels are listed, and with
    `keep_cdr` their messages kept."""
    path = Path(path)
    if not path.is_file():
        raise RunLogError(f"{path}: no such file")
    with open(path, "rb") as f:
        if f.read(len(_MAGIC)) != _MAGIC:
            raise RunLogError(f"{path}: not an MCAP file (no MCAP magic)")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:  # paged in as read
            out = RawLog()
            reader = _RawReader(out, keep_cdr)
            try:
                out.truncated = not reader.walk(data, len(_MAGIC))
            except Exception as exc:  # struct, zstd, lz4 and UTF-8 errors on a torn record
                if not reader.records:
                    raise RunLogError(
                        f"{path}: not an MCAP file ({type(exc).__name__})") from None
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
    truths = [by_tick[k][1] for k in ticks]
    fleets = {truth.ids for truth in truths}
    ids = tuple(sorted(set().union(*fleets)))
    if fleets == {ids}:  # the whole fleet at every tick, in id order: one array
        poses = np.array([truth.poses for truth in truths], dtype=float).reshape(
            len(ticks), len(ids), 3)
    else:
        column = {rid: n for n, rid in enumerate(ids)}
        poses = np.full((len(ticks), len(ids), 3), np.nan)
        for row, truth in enumerate(truths):
            poses[row, [column[i] for i in truth.ids]] = np.array(truth.poses).reshape(-1, 3)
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

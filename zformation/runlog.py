"""The MCAP run log: one channel per Zenoh key, msgpack payloads, the config as metadata.

Beside them, the viewer channels (zformation/viz/viewer.py): JSON messages with a
``jsonschema`` schema record each, which Foxglove and PlotJuggler open; ``read_raw`` and
the analysis read only the msgpack ones. The only module that imports mcap. Writing is
chunked and zstd-compressed; reading is sequential and tolerant, so a file cut short by a
crash still yields every complete chunk (``RunLog.truncated`` says so).
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from zformation.control.geometry import Obstacle
from zformation.errors import RunLogError
from zformation.net.messages import MessageError, Truth, decode_obstacles, unpack

CONFIG_METADATA = "zformation.config"
LIBRARY = "zformation"
ENCODING = "msgpack"
VIEWER_ENCODING, SCHEMA_ENCODING = "json", "jsonschema"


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
        self.written = 0  # raw (msgpack) messages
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
class RawLog:
    """Every message of a file by topic, its metadata, and whether it was cut short."""

    messages: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False


def read_raw(path: str | Path) -> RawLog:
    """All raw messages (log_time_ns, payload) by topic, tolerating a truncated tail."""
    path = Path(path)
    if not path.is_file():
        raise RunLogError(f"{path}: no such file")
    out = RawLog()
    topics: dict[int, str] = {}
    with open(path, "rb") as f:
        records = StreamReader(f, validate_crcs=True).records
        try:
            first = True
            for record in records:
                first = False
                if isinstance(record, Channel):
                    if record.message_encoding == ENCODING:  # not the viewer's
                        topics[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = topics.get(record.channel_id)
                    if topic is not None:
                        out.messages.setdefault(topic, []).append((record.log_time, record.data))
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


@dataclass
class RunLog:
    """A run log decoded for analysis: truth trajectory, obstacles, config, everything else."""

    config: dict
    ticks: np.ndarray  # (T,)
    times: np.ndarray  # (T,) simulated seconds
    ids: tuple[int, ...]
    poses: np.ndarray  # (T, N, 3)
    obstacles: tuple[Obstacle, ...]
    raw: RawLog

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


def read_run_log(path: str | Path) -> RunLog:
    """Decode a zformation run log, or raise RunLogError saying why it is not one."""
    raw = read_raw(path)
    meta = raw.metadata.get(CONFIG_METADATA)
    if meta is None or "json" not in meta:
        raise RunLogError(f"{path}: not a zformation run log (no {CONFIG_METADATA} metadata)")
    try:
        config = json.loads(meta["json"])
        fleet = config["scenario"]["name"]
        last_tick = int(round(config["scenario"]["duration"] * config["control"]["rate"]))
    except (ValueError, KeyError, TypeError):
        raise RunLogError(f"{path}: unreadable {CONFIG_METADATA} metadata") from None
    truth_msgs = raw.messages.get(f"zf/{fleet}/world/truth", [])
    by_tick: dict[int, Truth] = {}
    for _, data in truth_msgs:
        try:
            truth = Truth.decode(data)
        except MessageError:
            continue
        if truth.tick <= last_tick:  # a tick after the run's end is not the run's
            by_tick.setdefault(truth.tick, truth)
    if not by_tick:
        raise RunLogError(f"{path}: no ground truth in the log"
                          + (" (the file is truncated)" if raw.truncated else ""))
    ticks = sorted(by_tick)
    ids = tuple(sorted(set().union(*(by_tick[k].ids for k in ticks))))
    column = {rid: n for n, rid in enumerate(ids)}
    poses = np.full((len(ticks), len(ids), 3), np.nan)
    for row, k in enumerate(ticks):
        truth = by_tick[k]
        cols = [column[i] for i in truth.ids]
        poses[row, cols] = np.array(truth.poses).reshape(-1, 3)
    obstacles: tuple[Obstacle, ...] = ()
    for _, data in raw.messages.get(f"zf/{fleet}/world/obstacles", [])[:1]:
        with contextlib.suppress(MessageError):
            obstacles = decode_obstacles(data)
    return RunLog(config=config, ticks=np.array(ticks),
                  times=np.array([by_tick[k].t for k in ticks]), ids=ids, poses=poses,
                  obstacles=obstacles, raw=raw)

"""`zformation record --out RUN.mcap`: every key of the fleet into the MCAP run log.

One channel per key, the wire bytes as payload, log time = when the recorder took the
message from Zenoh (ns since the epoch; it pulls what Zenoh queued for it every 5 ms at
most, and after every WRITE_STEP messages it writes). What it has taken and not yet
written waits in its backlog (zformation/nodes/backlog.py), bounded by
runtime.recorder_backlog: under overload what would exceed it is dropped, counted by key
in the metadata and as "dropped" events on zf/<fleet>/recorder/drops. A chunk is flushed
at least every second, so a killed recorder loses at most about a second; SIGINT/SIGTERM,
or the world's "end" event once the world and every robot have left (their liveliness
tokens gone, at most END_GRACE later), finalise the file. A node about to leave queries
zf/<fleet>/recorder/sync, and the recorder answers once it has written what came before
the query. Received, written and dropped counts are printed and stored as metadata
``zformation.recorder`` (received = written + dropped). Beside the raw channels it writes
the viewer channels (zformation/viz/viewer.py) derived from the truth, obstacles, events
and link reports.

Given a ROS 2 tap (``Tap``: zformation/ros2/tap.py's ``Ros2Tap``, which cli.py builds only
when asked, for this module imports no rosbags), it also records every sample on the tap's
keys (``<domain>/**``: the rmw_zenoh data keys of the ROS 2 bodies) as the tap decides:
typed cdr channels named by their ROS 2 topics. Those count in received and written like
the rest, are drained before a sync query is answered, and the tap's rejections join the
recorder's.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from zformation.config import Config
from zformation.cores.core_kit import Rejections
from zformation.net import keys
from zformation.net.messages import Event, MessageError
from zformation.net.zenoh_session import Bus, Pending, Requests
from zformation.nodes import status
from zformation.nodes.backlog import FLEET, ROS2, Backlog, Episode
from zformation.nodes.common import Deadline, Inbox, say
from zformation.runlog import RunLogWriter
from zformation.viz.viewer import Viewer, write_log

FLUSH_EVERY = 1.0  # s
FIFO_CAPACITY = 2048  # samples waiting inside Zenoh between two pulls; beyond, Zenoh holds
# the rest back (each may keep a receive buffer of up to 64 KiB alive)
WRITE_STEP = 64  # messages written between two pulls from Zenoh
IDLE_WAIT = 0.005  # s between two pulls that found nothing, with nothing left to write
END_GRACE = 10.0  # s at most to keep recording after the world's "end" event, while the
# world and robots still have liveliness tokens (each leaves after its last message)
KINDS_MAX = 4096  # keys whose topic the recorder remembers (a flood of new keys: forgotten)


class Tap(Protocol):
    """Keys beyond the fleet's that the recorder records, and how (the ROS 2 tap)."""

    key_exprs: tuple[str, ...]  # what the recorder subscribes for the tap, e.g. ("0/**",)

    def take(self, log: RunLogWriter, key: str, payload: bytes, log_time_ns: int
             ) -> str | None:
        """Write the sample as it came; returns why it is rejected (None: it is not)."""
        ...


class RecorderNode:
    def __init__(self, config: Config, bus: Bus, out: Path, stop: threading.Event,
                 ros2: Tap | None = None):
        self.config, self.bus, self.out, self.stop = config, bus, out, stop
        self.ros2 = ros2
        self.ros2_received = 0
        self.fleet = config.scenario.name
        self.inbox = Inbox()
        self.received = 0
        self.rejected = Rejections()  # malformed messages: still written, as they came
        self.others: set[str] = set()  # liveliness keys of the world and robots still up
        self.viewer = Viewer(config) if config.viewer.enabled else None
        self.backlog = Backlog(int(config.runtime.recorder_backlog * 2 ** 20))
        self.end: Deadline | None = None  # from the world's "end" event on
        self.events_key = keys.world_key(self.fleet, "events")
        self.drops_key = keys.recorder_drops_key(self.fleet)
        self.t = 0.0  # simulated time of the last truth written
        self.drop_events = 0  # "dropped" events written (not counted as written messages)
        self._kinds: dict[str, tuple[Callable[[bytes], Any] | None, bool, bool]] = {}

    def run(self) -> int:
        with RunLogWriter(self.out, self.config.to_json()) as log:
            feed = self.bus.subscribe_fifo(keys.fleet_prefix(self.fleet), FIFO_CAPACITY)
            tapped = [self.bus.subscribe_fifo(key_expr, FIFO_CAPACITY)
                      for key_expr in (self.ros2.key_exprs if self.ros2 is not None else ())]
            self.bus.watch_liveliness(keys.all_alive(self.fleet), self.inbox.liveliness)
            syncs = self.bus.serve(keys.sync_key(self.fleet))
            self.bus.token(keys.alive_key(self.fleet, "recorder"))
            also = (f" and {', '.join(self.ros2.key_exprs)} (ROS 2)" if self.ros2 is not None
                    else "")
            say("recorder", f"recording {keys.fleet_prefix(self.fleet)}{also} to {self.out}")
            status.emit("recorder", "recording", out=str(self.out))
            flush = Deadline(FLUSH_EVERY)
            while not self.stop.is_set() and (self.end is None or (self.others
                                                                    and not self.end.passed())):
                pulled = self._pull(feed, tapped, syncs)
                self._write(log, WRITE_STEP)
                item = self.inbox.get_nowait()
                while item is not None:  # liveliness: who is still up
                    if item.key != keys.alive_key(self.fleet, "recorder"):
                        (self.others.add if item.alive else self.others.discard)(item.key)
                    item = self.inbox.get_nowait()
                if flush.passed():
                    log.flush()
                    flush = Deadline(FLUSH_EVERY)
                if not pulled and not self.backlog.items:
                    time.sleep(IDLE_WAIT)
            self._pull(feed, tapped, syncs)  # what came with the last tokens' going
            self._write(log, len(self.backlog.items))  # and the last queries answered
            backlog = self.backlog
            written = log.written - self.drop_events  # as they came
            counts = {"received": str(self.received), "written": str(written),
                      "viewer": str(log.derived),
                      "dropped": str(sum(backlog.dropped.values())),
                      "dropped_bytes": str(backlog.dropped_bytes),
                      "dropped_keys": json.dumps(dict(sorted(backlog.dropped.items()))),
                      "backlog_limit": str(backlog.limit), "backlog_peak": str(backlog.peak),
                      "backlog_peak_messages": str(backlog.peak_messages)}
            if self.ros2 is not None:
                counts["ros2"] = str(self.ros2_received)  # of received, on the tap's keys
            log.add_metadata("zformation.recorder", {
                **counts, "rejected": json.dumps(self.rejected.to_dict()),
                "pid": str(os.getpid())})
        dropped = sum(self.backlog.dropped.values())
        status.emit("recorder", "end", received=self.received, written=written,
                    dropped=dropped, rejected=self.rejected.to_dict())
        say("recorder", f"received {self.received} messages, wrote {written} to {self.out}"
                        + (f", dropped {dropped} (backlog full)" if dropped else "")
                        + f"; rejected {self.rejected.total} messages {self.rejected.to_dict()}")
        return 0

    def _pull(self, feed: Pending, tapped: list[Pending], syncs: Requests) -> int:
        """Copy what Zenoh holds for the recorder into the backlog (stamped now), the sync
        queries that came before it behind it; returns how many samples came."""
        fenced = syncs.pending()  # all that came before these is in the feeds now
        now = time.time_ns()
        samples = feed.drain()
        for key, payload in samples:
            if key == self.events_key and self.end is None and self._is_end(payload):
                self.end = Deadline(END_GRACE)
        lost = self.backlog.add(FLEET, samples, now)
        count = len(samples)
        for ros2_feed in tapped:
            ros2 = ros2_feed.drain()
            self.ros2_received += len(ros2)
            count += len(ros2)
            lost += self.backlog.add(ROS2, ros2, now)
        self.backlog.fence(fenced)
        self.received += count
        if lost and self.backlog.episode is not None \
                and self.backlog.episode.messages == len(lost):
            say("recorder", f"backlog full ({self.backlog.limit / 2 ** 20:g} MiB unwritten): "
                            "dropping what comes until it is written")
            status.emit("recorder", "dropping", backlog=self.backlog.size)
        return count

    def _write(self, log: RunLogWriter, most: int) -> None:
        """Write up to `most` items of the backlog, answering the fences on the way; once
        it is empty, the drop episode under way (if any) goes in the log."""
        backlog = self.backlog
        for _ in range(min(most, len(backlog.items))):
            kind, key, payload, log_time = backlog.pop()
            if kind == FLEET:
                self._take(log, key, payload, log_time)
            elif kind == ROS2:
                self._take_ros2(log, key, payload, log_time)
            else:
                Requests.answer(payload)  # what came before a node's query is in
        if not backlog.items:
            episode = backlog.close_episode()
            if episode is not None:
                self._log_drops(log, episode)

    def _log_drops(self, log: RunLogWriter, episode: Episode) -> None:
        """A "dropped" event on the log's zf/<fleet>/recorder/drops channel: how many
        messages and bytes, from when to when, by key."""
        detail = episode.to_dict()
        log.write(self.drops_key, time.time_ns(), Event(self.t, "dropped", None, detail).encode())
        self.drop_events += 1
        status.emit("recorder", "dropped", **detail)
        say("recorder", f"dropped {episode.messages} messages ({episode.bytes} bytes) over "
                        f"{(episode.last_ns - episode.first_ns) / 1e9:.2f} s, backlog full")

    def _kind(self, key: str) -> tuple[Callable[[bytes], Any] | None, bool, bool]:
        """(decoder, shown by the viewer, is the truth) of a key, remembered."""
        kind = self._kinds.get(key)
        if kind is None:
            topic = keys.parse_key(key)
            leaf = topic.leaf if topic is not None and topic.fleet == self.fleet else None
            kind = (keys.TOPICS[topic.leaf][1] if topic is not None else None,
                    self.viewer is not None and leaf in self.viewer.handlers, leaf == "truth")
            if len(self._kinds) >= KINDS_MAX:
                self._kinds.clear()
            self._kinds[key] = kind
        return kind

    def _take(self, log: RunLogWriter, key: str, payload: bytes, now: int) -> None:
        """Write what came, as it came; count what does not decode as its key says."""
        log.write(key, now, payload)
        decode, shown, truth = self._kind(key)
        if shown:
            assert self.viewer is not None
            write_log(log, self.viewer.take(key, now, payload))
        if decode is None:
            self.rejected.add("unknown_key")
            return
        try:
            message = decode(payload)
        except MessageError as exc:
            self.rejected.add(exc.reason)
            return
        if truth:
            self.t = message.t

    def _take_ros2(self, log: RunLogWriter, key: str, payload: bytes, now: int) -> None:
        """A sample of the ROS 2 tap: written as the tap decides, its rejection counted."""
        assert self.ros2 is not None
        reason = self.ros2.take(log, key, payload, now)
        if reason is not None:
            self.rejected.add(reason)

    @staticmethod
    def _is_end(payload: bytes) -> bool:
        try:
            return Event.decode(payload).kind == "end"
        except MessageError:
            return False

"""`zformation record --out RUN.mcap`: every key of the fleet into the MCAP run log.

One channel per key, the wire bytes as payload, log time = when the recorder took the
message (ns since the epoch; it drains what Zenoh queued for it every 2 ms at most).
A chunk is flushed at least every second, so a killed recorder loses at most about a
second; SIGINT/SIGTERM, or the world's "end" event once the world and every robot have
left (their liveliness tokens gone, at most END_GRACE later), finalise the file. A node
about to leave queries zf/<fleet>/recorder/sync, and the recorder answers once it has
taken what came before the query. Received and written counts are printed and stored as
metadata ``zformation.recorder``. Beside the raw channels it writes the viewer channels
(zformation/viz/viewer.py) derived from the truth, obstacles, events and link reports.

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
from pathlib import Path
from typing import Protocol

from zformation.config import Config
from zformation.cores.core_kit import Rejections
from zformation.net import keys
from zformation.net.messages import Event, MessageError
from zformation.net.zenoh_session import Bus
from zformation.nodes import status
from zformation.nodes.common import Deadline, Inbox, say
from zformation.runlog import RunLogWriter
from zformation.viz.viewer import Viewer, write_log

FLUSH_EVERY = 1.0  # s
FIFO_CAPACITY = 1 << 16  # messages waiting inside Zenoh; beyond, their publishers block
IDLE_WAIT = 0.002  # s between two drains that found nothing
END_GRACE = 10.0  # s at most to keep recording after the world's "end" event, while the
# world and robots still have liveliness tokens (each leaves after its last message)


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
            end: Deadline | None = None
            while not self.stop.is_set() and (end is None or (self.others
                                                                and not end.passed())):
                fenced = syncs.pending()  # all that came before these is in the feed now
                batch = feed.drain()
                for key, payload in batch:
                    self._take(log, key, payload)
                    if end is None and self._is_end(key, payload):
                        end = Deadline(END_GRACE)
                for ros2_feed in tapped:
                    ros2 = ros2_feed.drain()
                    for key, payload in ros2:
                        self._take_ros2(log, key, payload)
                    batch += ros2
                syncs.answer(fenced)  # what came before a node's query is in
                item = self.inbox.get(0.0 if batch else IDLE_WAIT)
                while item is not None:  # liveliness: who is still up
                    if item.key != keys.alive_key(self.fleet, "recorder"):
                        (self.others.add if item.alive else self.others.discard)(item.key)
                    item = self.inbox.get_nowait()
                if flush.passed():
                    log.flush()
                    flush = Deadline(FLUSH_EVERY)
            fenced = syncs.pending()  # the last queries, answered once the rest is in
            for key, payload in feed.drain():  # what came with the last tokens' going
                self._take(log, key, payload)
            for key, payload in (sample for ros2_feed in tapped for sample in ros2_feed.drain()):
                self._take_ros2(log, key, payload)
            syncs.answer(fenced)
            counts = {"received": str(self.received), "written": str(log.written),
                      "viewer": str(log.derived)}
            if self.ros2 is not None:
                counts["ros2"] = str(self.ros2_received)  # of received, on the tap's keys
            log.add_metadata("zformation.recorder", {
                **counts, "rejected": json.dumps(self.rejected.to_dict()),
                "pid": str(os.getpid())})
            written = log.written
        status.emit("recorder", "end", received=self.received, written=written,
                    rejected=self.rejected.to_dict())
        say("recorder", f"received {self.received} messages, wrote {written} to {self.out}; "
                        f"rejected {self.rejected.total} messages {self.rejected.to_dict()}")
        return 0

    def _take(self, log: RunLogWriter, key: str, payload: bytes) -> None:
        """Write what came, as it came; count what does not decode as its key says."""
        self.received += 1
        now = time.time_ns()
        log.write(key, now, payload)
        if self.viewer:
            write_log(log, self.viewer.take(key, now, payload))
        decode = keys.decoder(key)
        if decode is None:
            self.rejected.add("unknown_key")
            return
        try:
            decode(payload)
        except MessageError as exc:
            self.rejected.add(exc.reason)

    def _take_ros2(self, log: RunLogWriter, key: str, payload: bytes) -> None:
        """A sample of the ROS 2 tap: written as the tap decides, its rejection counted."""
        assert self.ros2 is not None
        self.received += 1
        self.ros2_received += 1
        reason = self.ros2.take(log, key, payload, time.time_ns())
        if reason is not None:
            self.rejected.add(reason)

    def _is_end(self, key: str, payload: bytes) -> bool:
        if key != keys.world_key(self.fleet, "events"):
            return False
        try:
            return Event.decode(payload).kind == "end"
        except MessageError:
            return False

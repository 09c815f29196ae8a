"""`zformation record --out RUN.mcap`: every key of the fleet into the MCAP run log.

One channel per key, the wire bytes as payload, log time = arrival (ns since the epoch).
A chunk is flushed at least every second, so a killed recorder loses at most about a
second; SIGINT/SIGTERM or the world's "end" event finalise the file. Received and
written counts are printed and stored as metadata ``zformation.recorder``.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from zformation.config import Config
from zformation.net import keys
from zformation.net.messages import Event, MessageError
from zformation.net.zenoh_session import Bus
from zformation.nodes.common import Deadline, Inbox, say
from zformation.runlog import RunLogWriter

FLUSH_EVERY = 1.0  # s
END_GRACE = 0.5  # s to keep recording after the world's "end" event


class RecorderNode:
    def __init__(self, config: Config, bus: Bus, out: Path, stop: threading.Event):
        self.config, self.bus, self.out, self.stop = config, bus, out, stop
        self.fleet = config.scenario.name
        self.inbox = Inbox()
        self.received = 0

    def run(self) -> int:
        with RunLogWriter(self.out, self.config.to_json()) as log:
            self.bus.subscribe(keys.fleet_prefix(self.fleet), self.inbox.sample)
            self.bus.token(keys.alive_key(self.fleet, "recorder"))
            say("recorder", f"recording zf/{self.fleet}/** to {self.out}")
            flush = Deadline(FLUSH_EVERY)
            end: Deadline | None = None
            while not self.stop.is_set() and (end is None or not end.passed()):
                item = self.inbox.get(min(0.1, max(flush.left(), 0.0)))
                if item is not None:
                    self.received += 1
                    log.write(item.key, time.time_ns(), item.payload)
                    if end is None and self._is_end(item):
                        end = Deadline(END_GRACE)
                if flush.passed():
                    log.flush()
                    flush = Deadline(FLUSH_EVERY)
            while (item := self.inbox.get_nowait()) is not None:
                self.received += 1
                log.write(item.key, time.time_ns(), item.payload)
            log.add_metadata("zformation.recorder", {
                "received": str(self.received), "written": str(log.written),
                "pid": str(os.getpid())})
            written = log.written
        say("recorder", f"received {self.received} messages, wrote {written} to {self.out}")
        return 0

    def _is_end(self, item) -> bool:
        if item.key != keys.world_key(self.fleet, "events"):
            return False
        try:
            return Event.decode(item.payload).kind == "end"
        except MessageError:
            return False

"""`zformation view CONFIG`: a running fleet, live in Foxglove (its WebSocket protocol).

Joins the fleet like the recorder (same network options), turns what it hears on
zf/<fleet>/** into the viewer channels of the run log (zformation/viz/viewer.py: the same
topics, schemas and messages) and serves them with the foxglove-sdk WebSocket server
(subprotocol ``foxglove.sdk.v1``), so that Foxglove's "Open connection" to ws://HOST:PORT shows
the fleet. Samples wait in a Zenoh ring: a slow viewer drops the oldest, it never holds
the fleet back. The robots and the world are sent again every second for a client that
connects late. A fleet that is not up yet is waited for; a new run (a world that comes
back) starts a new view. SIGINT/SIGTERM stop it.
"""

from __future__ import annotations

import threading
import time

import foxglove

from zformation.config import Config
from zformation.net import keys
from zformation.net.zenoh_session import Bus
from zformation.nodes.common import Deadline, Inbox, say
from zformation.viz.viewer import Out, Viewer, schema

RING_CAPACITY = 1 << 16  # samples waiting inside Zenoh for the viewer
IDLE_WAIT = 0.005  # s between two drains that found nothing
STATICS_EVERY = 1.0  # s between two re-sends of /viz/robots and /viz/world


class ViewNode:
    def __init__(self, config: Config, bus: Bus, host: str, port: int,
                 stop: threading.Event):
        self.config, self.bus, self.host, self.port, self.stop = config, bus, host, port, stop
        self.fleet = config.scenario.name
        self.inbox = Inbox()
        self.context = foxglove.Context()
        self.channels: dict[str, foxglove.Channel] = {}
        self.sent = 0

    def run(self) -> int:
        try:
            server = foxglove.start_server(name=f"zformation {self.fleet}", host=self.host,
                                           port=self.port, context=self.context)
        except RuntimeError as exc:  # the port taken, a bad address
            raise ConnectionError(f"cannot serve on {self.host}:{self.port}: {exc}") from None
        try:
            say("view", f"serving fleet {self.fleet} on ws://{self.host}:{server.port} "
                        "(Foxglove: Open connection, Foxglove WebSocket)")
            self._serve()
        finally:
            server.stop()
        say("view", f"stopped; sent {self.sent} messages")
        return 0

    def _serve(self) -> None:
        """Only what the viewer decodes: the world's truth, obstacles and events, and the
        robots' link reports (their senses, states and commands would fill the ring)."""
        feeds = [self.bus.subscribe_ring(keys.world_key(self.fleet, "*"), RING_CAPACITY),
                 self.bus.subscribe_ring(keys.robot_key(self.fleet, "*", "links"),
                                         RING_CAPACITY)]
        self.bus.watch_liveliness(keys.alive_key(self.fleet, "world"), self.inbox.liveliness)
        say("view", f"waiting for fleet {self.fleet} (no world yet)")
        viewer = Viewer(self.config)
        statics = Deadline(STATICS_EVERY)
        while not self.stop.is_set():
            batch = [sample for feed in feeds for sample in feed.drain()]
            for key, payload in batch:
                self._publish(viewer.take(key, time.time_ns(), payload))
            item = self.inbox.get(0.0 if batch else IDLE_WAIT)
            while item is not None:
                if item.alive:
                    say("view", f"fleet {self.fleet}: the world is up")
                    viewer = Viewer(self.config)  # a new run: new trails and shape
                else:
                    say("view", f"fleet {self.fleet}: the world left; waiting for it")
                item = self.inbox.get_nowait()
            if statics.passed():
                self._publish(viewer.statics(time.time_ns()))
                statics = Deadline(STATICS_EVERY)

    def _publish(self, outs: list[Out]) -> None:
        for o in outs:
            channel = self.channels.get(o.topic)
            if channel is None:
                channel = foxglove.Channel(
                    o.topic, message_encoding="json", context=self.context,
                    schema=foxglove.Schema(name=o.schema, encoding="jsonschema",
                                           data=schema(o.schema)))
                self.channels[o.topic] = channel
            channel.log(o.data, log_time=o.log_time)
            self.sent += 1

"""`zformation world`: owns the truth, senses for each robot, applies commands (ZOH).

A thin Zenoh shell around ``WorldCore`` (the world's whole behaviour, pure: lockstep and
real time, ``zformation.cores.world_core``): each subscription hands its messages to the
core on the node's thread, the core's timer runs when it is due, and what the core returns
is published in its order. While the core listens to the states (lockstep, before it
leaves a silent member out), the shell subscribes to every state.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from zformation.config import Config
from zformation.cores.core_kit import Clock
from zformation.cores.world_core import Put, WorldCore
from zformation.net import keys
from zformation.net.zenoh_session import Bus
from zformation.nodes import status
from zformation.nodes.common import Inbox, Item, say, sync_with_recorder

END_GRACE = 0.3  # s between the "end" event and closing the session
MAX_WAIT = 0.25  # s: the longest the node sleeps (it checks its stop event then)


class WorldNode:
    def __init__(self, config: Config, bus: Bus, clock: str, stop: threading.Event,
                 expect_recorder: bool = False):
        self.config, self.bus, self.stop = config, bus, stop
        self.fleet = config.scenario.name
        self.clock = Clock()
        self.core = WorldCore(config, clock, self.clock, expect_recorder,
                              log=lambda line: say("world", line),
                              emit=lambda event, **fields: status.emit("world", event, **fields))
        self.inbox = Inbox()
        self.states: Any = None  # the subscription to every state, while the core listens

    def start(self) -> None:
        core, sink = self.core, self.inbox.sink
        self.bus.subscribe(keys.commands(self.fleet),
                           sink(lambda item: core.on_command(item.key, item.payload)))
        self.bus.subscribe(keys.control_key(self.fleet, "impair"),
                           sink(lambda item: core.on_impair(item.payload)))
        self.bus.watch_liveliness(keys.all_alive(self.fleet), self.inbox.liveliness_sink(
            lambda item: core.on_liveliness(item.key, bool(item.alive))))
        for rid in self.config.ids:
            self.bus.publisher(keys.robot_key(self.fleet, rid, "sense"))
        for leaf in ("truth", "obstacles", "events"):
            self.bus.publisher(keys.world_key(self.fleet, leaf))
        self.bus.token(keys.alive_key(self.fleet, "world"))

    def run(self) -> int:
        self.start()
        self.loop()
        core = self.core
        if core.phase == "failed":
            return 1
        time.sleep(END_GRACE)  # let the "end" event reach everyone before the token goes
        if core.recorder_alive:
            sync_with_recorder(self.bus, self.fleet, "world")
        t, finished = core.world.t, core.completed
        status.emit("world", "end", completed=finished, t=t, ticks=core.tick,
                    sent=self.bus.sent, rejected=core.rejected.to_dict())
        say("world", f"{'finished' if finished else 'stopped'} at t = {t:.2f} s; "
                     f"sent {self.bus.sent} messages; rejected {core.rejected.total} messages "
                     f"{core.rejected.to_dict()}")
        return 0

    def loop(self) -> None:
        """Until the core's run is over: all that has come, then its timer if due."""
        core = self.core
        while core.phase in ("joining", "running", "ending"):
            if self.stop.is_set():
                self.publish(core.stop())
                return
            wait = min(core.next_timer() - self.clock.monotonic(), MAX_WAIT)
            item = self.inbox.get(wait)
            while item is not None and core.phase in ("joining", "running", "ending"):
                if item.handler is not None:
                    self.publish(item.handler(item))
                item = self.inbox.get_nowait()
            if self.clock.monotonic() >= core.next_timer():
                self.publish(core.on_timer())

    def publish(self, puts: list[Put]) -> None:
        """Follow the core's listening first (the subscription declared before the senses
        that make the robots re-send their states), then publish what it returned."""
        if self.core.listening and self.states is None:
            self.states = self.bus.subscribe(keys.all_states(self.fleet),
                                             self.inbox.sink(self._state))
        elif not self.core.listening and self.states is not None:
            self.bus.undeclare(self.states)
            self.states = None
        for put in puts:
            self.bus.put(put.key, put.payload)

    def _state(self, item: Item) -> list[Put]:
        return self.core.on_state(item.key)

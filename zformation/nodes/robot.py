"""`zformation robot --id I`: one robot, its own OS process. It never reads the truth.

A thin Zenoh shell around ``RobotCore`` (the robot's whole behaviour, pure): each
subscription hands its messages to its own handler on the node's thread, what the core
returns is published, and the subscriptions to the state cells follow the core's position
(``zformation.net.cells``). In real time over perfect links, states wait undecoded in
rings inside Zenoh and only the latest of each is read, at a sense.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any, Protocol

from zformation.config import Config
from zformation.cores.robot_core import Out, RobotCore
from zformation.net import keys
from zformation.net.cells import Cell
from zformation.net.zenoh_session import Bus, Pending
from zformation.nodes import status
from zformation.nodes.common import Inbox, Item, say, sync_with_recorder

RING_PER_ROBOT = 4  # real time over perfect links: states kept per fleet member and cell
MAX_WAIT = 0.25  # s: the longest the node sleeps (it checks its stop event then)


class CellFeed:
    """The subscriptions to the state cells a robot listens to, through the inbox (one
    handler per cell) or, when coalescing, into rings drained at a sense."""

    def __init__(self, bus: Bus, fleet: str, inbox: Inbox,
                 handle_state: Callable[[bytes, Cell, int | None], list[Out]], capacity: int):
        self.bus, self.fleet, self.inbox = bus, fleet, inbox
        self.handle_state, self.capacity = handle_state, capacity
        self.subs: dict[Cell, Any] = {}  # a callback subscriber, or a ring (Pending)
        self.ring = False

    def sync(self, wanted: frozenset[Cell], ring: bool) -> None:
        """Listen to exactly `wanted`: the new subscriptions are declared before the old
        ones go, so that no state is missed while moving."""
        if ring == self.ring and wanted == self.subs.keys():
            return
        old = self.subs if ring != self.ring else {c: s for c, s in self.subs.items()
                                                   if c not in wanted}
        keep = {} if ring != self.ring else {c: s for c, s in self.subs.items() if c in wanted}
        self.ring = ring
        for cell in wanted - keep.keys():
            keep[cell] = self._declare(cell)
        for handle in old.values():
            self.bus.undeclare(handle)
        self.subs = keep

    def _declare(self, cell: Cell) -> Any:
        expr = keys.cell_states(self.fleet, cell)
        if self.ring:
            return self.bus.subscribe_ring(expr, self.capacity)

        def handle(item: Item) -> list[Out]:
            return self.handle_state(item.payload, cell, sender(item.key))

        return self.bus.subscribe(expr, self.inbox.sink(handle))

    def latest(self) -> list[tuple[bytes, Cell, int | None]]:
        """Ring mode: the latest state per key that came since the last call."""
        out: dict[str, tuple[bytes, Cell, int | None]] = {}
        for cell, handle in self.subs.items():
            if isinstance(handle, Pending):
                for key, payload in handle.drain():
                    out[key] = (payload, cell, sender(key))
        return list(out.values())


def sender(key: str) -> int | None:
    """The robot id in a state's key (the ACL's guarantee of who published it)."""
    parsed = keys.parse_robot_key(key)
    return None if parsed is None else parsed[0]


class Body(Protocol):
    """Where the robot's senses come from and its commands go: the world process
    (``WorldBody``) or a ROS 2 robot (``zformation.nodes.ros2_body``). The world-bound
    rules are the body's: when the robot may command, when its odometry is stale."""

    def attach(self, node: RobotNode) -> None:
        """Declare the body's subscriptions and publishers on the node's bus."""

    def on_world(self, alive: bool) -> None:
        """The world's liveliness token came or went."""

    def select(self, batch: list[Item]) -> list[Item]:
        """The items of a batch to handle (a body drops the senses its core calls stale)."""

    def command(self, out: Out) -> None:
        """Send a command the core returned."""

    def next_timer(self) -> float:
        """The monotonic time of the body's next timer (inf: none)."""

    def timer(self) -> list[Out]:
        """The body's timer work (a ROS 2 body's tick); what the core returned."""

    def halt(self) -> None:
        """The node is leaving (its end, a signal or an error): stop the robot."""


class WorldBody:
    """The world process simulates this robot: its sense comes on zf/<fleet>/robot/<id>/
    sense, its command goes to zf/<fleet>/robot/<id>/cmd, and it commands only while the
    world's token is up."""

    def attach(self, node: RobotNode) -> None:
        self.node, self.core = node, node.core
        self.cmd_key = keys.robot_key(node.fleet, node.id, "cmd")
        node.bus.subscribe(keys.robot_key(node.fleet, node.id, "sense"),
                           node.inbox.sink(self._on_sense))
        node.bus.publisher(self.cmd_key)

    def on_world(self, alive: bool) -> None:
        self.core.on_world(alive)

    def select(self, batch: list[Item]) -> list[Item]:
        senses = [k for k, item in enumerate(batch) if item.handler == self._on_sense]
        stale = set(senses[:self.core.skip_stale(len(senses))])
        return [item for k, item in enumerate(batch) if k not in stale]

    def command(self, out: Out) -> None:
        self.node.bus.put(self.cmd_key, out.payload)

    def next_timer(self) -> float:
        return math.inf

    def timer(self) -> list[Out]:
        return []

    def halt(self) -> None:
        pass  # the world's watchdog stops a robot whose commands stop

    def _on_sense(self, item: Item) -> list[Out]:
        feed = self.node.feed
        if feed.ring:
            self.core.on_states(feed.latest())
        return self.core.on_sense(item.payload)


class RobotNode:
    def __init__(self, config: Config, robot_id: int, bus: Bus, stop: threading.Event,
                 expect_recorder: bool = False, body: Body | None = None):
        self.config, self.id, self.bus, self.stop = config, robot_id, bus, stop
        self.expect_recorder = expect_recorder
        self.fleet = config.scenario.name
        self.role = f"robot {robot_id}"
        self.core = RobotCore(config, robot_id, log=lambda line: say(self.role, line),
                              emit=lambda event, **fields: status.emit(
                                  "robot", event, robot=robot_id, **fields))
        self.body: Body = body or WorldBody()
        self.inbox = Inbox()
        self.joined = False  # our liveliness token declared
        self.recorder_alive = False
        self.feed = CellFeed(bus, self.fleet, self.inbox, self.core.on_state,
                             RING_PER_ROBOT * len(config.robots))
        self.links_key = keys.robot_key(self.fleet, robot_id, "links")

    def start(self) -> None:
        f, sink = self.fleet, self.inbox.sink
        self.body.attach(self)
        self.bus.subscribe(keys.world_key(f, "events"),
                           sink(lambda item: self.core.on_event(item.payload)))
        self.bus.subscribe(keys.control_key(f, "impair"),
                           sink(lambda item: self.core.on_impair(item.payload)))
        self.bus.watch_liveliness(keys.all_alive(f), self.inbox.liveliness_sink(self._on_token))
        self.feed.sync(self.core.cells, self.core.coalesce)
        self.bus.publisher(self.links_key)
        for cell in self.core.cells:
            self.bus.publisher(keys.state_key(f, self.id, cell))
        if not self.expect_recorder:
            self.join()

    def join(self) -> None:
        """Declare our token: the world counts us in from then on. Expecting a recorder, we
        wait for its token, which comes after its subscription: our first messages then
        reach it (a put before a subscription is known goes nowhere)."""
        self.bus.token(keys.alive_key(self.fleet, "robot", self.id))
        self.joined = True

    def run(self) -> int:
        try:
            self.start()
            say(self.role, "up, waiting for the world")
            self.loop()
        finally:
            self.body.halt()  # also on an exception: a ROS 2 robot gets a zero command
        if self.recorder_alive:
            sync_with_recorder(self.bus, self.fleet, self.role)
        counts = self.core.counts
        say(self.role, f"exiting; sent {self.bus.sent} messages; skipped {counts.stale_senses} "
                       f"stale senses; rejected {counts.rejected.total} messages "
                       f"{counts.rejected.to_dict()}")
        status.emit("robot", "end", robot=self.id, sent=self.bus.sent,
                    delivered=counts.delivered, stale_senses=counts.stale_senses,
                    rejected=counts.rejected.to_dict())
        return 0

    def loop(self) -> None:
        core, body = self.core, self.body
        while not self.stop.is_set() and not core.done:
            due = min(core.next_timer(), body.next_timer())
            item = self.inbox.get(min(due - core.clock.monotonic(), MAX_WAIT))
            batch: list[Item] = []
            while item is not None:  # all that has come, then the timers
                batch.append(item)
                item = self.inbox.get_nowait()
            for item in body.select(batch):
                if item.handler is not None:
                    self.publish(item.handler(item))
            now = core.clock.monotonic()
            if now >= body.next_timer():
                self.publish(body.timer())
            if batch or now >= core.next_timer():
                self.publish(core.on_timer())

    def _on_token(self, item: Item) -> list[Out]:
        parsed = keys.parse_alive(item.key)
        if parsed is None:
            return []
        role, rid = parsed
        if role == "recorder":
            self.recorder_alive = bool(item.alive)
            if item.alive and not self.joined:
                self.join()
        elif role == "world":
            self.body.on_world(bool(item.alive))
        elif role == "robot" and rid is not None:
            return self.core.on_peer(rid, bool(item.alive))
        return []

    def publish(self, outs: list[Out] | None) -> None:
        """Follow the core's cells first (declared before our command goes out: lockstep
        relies on it), then publish what it returned."""
        self.feed.sync(self.core.cells, self.core.coalesce)
        for out in outs or ():
            if out.leaf == "state" and out.cell is not None:
                self.bus.put(keys.state_key(self.fleet, self.id, out.cell), out.payload)
            elif out.leaf == "cmd":
                self.body.command(out)
            else:
                self.bus.put(self.links_key, out.payload)

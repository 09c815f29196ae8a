"""`zformation robot --id I`: one robot, its own OS process. It never reads the truth.

On each sense from the world it publishes its state (pose and detected obstacles, as the
paper's robots share them), computes its command with ``RobotController`` from its own
sense and the states of the others as its links deliver them (``Receiver``), and sends it
to the world. Lockstep: it waits until the states of this tick from every member still
alive have reached it (re-sending its own while it waits); link delays are in simulated
time. Real time: it uses what its links have delivered, in wall-clock time.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from zformation.config import Config
from zformation.control.robot import RobotController
from zformation.errors import ConfigError
from zformation.net import keys
from zformation.net.messages import (
    Command,
    Event,
    Impair,
    LinkReport,
    MessageError,
    Sense,
    State,
)
from zformation.net.receiver import Receiver, report_due
from zformation.net.zenoh_session import Bus
from zformation.nodes.common import Deadline, Inbox, Item, Rejections, say, sync_with_recorder

RESEND_AFTER = 0.1  # s waiting for neighbours in lockstep before re-sending our state
FUTURE_TICKS = 2  # lockstep states more than this many ticks ahead are rejected
RING_PER_ROBOT = 4  # real time over perfect links: states kept per fleet member between senses


class RobotNode:
    def __init__(self, config: Config, robot_id: int, bus: Bus, stop: threading.Event,
                 expect_recorder: bool = False):
        self.config, self.id, self.bus, self.stop = config, robot_id, bus, stop
        self.expect_recorder = expect_recorder
        self.joined = False  # our liveliness token declared
        self.fleet = config.scenario.name
        self.role = f"robot {robot_id}"
        self.inbox = Inbox()
        self.rejected = Rejections()
        self.alive: set[int] = set()
        self.world_alive = False
        self.recorder_alive = False
        self.report_every = max(1, int(round(config.control.rate)))
        self.stale_senses = 0  # real time: senses passed over for a newer one
        self.reported_rejections = 0  # rejections as of the last /links report
        self.state_feed = None  # states through the inbox, one wake-up each ...
        self.state_ring = None  # ... or waiting in a ring until a command is due
        self._reset()

    def _reset(self) -> None:
        """A fresh controller and links: at start and when a world (re)appears."""
        self.controller = RobotController(self.id, self.config)
        self.receiver = Receiver(self.config, self.id)
        self.arrived: dict[int, set[int]] = {}  # lockstep: tick -> ids whose state came
        self.early: list[tuple[State, bytes]] = []  # lockstep: came before our own sense
        self.unread: dict[str, bytes] = {}  # real time, perfect links: latest state per key
        self.sense: Sense | None = None  # the tick being worked on
        self.sensed_at = 0.0  # monotonic time it came
        self.world_silent = False  # real time: no sense for runtime.world_timeout
        self.anchor = math.inf  # real time: earliest (handling time − tick period) of senses
        self.beyond: int | None = None  # real time: the last tick rejected as too far ahead
        self.own_state: bytes | None = None
        self.cmd_sent_for: int | None = None
        self.cmd_payload: bytes | None = None
        self.resend = Deadline(RESEND_AFTER)
        self.seq = 0
        self.done = False
        self._choose_state_feed()

    def start(self) -> None:
        f = self.fleet
        self.bus.subscribe(keys.robot_key(f, self.id, "sense"), self.inbox.sample)
        self.state_feed = self.bus.subscribe(f"zf/{f}/robot/*/state", self.inbox.sample)
        self.bus.subscribe(keys.world_key(f, "events"), self.inbox.sample)
        self.bus.subscribe(keys.control_key(f, "impair"), self.inbox.sample)
        self.bus.watch_liveliness(f"zf/{f}/alive/**", self.inbox.liveliness)
        for leaf in ("state", "cmd", "links"):
            self.bus.publisher(keys.robot_key(f, self.id, leaf))
        if not self.expect_recorder:
            self.join()

    def join(self) -> None:
        """Declare our token: the world counts us in from then on. Expecting a recorder, we
        wait for its token, which comes after its subscription: our first messages then
        reach it (a put before a subscription is known goes nowhere)."""
        self.bus.token(keys.alive_key(self.fleet, "robot", self.id))
        self.joined = True

    def run(self) -> int:
        self.start()
        say(self.role, "up, waiting for the world")
        while not self.stop.is_set() and not self.done:
            item = self.inbox.get(0.02)
            batch = []
            while item is not None:  # all that has come, then the timers
                batch.append(item)
                item = self.inbox.get_nowait()
            for item in self._newest_sense_only(batch):
                self.handle(item)
            self.maybe_resend()
            self.watch_world_silence()
        if self.recorder_alive:
            sync_with_recorder(self.bus, self.fleet, self.role)
        say(self.role, f"exiting; sent {self.bus.sent} messages; skipped {self.stale_senses} "
                       f"stale senses; rejected {self.rejected.total} messages "
                       f"{self.rejected.to_dict()}")
        return 0

    def watch_world_silence(self) -> None:
        """Real time: say so when a world still up (its token there) sends no sense for
        runtime.world_timeout (hung, or paused), and when its senses come again."""
        sense = self.sense
        if sense is None or sense.clock != "realtime" or not self.world_alive:
            return
        silent = time.monotonic() - self.sensed_at > self.config.runtime.world_timeout
        if silent != self.world_silent:
            self.world_silent = silent
            say(self.role, f"no sense from the world for {self.config.runtime.world_timeout:g} s"
                           if silent else "senses from the world again")

    def _newest_sense_only(self, batch: list[Item]) -> list[Item]:
        """Real time: a robot that fell behind acts on its newest sense only, instead of
        working through a backlog of periods already gone."""
        if self.sense is None or self.sense.clock != "realtime":
            return batch
        senses = [k for k, item in enumerate(batch) if item.key.endswith("/sense")]
        self.stale_senses += max(0, len(senses) - 1)
        stale = set(senses[:-1])
        return [item for k, item in enumerate(batch) if k not in stale]

    # -- input ----------------------------------------------------------------------------
    def handle(self, item: Item) -> None:
        if item.alive is not None:
            self._liveliness(item.key, item.alive)
            return
        leaf = item.key.rsplit("/", 1)[-1]
        try:
            if leaf == "sense":
                self._on_sense(Sense.decode(item.payload))
            elif leaf == "state":
                if self._coalesce():
                    self.unread[item.key] = item.payload  # decoded when a command needs it
                else:
                    self._on_state(item.key, item.payload)
            elif leaf == "events":
                self._on_event(Event.decode(item.payload))
            elif leaf == "impair":
                self._on_impair(Impair.decode(item.payload))
        except MessageError as exc:
            self.rejected.add(exc.reason)

    def _liveliness(self, key: str, alive: bool) -> None:
        parts = key.split("/")
        if parts[3:4] == ["recorder"]:
            self.recorder_alive = alive
            if alive and not self.joined:
                self.join()
        elif parts[3:4] == ["world"]:
            self.world_alive = alive
            if alive:
                say(self.role, "world is up")
            else:
                say(self.role, "world lost: no more commands until it is back")
                self._reset()
                self.done = self.config.runtime.on_world_lost == "exit"
        elif parts[3:4] == ["robot"] and len(parts) == 5 and parts[4].isdigit():
            rid = int(parts[4])
            if alive:
                self.alive.add(rid)
            else:
                self.alive.discard(rid)
                self.receiver.forget(rid)
                self.try_command()

    def _on_event(self, event: Event) -> None:
        if event.kind == "end":
            say(self.role, f"world ended the run at t = {event.t:.2f} s")
            if self.sense is not None and (
                    not report_due(self.sense.tick, self.id, self.report_every)
                    or self.rejected.total != self.reported_rejections):
                self.report_links()  # a final report, with the whole run
            self.done = True

    def _on_impair(self, impair: Impair) -> None:
        sources = (None if impair.links is None
                   else [src for src, dst in impair.links if dst == self.id])
        if sources == []:
            return
        try:
            self.receiver.change(sources, impair.change)
        except ConfigError as exc:
            self.rejected.add("bad_impair")
            say(self.role, f"impair rejected: {exc}")
            return
        say(self.role, f"links from {sources or 'all'} changed: {impair.change}")
        self._choose_state_feed()

    def _on_sense(self, sense: Sense) -> None:
        if sense.id != self.id:
            self.rejected.add("id_mismatch")
            return
        current = self.sense
        if current is not None and sense.tick == current.tick and sense.clock == "lockstep":
            # the world sent this tick again: it may have missed our command
            if self.cmd_sent_for == sense.tick and self.cmd_payload is not None:
                self.bus.put(keys.robot_key(self.fleet, self.id, "cmd"), self.cmd_payload)
            return
        if current is not None and sense.tick < current.tick:
            self.rejected.add("old_tick")
            return
        if current is not None and not self._next_tick_ok(current, sense):
            self.rejected.add("future_tick")  # a world moves one tick at a time
            return
        self.sense = sense
        self.sensed_at = time.monotonic()
        self.anchor = min(self.anchor, time.monotonic() - sense.tick / self.config.control.rate)
        self._choose_state_feed()
        self.seq += 1
        velocity = tuple(float(v) for v in self.controller.velocity)
        self.own_state = State(self.id, sense.tick, sense.t, self.seq, sense.pose,
                               sense.obstacles, velocity, time.time()).encode()
        self.bus.put(keys.robot_key(self.fleet, self.id, "state"), self.own_state)
        self.resend = Deadline(RESEND_AFTER)
        for tick in [k for k in self.arrived if k < sense.tick]:
            del self.arrived[tick]
        self.try_command()

    def _choose_state_feed(self) -> None:
        """States come through the inbox, except in real time over perfect links, where
        they wait in a ring that the command drains (no wake-up per state). The new
        subscriber is declared before the old one goes, so that no state is missed."""
        if self.state_feed is None and self.state_ring is None:
            return  # not started
        ring = self._coalesce()
        if ring == (self.state_ring is not None):
            return
        expr = f"zf/{self.fleet}/robot/*/state"
        if ring:
            self.state_ring = self.bus.subscribe_ring(expr, RING_PER_ROBOT * len(self.config.ids))
            self.bus.undeclare(self.state_feed)
            self.state_feed = None
        else:
            self.state_feed = self.bus.subscribe(expr, self.inbox.sample)
            self.bus.undeclare(self.state_ring)
            self.state_ring = None

    def _coalesce(self) -> bool:
        """Real time over perfect links: only each robot's latest state can matter, so
        states wait undecoded and a backlog costs nothing (links with impairments see
        every message)."""
        return (self.sense is not None and self.sense.clock == "realtime"
                and self.receiver.perfect)

    def _read_unread(self) -> None:
        unread, self.unread = self.unread, {}
        for key, payload in unread.items():
            try:
                self._on_state(key, payload)
            except MessageError as exc:
                self.rejected.add(exc.reason)

    def _next_tick_ok(self, current: Sense, sense: Sense) -> bool:
        """Lockstep: tick k+1 comes only after our command for k. Real time: no further
        ahead than the wall time since the world's start allows, plus a tick or two (a
        world that fell behind skips ticks to catch up)."""
        if sense.clock == "lockstep":
            return sense.tick == current.tick + 1 and self.cmd_sent_for == current.tick
        # the world sends tick k no earlier than k periods after its start, which is at
        # most about a period before self.anchor, unless we were late for every sense so far
        limit = (time.monotonic() - self.anchor) * self.config.control.rate + 1 + FUTURE_TICKS
        if sense.tick <= limit:
            return True
        # two senses beyond the limit, one after the other: the world is there, we were late
        follows = self.beyond is not None and 0 < sense.tick - self.beyond <= FUTURE_TICKS
        self.beyond = sense.tick
        if follows:
            self.anchor = math.inf  # measured again from this sense on
        return follows

    def _on_state(self, key: str, payload: bytes) -> None:
        state = State.decode(payload)
        parsed = keys.parse_robot_key(key)
        if parsed is None or parsed[0] != state.id:
            self.rejected.add("id_mismatch")
            return
        if state.id == self.id:
            return  # our own, looped back
        if state.id not in self.config.ids:
            self.rejected.add("unknown_robot")
            return
        sense = self.sense
        if sense is not None and sense.clock == "realtime":
            self.receiver.offer(state, payload, time.monotonic(), np.array(sense.pose[:2]))
            return
        # lockstep, or before our first sense: one arrival per (robot, tick)
        current = -1 if sense is None else sense.tick
        if sense is not None and state.tick > current + FUTURE_TICKS:
            self.rejected.add("future_tick")
            return
        if state.tick < current:
            return  # a re-send of a tick we are done with
        arrived = self.arrived.setdefault(state.tick, set())
        if state.id in arrived:
            return
        arrived.add(state.id)
        if sense is None and len(self.arrived) > FUTURE_TICKS + 1:  # joining a running world
            oldest = min(self.arrived)
            del self.arrived[oldest]
            self.early = [(s, p) for s, p in self.early if s.tick != oldest]
        if state.tick == current:
            self.receiver.offer(state, payload, state.t, np.array(sense.pose[:2]))
        else:
            self.early.append((state, payload))  # offered once our sense of its tick comes
        self.try_command()

    # -- output ---------------------------------------------------------------------------
    def try_command(self) -> None:
        sense = self.sense
        if sense is None or self.cmd_sent_for == sense.tick or not self.world_alive:
            return
        own_xy = np.array(sense.pose[:2])
        if sense.clock == "lockstep":
            due = [(s, p) for s, p in self.early if s.tick == sense.tick]
            self.early = [(s, p) for s, p in self.early if s.tick > sense.tick]
            for state, payload in due:
                self.receiver.offer(state, payload, state.t, own_xy)
            members = {m for m in sense.members if m != self.id and m in self.alive}
            if not members <= self.arrived.get(sense.tick, set()):
                return
            self.receiver.deliver(sense.t)
            views = self.receiver.views(sense.t, members)
        else:
            if self.state_ring is not None:
                self.unread.update(self.state_ring.drain())  # the latest per key wins
            self._read_unread()
            self.receiver.deliver(time.monotonic())
            wall = time.time()
            ages = {rid: max(0.0, wall - s.stamp) for rid, s in self.receiver.latest.items()}
            views = self.receiver.views(sense.t, self.alive, ages)
        cmd = self.controller.step(np.array(sense.pose), sense.obstacles, views, sense.t)
        self.cmd_payload = Command(self.id, sense.tick, sense.t,
                                   (float(cmd[0]), float(cmd[1]))).encode()
        self.bus.put(keys.robot_key(self.fleet, self.id, "cmd"), self.cmd_payload)
        self.cmd_sent_for = sense.tick
        if report_due(sense.tick, self.id, self.report_every):
            self.report_links()

    def report_links(self) -> None:
        self.reported_rejections = self.rejected.total
        self.bus.put(keys.robot_key(self.fleet, self.id, "links"),
                     LinkReport(self.id, self.sense.t, self.receiver.diagnostics(),
                                self.rejected.to_dict()).encode())

    def maybe_resend(self) -> None:
        """Lockstep: re-send our state while the tick's command still waits on others."""
        sense = self.sense
        if (sense is None or sense.clock != "lockstep" or self.cmd_sent_for == sense.tick
                or not self.resend.passed() or self.own_state is None):
            return
        self.bus.put(keys.robot_key(self.fleet, self.id, "state"), self.own_state)
        self.resend = Deadline(RESEND_AFTER)

"""`zformation robot --id I`: one robot, its own OS process. It never reads the truth.

On each sense from the world it publishes its state (pose and detected obstacles, as the
paper's robots share them), computes its command with ``RobotController`` from its own
sense and the states of the others, and sends it to the world. Lockstep: it waits for the
states of this tick from every member still alive (re-sending its own while it waits).
Real time: it uses the latest state of each robot heard within ``neighbour_timeout``.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from zformation.config import Config
from zformation.control.robot import NeighbourView, RobotController
from zformation.net import keys
from zformation.net.messages import Command, Event, MessageError, Sense, State
from zformation.net.zenoh_session import Bus
from zformation.nodes.common import Deadline, Inbox, Item, Rejections, say

RESEND_AFTER = 0.1  # s waiting for neighbours in lockstep before re-sending our state
FUTURE_TICKS = 2  # lockstep states more than this many ticks ahead are rejected


class RobotNode:
    def __init__(self, config: Config, robot_id: int, bus: Bus, stop: threading.Event):
        self.config, self.id, self.bus, self.stop = config, robot_id, bus, stop
        self.fleet = config.scenario.name
        self.controller = RobotController(robot_id, config)
        self.inbox = Inbox()
        self.rejected = Rejections()
        self.latest: dict[int, tuple[State, float]] = {}  # id -> (state, monotonic arrival)
        self.by_tick: dict[int, dict[int, State]] = {}  # lockstep: tick -> id -> state
        self.alive: set[int] = set()
        self.world_alive = False
        self.world_seen = False
        self.sense: Sense | None = None  # the tick being worked on
        self.own_state: bytes | None = None
        self.cmd_sent_for: int | None = None
        self.cmd_payload: bytes | None = None
        self.resend = Deadline(RESEND_AFTER)
        self.seq = 0
        self.done = False

    def start(self) -> None:
        f = self.fleet
        self.bus.subscribe(keys.robot_key(f, self.id, "sense"), self.inbox.sample)
        self.bus.subscribe(f"zf/{f}/robot/*/state", self.inbox.sample)
        self.bus.subscribe(keys.world_key(f, "events"), self.inbox.sample)
        self.bus.watch_liveliness(f"zf/{f}/alive/**", self.inbox.liveliness)
        self.bus.token(keys.alive_key(f, "robot", self.id))

    def run(self) -> int:
        self.start()
        say(f"robot {self.id}", "up, waiting for the world")
        while not self.stop.is_set() and not self.done:
            item = self.inbox.get(0.05)
            if item is not None:
                self.handle(item)
            self.maybe_resend()
        say(f"robot {self.id}", f"exiting; rejected {self.rejected.total} messages "
                                f"{self.rejected.to_dict()}")
        return 0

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
                self._on_state(item.key, State.decode(item.payload))
            elif leaf == "events":
                self._on_event(Event.decode(item.payload))
        except MessageError as exc:
            self.rejected.add(exc.reason)

    def _liveliness(self, key: str, alive: bool) -> None:
        parts = key.split("/")
        if parts[3:4] == ["world"]:
            self.world_alive = alive
            if alive:
                self.world_seen = True
                say(f"robot {self.id}", "world is up")
            else:
                self._world_lost()
        elif parts[3:4] == ["robot"] and len(parts) == 5 and parts[4].isdigit():
            rid = int(parts[4])
            if alive:
                self.alive.add(rid)
            else:
                self.alive.discard(rid)
                self.latest.pop(rid, None)
                self.try_command()

    def _world_lost(self) -> None:
        say(f"robot {self.id}", "world lost: no more commands until it is back")
        self.sense = None
        self.cmd_sent_for = None
        self.by_tick.clear()
        self.controller = RobotController(self.id, self.config)  # a new world runs anew
        if self.config.runtime.on_world_lost == "exit":
            self.done = True

    def _on_event(self, event: Event) -> None:
        if event.kind == "end":
            say(f"robot {self.id}", f"world ended the run at t = {event.t:.2f} s")
            self.done = True

    def _on_sense(self, sense: Sense) -> None:
        if sense.id != self.id:
            self.rejected.add("id_mismatch")
            return
        current = self.sense
        if current is not None and sense.tick == current.tick and sense.clock == "lockstep":
            # the world re-sent this tick: it may have missed our command
            if self.cmd_sent_for == sense.tick and self.cmd_payload is not None:
                self.bus.put(keys.robot_key(self.fleet, self.id, "cmd"), self.cmd_payload)
            return
        if current is not None and sense.tick < current.tick:
            self.rejected.add("old_tick")
            return
        self.sense = sense
        self.seq += 1
        velocity = tuple(float(v) for v in self.controller.velocity)
        self.own_state = State(self.id, sense.tick, sense.t, self.seq, sense.pose,
                               sense.obstacles, velocity, time.time()).encode()
        self.bus.put(keys.robot_key(self.fleet, self.id, "state"), self.own_state)
        self.resend = Deadline(RESEND_AFTER)
        for tick in [k for k in self.by_tick if k < sense.tick]:
            del self.by_tick[tick]
        self.try_command()

    def _on_state(self, key: str, state: State) -> None:
        parsed = keys.parse_robot_key(key)
        if parsed is None or parsed[0] != state.id:
            self.rejected.add("id_mismatch")
            return
        if state.id == self.id:
            return  # our own, looped back
        if state.id not in self.config.ids:
            self.rejected.add("unknown_robot")
            return
        now = time.monotonic()
        previous = self.latest.get(state.id)
        if previous is None or state.tick >= previous[0].tick:
            self.latest[state.id] = (state, now)
        if self.sense is not None and self.sense.clock == "lockstep":
            if state.tick > self.sense.tick + FUTURE_TICKS:
                self.rejected.add("future_tick")
                return
            if state.tick >= self.sense.tick:
                self.by_tick.setdefault(state.tick, {})[state.id] = state
                self.try_command()
        elif self.sense is None and (state.tick in self.by_tick or len(self.by_tick) < 4):
            self.by_tick.setdefault(state.tick, {})[state.id] = state  # before our first sense

    # -- output ---------------------------------------------------------------------------
    def neighbours(self) -> list[NeighbourView] | None:
        """The states this tick's command uses, or None while some are still missing."""
        sense = self.sense
        if sense.clock == "lockstep":
            have = self.by_tick.get(sense.tick, {})
            need = [m for m in sense.members if m != self.id and m in self.alive]
            if any(m not in have for m in need):
                return None
            return [NeighbourView(m, have[m].pose, have[m].obstacles, have[m].velocity,
                                  sense.t - have[m].t) for m in need]
        now = time.monotonic()
        timeout = self.config.runtime.neighbour_timeout
        views = []
        for rid, (state, arrived) in sorted(self.latest.items()):
            if now - arrived <= timeout and rid in self.alive:
                age = max(0.0, time.time() - state.stamp)
                views.append(NeighbourView(rid, state.pose, state.obstacles, state.velocity,
                                           age))
        return views

    def try_command(self) -> None:
        sense = self.sense
        if sense is None or self.cmd_sent_for == sense.tick or not self.world_alive:
            return
        views = self.neighbours()
        if views is None:
            return
        cmd = self.controller.step(np.array(sense.pose), sense.obstacles, views, sense.t)
        self.cmd_payload = Command(self.id, sense.tick, sense.t,
                                   (float(cmd[0]), float(cmd[1]))).encode()
        self.bus.put(keys.robot_key(self.fleet, self.id, "cmd"), self.cmd_payload)
        self.cmd_sent_for = sense.tick

    def maybe_resend(self) -> None:
        """Lockstep: re-send our state while the tick's command still waits on others."""
        sense = self.sense
        if (sense is None or sense.clock != "lockstep" or self.cmd_sent_for == sense.tick
                or not self.resend.passed() or self.own_state is None):
            return
        self.bus.put(keys.robot_key(self.fleet, self.id, "state"), self.own_state)
        self.resend = Deadline(RESEND_AFTER)

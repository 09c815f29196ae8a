"""The router of a batch run: a lockstep ``WorldCore`` and one ``RobotCore`` per robot in
one process, the same objects the world and robot processes run, with no Zenoh.

Delivery rule, a router's: a message goes, as it is published, to the log (``record``) and
to the inbox of every core that subscribes to its key, in publish order: a sense to its
robot, a command to the world, the world's events to every robot, a state to every robot
whose ``cells`` (its subscription, as it declared it at its last sense) hold the cell of
its key, its own included (a router loops it back). The cores then take their inboxes in
turn, the world and the robots in id order, each its whole inbox, until all are empty;
then the clock moves to the earliest timer of a core, which is called; the run is over
when no core has one. Each core sees its messages in the order they were published, as
from a router; how deliveries from different senders interleave does not change a
lockstep run. Time is simulated: the clock reads the world's time (a state's stamp is its
t, link delays are in simulated seconds as lockstep has them) but for the timers, and a
message is logged at the time of the core that published it.

A sense, a state or a command goes as the core made it, not as bytes, when it is plain
(``Sense.plain``: its bytes would decode to it again), so its bytes are made only if the
log takes it; anything else goes as bytes, through the receiver's decoding.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence

from zformation.cores.core_kit import ManualClock, Published
from zformation.cores.robot_core import Out, RobotCore
from zformation.cores.world_core import Put, WorldCore
from zformation.net import keys
from zformation.net.cells import Cell
from zformation.net.messages import Command, MessageError, Sense, State

SENSE, STATE, EVENT = range(3)  # what a robot's inbox holds
# kind, what was published, the state's cell, its sender and the state as made (if plain)
Delivery = tuple[int, Published, Cell | None, int | None, State | None]


def _decoded(payload: bytes) -> State | None:
    """The state, or None: each listener decodes it and counts why it is rejected."""
    try:
        return State.decode(payload)
    except MessageError:
        return None


class MemoryBus:
    """`world` and `robots` (on `clock`) exchanging their messages; `record(key, t,
    payload)` takes every message as it is published, `t` its publisher's time [s]."""

    def __init__(self, world: WorldCore, robots: Sequence[RobotCore], clock: ManualClock,
                 record: Callable[[str, float, Published], None]):
        self.world, self.robots, self.clock, self.record = world, robots, clock, record
        fleet = world.fleet
        self.senses = {keys.robot_key(fleet, robot.id, "sense"): robot.id for robot in robots}
        self.events_key = world.sim.events_key
        self.cmd_keys = {robot.id: keys.robot_key(fleet, robot.id, "cmd") for robot in robots}
        self.links_keys = {robot.id: keys.robot_key(fleet, robot.id, "links")
                           for robot in robots}
        self.state_keys: dict[tuple[int, Cell], str] = {}
        self.listeners: dict[Cell, set[int]] = {}  # cell -> ids subscribed to it
        self.subscribed: dict[int, frozenset[Cell]] = {}
        self.commands: deque[tuple[str, Published]] = deque()  # the world's inbox
        self.inboxes: dict[int, deque[Delivery]] = {robot.id: deque() for robot in robots}

    def run(self) -> None:
        """The world up for every robot, every robot's token up for the world, then every
        message and timer until none is left."""
        for robot in self.robots:
            robot.on_world(True)
            self._subscribe(robot)
        for robot in self.robots:
            self._from_world(self.world.on_liveliness(
                keys.alive_key(self.world.fleet, "robot", robot.id), True))
        while True:
            self._drain()
            if not self._timers():
                return

    def _drain(self) -> None:
        """Each core in turn takes its whole inbox, until every inbox is empty."""
        busy = True
        world, commands = self.world, self.commands
        while busy:
            busy = bool(commands)
            while commands:
                key, command = commands.popleft()
                cmd = command.message
                self._from_world(world.take_command(key, cmd)
                                 if isinstance(cmd, Command) and cmd.plain()
                                 else world.on_command(key, command.payload))
            for robot in self.robots:
                inbox = self.inboxes[robot.id]
                busy = busy or bool(inbox)
                while inbox:
                    kind, item, cell, sender, state = inbox.popleft()
                    if kind == STATE:
                        assert cell is not None
                        outs = robot.on_state(item.payload, cell, sender, state)
                    elif kind == SENSE:
                        sense = item.message
                        outs = (robot.on_reading(sense)
                                if isinstance(sense, Sense) and sense.plain()
                                else robot.on_sense(item.payload))
                        self._subscribe(robot)
                    else:
                        outs = robot.on_event(item.payload)
                    if outs:
                        self._from_robot(robot, outs)

    def _from_world(self, puts: list[Put]) -> None:
        t = self.world.world.t
        self.clock.now = max(self.clock.now, t)
        for put in puts:
            self.record(put.key, t, put)
            rid = self.senses.get(put.key)
            if rid is not None:
                self.inboxes[rid].append((SENSE, put, None, None, None))
            elif put.key == self.events_key:
                for inbox in self.inboxes.values():
                    inbox.append((EVENT, put, None, None, None))

    def _from_robot(self, robot: RobotCore, outs: list[Out]) -> None:
        t = robot.tick.sense.t if robot.tick is not None else 0.0
        rid = robot.id
        for out in outs:
            if out.leaf == "state":
                cell = out.cell
                assert cell is not None
                key = self.state_keys.get((rid, cell))
                if key is None:
                    key = self.state_keys[rid, cell] = keys.state_key(self.world.fleet, rid,
                                                                      cell)
                self.record(key, t, out)
                state = out.message  # one for every listener
                if not (isinstance(state, State) and state.plain()):
                    state = _decoded(out.payload)
                for listener in self.listeners.get(cell, ()):
                    self.inboxes[listener].append((STATE, out, cell, rid, state))
            elif out.leaf == "cmd":
                key = self.cmd_keys[rid]
                self.record(key, t, out)
                self.commands.append((key, out))
            else:
                self.record(self.links_keys[rid], t, out)

    def _subscribe(self, robot: RobotCore) -> None:
        """Follow the cells `robot` listens to (they move with it, at each sense)."""
        cells, before = robot.cells, self.subscribed.get(robot.id, frozenset())
        if cells == before:
            return
        for cell in before - cells:
            self.listeners[cell].discard(robot.id)
        for cell in cells - before:
            self.listeners.setdefault(cell, set()).add(robot.id)
        self.subscribed[robot.id] = cells

    def _timers(self) -> bool:
        """Move the clock to the earliest timer and call the cores due; False: none has one."""
        cores: list[WorldCore | RobotCore] = [self.world, *self.robots]
        due = min(core.next_timer() for core in cores)
        if due == math.inf:
            return False
        self.clock.now = max(self.clock.now, due)
        if self.world.next_timer() <= self.clock.now:
            self._from_world(self.world.on_timer())
        for robot in self.robots:
            if robot.next_timer() <= self.clock.now:
                self._from_robot(robot, robot.on_timer())
        return True

"""Robot i as a pure state machine: messages and timers in, what to publish out.

No zenoh and no clock reads: the shell (``zformation.nodes.robot``) feeds it decoded-on-
demand payloads with the time from an injected ``Clock``, and publishes what it returns.
The lockstep and real-time rules are two small policies on it (``Lockstep``, ``RealTime``):
which senses to take, when a command is due and whose states it uses.

A tick: the world's sense (own pose p̂_i, detected obstacles) comes; the robot shares its
state in the cell of its offset point (``zformation.net.cells``) and computes its command
from its sense and the neighbour states its links delivered (``RobotController``, law 18
or 20), once the policy says the states it needs are there.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from zformation.config import Config
from zformation.control.robot import NeighbourView, RobotController
from zformation.errors import ConfigError
from zformation.net import cells
from zformation.net.messages import Command, Event, Impair, LinkReport, MessageError, Sense, State
from zformation.net.receiver import Receiver, report_due
from zformation.nodes.core_kit import Clock, Rejections

M = TypeVar("M")
RESEND_AFTER = 0.1  # s waiting for neighbours in lockstep before re-sending our state ...
RESEND_MAX = 2.0  # ... and the wait doubles up to this: a slow tick is not a lost message
FUTURE_TICKS = 2  # states (lockstep) and senses (real time) at most this many ticks ahead


@dataclass(frozen=True)
class Out:
    """Something to publish: leaf in "state", "cmd", "links" (the state in `cell`; a
    command also as its (v, ω), for a body that speaks another format)."""

    leaf: str
    payload: bytes
    cell: cells.Cell | None = None
    cmd: tuple[float, float] | None = None


class RobotCore:
    """Robot `robot_id`'s whole behaviour; every input returns the messages to publish."""

    def __init__(self, config: Config, robot_id: int, clock: Clock | None = None,
                 log: Callable[[str], None] = lambda line: None,
                 emit: Callable[..., None] = lambda event, **fields: None):
        """`log`: a line for people; `emit(event, **fields)`: the same as a status event."""
        self.config, self.id, self.clock, self.log = config, robot_id, clock or Clock(), log
        self.emit = emit
        self.members_known = frozenset(config.ids)
        self.side = config.runtime.cell_side(config.control.interaction_range)
        self.rate = config.control.rate
        self.report_every = max(1, int(round(self.rate)))
        self.rejected = Rejections()
        self.reported_rejections = 0
        self.stale_senses = 0
        self.delivered = 0  # states that reached us, from any cell we listen to
        self.world_alive = False
        self.done = False
        pose = next(r.pose for r in config.robots if r.id == robot_id)
        self.cells = self._subscription(pose)  # where we listen, before any sense
        self.reset()

    def reset(self) -> None:
        """A fresh controller and links: at start and when a world (re)appears."""
        self.controller = RobotController(self.id, self.config)
        self.receiver = Receiver(self.config, self.id)
        self.policy: Lockstep | RealTime | None = None
        self.sense: Sense | None = None
        self.cell: cells.Cell | None = None  # of our offset point at the current sense
        self.own_state: bytes | None = None
        self.cmd_sent_for: int | None = None
        self.cmd_payload: bytes | None = None
        self.seq = 0

    @property
    def realtime(self) -> bool:
        return isinstance(self.policy, RealTime)

    @property
    def coalesce(self) -> bool:
        """Real time over perfect links: only each robot's latest state can matter, so the
        shell may keep states undecoded in a ring and hand over the latest at a sense."""
        return self.realtime and self.receiver.perfect

    def _subscription(self, pose: Sequence[float]) -> frozenset[cells.Cell]:
        offset = self.config.control.offset
        return cells.subscription(pose[0] + offset * math.cos(pose[2]),
                                  pose[1] + offset * math.sin(pose[2]), self.side,
                                  self.config.runtime.cell_margin)

    def cell_of_pose(self, pose: Sequence[float]) -> cells.Cell:
        return cells.pose_cell(pose, self.config.control.offset, self.side)

    # -- inputs -----------------------------------------------------------------------------
    def _decode(self, decode: Callable[[bytes], M], payload: bytes) -> M | None:
        """The message, or None once a malformed one is counted (by its reason) and dropped."""
        try:
            return decode(payload)
        except MessageError as exc:
            self.rejected.add(exc.reason)
            return None

    def on_sense(self, payload: bytes) -> list[Out]:
        """A sense from the world, as it came on the wire."""
        sense = self._decode(Sense.decode, payload)
        return [] if sense is None else self.on_reading(sense)

    def on_reading(self, sense: Sense) -> list[Out]:
        """A sense, decoded (or made by a body of the robot's own odometry and sensors)."""
        if sense.id != self.id:
            self.rejected.add("id_mismatch")
            return []
        policy = self.policy
        if sense.clock == "realtime" and not isinstance(policy, RealTime):
            policy = self.policy = RealTime(self)
        elif sense.clock == "lockstep" and not isinstance(policy, Lockstep):
            policy = self.policy = Lockstep(self)
        assert policy is not None  # for the type checker: both branches set one
        out = policy.take_sense(sense)
        return out if out is not None else self._new_tick(sense, policy)

    def _new_tick(self, sense: Sense, policy: Lockstep | RealTime) -> list[Out]:
        self.sense = sense
        self.cell = self.cell_of_pose(sense.pose)
        self.cells = self._subscription(sense.pose)
        self.seq += 1
        velocity = (float(self.controller.velocity[0]), float(self.controller.velocity[1]))
        self.own_state = State(self.id, sense.tick, sense.t, self.seq, sense.pose,
                               sense.obstacles, velocity, self.clock.wall()).encode()
        out = [Out("state", self.own_state, self.cell)]
        policy.new_tick(sense)
        return out + self.try_command()

    def on_state(self, payload: bytes, cell: cells.Cell, sender: int | None = None,
                 state: State | None = None) -> list[Out]:
        """A state that came on the subscription of `cell`, from the key of `sender`;
        `state`: the payload decoded already (the batch's bus decodes once for all)."""
        self.delivered += 1
        if self.realtime and self.cell is not None and not cells.hears(self.cell, cell):
            return []  # a cell we listen to ahead of need: not decoded
        state = state or self._decode(State.decode, payload)
        if state is None:
            return []
        if sender is not None and sender != state.id:
            self.rejected.add("id_mismatch")
            return []
        if self.cell_of_pose(state.pose) != cell:
            self.rejected.add("wrong_cell")
            return []
        if state.id == self.id:
            return []  # our own, looped back
        if state.id not in self.members_known:
            self.rejected.add("unknown_robot")
            return []
        if self.policy is None:
            self.policy = Lockstep(self)  # before our first sense: keep it for its tick
        if not self.policy.take_state(state, payload, cell):
            return []
        return self.try_command()

    def on_states(self, latest: list[tuple[bytes, cells.Cell, int | None]]) -> None:
        """Real time, coalesced: the latest state per key, handed over just before a sense."""
        for payload, cell, sender in latest:
            self.on_state(payload, cell, sender)

    def on_event(self, payload: bytes) -> list[Out]:
        event = self._decode(Event.decode, payload)
        if event is None or event.kind != "end":
            return []
        self.log(f"world ended the run at t = {event.t:.2f} s")
        self.done = True
        if self.sense is not None and (
                not report_due(self.sense.tick, self.id, self.report_every)
                or self.rejected.total != self.reported_rejections):
            return [self.link_report()]  # a final report, with the whole run
        return []

    def on_impair(self, payload: bytes) -> list[Out]:
        impair = self._decode(Impair.decode, payload)
        if impair is None:
            return []
        sources = (None if impair.links is None
                   else [src for src, dst in impair.links if dst == self.id])
        if sources == []:
            return []
        try:
            self.receiver.change(sources, impair.change)
        except ConfigError as exc:
            self.rejected.add("bad_impair")
            self.log(f"impair rejected: {exc}")
            return []
        self.log(f"links from {sources or 'all'} changed: {impair.change}")
        self.emit("impair", links=sources, change=impair.change)
        return []

    def on_peer(self, robot_id: int, alive: bool) -> list[Out]:
        """A robot's token came or went. Lockstep needs none of this (the world's member
        list is the only truth); real time forgets a robot that left."""
        if not alive:
            self.receiver.forget(robot_id)
        return []

    def on_world(self, alive: bool) -> None:
        self.world_alive = alive
        self.emit("world", alive=alive)
        if alive:
            self.log("world is up")
            return
        self.log("world lost: no more commands until it is back")
        self.reset()
        self.done = self.config.runtime.on_world_lost == "exit"

    def on_timer(self) -> list[Out]:
        return [] if self.policy is None else self.policy.timer()

    def next_timer(self) -> float:
        """The monotonic time at which ``on_timer`` has something to do (inf: none), so
        that the shell sleeps until a message comes or then, not on a fixed period."""
        return math.inf if self.policy is None else self.policy.next_timer()

    # -- output -----------------------------------------------------------------------------
    def try_command(self) -> list[Out]:
        sense, policy = self.sense, self.policy
        if (sense is None or policy is None or self.cmd_sent_for == sense.tick
                or not self.world_alive):
            return []
        views = policy.views(sense)
        if views is None:
            return []
        cmd = self.controller.step(np.array(sense.pose), sense.obstacles, views, sense.t)
        v_omega = (float(cmd[0]), float(cmd[1]))
        self.cmd_payload = Command(self.id, sense.tick, sense.t, v_omega).encode()
        self.cmd_sent_for = sense.tick
        out = [Out("cmd", self.cmd_payload, cmd=v_omega)]
        if report_due(sense.tick, self.id, self.report_every):
            out.append(self.link_report())
        return out

    def link_report(self) -> Out:
        self.reported_rejections = self.rejected.total
        t = self.sense.t if self.sense is not None else 0.0
        return Out("links", LinkReport(self.id, t, self.receiver.diagnostics(),
                                       self.rejected.to_dict(), self.delivered).encode())


class Lockstep:
    """Tick k+1 only after our command for k; the command waits for the state of tick k of
    every robot the world lists for us (those in our cell window: eq. 1 needs no other)."""

    def __init__(self, core: RobotCore):
        self.core = core
        self.members: frozenset[int] = frozenset()
        self.arrived: dict[int, set[int]] = {}  # tick -> ids whose state came
        self.early: list[tuple[State, bytes, cells.Cell]] = []  # before our sense of its tick
        self.resend_at = math.inf
        self.resend_wait = RESEND_AFTER
        self.tick_started = math.nan  # monotonic time of the current tick's sense

    def take_sense(self, sense: Sense) -> list[Out] | None:
        """None: a new tick to work on; else what to send instead (maybe nothing)."""
        core, current = self.core, self.core.sense
        if current is None:
            return None
        if sense.tick == current.tick:
            # the world sent this tick again: it may have missed our command or a state,
            # and whom we wait for may have changed (a robot gone)
            self.members = frozenset(sense.members) - {core.id}
            out = [Out("state", core.own_state, core.cell)] if core.own_state else []
            if core.cmd_sent_for == sense.tick and core.cmd_payload is not None:
                return out + [Out("cmd", core.cmd_payload)]
            return out + core.try_command()
        if sense.tick < current.tick:
            core.rejected.add("old_tick")
            return []
        if sense.tick != current.tick + 1 or core.cmd_sent_for != current.tick:
            core.rejected.add("future_tick")  # a world moves one tick at a time
            return []
        return None

    def new_tick(self, sense: Sense) -> None:
        core = self.core
        self.members = frozenset(sense.members) - {core.id}
        now = core.clock.monotonic()
        last_tick = now - self.tick_started  # nan on the first: max() keeps RESEND_AFTER
        self.tick_started = now
        # a fleet whose ticks take long waits as long before taking a state for lost
        self.resend_wait = min(max(RESEND_AFTER, 2.0 * last_tick), RESEND_MAX)
        self.resend_at = now + self.resend_wait
        for tick in [k for k in self.arrived if k < sense.tick]:
            del self.arrived[tick]
        due = [e for e in self.early if e[0].tick == sense.tick]
        self.early = [e for e in self.early if e[0].tick > sense.tick]
        for state, payload, cell in due:
            self._offer(state, payload, cell)

    def take_state(self, state: State, payload: bytes, cell: cells.Cell) -> bool:
        """One arrival per (robot, tick); True if a command may now be due."""
        sense = self.core.sense
        current = -1 if sense is None else sense.tick
        if sense is not None and state.tick > current + FUTURE_TICKS:
            self.core.rejected.add("future_tick")
            return False
        if state.tick < current:
            return False  # a re-send of a tick we are done with
        arrived = self.arrived.setdefault(state.tick, set())
        if state.id in arrived:
            return False
        if sense is None and len(self.arrived) > FUTURE_TICKS + 1:  # joining a running world
            oldest = min(self.arrived)
            del self.arrived[oldest]
            self.early = [e for e in self.early if e[0].tick != oldest]
        if state.tick == current:
            self._offer(state, payload, cell)
        else:
            arrived.add(state.id)
            self.early.append((state, payload, cell))  # offered once our sense of its tick comes
        return True

    def _offer(self, state: State, payload: bytes, cell: cells.Cell) -> None:
        """A state of the current tick: used if its cell is in our window (as in batch)."""
        core, sense = self.core, self.core.sense
        self.arrived.setdefault(state.tick, set()).add(state.id)
        if sense is not None and core.cell is not None and cells.hears(core.cell, cell):
            core.receiver.offer(state, payload, state.t, np.array(sense.pose[:2]))

    def views(self, sense: Sense) -> list[NeighbourView] | None:
        """The neighbour views of this tick's command, or None while states are missing."""
        core = self.core
        if not self.members <= self.arrived.get(sense.tick, set()):
            return None
        core.receiver.deliver(sense.t)
        return core.receiver.views(sense.t, self.members)

    def next_timer(self) -> float:
        core = self.core
        waiting = core.sense is not None and core.cmd_sent_for != core.sense.tick
        return self.resend_at if waiting and core.own_state is not None else math.inf

    def timer(self) -> list[Out]:
        """Re-send our state while the tick's command still waits on others, waiting twice
        as long each time (a fleet too slow for its ticks must not flood itself)."""
        core = self.core
        if (core.sense is None or core.cmd_sent_for == core.sense.tick
                or core.own_state is None or core.clock.monotonic() < self.resend_at):
            return []
        self.resend_wait = min(2.0 * self.resend_wait, RESEND_MAX)
        self.resend_at = core.clock.monotonic() + self.resend_wait
        return [Out("state", core.own_state, core.cell)]


class RealTime:
    """Wall-clock time: act on each sense at once with what the links have delivered."""

    def __init__(self, core: RobotCore):
        self.core = core
        self.anchor = math.inf  # earliest (handling time − tick period) of senses
        self.beyond: int | None = None  # the last tick rejected as too far ahead
        self.sensed_at = core.clock.monotonic()
        self.world_silent = False

    def take_sense(self, sense: Sense) -> list[Out] | None:
        core, current = self.core, self.core.sense
        if current is not None and sense.tick <= current.tick:
            core.rejected.add("old_tick")
            return []
        if current is not None and not self._within_reach(sense):
            core.rejected.add("future_tick")
            return []
        now = core.clock.monotonic()
        self.sensed_at = now
        self.anchor = min(self.anchor, now - sense.tick / core.rate)
        return None

    def _within_reach(self, sense: Sense) -> bool:
        """No further ahead than the wall time since the world's start allows, plus a tick
        or two (a world that fell behind skips ticks to catch up)."""
        limit = (self.core.clock.monotonic() - self.anchor) * self.core.rate + 1 + FUTURE_TICKS
        if sense.tick <= limit:
            return True
        # two senses beyond the limit, one after the other: the world is there, we were late
        follows = self.beyond is not None and 0 < sense.tick - self.beyond <= FUTURE_TICKS
        self.beyond = sense.tick
        if follows:
            self.anchor = math.inf  # measured again from this sense on
        return follows

    def new_tick(self, sense: Sense) -> None:
        pass

    def take_state(self, state: State, payload: bytes, cell: cells.Cell) -> bool:
        core = self.core
        own = np.array(core.sense.pose[:2]) if core.sense is not None else np.zeros(2)
        core.receiver.offer(state, payload, core.clock.monotonic(), own)
        return False  # real time commands at the sense, not at a state

    def views(self, sense: Sense) -> list[NeighbourView]:
        """What the links delivered by now, each state's age from its sender's stamp."""
        core = self.core
        core.receiver.deliver(core.clock.monotonic())
        wall = core.clock.wall()
        ages = {rid: max(0.0, wall - s.stamp) for rid, s in core.receiver.latest.items()}
        return core.receiver.views(sense.t, None, ages)

    def next_timer(self) -> float:
        core = self.core
        if core.sense is None or not core.world_alive or self.world_silent:
            return math.inf  # a sense wakes the shell, and its timer call says so
        return self.sensed_at + core.config.runtime.world_timeout

    def timer(self) -> list[Out]:
        """Say so when a world still up sends no sense for runtime.world_timeout (hung, or
        paused), and when its senses come again."""
        core = self.core
        if core.sense is None or not core.world_alive:
            return []
        timeout = core.config.runtime.world_timeout
        silent = core.clock.monotonic() - self.sensed_at > timeout
        if silent != self.world_silent:
            self.world_silent = silent
            core.log(f"no sense from the world for {timeout:g} s" if silent
                     else "senses from the world again")
            core.emit("senses", silent=silent, timeout=timeout)
        return []

"""Robot i as a pure state machine: messages and timers in, what to publish out.

No zenoh and no clock reads: the shell (``zformation.nodes.robot``) feeds it decoded-on-
demand payloads with the time from an injected ``Clock``, and publishes what it returns.
The rules of the world's clock are a policy (``Lockstep``, ``RealTime``), chosen by the
clock of the first sense: it reads the tick (``Tick``) and its clock, never the core, and
answers with decisions (``Reject``, ``Offer``, ``Ask``, ``Resend``, ``Silence``) that the
core carries out.

A tick: the world's sense (own pose p̂_i, detected obstacles) comes; the robot shares its
state in the cell of its offset point (``zformation.net.cells``) and computes its command
from its sense and the neighbour states its links delivered (``RobotController``, law 18
or 20), once the policy says the states it needs are there.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import ClassVar, Literal, NamedTuple, Protocol, TypeVar

from zformation.agent.robot import PushCache, RobotController
from zformation.config import Config
from zformation.cores.core_kit import Clock, Published, Rejections
from zformation.errors import ConfigError
from zformation.net import cells
from zformation.net.messages import Command, Event, Impair, LinkReport, MessageError, Sense, State
from zformation.net.receiver import Receiver, report_due

M = TypeVar("M")
RESEND_AFTER = 0.1  # s waiting for neighbours in lockstep before re-sending our state ...
RESEND_MAX = 2.0  # ... and the wait doubles up to this: a slow tick is not a lost message
FUTURE_TICKS = 2  # states (lockstep) and senses (real time) at most this many ticks ahead
Held = tuple[State, bytes, cells.Cell, float]  # a state before the first sense, and when


@lru_cache(maxsize=1 << 12)
def _pose_cell(pose: tuple[float, ...], offset: float, side: float) -> cells.Cell:
    """``cells.pose_cell``, cached on the pose: a robot's state has its sense's pose, and
    the robots of a batch that hear a state share its decoded pose."""
    return cells.pose_cell(pose, offset, side)


class Out(Published):
    """Something to publish: leaf in "state", "cmd", "links", its `message` (the bytes made
    on first use); the state in `cell`, a command also as its (v, ω), for a body that
    speaks another format."""

    __slots__ = ("leaf", "cell", "cmd")

    def __init__(self, leaf: str, message: State | Command | LinkReport,
                 cell: cells.Cell | None = None, cmd: tuple[float, float] | None = None):
        self.leaf, self.message, self.cell, self.cmd = leaf, message, cell, cmd


class Tick(NamedTuple):
    """The tick the robot is in: the world's sense, the cell of our offset point there, the
    state we shared (`seq` its number) and the command we sent (None: not yet), each as
    published (its bytes made once)."""

    sense: Sense
    cell: cells.Cell
    state: Out
    seq: int
    cmd: Out | None = None


@dataclass
class Counts:
    """What the robot counts over its life (a new world keeps them): messages rejected, by
    reason; states delivered to it; stale senses skipped; the rejections last reported."""

    rejected: Rejections = field(default_factory=Rejections)
    delivered: int = 0
    stale_senses: int = 0
    reported: int = 0


# -- the policies' decisions --------------------------------------------------------------------
class Reject(NamedTuple):
    """Count the message under `reason` and drop it."""

    reason: str


class Offer(NamedTuple):
    """Hand `state` to the links as come at `at` (lockstep: the tick's t; real time: now)."""

    state: State
    payload: bytes
    at: float


class Ask(NamedTuple):
    """Read the links for the command: take in what is due by `by`, then the latest state of
    each of `members` (None: all) at time `now`, aged from the senders' stamps at wall time
    `wall` (None: from their t)."""

    by: float
    now: float
    members: frozenset[int] | None
    wall: float | None


class Resend(NamedTuple):
    """Publish our state again."""


class Silence(NamedTuple):
    """The world, still up, has sent no sense for `timeout` s (or sends again)."""

    silent: bool
    timeout: float


class Policy(Protocol):
    """The rules of a clock: what the core asks of them, with the tick to read."""

    mode: ClassVar[str]  # the Sense.clock it serves
    commands_on_states: ClassVar[bool]  # a state may make the command due
    forgets_left: ClassVar[bool]  # a robot whose token went is no neighbour any more

    def coalesces(self, perfect: bool) -> bool:
        """May the shell keep states in rings and hand over the latest at a sense?"""

    def heard(self, tick: Tick) -> frozenset[cells.Cell] | None:
        """The cells whose states are worth decoding during `tick` (None: every cell)."""

    def stale(self, senses: int) -> int:
        """Of `senses` senses that came together, how many (the oldest) to skip."""

    def take_sense(self, sense: Sense, tick: Tick | None) -> Literal["tick", "again"] | Reject:
        """"tick": start a tick on `sense`; "again": the world sent our tick again."""

    def start(self, tick: Tick) -> list[Offer]:
        """`tick` has begun: the states to hand to the links now."""

    def take_state(self, state: State, payload: bytes, cell: cells.Cell, tick: Tick,
                   at: float | None) -> Reject | list[Offer] | None:
        """A state came (at `at`, monotonic; None: now): what goes to the links (None:
        dropped)."""

    def ask(self, tick: Tick) -> Ask | None:
        """How to read the links for the tick's command; None: not yet."""

    def next_timer(self, tick: Tick, world_alive: bool) -> float:
        """The monotonic time of the next `timer` with something to do (inf: none)."""

    def timer(self, tick: Tick, world_alive: bool) -> Resend | Silence | None:
        """The timer's work, as a decision."""


class RobotCore:
    """Robot `robot_id`'s whole behaviour; every input returns the messages to publish."""

    def __init__(self, config: Config, robot_id: int, clock: Clock | None = None,
                 log: Callable[[str], None] = lambda line: None,
                 emit: Callable[..., None] = lambda event, **fields: None,
                 pushes: PushCache | None = None):
        """`log`: a line for people; `emit(event, **fields)`: the same as a status event;
        `pushes`: the obstacle pushes' cache its controllers share with other robots' (a
        batch's), else their own."""
        self.config, self.id, self.clock, self.log = config, robot_id, clock or Clock(), log
        self.emit = emit
        self.pushes = pushes or PushCache(config)
        self.offset = config.control.offset
        self.side = config.runtime.cell_side(config.control.interaction_range)
        # ticks between two /links reports: once a second of simulated time
        self.report_every = max(1, int(round(config.control.rate)))
        self.counts = Counts()
        self.world_alive = False
        self.done = False
        pose = next(r.pose for r in config.robots if r.id == robot_id)
        self.cells = self._subscription(pose)  # where we listen, before any sense
        self.reset()

    def reset(self) -> None:
        """A fresh controller and links: at start and when a world (re)appears."""
        self.controller = RobotController(self.id, self.config, self.pushes)
        self.receiver = Receiver(self.config, self.id)
        self.policy: Policy | None = None  # chosen by the first sense's clock
        self.tick: Tick | None = None
        self.heard: frozenset[cells.Cell] | None = None  # the policy's, for this tick
        self.held: dict[tuple[int, int], Held] = {}  # (id, tick): states before that sense

    @property
    def coalesce(self) -> bool:
        """Whether the shell may keep states undecoded in rings and hand over the latest of
        each at a sense (``on_states``)."""
        return self.policy is not None and self.policy.coalesces(self.receiver.perfect)

    def skip_stale(self, senses: int) -> int:
        """Of `senses` senses that came together, how many (the oldest) the shell skips."""
        skip = 0 if self.policy is None else self.policy.stale(senses)
        self.counts.stale_senses += skip
        return skip

    def _subscription(self, pose: Sequence[float]) -> frozenset[cells.Cell]:
        offset = self.offset
        return cells.subscription(pose[0] + offset * math.cos(pose[2]),
                                  pose[1] + offset * math.sin(pose[2]), self.side,
                                  self.config.runtime.cell_margin)

    # -- inputs -----------------------------------------------------------------------------
    def _reject(self, reason: str) -> list[Out]:
        self.counts.rejected.add(reason)
        return []

    def _decode(self, decode: Callable[[bytes], M], payload: bytes) -> M | None:
        """The message, or None once a malformed one is counted (by its reason) and dropped."""
        try:
            return decode(payload)
        except MessageError as exc:
            self._reject(exc.reason)
            return None

    def on_sense(self, payload: bytes) -> list[Out]:
        """A sense from the world, as it came on the wire."""
        sense = self._decode(Sense.decode, payload)
        return [] if sense is None else self.on_reading(sense)

    def on_reading(self, sense: Sense) -> list[Out]:
        """A sense, decoded (or made by a body of the robot's own odometry and sensors)."""
        if sense.id != self.id:
            return self._reject("id_mismatch")
        policy = self.policy
        if policy is None:
            policy = Lockstep(self.clock) if sense.clock == "lockstep" else RealTime(
                self.clock, self.config.control.rate, self.config.runtime.world_timeout)
        elif sense.clock != policy.mode:
            return self._reject("wrong_clock")  # one world, one clock, until the world goes
        verdict = policy.take_sense(sense, self.tick)
        if isinstance(verdict, Reject):
            return self._reject(verdict.reason)
        self.policy = policy
        tick = self.tick
        if verdict == "tick" or tick is None:
            return self._new_tick(sense, policy)
        return [tick.state] + ([tick.cmd] if tick.cmd is not None else self._command())

    def _new_tick(self, sense: Sense, policy: Policy) -> list[Out]:
        seq = 1 if self.tick is None else self.tick.seq + 1
        velocity = (float(self.controller.velocity[0]), float(self.controller.velocity[1]))
        cell = _pose_cell(tuple(sense.pose), self.offset, self.side)
        own = Out("state", State(self.id, sense.tick, sense.t, seq, sense.pose, sense.obstacles,
                                 velocity, self.clock.wall()), cell)
        tick = self.tick = Tick(sense, cell, own, seq)
        self.cells = self._subscription(sense.pose)
        heard = self.heard = policy.heard(tick)
        self._offer(policy.start(tick), tick)
        held, self.held = self.held, {}
        for state, payload, cell, at in held.values():
            if heard is None or cell in heard:
                self._take(state, payload, cell, at, policy, tick)
        return [own] + self._command()

    def on_state(self, payload: bytes, cell: cells.Cell, sender: int | None = None,
                 state: State | None = None) -> list[Out]:
        """A state that came on the subscription of `cell`, from the key of `sender`;
        `state`: the payload decoded already (the batch's bus decodes once for all)."""
        self.counts.delivered += 1
        heard = self.heard
        if heard is not None and cell not in heard:
            return []  # not decoded
        if state is None:
            state = self._decode(State.decode, payload)
            if state is None:
                return []
        if sender is not None and sender != state.id:
            return self._reject("id_mismatch")
        if _pose_cell(state.pose, self.offset, self.side) != cell:
            return self._reject("wrong_cell")
        if state.id == self.id:
            return []  # our own, looped back
        if state.id not in self.receiver.links:
            return self._reject("unknown_robot")
        policy, tick = self.policy, self.tick
        if policy is None or tick is None:
            self._hold(state, payload, cell)
            return []
        if self._take(state, payload, cell, None, policy, tick):
            return self._command()
        return []

    def _hold(self, state: State, payload: bytes, cell: cells.Cell) -> None:
        """Before the first sense the world's clock is unknown: keep each robot's first
        state of each of its FUTURE_TICKS + 1 newest ticks, and when it came, for the
        policy that sense chooses."""
        if (state.id, state.tick) in self.held:
            return
        self.held[state.id, state.tick] = (state, payload, cell, self.clock.monotonic())
        ticks = sorted(tick for rid, tick in self.held if rid == state.id)
        if len(ticks) > FUTURE_TICKS + 1:
            del self.held[state.id, ticks[0]]

    def _take(self, state: State, payload: bytes, cell: cells.Cell, at: float | None,
              policy: Policy, tick: Tick) -> bool:
        """A state (come at `at`; None: now) to the policy; True if the tick's command may
        now be due (the policy commands on states and the tick has no command yet):
        ``_command`` asks the policy."""
        verdict = policy.take_state(state, payload, cell, tick, at)
        if verdict is None:
            return False
        if isinstance(verdict, Reject):
            self._reject(verdict.reason)
            return False
        self._offer(verdict, tick)
        return policy.commands_on_states and tick.cmd is None

    def _offer(self, offers: list[Offer], tick: Tick) -> None:
        for state, payload, at in offers:
            self.receiver.offer(state, payload, at, tick.sense.pose)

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
        if self.tick is not None and (
                not report_due(self.tick.sense.tick, self.id, self.report_every)
                or self.counts.rejected.total != self.counts.reported):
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
            self.log(f"impair rejected: {exc}")
            return self._reject("bad_impair")
        self.log(f"links from {sources or 'all'} changed: {impair.change}")
        self.emit("impair", links=sources, change=impair.change)
        return []

    def on_peer(self, robot_id: int, alive: bool) -> list[Out]:
        """A robot's token came or went: the policy says whether that matters."""
        if not alive and self.policy is not None and self.policy.forgets_left:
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
        policy, tick = self.policy, self.tick
        if policy is None or tick is None:
            return []
        decision = policy.timer(tick, self.world_alive)
        if isinstance(decision, Resend):
            return [tick.state]
        if isinstance(decision, Silence):
            self.log(f"no sense from the world for {decision.timeout:g} s" if decision.silent
                     else "senses from the world again")
            self.emit("senses", silent=decision.silent, timeout=decision.timeout)
        return []

    def next_timer(self) -> float:
        """The monotonic time at which ``on_timer`` has something to do (inf: none), so
        that the shell sleeps until a message comes or then, not on a fixed period."""
        policy, tick = self.policy, self.tick
        return math.inf if policy is None or tick is None else policy.next_timer(
            tick, self.world_alive)

    # -- output -----------------------------------------------------------------------------
    def _command(self) -> list[Out]:
        """The tick's command, once the policy says the states it needs are in."""
        policy, tick = self.policy, self.tick
        if policy is None or tick is None or tick.cmd is not None or not self.world_alive:
            return []
        ask = policy.ask(tick)
        if ask is None:
            return []
        receiver, sense = self.receiver, tick.sense
        receiver.deliver(ask.by)
        ages = None if ask.wall is None else {rid: max(0.0, ask.wall - s.stamp)
                                              for rid, s in receiver.latest.items()}
        views = receiver.views(ask.now, ask.members, ages)
        cmd = self.controller.step(sense.pose, sense.obstacles, views, sense.t)
        v_omega = (float(cmd[0]), float(cmd[1]))
        command = Out("cmd", Command(self.id, sense.tick, sense.t, v_omega), cmd=v_omega)
        self.tick = Tick(sense, tick.cell, tick.state, tick.seq, command)
        out = [command]
        if report_due(sense.tick, self.id, self.report_every):
            out.append(self.link_report())
        return out

    def link_report(self) -> Out:
        counts = self.counts
        counts.reported = counts.rejected.total
        t = self.tick.sense.t if self.tick is not None else 0.0
        return Out("links", LinkReport(self.id, t, self.receiver.diagnostics(),
                                       counts.rejected.to_dict(), counts.delivered))


class Lockstep:
    """Tick k+1 only after our command for k; the command waits for the state of tick k of
    every robot the world lists for us (those in our cell window: eq. 1 needs no other)."""

    mode: ClassVar[str] = "lockstep"
    commands_on_states: ClassVar[bool] = True
    forgets_left: ClassVar[bool] = False  # the world's member list is the only truth

    def __init__(self, clock: Clock):
        self.clock = clock
        self.members: frozenset[int] = frozenset()
        self.window: frozenset[cells.Cell] = frozenset()  # the cells whose states we use
        self.arrived: set[int] = set()  # ids whose state of the current tick came ...
        self.missing = 0  # ... and how many members' have not
        # tick -> id -> the first state of a tick ahead of ours, in the order they came
        self.early: dict[int, dict[int, tuple[State, bytes, cells.Cell]]] = {}
        self.resend_at = math.inf
        self.resend_wait = RESEND_AFTER
        self.tick_started = math.nan  # monotonic time of the current tick's sense

    def coalesces(self, perfect: bool) -> bool:
        return False  # every state of the tick is an arrival to count

    def heard(self, tick: Tick) -> None:
        return None  # ... whatever its cell

    def stale(self, senses: int) -> int:
        return 0  # every tick, in order

    def take_sense(self, sense: Sense, tick: Tick | None) -> Literal["tick", "again"] | Reject:
        if tick is None:
            return "tick"
        current = tick.sense.tick
        if sense.tick == current:
            # the world sent this tick again: it may have missed our command or a state,
            # and whom we wait for may have changed (a robot gone)
            self.members = frozenset(sense.members) - {sense.id}
            self.missing = len(self.members - self.arrived)
            return "again"
        if sense.tick < current:
            return Reject("old_tick")
        if sense.tick != current + 1 or tick.cmd is None:
            return Reject("future_tick")  # a world moves one tick at a time
        return "tick"

    def start(self, tick: Tick) -> list[Offer]:
        sense = tick.sense
        self.members = frozenset(sense.members) - {sense.id}
        now = self.clock.monotonic()
        last_tick = now - self.tick_started  # nan on the first: max() keeps RESEND_AFTER
        self.tick_started = now
        # a fleet whose ticks take long waits as long before taking a state for lost
        self.resend_wait = min(max(RESEND_AFTER, 2.0 * last_tick), RESEND_MAX)
        self.resend_at = now + self.resend_wait
        for k in [k for k in self.early if k < sense.tick]:
            del self.early[k]
        due = self.early.pop(sense.tick, {})
        self.window = cells.window(tick.cell)
        self.arrived = set(due)
        self.missing = len(self.members - self.arrived)
        return [Offer(state, payload, state.t) for state, payload, cell in due.values()
                if cell in self.window]

    def take_state(self, state: State, payload: bytes, cell: cells.Cell, tick: Tick,
                   at: float | None) -> Reject | list[Offer] | None:
        """One arrival per (robot, tick); a state of the current tick is used if its cell is
        in our window (as in batch), at its t (the links' delays are in simulated time)."""
        current = tick.sense.tick
        if state.tick == current:
            if state.id in self.arrived:
                return None
            self.arrived.add(state.id)
            if state.id in self.members:
                self.missing -= 1
            return [Offer(state, payload, state.t)] if cell in self.window else []
        if state.tick > current + FUTURE_TICKS:
            return Reject("future_tick")
        if state.tick < current:
            return None  # a re-send of a tick we are done with
        ahead = self.early.setdefault(state.tick, {})
        if state.id in ahead:
            return None
        ahead[state.id] = (state, payload, cell)  # offered once our sense of its tick comes
        return []

    def ask(self, tick: Tick) -> Ask | None:
        """The states of this tick, once every member's has come."""
        if self.missing:
            return None
        sense = tick.sense
        return Ask(sense.t, sense.t, self.members, None)

    def next_timer(self, tick: Tick, world_alive: bool) -> float:
        return self.resend_at if tick.cmd is None else math.inf

    def timer(self, tick: Tick, world_alive: bool) -> Resend | None:
        """Re-send our state while the tick's command still waits on others, waiting twice
        as long each time (a fleet too slow for its ticks must not flood itself)."""
        now = self.clock.monotonic()
        if tick.cmd is not None or now < self.resend_at:
            return None
        self.resend_wait = min(2.0 * self.resend_wait, RESEND_MAX)
        self.resend_at = now + self.resend_wait
        return Resend()


class RealTime:
    """Wall-clock time: act on each sense at once with what the links have delivered."""

    mode: ClassVar[str] = "realtime"
    commands_on_states: ClassVar[bool] = False  # at the sense, with what came by then
    forgets_left: ClassVar[bool] = True

    def __init__(self, clock: Clock, rate: float, world_timeout: float):
        self.clock, self.rate, self.world_timeout = clock, rate, world_timeout
        self.anchor = math.inf  # earliest (handling time − tick period) of senses
        self.beyond: int | None = None  # the last tick rejected as too far ahead
        self.sensed_at = clock.monotonic()
        self.world_silent = False

    def coalesces(self, perfect: bool) -> bool:
        return perfect  # only each robot's latest state can matter

    def heard(self, tick: Tick) -> frozenset[cells.Cell]:
        return cells.window(tick.cell)  # not a cell we listen to ahead of need

    def stale(self, senses: int) -> int:
        """A robot that fell behind acts on its newest sense only, instead of working
        through a backlog of periods already gone."""
        return max(0, senses - 1)

    def take_sense(self, sense: Sense, tick: Tick | None) -> Literal["tick"] | Reject:
        if tick is not None and sense.tick <= tick.sense.tick:
            return Reject("old_tick")
        if tick is not None and not self._within_reach(sense):
            return Reject("future_tick")
        now = self.clock.monotonic()
        self.sensed_at = now
        self.anchor = min(self.anchor, now - sense.tick / self.rate)
        return "tick"

    def _within_reach(self, sense: Sense) -> bool:
        """No further ahead than the wall time since the world's start allows, plus a tick
        or two (a world that fell behind skips ticks to catch up)."""
        limit = (self.clock.monotonic() - self.anchor) * self.rate + 1 + FUTURE_TICKS
        if sense.tick <= limit:
            return True
        # two senses beyond the limit, one after the other: the world is there, we were late
        follows = self.beyond is not None and 0 < sense.tick - self.beyond <= FUTURE_TICKS
        self.beyond = sense.tick
        if follows:
            self.anchor = math.inf  # measured again from this sense on
        return follows

    def start(self, tick: Tick) -> list[Offer]:
        return []

    def take_state(self, state: State, payload: bytes, cell: cells.Cell, tick: Tick,
                   at: float | None) -> list[Offer]:
        return [Offer(state, payload, self.clock.monotonic() if at is None else at)]

    def ask(self, tick: Tick) -> Ask:
        """What the links delivered by now, each state's age from its sender's stamp."""
        return Ask(self.clock.monotonic(), tick.sense.t, None, self.clock.wall())

    def next_timer(self, tick: Tick, world_alive: bool) -> float:
        if not world_alive or self.world_silent:
            return math.inf  # a sense wakes the shell, and its timer call says so
        return self.sensed_at + self.world_timeout

    def timer(self, tick: Tick, world_alive: bool) -> Silence | None:
        """Say so when a world still up sends no sense for runtime.world_timeout (hung, or
        paused), and when its senses come again."""
        if not world_alive:
            return None
        silent = self.clock.monotonic() - self.sensed_at > self.world_timeout
        if silent == self.world_silent:
            return None
        self.world_silent = silent
        return Silence(silent, self.world_timeout)

"""The world as a pure state machine: messages and timers in, what to publish out.

No zenoh and no clock reads of its own: the shell (``zformation.nodes.world``) hands it
what came on its subscriptions, with the time from an injected ``Clock``, calls
``on_timer`` once ``next_timer()`` has passed, and publishes the ``Put``s it gets back, in
their order. The two clocks' rules are two small policies on it:

* ``LockstepWorld``: tick k is each member's sense (listing the members in its cell
  window whose states it waits for), then the truth; the world advances once every member
  still alive has sent its command for k, re-sends the senses while one is missing, and
  leaves out a member that never commands nor shares a state for runtime.lockstep_timeout.
* ``RealTimeWorld``: physics at the world rate, each robot sensed once a control period
  at its phase (``sense_phases``), commands applied as they come, a tick skipped when the
  world is a whole period late, and a watchdog that stops a robot whose commands stop.

Before the run the core waits for the fleet (and the recorder, if expected) up to
runtime.join_timeout; ``WorldSim`` (truth and collision events on the zf/ keys) is the part
any world shell can use.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from zformation.config import Config
from zformation.config.links import LinkParams, apply_change
from zformation.cores.core_kit import Clock, Message, Published, Rejections
from zformation.errors import ConfigError
from zformation.net import keys
from zformation.net.cells import pose_cell, window
from zformation.net.messages import (
    Command,
    Event,
    Impair,
    MessageError,
    Sense,
    Truth,
    encode_obstacles,
)
from zformation.net.plan_message import first_plan
from zformation.physics.collisions import CollisionMonitor
from zformation.physics.world import Reading, World

RESEND_AFTER = 0.25  # s without a command in lockstep before the senses go again ...
RESEND_MAX = 4.0  # ... and the wait doubles up to this within a tick
SHARING_WINDOW = 0.5  # s of listening to the states before leaving a silent member out
TAIL_QUIET = 0.2  # s: after the last tick the "end" event waits until no message was refused
TAIL_MOST = 2.0  # for this long (at most this long): a flood's queued tail is counted too
LATENCY_FLOOR = 1e-6  # s: the lower edge of the first latency bin (below it: that bin)
LATENCY_RATIO = 1.01  # between latency bins' edges: at most about 1,600 bins up to 10 s
LOG_RATIO = math.log(LATENCY_RATIO)


class Put(Published):
    """Something to publish on `key`: `payload`, or `message` with its bytes made on first
    use."""

    __slots__ = ("key",)

    def __init__(self, key: str, payload: bytes | None = None, message: Message | None = None):
        self.key, self.message = key, message
        if payload is not None:
            self.payload = payload


class WorldSim:
    """The simulated world as the log sees it: the truth and the collision events on the
    zf/ keys, from the world model seeded as every world seeds it."""

    def __init__(self, config: Config):
        fleet = config.scenario.name
        rng = np.random.default_rng(np.random.SeedSequence(config.scenario.seed).spawn(1)[0])
        self.ids = config.ids
        self.world = World(config, rng)
        self.monitor = CollisionMonitor(config, self.world.obstacles)
        self.truth_key = keys.world_key(fleet, "truth")
        self.events_key = keys.world_key(fleet, "events")

    def truth(self, tick: int) -> Put:
        world = self.world
        return Put(self.truth_key, message=Truth(tick, world.t, self.ids,
                                                 tuple(map(tuple, world.poses.tolist()))))

    def advance(self, duration: float, steps: int) -> list[Put]:
        """Integrate under the held commands; a collision event for each that begins."""
        path = self.world.advance(duration, steps)
        return [Put(self.events_key, message=e) for e in self.monitor.check(path, self.world.t)]


def sense_phases(config: Config) -> dict[int, float]:
    """Real time: when in each control period [s] each robot is sensed. "groups" (the
    default): robot k of n in group k mod G, at that group's G-th of the period, so that a
    group's senses and states travel together (Zenoh batches them) while the fleet's work
    still spreads over the period; "staggered": robot k at k/n of the period (every message
    alone); "together": all at the start of the tick."""
    ids = sorted(config.ids)
    runtime, dt = config.runtime, 1.0 / config.control.rate
    if runtime.sense_phase == "together":
        return {rid: 0.0 for rid in ids}
    if runtime.sense_phase == "groups":
        groups = min(runtime.phase_groups, len(ids))
        return {rid: (k % groups) * dt / groups for k, rid in enumerate(ids)}
    return {rid: k * dt / len(ids) for k, rid in enumerate(ids)}


class WorldCore:
    """The world process's whole behaviour; every input returns the messages to publish.

    `phase` is "joining" (waiting for the fleet), "running", "ending" (the last truth is
    out; what still comes is counted until it is quiet), "ended" (the end event is out) or
    "failed" (no robot joined: nothing ran). While `listening` is true the shell
    hands every state's key to ``on_state`` (lockstep: who shares before a member is left
    out)."""

    def __init__(self, config: Config, clock_kind: str, clock: Clock | None = None,
                 expect_recorder: bool = False, log: Callable[[str], None] = lambda line: None,
                 emit: Callable[..., None] = lambda event, **fields: None):
        """`clock_kind`: "lockstep" or "realtime"; `log`: a line for people;
        `emit(event, **fields)`: a status event."""
        self.config, self.clock_kind, self.clock = config, clock_kind, clock or Clock()
        self.expect_recorder, self.log, self.emit = expect_recorder, log, emit
        self.fleet = config.scenario.name
        self.sense_keys = {rid: keys.robot_key(self.fleet, rid, "sense") for rid in config.ids}
        self.sim = WorldSim(config)
        self.world = self.sim.world
        self.dt = 1.0 / config.control.rate
        self.side = config.runtime.cell_side(config.control.interaction_range)
        self.rejected = Rejections()
        self.alive: set[int] = set()
        self.unresponsive: set[int] = set()  # left out (lockstep) until their token goes
        self.recorder_alive = False
        self.listening = False
        self.tick = 0
        self.phase = "joining"
        self.completed = False
        self.tail_quiet_at = self.tail_until = math.inf  # "ending": when the end event goes
        self.tail_rejected = 0  # refused messages counted at the last look at the tail
        self.early_events: list[Event] = []  # joins and leaves before the start event
        self.join_deadline = self.clock.monotonic() + config.runtime.join_timeout
        self.policy: LockstepWorld | RealTimeWorld = (
            LockstepWorld(self) if clock_kind == "lockstep" else RealTimeWorld(self))

    # -- inputs -----------------------------------------------------------------------------
    def on_command(self, key: str, payload: bytes) -> list[Put]:
        """A robot's command, as it came on `key`."""
        if self.phase in ("ended", "failed"):
            return []
        try:
            cmd = Command.decode(payload)
        except MessageError as exc:
            self.rejected.add(exc.reason)
            return []
        return self.take_command(key, cmd)

    def take_command(self, key: str, cmd: Command) -> list[Put]:
        """A robot's command on `key`, decoded (or, on an in-process bus, as it was made)."""
        if self.phase in ("ended", "failed"):
            return []
        parsed = keys.parse_robot_key(key)
        if parsed is None or parsed[0] != cmd.id:
            self.rejected.add("id_mismatch")
        elif cmd.id not in self.alive:
            self.rejected.add("not_alive")
        elif self.phase == "running":
            self.policy.on_command(cmd)
        return self._progress()

    def on_impair(self, payload: bytes) -> list[Put]:
        """A live link change: logged as an event (the robots apply it on their side)."""
        if self.phase in ("ended", "failed"):
            return []
        try:
            impair = Impair.decode(payload)
            apply_change(LinkParams(), impair.change)  # the robots' own validation
        except MessageError as exc:
            self.rejected.add(exc.reason)
            return []
        except ConfigError:
            self.rejected.add("bad_impair")
            return []
        if self.phase == "ending":
            return []
        self.log(f"links {impair.links or 'all'} changed: {impair.change}")
        return self.event("impair", None, links=impair.links, change=impair.change) \
            + self._progress()

    def on_liveliness(self, key: str, alive: bool) -> list[Put]:
        """A token on zf/<fleet>/alive/** came or went."""
        if self.phase in ("ended", "failed"):
            return []
        parsed = keys.parse_alive(key)
        if parsed is not None and parsed[0] == "recorder":
            self.recorder_alive = alive
            return self._progress()
        if parsed is None or parsed[0] != "robot" or parsed[1] is None:
            return []
        rid, out = parsed[1], []
        if rid not in self.config.ids:
            self.rejected.add("unknown_robot")
            return []
        if not alive:
            self.unresponsive.discard(rid)
        if alive and rid not in self.alive and rid not in self.unresponsive:
            self.alive.add(rid)
            self.policy.on_join(rid)
            self.log(f"robot {rid} joined")
            out = self.event("joined", rid)
        elif not alive and rid in self.alive:
            self.alive.discard(rid)
            self.stop_robot(rid)
            self.log(f"robot {rid} left: stopped")
            out = self.event("left", rid)
        return out + self._progress()

    def on_state(self, key: str) -> list[Put]:
        """A state's key, while `listening`."""
        parsed = keys.parse_robot_key(key)
        if self.listening and parsed is not None:
            self.policy.on_state(parsed[0])
        return []

    def next_timer(self) -> float:
        """The monotonic time at which ``on_timer`` has something to do (inf: none)."""
        if self.phase == "joining":
            return self.join_deadline
        if self.phase == "ending":
            return self.tail_quiet_at
        return self.policy.next_timer() if self.phase == "running" else math.inf

    def on_timer(self) -> list[Put]:
        """The work due by now, one step of it: the shell calls again while next_timer()
        has passed, handling what came in between (as the world always has)."""
        if self.phase == "joining":
            if self.clock.monotonic() < self.join_deadline:
                return []
            return self._give_up_joining()
        if self.phase == "ending":
            return self._tail()
        return self.policy.on_timer() if self.phase == "running" else []

    def stop(self) -> list[Put]:
        """A signal: end the run now (a fleet still joining starts with those up, and ends)."""
        if self.phase == "joining":
            out = self._give_up_joining()
            return out + (self.finish(False) + self._end() if self.phase == "running" else [])
        if self.phase == "ending":
            return self._end()
        return self.finish(False) + self._end() if self.phase == "running" else []

    # -- the run ----------------------------------------------------------------------------
    def _progress(self) -> list[Put]:
        if self.phase == "joining":
            if self.alive >= set(self.config.ids) and (self.recorder_alive
                                                       or not self.expect_recorder):
                return self.begin()
            return []
        return self.policy.progress() if self.phase == "running" else []

    def _give_up_joining(self) -> list[Put]:
        if not self.alive:
            self.phase = "failed"
            self.log("no robot joined: nothing to run")
            return []
        self.log(f"starting with robots {sorted(self.alive)} of {sorted(self.config.ids)}")
        return self.begin()

    def begin(self) -> list[Put]:
        """The run starts: the obstacles, the plan, the early events, "start", tick 0."""
        obstacles = encode_obstacles(self.config.obstacles)
        out = [Put(keys.world_key(self.fleet, "obstacles"), obstacles)]
        plan = first_plan(self.config)  # every robot computes it too: this copy is for the log
        if plan is not None:
            out.append(Put(keys.world_key(self.fleet, "plan"), message=plan))
            self.log(plan.summary())
        self.log(f"{self.clock_kind} run of {self.config.scenario.duration:g} s with robots "
                 f"{sorted(self.alive)}")
        out += [Put(self.sim.events_key, message=event) for event in self.early_events]
        self.phase = "running"
        out += self.event("start", None, clock=self.clock_kind, robots=sorted(self.alive))
        if self.config.ticks == 0:
            return out + self.finish(True)
        return out + self.policy.begin()

    def finish(self, completed: bool) -> list[Put]:
        """The last truth; the "end" event follows once the tail is quiet (``_tail``)."""
        self.phase, self.completed = "ending", completed
        if completed:
            self.tick = self.config.ticks
        self.listening = False
        now = self.clock.monotonic()
        self.tail_quiet_at, self.tail_until = now + TAIL_QUIET, now + TAIL_MOST
        self.tail_rejected = self.rejected.total
        return [self.sim.truth(self.tick)]

    def _tail(self) -> list[Put]:
        """The "end" event once TAIL_QUIET s went by without a refused message, or
        TAIL_MOST s after the last tick; meanwhile what comes is counted, not acted on."""
        now = self.clock.monotonic()
        if self.rejected.total > self.tail_rejected and now < self.tail_until:
            self.tail_rejected = self.rejected.total
            self.tail_quiet_at = min(now + TAIL_QUIET, self.tail_until)
            return []
        return self._end()

    def _end(self) -> list[Put]:
        """The "end" event, with the counts."""
        self.phase = "ended"
        return self.event("end", None, ticks=self.tick, completed=self.completed,
                          rejected=self.rejected.to_dict(), **self.policy.timing())

    def event(self, kind: str, robot_id: int | None = None, **detail: object) -> list[Put]:
        """An event (and its status line, but for "end", which the shell's comes with the
        counts); joins and leaves before the run starts (the recorder may not be up yet)
        wait, and go out just before the "start" event."""
        event = Event(self.world.t, kind, robot_id, detail)
        if kind != "end":
            self.emit(kind, t=event.t, robot=robot_id, **detail)
        if self.phase == "joining" and kind in ("joined", "left"):
            self.early_events.append(event)
            return []
        return [Put(self.sim.events_key, message=event)]

    def sense(self, rid: int, reading: Reading, members: tuple[int, ...]) -> Put:
        return Put(self.sense_keys[rid], message=Sense(
            rid, self.tick, self.world.t, tuple(reading.pose.tolist()), reading.obstacles,
            self.clock_kind, members))

    def stop_robot(self, rid: int) -> None:
        self.world.inputs[self.world.index(rid)] = 0.0


class LockstepWorld:
    """Tick k+1 only once every live member's command for k has come; senses re-sent while
    one is missing; a member that never commands nor shares a state is left out."""

    def __init__(self, core: WorldCore):
        self.core = core
        self.members: tuple[int, ...] = ()  # the robots sensed this tick
        self.commands: dict[int, Command] = {}  # of the current tick
        self.pending: set[int] = set()  # members whose command for this tick has not come
        self.commanded: set[int] = set()  # robots that sent a command of some tick
        self.heard: dict[int, tuple[int, ...]] = {}  # whom each member waits for
        self.readings: dict[int, Reading] = {}  # each member's reading of this tick
        self.last_tick = 0.0  # s the last tick took, from its senses to its last command
        self.started = math.nan  # monotonic time of this tick's senses
        self.wait = RESEND_AFTER
        self.resend_at = math.inf
        self.give_up_at = math.inf
        self.idle_until: float | None = None  # no robot alive: waiting for one until then
        self.window_until: float | None = None  # listening to the states until then ...
        self.never: list[int] = []  # ... before leaving out these if they share nothing
        self.sharing: set[int] = set()

    def begin(self) -> list[Put]:
        return self._start_tick()

    def on_join(self, rid: int) -> None:
        pass

    def on_command(self, cmd: Command) -> None:
        core = self.core
        if cmd.tick == core.tick - 1:
            return  # a re-send of the tick just done (its sense came again)
        if cmd.tick != core.tick:
            core.rejected.add("wrong_tick")
        else:
            self.commands[cmd.id] = cmd
            self.commanded.add(cmd.id)
            self.pending.discard(cmd.id)

    def on_state(self, rid: int) -> None:
        self.sharing.add(rid)

    def waiting_for(self) -> list[int]:
        """Members still alive whose command for this tick has not come."""
        alive, pending = self.core.alive, self.pending
        return [rid for rid in self.members if rid in alive and rid in pending]

    def progress(self) -> list[Put]:
        """After an input: a robot up while none was, or the tick's last command."""
        if self.idle_until is not None:
            return self._start_tick() if self.core.alive else []
        if self.window_until is None and self.pending.isdisjoint(self.core.alive):
            return self._complete()
        return []

    def next_timer(self) -> float:
        if self.idle_until is not None:
            return self.idle_until
        return self.window_until if self.window_until is not None else self.resend_at

    def on_timer(self) -> list[Put]:
        now = self.core.clock.monotonic()
        if self.idle_until is not None:
            return self.core.finish(False) if now >= self.idle_until else []
        if self.window_until is not None:
            return self._close_window() if now >= self.window_until else []
        return self._wake() if now >= self.resend_at else []

    def timing(self) -> dict:
        return {}

    def _start_tick(self) -> list[Put]:
        core = self.core
        if not core.alive:
            if self.idle_until is None:
                self.idle_until = core.clock.monotonic() + core.config.runtime.join_timeout
            return []
        self.idle_until = None
        self.members = tuple(sorted(core.alive))
        out = self._senses()
        self.commands, self.pending = {}, set(self.members)
        out.append(core.sim.truth(core.tick))  # after the senses: only the log waits on it
        now = core.clock.monotonic()
        self.started = now
        self.wait = min(max(RESEND_AFTER, 2.0 * self.last_tick), RESEND_MAX)  # slow ticks, slow
        self.resend_at = now + self.wait                                     # resends
        self.give_up_at = now + core.config.runtime.lockstep_timeout
        return out

    def _senses(self) -> list[Put]:
        """Every member's sense of this tick, each listing the members whose states it must
        wait for: those publishing in a cell of its window (the world knows every sensed
        pose, and so every robot's cell)."""
        core, members = self.core, self.members
        readings = core.world.sense()
        self.readings = {rid: readings[core.world.index(rid)] for rid in members}
        offset = core.config.control.offset
        cell = {rid: pose_cell(self.readings[rid].pose.tolist(), offset, core.side)
                for rid in members}
        in_cell: dict = {}
        for rid in members:
            in_cell.setdefault(cell[rid], []).append(rid)
        around = {c: tuple(sorted(j for w in window(c) for j in in_cell.get(w, ())))
                  for c in in_cell}  # once per occupied cell: its robots wait for the same
        self.heard = {rid: around[cell[rid]] for rid in members}
        return [core.sense(rid, self.readings[rid], self.heard[rid]) for rid in members]

    def _resend(self, members: tuple[int, ...] | list[int]) -> list[Put]:
        """A command late: the senses again, whom to wait for cut to the robots still alive;
        a robot that has its sense re-sends its state (someone may have missed it) and its
        command."""
        alive = self.core.alive
        return [self.core.sense(rid, self.readings[rid],
                                tuple(j for j in self.heard[rid] if j in alive))
                for rid in members if rid in alive]

    def _wake(self) -> list[Put]:
        """The resend timer: the tick's wait goes on (as long as commands are missing)."""
        core = self.core
        out: list[Put] = []
        while True:
            waiting = self.waiting_for()
            if not waiting:
                return out + self._complete()
            if core.clock.monotonic() >= self.give_up_at:
                never = [rid for rid in waiting if rid not in self.commanded]
                if never:
                    return out + self._open_window(waiting, never)
                out += self._resend(self.members)
                self.give_up_at = core.clock.monotonic() + core.config.runtime.lockstep_timeout
                continue
            if core.clock.monotonic() >= self.resend_at:
                out += self._resend(self.members)
                self.wait = min(2.0 * self.wait, RESEND_MAX)
                self.resend_at = core.clock.monotonic() + self.wait
            return out

    def _open_window(self, waiting: list[int], never: list[int]) -> list[Put]:
        """Members whose token is up but who never sent a command for lockstep_timeout: their
        senses go again and the world listens to the states for a moment. A robot waiting
        for a neighbour re-sends its state, a token without a robot behind it does not. (A
        robot that has commanded before and is slow now, or paused, is waited for: lockstep
        is exact.)"""
        core = self.core
        core.listening, self.sharing, self.never = True, set(), never
        out = self._resend(waiting)
        self.window_until = core.clock.monotonic() + SHARING_WINDOW
        return out

    def _close_window(self) -> list[Put]:
        core = self.core
        out: list[Put] = []
        core.listening, self.window_until = False, None
        limit = core.config.runtime.lockstep_timeout
        for rid in self.never:
            if rid in self.sharing:
                continue
            core.alive.discard(rid)
            core.unresponsive.add(rid)
            core.stop_robot(rid)
            core.log(f"robot {rid} sent no command for tick {core.tick} in {limit:g} s: "
                     f"left out of the run")
            out += core.event("unresponsive", rid, tick=core.tick, waited=limit)
        out += self._resend(self.members)
        self.give_up_at = core.clock.monotonic() + limit
        return out + self._wake()

    def _complete(self) -> list[Put]:
        """Every command of the tick is in: hold them over Δt, then the next tick."""
        core = self.core
        self.last_tick = core.clock.monotonic() - self.started
        core.world.inputs[:] = 0.0
        for rid, cmd in self.commands.items():
            core.world.inputs[core.world.index(rid)] = cmd.cmd
        out = core.sim.advance(core.dt, core.config.substeps)
        core.world.t = (core.tick + 1) * core.dt  # as the batch simulation counts time
        core.tick += 1
        if core.tick >= core.config.ticks:
            return out + core.finish(True)
        return out + self._start_tick()


class Latencies:
    """Sense → command latencies in geometric bins (edges LATENCY_RATIO apart from
    LATENCY_FLOOR), each with its count and sum: memory bounded however long the run
    (a list of every sample grew a 16-robot world by about 0.6 MiB a minute); a percentile
    is the mean of the samples in its bin, within 1 % of numpy's; count and max exact."""

    def __init__(self) -> None:
        self.bins: dict[int, tuple[int, float]] = {}  # bin -> (count, sum)
        self.count, self.max = 0, 0.0

    def add(self, seconds: float) -> None:
        b = int(math.log(max(seconds, LATENCY_FLOOR) / LATENCY_FLOOR) / LOG_RATIO)
        count, total = self.bins.get(b, (0, 0.0))
        self.bins[b] = (count + 1, total + seconds)
        self.count += 1
        self.max = max(self.max, seconds)

    def percentile(self, q: float) -> float:
        """numpy's linear percentile (rank q / 100 · (count − 1)), each sample taken as the
        mean of its bin."""
        rank = q / 100 * (self.count - 1)
        low = math.floor(rank)
        a, b = self._sample(low), self._sample(min(low + 1, self.count - 1))
        return a + (rank - low) * (b - a)

    def _sample(self, index: int) -> float:
        """The mean of the bin holding the index-th smallest sample."""
        seen = 0
        for b in sorted(self.bins):
            count, total = self.bins[b]
            seen += count
            if seen > index:
                break
        return total / count


class RealTimeWorld:
    """Physics at the world rate on the monotonic clock; each robot's sense at its phase in
    every control period, from the latest physics step; commands held as they come."""

    def __init__(self, core: WorldCore):
        self.core = core
        self.steps = core.config.substeps
        self.dt_physics = core.dt / self.steps
        self.phases = sense_phases(core.config)
        self.order = sorted(self.phases, key=lambda rid: self.phases[rid])
        self.start = math.nan  # monotonic time of tick 0
        self.step = 0  # the physics step under way in the tick
        self.skipping = False  # this tick is a period late: skipped at the next call
        self.due: list[int] = []  # robots still to sense this tick, in phase order
        self.readings: dict[int, Reading] | None = None  # this physics step's, once needed
        self.last_command_at: dict[int, float] = {}
        self.stopped_by_watchdog: set[int] = set()
        self.sent_at: dict[tuple[int, int], float] = {}  # (id, tick) -> sense sent
        self.latency = Latencies()  # sense -> command, seconds
        self.expected = 0  # senses sent, each wanting a command within its period
        self.on_time = 0  # commands that came within a period of their sense
        self.skipped = 0  # ticks without senses, the world being a period late

    def begin(self) -> list[Put]:
        self.start = self.core.clock.monotonic()
        return self._start_tick()

    def on_join(self, rid: int) -> None:
        self.last_command_at[rid] = self.core.clock.monotonic()

    def on_command(self, cmd: Command) -> None:
        core = self.core
        now = core.clock.monotonic()
        sent = self.sent_at.pop((cmd.id, cmd.tick), None)
        if sent is not None:
            self.latency.add(now - sent)
            if now - sent < core.dt:  # before this robot's next sense
                self.on_time += 1
        core.world.inputs[core.world.index(cmd.id)] = cmd.cmd
        self.last_command_at[cmd.id] = now
        self.stopped_by_watchdog.discard(cmd.id)

    def on_state(self, rid: int) -> None:
        pass

    def progress(self) -> list[Put]:
        return []

    def _base(self) -> float:
        return self.start + self.core.tick * self.core.dt

    def _sense_due(self) -> float | None:
        """When the next sense of this physics step is due (None: none is)."""
        base = self._base()
        if self.due and base + self.phases[self.due[0]] < base + (self.step + 1) * self.dt_physics:
            return base + self.phases[self.due[0]]
        return None

    def next_timer(self) -> float:
        if self.skipping:
            return -math.inf  # at once (the shell handles what came first)
        at = self._sense_due()
        return at if at is not None else self._base() + (self.step + 1) * self.dt_physics

    def on_timer(self) -> list[Put]:
        """The next thing due, if it is: a sense, the end of a physics step (and then, at a
        tick's end, the next tick's start), or a late tick's skip."""
        core = self.core
        if core.clock.monotonic() < self.next_timer():
            return []
        if self.skipping:
            return self._skip_tick()
        if self._sense_due() is not None:
            if self.readings is None:
                self.readings = self._readings()
            rid = self.due.pop(0)
            if rid not in core.alive:
                return []
            self.sent_at[(rid, core.tick)] = core.clock.monotonic()
            self.expected += 1
            return [core.sense(rid, self.readings[rid], ())]
        out = self._watchdog() + core.sim.advance(self.dt_physics, 1)
        core.world.t = (core.tick * self.steps + self.step + 1) * self.dt_physics
        self.step, self.readings = self.step + 1, None
        if self.step == self.steps:
            core.tick += 1
            out += self._start_tick()
        return out

    def _readings(self) -> dict[int, Reading]:
        """The senses of the robots due in this physics step (a prefix of `due`), from its
        poses: only those, not the fleet's, at each of the period's phases."""
        world, base = self.core.world, self._base()
        end = base + (self.step + 1) * self.dt_physics
        due = [rid for rid in self.due if base + self.phases[rid] < end]
        return dict(zip(due, world.sense([world.index(rid) for rid in due]), strict=True))

    def _start_tick(self) -> list[Put]:
        """A tick's start: its truth, then its senses are due; or, a whole period late (an
        overloaded machine), its skip."""
        core = self.core
        if core.tick >= core.config.ticks:
            return core.finish(True)
        out = [core.sim.truth(core.tick)]
        for rid in self.order:
            self.sent_at.pop((rid, core.tick - 100), None)
        self.skipping = core.clock.monotonic() > self._base() + core.dt
        self.due, self.step, self.readings = ([] if self.skipping else list(self.order)), 0, None
        return out

    def _skip_tick(self) -> list[Put]:
        """The physics goes on over the tick but no sense goes out, and each robot alive
        misses the period: the world catches up instead of sending a backlog of senses."""
        core = self.core
        self.skipping = False
        self.skipped += 1
        self.expected += len(core.alive)
        out = self._watchdog() + core.sim.advance(core.dt, core.config.substeps)
        core.world.t = (core.tick + 1) * core.dt
        core.tick += 1
        return out + self._start_tick()

    def _watchdog(self) -> list[Put]:
        """Stop a robot whose commands stopped coming (and log it once)."""
        core = self.core
        out: list[Put] = []
        now = core.clock.monotonic()
        limit = core.config.runtime.watchdog
        for rid in sorted(core.alive - self.stopped_by_watchdog):
            if now - self.last_command_at.get(rid, now) > limit:
                core.stop_robot(rid)
                self.stopped_by_watchdog.add(rid)
                core.log(f"watchdog: no command from robot {rid} for {limit:g} s")
                out += core.event("watchdog", rid, silence=limit)
        return out

    def timing(self) -> dict:
        """Sense → command latency percentiles [s] and missed control periods."""
        lat = self.latency
        if not lat.count:
            return {}
        return {"latency": {"p50": lat.percentile(50), "p99": lat.percentile(99),
                            "max": lat.max, "count": lat.count},
                "commands_expected": self.expected,
                "missed_periods": self.expected - self.on_time,
                "skipped_ticks": self.skipped}

"""`zformation world`: owns the truth, senses for each robot, applies commands (ZOH).

Lockstep: tick k is published (each member's sense, listing the members in its cell window
whose states it waits for, then the truth), and the world advances only when every member
still alive has sent its command for k (a member silent for runtime.lockstep_timeout is
left out). Real time: physics at the world rate on the monotonic clock, the robots sensed
at the control rate in a few phase groups spread over the period (so that each group's
messages travel together), commands applied when they arrive, and a watchdog that stops a
robot whose commands stop coming.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from zformation.config import Config
from zformation.config.links import LinkParams, apply_change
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
from zformation.net.zenoh_session import Bus
from zformation.nodes import status
from zformation.nodes.common import Deadline, Inbox, Item, say, sync_with_recorder
from zformation.nodes.core_kit import Rejections
from zformation.sim.collisions import CollisionMonitor
from zformation.sim.world import Reading, World

RESEND_AFTER = 0.25  # s without a command in lockstep before the senses go again ...
RESEND_MAX = 4.0  # ... and the wait doubles up to this within a tick
END_GRACE = 0.3  # s between the "end" event and closing the session
SHARING_WINDOW = 0.5  # s of listening to the states before leaving a silent member out


class WorldNode:
    def __init__(self, config: Config, bus: Bus, clock: str, stop: threading.Event,
                 expect_recorder: bool = False):
        self.config, self.bus, self.clock, self.stop = config, bus, clock, stop
        self.expect_recorder = expect_recorder
        self.fleet = config.scenario.name
        rng = np.random.default_rng(np.random.SeedSequence(config.scenario.seed).spawn(1)[0])
        self.world = World(config, rng)
        self.monitor = CollisionMonitor(config, self.world.obstacles)
        self.dt = 1.0 / config.control.rate
        self.inbox = Inbox()
        self.rejected = Rejections()
        self.alive: set[int] = set()
        self.recorder_alive = False
        self.commands: dict[int, Command] = {}  # lockstep: commands of the current tick
        self.last_command_at: dict[int, float] = {}  # real time: monotonic arrival times
        self.stopped_by_watchdog: set[int] = set()
        self.tick = 0
        self.early_events: list[Event] | None = []  # None once the run has started
        self.sent_at: dict[tuple[int, int], float] = {}  # real time: (id, tick) -> sense sent
        self.latency: list[float] = []  # real time: sense -> command, seconds
        self.expected = 0  # real time: senses sent, each wanting a command within its period
        self.on_time = 0  # real time: commands that came within a period of their sense
        self.skipped = 0  # real time: ticks without senses, the world being a period late
        self.heard: dict[int, tuple[int, ...]] = {}  # lockstep: whom each member waits for
        self.readings: dict = {}  # lockstep: each member's reading of this tick
        self.unresponsive: set[int] = set()
        self.commanded: set[int] = set()  # lockstep: robots that sent a command of a tick
        self.side = config.runtime.cell_side(config.control.interaction_range)

    # -- wiring ---------------------------------------------------------------------------
    def start(self) -> None:
        sink = self.inbox.sink
        self.bus.subscribe(keys.commands(self.fleet), sink(self._command))
        self.bus.subscribe(keys.control_key(self.fleet, "impair"),
                           sink(lambda item: self._impair(item.payload)))
        self.bus.watch_liveliness(keys.all_alive(self.fleet),
                                  self.inbox.liveliness_sink(self._liveliness))
        for rid in self.config.ids:
            self.bus.publisher(keys.robot_key(self.fleet, rid, "sense"))
        for leaf in ("truth", "obstacles", "events"):
            self.bus.publisher(keys.world_key(self.fleet, leaf))
        self.bus.token(keys.alive_key(self.fleet, "world"))

    def publish_event(self, kind: str, robot_id: int | None = None, **detail: object) -> None:
        """Publish an event; joins and leaves before the run starts (the recorder may not
        be up yet) wait, and go out just before the "start" event."""
        event = Event(self.world.t, kind, robot_id, detail)
        if kind != "end":  # the status line "end" comes last, with the counts (run)
            status.emit("world", kind, t=event.t, robot=robot_id, **detail)
        if self.early_events is not None and kind in ("joined", "left"):
            self.early_events.append(event)
            return
        self.bus.put(keys.world_key(self.fleet, "events"), event.encode())

    def _command(self, item: Item) -> None:
        parsed = keys.parse_robot_key(item.key)
        try:
            cmd = Command.decode(item.payload)
        except MessageError as exc:
            self.rejected.add(exc.reason)
            return
        if parsed is None or parsed[0] != cmd.id:
            self.rejected.add("id_mismatch")
        elif cmd.id not in self.alive:
            self.rejected.add("not_alive")
        elif self.clock == "lockstep":
            if cmd.tick == self.tick - 1:
                return  # a re-send of the tick just done (its sense came again)
            if cmd.tick != self.tick:
                self.rejected.add("wrong_tick")
            else:
                self.commands[cmd.id] = cmd
                self.commanded.add(cmd.id)
        else:
            self._apply(cmd)

    def _impair(self, payload: bytes) -> None:
        """Log a live link change as an event (the robots apply it on their side)."""
        try:
            impair = Impair.decode(payload)
            apply_change(LinkParams(), impair.change)  # the robots' own validation
        except MessageError as exc:
            self.rejected.add(exc.reason)
            return
        except ConfigError:
            self.rejected.add("bad_impair")
            return
        say("world", f"links {impair.links or 'all'} changed: {impair.change}")
        self.publish_event("impair", None, links=impair.links, change=impair.change)

    def _liveliness(self, item: Item) -> None:
        parsed, alive = keys.parse_alive(item.key), bool(item.alive)
        if parsed is not None and parsed[0] == "recorder":
            self.recorder_alive = alive
            return
        if parsed is None or parsed[0] != "robot" or parsed[1] is None:
            return
        rid = parsed[1]
        if rid not in self.config.ids:
            self.rejected.add("unknown_robot")
            return
        if not alive:
            self.unresponsive.discard(rid)
        if alive and rid not in self.alive and rid not in self.unresponsive:
            self.alive.add(rid)
            self.last_command_at[rid] = time.monotonic()
            say("world", f"robot {rid} joined")
            self.publish_event("joined", rid)
        elif not alive and rid in self.alive:
            self.alive.discard(rid)
            self.world.inputs[self.world.index(rid)] = 0.0
            say("world", f"robot {rid} left: stopped")
            self.publish_event("left", rid)

    def _apply(self, cmd: Command) -> None:
        now = time.monotonic()
        sent = self.sent_at.pop((cmd.id, cmd.tick), None)
        if sent is not None:
            self.latency.append(now - sent)
            if now - sent < self.dt:  # before this robot's next sense
                self.on_time += 1
        self.world.inputs[self.world.index(cmd.id)] = cmd.cmd
        self.last_command_at[cmd.id] = now
        self.stopped_by_watchdog.discard(cmd.id)

    def drain(self, until: Deadline, done: Callable[[], bool] | None = None) -> None:
        self.inbox.handle_until(until, done)

    # -- the run --------------------------------------------------------------------------
    def wait_for_fleet(self) -> bool:
        """Until every configured robot (and the recorder, if expected) is up."""
        deadline = Deadline(self.config.runtime.join_timeout)
        want = set(self.config.ids)
        while not self.stop.is_set() and not deadline.passed():
            if self.alive >= want and (self.recorder_alive or not self.expect_recorder):
                return True
            self.drain(Deadline(0.05))
        if self.alive:
            say("world", f"starting with robots {sorted(self.alive)} of {sorted(want)}")
            return True
        return False

    def publish_truth(self) -> None:
        truth = Truth(self.tick, self.world.t, self.config.ids,
                      tuple(map(tuple, self.world.poses.tolist())))
        self.bus.put(keys.world_key(self.fleet, "truth"), truth.encode())

    def sense_messages(self, members: tuple[int, ...]) -> dict[int, bytes]:
        """Lockstep: every member's sense of this tick, each listing the members whose
        states it must wait for: those publishing in a cell of its window (the world
        knows every sensed pose, and so every robot's cell)."""
        readings = self.world.sense()
        self.readings = {rid: readings[self.world.index(rid)] for rid in members}
        offset = self.config.control.offset
        cell = {rid: pose_cell(self.readings[rid].pose.tolist(), offset, self.side)
                for rid in members}
        in_cell: dict = {}
        for rid in members:
            in_cell.setdefault(cell[rid], []).append(rid)
        self.heard = {rid: tuple(sorted(j for c in window(cell[rid]) for j in in_cell.get(c, ())))
                      for rid in members}
        return {rid: self.sense_payload(rid, self.readings[rid], self.heard[rid])
                for rid in members}

    def sense_payload(self, rid: int, reading: Reading, members: tuple[int, ...]) -> bytes:
        return Sense(rid, self.tick, self.world.t, tuple(reading.pose.tolist()),
                     reading.obstacles, self.clock, members).encode()

    def resend_senses(self, members: tuple[int, ...]) -> None:
        """Lockstep, a command late: every member's sense again, whom to wait for cut to
        the robots still alive; a robot that has its sense re-sends its state (someone
        may have missed it) and its command."""
        for rid in members:
            if rid in self.alive:
                heard = tuple(j for j in self.heard[rid] if j in self.alive)
                self.bus.put(keys.robot_key(self.fleet, rid, "sense"),
                             self.sense_payload(rid, self.readings[rid], heard))

    def drop_unresponsive(self, waiting: list[int]) -> None:
        """Lockstep: members whose token is up but who never sent a command, and share no
        state, for runtime.lockstep_timeout are left out of the run (until their token goes
        and comes back), so that a token without a robot behind it cannot stall the fleet.
        The world sends their senses again and listens to the states for a moment: a
        robot waiting for a neighbour re-sends its state, a silent token does not. A robot that has
        commanded before and is slow now (or paused) is waited for: lockstep is exact."""
        limit = self.config.runtime.lockstep_timeout
        never = [rid for rid in waiting if rid not in self.commanded]
        sharing = self.robots_sharing(SHARING_WINDOW, waiting) if never else set()
        for rid in never:
            if rid in sharing:
                continue
            self.alive.discard(rid)
            self.unresponsive.add(rid)
            self.world.inputs[self.world.index(rid)] = 0.0
            say("world", f"robot {rid} sent no command for tick {self.tick} in {limit:g} s: "
                         f"left out of the run")
            self.publish_event("unresponsive", rid, tick=self.tick, waited=limit)

    def robots_sharing(self, seconds: float, members: list[int]) -> set[int]:
        """Ids of the robots whose states come within `seconds` (any cell) once their
        senses went again (a robot that has its sense re-sends its state at once)."""
        ring = self.bus.subscribe_ring(keys.all_states(self.fleet), 4 * len(self.config.ids))
        self.resend_senses(tuple(members))
        self.drain(Deadline(seconds))
        ids = {parsed[0] for key, _ in ring.drain()
               if (parsed := keys.parse_robot_key(key)) is not None}
        self.bus.undeclare(ring)
        return ids

    def advance(self, duration: float, steps: int) -> None:
        path = self.world.advance(duration, steps)
        for event in self.monitor.check(path, self.world.t):
            self.bus.put(keys.world_key(self.fleet, "events"), event.encode())

    def run(self) -> int:
        self.start()
        if not self.wait_for_fleet():
            say("world", "no robot joined: nothing to run")
            return 1
        self.bus.put(keys.world_key(self.fleet, "obstacles"),
                     encode_obstacles(self.config.obstacles))
        plan = first_plan(self.config)  # every robot computes it too: this copy is for the log
        if plan is not None:
            self.bus.put(keys.world_key(self.fleet, "plan"), plan.encode())
            say("world", plan.summary())
        say("world", f"{self.clock} run of {self.config.scenario.duration:g} s with robots "
                     f"{sorted(self.alive)}")
        for event in self.early_events or ():
            self.bus.put(keys.world_key(self.fleet, "events"), event.encode())
        self.early_events = None
        self.publish_event("start", None, clock=self.clock, robots=sorted(self.alive))
        finished = self.run_lockstep() if self.clock == "lockstep" else self.run_realtime()
        self.publish_truth()
        self.publish_event("end", None, ticks=self.tick, completed=finished,
                           rejected=self.rejected.to_dict(), **self.timing())
        time.sleep(END_GRACE)  # let the "end" event reach everyone before the token goes
        if self.recorder_alive:
            sync_with_recorder(self.bus, self.fleet, "world")
        status.emit("world", "end", completed=finished, t=self.world.t, ticks=self.tick,
                    sent=self.bus.sent, rejected=self.rejected.to_dict())
        say("world", f"{'finished' if finished else 'stopped'} at t = {self.world.t:.2f} s; "
                     f"sent {self.bus.sent} messages; rejected {self.rejected.total} messages "
                     f"{self.rejected.to_dict()}")
        return 0

    def timing(self) -> dict:
        """Real time: sense → command latency percentiles [s] and missed control periods."""
        if not self.latency:
            return {}
        lat = np.array(self.latency)
        return {"latency": {"p50": float(np.percentile(lat, 50)),
                            "p99": float(np.percentile(lat, 99)), "max": float(lat.max()),
                            "count": len(lat)},
                "commands_expected": self.expected,
                "missed_periods": self.expected - self.on_time,
                "skipped_ticks": self.skipped}

    def run_lockstep(self) -> bool:
        last_tick = 0.0  # s the last tick took, from its senses to its last command
        for tick in range(self.config.ticks):
            self.tick = tick
            if not self.alive and not self.wait_for_any_robot():
                return False
            members = tuple(sorted(self.alive))
            senses = self.sense_messages(members)
            self.commands = {}
            for rid, payload in senses.items():
                self.bus.put(keys.robot_key(self.fleet, rid, "sense"), payload)
            self.publish_truth()  # after the senses: only the log and the launcher wait on it
            started = time.monotonic()
            wait = min(max(RESEND_AFTER, 2.0 * last_tick), RESEND_MAX)  # slow ticks, slow resends
            resend = Deadline(wait)
            give_up = Deadline(self.config.runtime.lockstep_timeout)
            while not self.stop.is_set():
                waiting = self.waiting_for(members)
                if not waiting:
                    break
                if give_up.passed():
                    self.drop_unresponsive(waiting)
                    self.resend_senses(members)
                    give_up = Deadline(self.config.runtime.lockstep_timeout)
                    continue
                if resend.passed():
                    self.resend_senses(members)
                    wait = min(2.0 * wait, RESEND_MAX)
                    resend = Deadline(wait)
                self.drain(resend, lambda: not self.waiting_for(members))  # noqa: B023
            if self.stop.is_set():
                return False
            last_tick = time.monotonic() - started
            self.world.inputs[:] = 0.0
            for rid, cmd in self.commands.items():
                self.world.inputs[self.world.index(rid)] = cmd.cmd
            self.advance(self.dt, self.config.substeps)
            self.world.t = (tick + 1) * self.dt  # as the batch simulation counts time
        self.tick = self.config.ticks
        return True

    def waiting_for(self, members: tuple[int, ...]) -> list[int]:
        """Members still alive whose command for this tick has not come."""
        return [rid for rid in members if rid in self.alive and rid not in self.commands]

    def wait_for_any_robot(self) -> bool:
        deadline = Deadline(self.config.runtime.join_timeout)
        while not self.alive and not self.stop.is_set() and not deadline.passed():
            self.drain(Deadline(0.05))
        return bool(self.alive)

    def sense_phases(self) -> dict[int, float]:
        """Real time: when in each control period [s] each robot is sensed. "groups" (the
        default): robot k of n in group k mod G, at that group's G-th of the period, so
        that a group's senses and states travel together (Zenoh batches them) while the
        fleet's work still spreads over the period; "staggered": robot k at k/n of the
        period (every message alone); "together": all at the start of the tick."""
        ids = sorted(self.config.ids)
        runtime = self.config.runtime
        if runtime.sense_phase == "together":
            return {rid: 0.0 for rid in ids}
        if runtime.sense_phase == "groups":
            groups = min(runtime.phase_groups, len(ids))
            return {rid: (k % groups) * self.dt / groups for k, rid in enumerate(ids)}
        return {rid: k * self.dt / len(ids) for k, rid in enumerate(ids)}

    def run_realtime(self) -> bool:
        """Physics at the world rate on the monotonic clock; each robot's sense at its
        phase in every control period, from the latest physics step."""
        steps = self.config.substeps
        dt_physics = self.dt / steps
        start = time.monotonic()
        phases = self.sense_phases()
        order = sorted(phases, key=lambda rid: phases[rid])
        for tick in range(self.config.ticks):
            self.tick = tick
            base = start + tick * self.dt
            self.publish_truth()
            for rid in order:
                self.sent_at.pop((rid, tick - 100), None)
            if time.monotonic() > base + self.dt:
                self.skip_tick()
                continue
            due = list(order)
            for j in range(steps):
                step_end = base + (j + 1) * dt_physics
                readings = None  # the senses of this physics step, computed when first needed
                while due and base + phases[due[0]] < step_end:
                    rid = due.pop(0)
                    self.drain(Deadline(base + phases[rid] - time.monotonic()))
                    if self.stop.is_set():
                        return False
                    if rid not in self.alive:
                        continue
                    readings = readings or self.world.sense()
                    self.send_sense(rid, readings[self.world.index(rid)])
                self.drain(Deadline(step_end - time.monotonic()))
                if self.stop.is_set():
                    return False
                self.watchdog()
                self.advance(dt_physics, 1)
                self.world.t = (tick * steps + j + 1) * dt_physics
        self.tick = self.config.ticks
        return True

    def skip_tick(self) -> None:
        """Real time, a whole period behind (an overloaded machine): the physics goes on
        over the tick but no sense goes out, and each robot alive misses the period.
        The world catches up instead of sending a backlog of senses."""
        self.skipped += 1
        self.expected += len(self.alive)
        self.drain(Deadline(0.0))
        self.watchdog()
        self.advance(self.dt, self.config.substeps)
        self.world.t = (self.tick + 1) * self.dt

    def send_sense(self, rid: int, reading: Reading) -> None:
        payload = self.sense_payload(rid, reading, ())
        self.sent_at[(rid, self.tick)] = time.monotonic()
        self.bus.put(keys.robot_key(self.fleet, rid, "sense"), payload)
        self.expected += 1

    def watchdog(self) -> None:
        """Real time: stop a robot whose commands stopped coming (and log it once)."""
        now = time.monotonic()
        limit = self.config.runtime.watchdog
        for rid in sorted(self.alive - self.stopped_by_watchdog):
            if now - self.last_command_at.get(rid, now) > limit:
                self.world.inputs[self.world.index(rid)] = 0.0
                self.stopped_by_watchdog.add(rid)
                say("world", f"watchdog: no command from robot {rid} for {limit:g} s")
                self.publish_event("watchdog", rid, silence=limit)

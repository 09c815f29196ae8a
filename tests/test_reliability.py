"""Reliability (issue 6): crashes, malformed traffic, bad configuration and arguments.

Every process of a test gets its own loopback port through ``network.world_listen``; tests
synchronise on output lines and on what an observer session in the test process receives,
always with deadlines; the ``processes`` fixture (conftest.py) stops whatever a test started.

1. Crashes: a SIGKILLed robot is noticed by the world and stopped, and can rejoin; a
   SIGKILLed world is noticed by every robot, which waits for a new one (or exits); a
   SIGKILLed recorder leaves a truncated but readable file; a SIGTERMed launcher a
   finalised one.
2. Malformed traffic: a fuzzer floods every key the fleet subscribes to during a lockstep
   run with messages that are each invalid in a way the receivers must detect; the run must
   equal the batch simulation and every process must say what it rejected and why.
3. Bad configuration and arguments: one line naming the problem, exit status 2, and no
   Zenoh session (nor child process) opened first.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
from conftest import Processes, pick_free_port, pid_alive
from fleet import (
    FIG5,
    FLEET,
    IDS,
    batch_log,
    endpoint,
    events_of,
    launched,
    net_set,
    wait_listening,
    zf,
)

from zformation.analysis.metrics import compute_metrics, format_summary, rejections
from zformation.config import NetworkConfig
from zformation.errors import RunLogError
from zformation.net.messages import Event, MessageError, Sense, Truth
from zformation.net.zenoh_session import Bus, NetOptions, zenoh_config
from zformation.runlog import RunLogWriter, read_raw, read_run_log

RATE = 20.0  # control.rate of paper_fig5.toml
DT = 1.0 / RATE
STARTUP = 60.0  # s for processes to start and find each other on a loaded machine
DETECT = 1.0  # s: the bound for noticing a crashed process
TRAJECTORY_TOL = 1e-6  # m
FUZZ_PER_KEY = 10_000


def robot_end(robot, rid: int) -> dict:
    """The `end` status event of a robot started with --json (it has exited)."""
    return robot.wait_event("robot", "end", 1, robot=rid)


def _p(obj) -> bytes:
    """msgpack, as the wire has it."""
    return msgpack.packb(obj, use_bin_type=True)


def assert_same_trajectory(run, batch) -> None:
    np.testing.assert_array_equal(run.ticks, batch.ticks)
    assert run.ids == batch.ids
    assert not np.isnan(run.poses).any(), "a tick lacks the truth of some robot"
    gap = np.abs(run.poses[..., :2] - batch.poses[..., :2])
    worst = np.unravel_index(np.argmax(gap), gap.shape)
    assert gap.max() <= TRAJECTORY_TOL, (
        f"the run differs from batch by {gap.max():.3g} m at tick {run.ticks[worst[0]]}, "
        f"robot {run.ids[worst[1]]}")


def start_router(processes, port: int) -> None:
    """`zformation router` on `port`, listening before this returns."""
    processes.start(zf("router", "--listen", endpoint(port)), "router")
    wait_listening(port, STARTUP)


class Observer:
    """A Zenoh session in the test process that timestamps (monotonic) what the fleet
    publishes: truth, events, commands and liveliness tokens."""

    def __init__(self, port: int):
        net = NetworkConfig(world_listen=(endpoint(port),))
        self.bus = Bus(zenoh_config(net, NetOptions(), "observer"))
        self.cond = threading.Condition()
        self.truths: list[tuple[float, Truth]] = []
        self.events: list[tuple[float, Event]] = []
        self.cmds: list[tuple[float, str]] = []
        self.tokens: set[str] = set()
        self.token_changes: list[tuple[float, str, bool]] = []
        self.bus.subscribe(f"zf/{FLEET}/world/truth", self._truth)
        self.bus.subscribe(f"zf/{FLEET}/world/events", self._event)
        self.bus.subscribe(f"zf/{FLEET}/robot/*/cmd", self._cmd)
        self.bus.watch_liveliness(f"zf/{FLEET}/alive/**", self._token)

    def _add(self, items: list, item) -> None:
        with self.cond:
            items.append((time.monotonic(), item))
            self.cond.notify_all()

    def _truth(self, key: str, payload: bytes) -> None:
        with contextlib.suppress(MessageError):
            self._add(self.truths, Truth.decode(payload))

    def _event(self, key: str, payload: bytes) -> None:
        with contextlib.suppress(MessageError):
            self._add(self.events, Event.decode(payload))

    def _cmd(self, key: str, payload: bytes) -> None:
        self._add(self.cmds, key)

    def _token(self, key: str, alive: bool) -> None:
        with self.cond:
            (self.tokens.add if alive else self.tokens.discard)(key)
            self.token_changes.append((time.monotonic(), key, alive))
            self.cond.notify_all()

    def wait_for(self, what: str, predicate, timeout: float):
        """The first truthy value of predicate() (called under the lock); fail after timeout."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                value = predicate()
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    last = self.truths[-1][1].tick if self.truths else None
                    kinds = [(e.kind, e.id) for _, e in self.events[-8:]]
                    raise AssertionError(f"observer: {what} not seen within {timeout:g} s "
                                         f"(last truth tick {last}, last events {kinds})")
                self.cond.wait(min(left, 0.5))

    def wait_connected(self, timeout: float = STARTUP) -> None:
        """Until the observer hears the world (its liveliness token)."""
        self.wait_for("the world's token", lambda: f"zf/{FLEET}/alive/world" in self.tokens,
                      timeout)

    def wait_tick(self, tick: int, timeout: float, after: float = 0.0) -> tuple[float, Truth]:
        return self.wait_for(f"truth tick >= {tick}", lambda: next(
            ((at, t) for at, t in self.truths if t.tick >= tick and at >= after), None), timeout)

    def wait_event(self, kind: str, timeout: float, rid: int | None = None,
                   after: float = 0.0) -> tuple[float, Event]:
        return self.wait_for(f"event {kind!r} (id {rid})", lambda: next(
            ((at, e) for at, e in self.events
             if e.kind == kind and (rid is None or e.id == rid) and at >= after), None), timeout)

    def last_tick(self) -> int:
        with self.cond:
            return self.truths[-1][1].tick if self.truths else -1

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> Observer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def pose_of(truth: Truth, rid: int) -> tuple[float, float, float]:
    return tuple(truth.poses[truth.ids.index(rid)])


@pytest.fixture(autouse=True)
def _show_process_output(request):
    """After a test, the last lines of every process it started (shown if it failed)."""
    yield
    procs = request.node.funcargs.get("processes")
    for proc in procs.children if procs is not None else ():
        print(f"--- {proc.name} (pid {proc.pid}, status {proc.popen.poll()}):")
        print("\n".join(proc.text().splitlines()[-12:]))


# == 1. crashes ============================================================================

@contextlib.contextmanager
def running_fleet(processes, port: int, sets: list[str], clock: str, ticks: int,
                  router: bool = False):
    """A world (with status events) and robots 0..3 on `port`, watched by an Observer
    connected before they start; yields (world, {id: robot}, observer) once the run has
    passed tick `ticks`. router: a router of its own on `port`, the world its client (the
    routed star of `launch`), instead of the world as the hub."""
    if router:
        start_router(processes, port)
    hub = ["--connect", endpoint(port)] if router else []
    world = processes.start(zf("world", FIG5, "--clock", clock, "--json", *sets, *hub),
                            "world")
    wait_listening(port, STARTUP)
    with Observer(port) as obs:
        obs.wait_connected()
        robots = {i: processes.start(zf("robot", FIG5, "--id", i, "--json", *sets),
                                     f"robot {i}") for i in IDS}
        obs.wait_event("start", STARTUP)
        obs.wait_tick(ticks, STARTUP)
        yield world, robots, obs


# A `zformation robot` whose interpreter has loaded its modules and waits for SIGUSR1 to run
# cli.main with its arguments: a robot that rejoins a lockstep run a fraction of a second
# after it is told to, instead of an interpreter's start-up later, so that the run can be
# short without racing the rejoin (the robot is the same; only its imports come first).
WARM_ROBOT = r"""
import signal
import sys

signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR1})
import zformation.nodes.robot  # noqa: E402,F401  (what cli.main loads for `robot`)
from zformation.cli import main  # noqa: E402

print("warm", flush=True)
signal.sigwait({signal.SIGUSR1})
sys.exit(main(sys.argv[1:]))
"""


def start_warm_robot(processes, args: list[str], name: str):
    """A robot process started now, which runs `args` (``robot ...``) once `go` is called."""
    proc = processes.start([sys.executable, "-c", WARM_ROBOT, *map(str, args)], name)

    def go() -> None:
        proc.wait_line(r"^warm$", STARTUP, stream="stdout")
        proc.popen.send_signal(signal.SIGUSR1)

    return proc, go


@pytest.mark.parametrize("clock", ["lockstep", pytest.param("realtime", marks=pytest.mark.slow)])
def test_killed_robot_is_stopped_and_rejoins(processes, free_port, clock):
    """SIGKILL robot 1: the world logs it gone within 1 s and freezes its pose, the others
    go on; a new `zformation robot --id 1` joins again and moves; the run completes.
    (Lockstep runs 20 s of simulated time in about 4 s here; the new robot is started
    before the kill and told to run after it: start_warm_robot.)"""
    victim = 1
    duration = 20 if clock == "lockstep" else 10
    sets = ["--set", f"scenario.duration={duration}", *net_set(free_port)]
    rejoined, rejoin = start_warm_robot(processes, ["robot", FIG5, "--id", victim, *sets],
                                        "robot again")
    with running_fleet(processes, free_port, sets, clock, 40) as (world, robots, obs):
        rejoined.wait_line(r"^warm$", STARTUP, stream="stdout")
        killed_at = time.monotonic()
        robots[victim].popen.kill()
        world.wait_event("world", "left", 10, robot=victim)
        line_after = time.monotonic() - killed_at
        left_at, left = obs.wait_event("left", 10, rid=victim, after=killed_at)
        event_after = left_at - killed_at
        assert robots[victim].wait(5) == -signal.SIGKILL
        obs.wait_tick(round(left.t * RATE) + 12, STARTUP)  # let it stand still a while

        rejoin()
        joined_at, joined = obs.wait_event("joined", STARTUP, rid=victim, after=killed_at)
        with obs.cond:
            frozen_ticks = [t for _, t in obs.truths if left.t + DT - 1e-9 <= t.t <= joined.t]
        assert len(frozen_ticks) >= 10, f"too few ticks between left and joined: {frozen_ticks}"
        frozen = pose_of(frozen_ticks[0], victim)
        moved = {rid: pose_of(frozen_ticks[-1], rid) != pose_of(frozen_ticks[0], rid)
                 for rid in IDS}
        obs.wait_for(f"robot {victim} moving again", lambda: any(
            pose_of(t, victim) != frozen for at, t in obs.truths if at > joined_at), STARTUP)
        _, end = obs.wait_event("end", 120)

    for truth in frozen_ticks:
        assert pose_of(truth, victim) == frozen, (
            f"robot {victim} moved at t = {truth.t:.2f} s after it left (t = {left.t:.2f} s)")
    assert moved == {0: True, 1: False, 2: True, 3: True}, moved
    assert end.detail["completed"] is True, end.detail
    assert world.wait(30) == 0, world.text()
    for rid in IDS:
        if rid != victim:
            assert robots[rid].wait(30) == 0, robots[rid].text()
    assert rejoined.wait(30) == 0, rejoined.text()
    print(f"\n[{clock}] robot {victim} SIGKILLed: world's 'left' line after "
          f"{line_after * 1e3:.0f} ms, 'left' event after {event_after * 1e3:.0f} ms; "
          f"frozen for {len(frozen_ticks)} ticks; rejoined {joined_at - killed_at:.1f} s "
          f"after the kill")
    assert line_after <= DETECT and event_after <= DETECT, (line_after, event_after)


@pytest.mark.parametrize(("clock", "duration"), [
    ("lockstep", 10), pytest.param("realtime", 6, marks=pytest.mark.slow)])
def test_killed_world_robots_wait_then_resume_with_a_new_world(processes, free_port, clock,
                                                               duration):
    """SIGKILL the world: every robot notices (status event `world`, not alive) within 1 s
    and sends no command;
    a new world on the same router runs the scenario with all four robots to the end.
    (The routed star of `launch`: a router of its own, the world one of its clients.)"""
    sets = ["--set", f"scenario.duration={duration}", *net_set(free_port)]
    with running_fleet(processes, free_port, sets, clock, 30, router=True) as (world, robots,
                                                                            obs):
        killed_at = time.monotonic()
        world.popen.kill()
        noticed = {}
        for rid, robot in robots.items():
            robot.wait_event("robot", "world", 10, robot=rid, alive=False)
            noticed[rid] = time.monotonic() - killed_at
        all_noticed = time.monotonic()
        obs.wait_for("the world's token gone", lambda: f"zf/{FLEET}/alive/world"
                     not in obs.tokens, 10)
        with obs.cond:  # the observer still hears the robots, through the router
            robot_tokens = {t for t in obs.tokens if "/alive/robot/" in t}
        assert robot_tokens == {f"zf/{FLEET}/alive/robot/{i}" for i in IDS}, robot_tokens
        assert world.wait(5) == -signal.SIGKILL

        time.sleep(0.5)  # a window with no world at all, to watch for commands in
        again = processes.start(zf("world", FIG5, "--clock", clock, *sets,
                                   "--connect", endpoint(free_port)), "world again")
        back_at = obs.wait_for("a new world's token", lambda: next(
            (at for at, key, alive in obs.token_changes if key == f"zf/{FLEET}/alive/world"
             and alive and at > killed_at), None), STARTUP)
        _, start = obs.wait_event("start", STARTUP, after=killed_at)
        _, end = obs.wait_event("end", 120, after=killed_at)
        silent = [at for at, _ in obs.cmds if all_noticed + 0.1 < at < back_at]
    assert back_at - all_noticed > 0.3, "no window to watch for commands in"
    assert not silent, f"{len(silent)} commands while no world was up"
    assert start.detail["robots"] == list(IDS), start.detail
    assert end.detail["completed"] is True, end.detail
    assert again.wait(30) == 0, again.text()
    for rid, robot in robots.items():
        assert robot.wait(30) == 0, robot.text()
        seen = [e["alive"] for e in robot.events() if e["event"] == "world"]
        assert False in seen and True in seen[seen.index(False):], (rid, seen)  # lost, back
    print(f"\n[{clock}] world SIGKILLed: robots noticed it after "
          + ", ".join(f"{rid}: {s * 1e3:.0f} ms" for rid, s in noticed.items())
          + f"; no command for {back_at - all_noticed:.1f} s until the new world")
    assert max(noticed.values()) <= DETECT, noticed


@pytest.mark.slow
def test_killed_world_robots_exit_cleanly_when_told_to(processes, free_port):
    """runtime.on_world_lost = "exit": in `-m slow`; that every robot notices a killed world
    within 1 s is tested quick, with the default "wait", by
    test_killed_world_robots_wait_then_resume_with_a_new_world[lockstep-10]."""
    sets = ["--set", "scenario.duration=30", "--set", "runtime.on_world_lost=exit",
            *net_set(free_port)]
    with running_fleet(processes, free_port, sets, "lockstep", 30, router=True) as (
            world, robots, obs):
        killed_at = time.monotonic()
        world.popen.kill()
        exited = {}
        for rid, robot in robots.items():
            assert robot.wait(10) == 0, robot.text()
            exited[rid] = time.monotonic() - killed_at
            last = robot.events()[-2:]  # it exits on the world's loss: its end comes next
            assert [(e["event"], e.get("alive")) for e in last] == [("world", False),
                                                                    ("end", None)], last
            assert last[1]["rejected"] == {}, last
    print("\n[on_world_lost=exit] robots exited (status 0) after "
          + ", ".join(f"{rid}: {s * 1e3:.0f} ms" for rid, s in exited.items()))
    assert max(exited.values()) <= 2 * DETECT, exited


@pytest.mark.slow
def test_killed_recorder_leaves_a_truncated_file_that_analyze_reads(processes, free_port,
                                                                    tmp_path):
    """SIGKILL the recorder mid-run: `analyze` reads the file up to its last flushed chunk
    (at most about a second lost) and says it is truncated."""
    sets = ["--set", "scenario.duration=8", *net_set(free_port)]
    out = tmp_path / "killed.mcap"
    world = processes.start(zf("world", FIG5, "--clock", "realtime", "--expect-recorder",
                               *sets), "world")
    wait_listening(free_port, STARTUP)
    with Observer(free_port) as obs:
        obs.wait_connected()
        recorder = processes.start(zf("record", FIG5, "--out", out, "--json", *sets),
                                   "recorder")
        recorder.wait_event("recorder", "recording", STARTUP)
        robots = [processes.start(zf("robot", FIG5, "--id", i, *sets), f"robot {i}")
                  for i in IDS]
        obs.wait_tick(int(4.0 * RATE), STARTUP)
        killed_at = time.monotonic()
        recorder.popen.kill()
        tick_at_kill = obs.last_tick()
        obs.wait_event("end", 60)
        seen = {t.tick: (at, t) for at, t in obs.truths}
    assert recorder.wait(5) == -signal.SIGKILL
    assert world.wait(30) == 0, world.text()
    for robot in robots:
        assert robot.wait(30) == 0, robot.text()

    log = read_run_log(out)
    assert log.truncated
    ticks = log.ticks.tolist()
    assert ticks == list(range(ticks[0], ticks[-1] + 1)), "a gap in the recorded truth"
    assert ticks[0] == 0
    for row, tick in enumerate(ticks):  # everything recorded is what the world sent
        _, truth = seen[tick]
        np.testing.assert_array_equal(log.poses[row], np.array(truth.poses))
    lost_sim = (tick_at_kill - ticks[-1]) / RATE
    lost_wall = killed_at - seen[ticks[-1]][0]
    assert {f"zf/{FLEET}/robot/{i}/cmd" for i in IDS} <= set(log.raw.messages)

    text = subprocess.run(zf("analyze", out), capture_output=True, text=True, timeout=60)
    assert text.returncode == 0, text.stderr
    assert "truncated" in text.stdout, text.stdout
    as_json = subprocess.run(zf("analyze", out, "--json"), capture_output=True, text=True,
                             timeout=60)
    assert as_json.returncode == 0, as_json.stderr
    assert json.loads(as_json.stdout)["truncated"] is True
    print(f"\nrecorder SIGKILLed at tick {tick_at_kill}: the file holds ticks "
          f"0..{ticks[-1]}, {lost_sim:.2f} s of simulated time and {lost_wall:.2f} s of "
          f"wall-clock time lost")
    assert lost_wall <= 1.5, (lost_sim, lost_wall)


def test_sigterm_to_launch_gives_a_finalised_file(processes, free_port, tmp_path,
                                                  zformation_main):
    """SIGTERM the launcher of a real-time run: every child is gone and the file is
    finalised, which `analyze` (in this process: what it reads is the file) says."""
    from mcap.reader import make_reader

    sets = ["--set", "scenario.duration=30", *net_set(free_port)]
    out = tmp_path / "launched.mcap"
    launch = processes.start(zf("launch", FIG5, "--out", out, "--clock", "realtime", "--json",
                                *sets), "launch", cwd=tmp_path)
    pids = launched(processes, launch, STARTUP)
    wait_listening(free_port, STARTUP)
    with Observer(free_port) as obs:
        obs.wait_tick(int(1.0 * RATE), STARTUP)
    launch.popen.send_signal(signal.SIGTERM)
    code = launch.wait(60)
    assert code in (0, 130), launch.text()
    for role, pid in pids.items():
        assert not pid_alive(pid), f"{role} (pid {pid}) outlived the launcher"
    code, text, err = zformation_main("analyze", out)
    assert code == 0, err
    assert "truncated" not in text, text
    code, as_json, err = zformation_main("analyze", out, "--json")
    assert code == 0, err
    assert json.loads(as_json)["truncated"] is False
    with open(out, "rb") as f:
        assert make_reader(f).get_summary() is not None
    log = read_run_log(out)
    assert not log.truncated
    assert "zformation.recorder" in log.raw.metadata


# == 2. malformed traffic ==================================================================

FUZZER = r'''
"""A rogue Zenoh peer: floods every key the fleet subscribes to with messages that are
each invalid in a way the receivers must detect. One JSON line on stdout at the end.

argv: ENDPOINT FLEET IDS PER_KEY SEED
"""
import json
import math
import random
import sys
import threading
import time
import zlib

import msgpack
import zenoh

from zformation.config import NetworkConfig
from zformation.errors import RunLogError
from zformation.net.messages import Event, MessageError
from zformation.net.zenoh_session import NetOptions, zenoh_config

ENDPOINT, FLEET, IDS_TEXT, PER_KEY, SEED = sys.argv[1:6]
IDS = [int(i) for i in IDS_TEXT.split(",")]
PER_KEY = int(PER_KEY)
rng = random.Random(int(SEED))
FAR = 10**4  # ticks ahead of the world's: no receiver may take them
PAST = 10  # past ticks are at least this far behind the world's


def pack(obj):
    return msgpack.packb(obj, use_bin_type=True)


def circle():
    return {"type": "circle", "center": [3.8, -1.8], "radius": 0.4}


def sense(rid, tick=0):
    return {"v": 1, "id": rid, "tick": tick, "t": tick / 20.0, "pose": [0.0, 1.0, 0.0],
            "obstacles": [circle()], "clock": "lockstep", "members": list(IDS)}


def state(rid, tick=0):  # its offset point in cell (0, 0), where the key says it is
    return {"v": 1, "id": rid, "tick": tick, "t": tick / 20.0, "seq": tick + 1,
            "pose": [1.5, 0.4, 0.3], "obstacles": [circle()], "velocity": [0.1, 0.0],
            "stamp": time.time()}


CRC_TAIL = b"\xa3crc\xc4\x04"  # the README: "crc" last, 4 bytes of CRC-32 of what precedes


def seal(body):
    """A state's bytes, its CRC over every byte before the "crc" key."""
    data = pack({**body, "crc": b"\0\0\0\0"})
    head = data[:-len(CRC_TAIL) - 4]
    return head + CRC_TAIL + zlib.crc32(head).to_bytes(4, "big")


def encode(kind, body):
    """Wire bytes of a (maybe mutated) message: states sealed, so that only the mutation
    is wrong."""
    return seal(body) if kind == "state" else pack(body)


def cmd(rid, tick=0):
    return {"v": 1, "id": rid, "tick": tick, "t": tick / 20.0, "cmd": [0.3, 0.1]}


def event(rid=0):
    return {"v": 1, "t": 1.0, "kind": rng.choice(["end", "start", "left", "collision"]),
            "id": 1, "detail": {}}


def impair(rid=0):
    return {"v": 1, "links": None, "change": {"loss": 0.5}}


BUILD = {"sense": sense, "state": state, "cmd": cmd, "events": event, "impair": impair}
NONFINITE = [math.nan, math.inf, -math.inf]
BAD_VERSIONS = [2, 0, -1, "1", None, 1.5, 2**40]  # not 1.0 or True: those equal 1
FLOATS = {"sense": ["t"], "state": ["t", "stamp"], "cmd": ["t"], "events": ["t"]}
INTS = {"sense": ["id", "tick"], "state": ["id", "tick", "seq"], "cmd": ["id", "tick"]}
VECTORS = {"sense": ["pose"], "state": ["pose", "velocity"], "cmd": ["cmd"]}
BAD_CHANGES = [{"loss": 1.5}, {"distribution": "cauchy"}, {"bogus": 1}, {"delay": -1.0},
               {"loss": math.nan}, {"clear": "yes"}, {"reorder": 0.5}, {"reorder_gap": 0},
               {"range": -3.0}, {"jitter": "10 parsecs"}, {"loss": math.inf}]
COMMON = ["random_bytes", "truncated", "not_a_map", "bad_version", "missing_field",
          "wrong_type", "non_finite", "huge_array"]
SPECIFIC = {"sense": ["id_mismatch", "past_tick", "future_tick", "bad_obstacle", "bad_clock",
                      "bad_members"],
            "state": ["id_mismatch", "past_tick", "future_tick", "bad_crc", "no_crc",
                      "bad_obstacle", "huge_obstacles", "wrong_cell"],
            "cmd": ["id_mismatch", "past_tick", "future_tick", "huge_value"],
            "events": ["bad_kind", "bad_detail"],
            "impair": ["bad_links", "bad_change_type", "bad_change"]}


def huge(big):
    return [None] * (2**20 + 1 if big else rng.choice([1000, 5000, 20000]))


def entry(kind, rid, other):
    """(category, payload bytes or a function of the world's tick giving them)."""
    cat = rng.choice(COMMON + SPECIFIC[kind] * 2)
    if cat == "huge_array" and rng.random() > 0.2:  # keep the volume sane
        cat = "not_a_map"
    b = BUILD[kind](rid)
    if cat == "random_bytes":
        return cat, rng.randbytes(rng.randrange(0, 64))
    if cat == "truncated":
        data = encode(kind, b)
        return cat, data[:rng.randrange(0, len(data))]
    if cat == "not_a_map":
        return cat, pack(rng.choice([[1, 2, 3], 7, "state", None, 1.5, b"\x81\xa1v\x01", [b]]))
    if cat == "bad_version":
        if rng.random() < 0.2:
            del b["v"]
        else:
            b["v"] = rng.choice(BAD_VERSIONS)
        return cat, encode(kind, b)
    if cat == "missing_field":
        del b[rng.choice([k for k in b if k not in ("v", "crc", "detail", "id", "links")])]
        return cat, encode(kind, b)
    if cat == "wrong_type":
        if kind == "impair":
            b["change"] = rng.choice(["loss", 1, None, [1]])
        elif kind == "events":
            field = rng.choice(["t", "kind", "detail", "id"])
            b[field] = {"t": "1.0", "kind": 7, "detail": [1], "id": "one"}[field]
        else:
            field = rng.choice(FLOATS[kind] + INTS[kind] + VECTORS[kind])
            if field in INTS[kind]:
                b[field] = rng.choice([1.0, True, "1", None, -1, [1]])
            elif field in FLOATS[kind]:
                b[field] = rng.choice(["1.0", True, None, [1.0]])
            else:
                n = len(b[field])
                b[field] = rng.choice([["x"] * n, [True] * n, [0.0] * (n + 1), [0.0], "0,0",
                                       {"x": 0}, None])
        return cat, encode(kind, b)
    if cat == "non_finite":
        if kind == "impair":
            b["change"] = {rng.choice(["loss", "delay", "range"]): rng.choice(NONFINITE)}
            if b["change"].get("range") == math.inf:
                b["change"] = {"range": math.nan}
            return "bad_change", pack(b)  # well-formed: only its content is wrong
        fields = FLOATS[kind] + VECTORS.get(kind, [])
        if kind in ("sense", "state"):
            fields = fields + ["obstacles"]
        field, bad = rng.choice(fields), rng.choice(NONFINITE)
        if field == "obstacles":
            b["obstacles"] = [{"type": "circle", "center": [bad, 0.0], "radius": 0.4}]
        elif field in FLOATS[kind]:
            b[field] = bad
        else:
            b[field] = list(b[field])
            b[field][rng.randrange(len(b[field]))] = bad
        return cat, encode(kind, b)
    if cat == "huge_array":
        big = rng.random() < 0.02
        if kind == "impair":
            b["links"] = huge(big)
        elif kind == "events":
            b[rng.choice(["kind", "t"])] = huge(big)
        elif kind == "sense" and rng.random() < 0.3:
            b["members"] = list(range(70000))
        else:
            b[rng.choice(VECTORS[kind])] = huge(big)
        return cat, encode(kind, b)
    if cat == "huge_obstacles":
        b["obstacles"] = [circle()] * 1025
        return cat, encode(kind, b)
    if cat == "id_mismatch":
        b["id"] = other
        return cat, encode(kind, b)
    if cat in ("past_tick", "future_tick"):
        def at(tick, build=BUILD[kind], past=cat == "past_tick"):
            # no tick is surely past before the world's PAST + 1st: tick 0 then would be a
            # genuine message (right key, id, cell and CRC), which only the ACL can refuse
            if past and tick > PAST:
                k = rng.randrange(0, tick - PAST)
            else:
                k = tick + FAR + rng.choice([0, 1, 10**6, 2**40, 2**62])
            return encode(kind, build(rid, k))
        return cat, at
    if cat == "bad_crc":
        data = seal(b)
        crc = (int.from_bytes(data[-4:], "big") + 1 + rng.randrange(1000)) % 2**32
        return cat, data[:-4] + crc.to_bytes(4, "big")
    if cat == "no_crc":
        return cat, pack(b)
    if cat == "wrong_cell":
        b["pose"] = [rng.choice([-60.0, 60.0]), 40.0, 0.0]  # not in the key's cell (0, 0)
        return cat, seal(b)
    if cat == "bad_obstacle":
        b["obstacles"] = [rng.choice([
            {"type": "circle", "center": [0.0, 0.0], "radius": rng.choice([0.0, -1.0])},
            {"type": "triangle", "center": [0.0, 0.0], "radius": 1.0},
            {"type": "polygon", "vertices": [[0.0, 0.0], [1.0, 0.0]]},
            {"type": "polygon", "vertices": [[0.0, 0.0]] * 300},
            {"type": "segment", "start": [0.0, 0.0, 0.0], "end": [1.0, 1.0]},
            {"type": "circle", "center": [0.0], "radius": 1.0},
            "circle", [1, 2], None])]
        return cat, encode(kind, b)
    if cat == "bad_clock":
        b["clock"] = rng.choice(["wallclock", "", None, 1, "LOCKSTEP"])
        return cat, pack(b)
    if cat == "bad_members":
        b["members"] = rng.choice([[-1], ["0"], [True, 1], "0,1", None, [0.5], {"0": 1}])
        return cat, pack(b)
    if cat == "huge_value":
        b["cmd"] = rng.choice([[1e308, 0.0], [0.0, -1e308]])
        b["tick"] = rng.choice([10**6, 2**62])
        return cat, pack(b)
    if cat == "bad_kind":
        b["kind"] = rng.choice([None, 1, ["end"], {"end": 1}, b"end", True])
        return cat, pack(b)
    if cat == "bad_detail":
        b["kind"] = "end"
        b["detail"] = rng.choice(["completed", [1], 1, None, True])
        return cat, pack(b)
    if cat == "bad_links":
        b["links"] = rng.choice([[[0]], [[0, "1"]], [[True, 1]], "all", [0, 1], [[0, 1, 2]],
                                 [[0.0, 1.0]], {"0": 1}, 1])
        return cat, pack(b)
    if cat == "bad_change_type":
        b["change"] = rng.choice(["loss=1", 1.5, [["loss", 1]], None, True])
        return cat, pack(b)
    if cat == "bad_change":
        b["change"] = dict(rng.choice(BAD_CHANGES))
        return cat, pack(b)
    raise AssertionError(cat)


def main():
    t0 = time.monotonic()
    targets = [(f"zf/{FLEET}/robot/{rid}/{kind}" + ("/0/0" if kind == "state" else ""), kind,
                rid) for rid in IDS for kind in ("sense", "state", "cmd")]
    targets += [(f"zf/{FLEET}/world/events", "events", 0),
                (f"zf/{FLEET}/control/impair", "impair", 0)]
    corpus = {key: [entry(kind, rid, rng.choice([i for i in IDS if i != rid]))
                    for _ in range(PER_KEY)] for key, kind, rid in targets}
    cond = threading.Condition()
    seen = {"tick": -1, "end": False, "tokens": set()}

    def on_truth(sample):
        try:
            tick = msgpack.unpackb(sample.payload.to_bytes())["tick"]
        except Exception:
            return
        with cond:
            if tick > seen["tick"]:
                print(f"tick {tick}", flush=True)  # progress, for the test's watchdog
                seen["tick"] = tick
            cond.notify_all()

    def on_event(sample):
        try:
            ev = Event.decode(sample.payload.to_bytes())
        except MessageError:
            return
        if ev.kind == "end" and "ticks" in ev.detail:
            with cond:
                seen["end"] = True
                cond.notify_all()

    def on_token(sample):
        with cond:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                seen["tokens"].add(key)
            else:
                seen["tokens"].discard(key)
            cond.notify_all()

    def wait(predicate, timeout):
        with cond:
            return cond.wait_for(predicate, timeout)

    session = zenoh.open(zenoh_config(NetworkConfig(world_listen=(ENDPOINT,)), NetOptions(),
                                      "fuzzer"))
    declared = []
    try:
        declared.append(session.declare_subscriber(f"zf/{FLEET}/world/truth", on_truth))
        declared.append(session.declare_subscriber(f"zf/{FLEET}/world/events", on_event))
        declared.append(session.liveliness().declare_subscriber(f"zf/{FLEET}/alive/**",
                                                                on_token, history=True))
        publishers = {}
        for key, _, _ in targets:  # batched (not express): a flood, not control traffic
            publishers[key] = session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE, express=False)
        declared.extend(publishers.values())
        want = {f"zf/{FLEET}/alive/world"} | {f"zf/{FLEET}/alive/robot/{i}" for i in IDS}
        if not wait(lambda: want <= seen["tokens"], 60):
            print(json.dumps({"error": f"fleet not seen: {sorted(seen['tokens'])}"}), flush=True)
            return 1
        print(f"fuzzer ready: corpus built in {time.monotonic() - t0:.1f} s", flush=True)
        if not wait(lambda: seen["tick"] >= 2 * PAST, 120):
            print(json.dumps({"error": "the run did not start"}), flush=True)
            return 1
        first_tick = seen["tick"]
        sent = {key: {} for key in corpus}
        started = time.monotonic()
        rounds = 0
        for n in range(PER_KEY):
            if seen["end"]:
                break
            for key, _, _ in targets:
                cat, payload = corpus[key][n]
                if callable(payload):
                    payload = payload(seen["tick"])
                publishers[key].put(payload)
                sent[key][cat] = sent[key].get(cat, 0) + 1
            rounds = n + 1
        seconds, last_tick, ended_before = time.monotonic() - started, seen["tick"], seen["end"]
        # The fence every node uses before leaving: the recorder answers from its own loop
        # once it has handled all this session put before the query. A recorder still
        # working through the flood may take longer than a query lives (the router gives
        # up on it): ask again, each query fencing all the one before did.
        synced, deadline = False, time.monotonic() + 120
        while not synced and time.monotonic() < deadline:
            synced = any(r.ok is not None
                         for r in session.get(f"zf/{FLEET}/recorder/sync", timeout=10))
        print(json.dumps({"sent": sent, "rounds": rounds, "first_tick": first_tick,
                          "last_tick": last_tick, "ended_before": ended_before,
                          "seconds": seconds, "synced": synced,
                          "synced_tick": seen["tick"]}), flush=True)
        wait(lambda: seen["end"], 300)
    finally:
        for item in reversed(declared):
            item.undeclare()
        session.close()
    return 0


sys.exit(main())
'''


@dataclass
class FuzzRun:
    sent: dict[str, dict[str, int]]
    summary: dict
    ends: dict[str, dict]  # the "end" status events: "world", "recorder", "robot 0", ...
    codes: dict[str, int]
    log: object  # RunLog
    batch: object  # RunLog


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (0 once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_unless_deadlocked(main, workers, progress, everyone, timeout: float,
                           idle: float = 10.0) -> None:
    """Wait for `main` to exit. Fail early on a deadlock: `progress()` unchanged for `idle`
    seconds while one of the `workers` used no CPU at all over them (a backlog being
    worked through keeps them busy); `everyone` is then killed, since a deadlocked process
    does not answer SIGTERM either."""
    deadline = time.monotonic() + timeout
    samples: list[tuple[float, object, list[float]]] = []
    while True:
        with contextlib.suppress(subprocess.TimeoutExpired):
            main.popen.wait(0.5)
            return
        now, mark = time.monotonic(), progress()
        samples.append((now, mark, [cpu_seconds(w.pid) for w in workers]))
        if samples[0][1] != mark:
            samples = samples[-1:]
        old = [sample for sample in samples if sample[0] <= now - idle]
        if old:
            stuck = [w.name for w, before, after in zip(workers, old[-1][2], samples[-1][2],
                                                        strict=True) if after == before]
            if stuck:
                tails = "\n".join(f"{p.name}: {p.text().splitlines()[-1:]}" for p in everyone)
                for p in everyone:
                    with contextlib.suppress(ProcessLookupError):
                        p.popen.kill()
                raise AssertionError(
                    f"deadlock: {main.name} made no progress (at {mark}) for {idle:g} s and "
                    f"{', '.join(stuck)} used no CPU at all meanwhile; last lines:\n{tails}")
        if now > deadline:
            raise AssertionError(f"{main.name} did not exit within {timeout:g} s")


def state_key(rid: int) -> str:
    """The key the fuzzer floods robot `rid`'s states on: cell (0, 0), which every robot of
    paper_fig5 listens to during the fuzzed run."""
    return f"zf/{FLEET}/robot/{rid}/state/0/0"


def fuzz_total(sent: dict[str, dict[str, int]], key: str, skip: tuple[str, ...] = ()) -> int:
    return sum(n for cat, n in sent.get(key, {}).items() if cat not in skip)


@pytest.fixture(scope="module")
def fuzz_run(tmp_path_factory) -> FuzzRun:
    """One lockstep run of paper_fig5 (10 s) under the fuzzer, and its batch reference."""
    tmp = tmp_path_factory.mktemp("fuzz")
    port = pick_free_port()
    sets = ["--set", "scenario.duration=10", *net_set(port)]
    batch = batch_log(tmp, sets[:2])
    script = tmp / "fuzzer.py"
    script.write_text(FUZZER)
    out = tmp / "fuzzed.mcap"
    procs = Processes()
    try:
        world = procs.start(zf("world", FIG5, "--clock", "lockstep", "--expect-recorder",
                               "--json", *sets), "world")
        wait_listening(port, STARTUP)
        fuzzer = procs.start([sys.executable, str(script), endpoint(port), FLEET,
                              ",".join(map(str, IDS)), str(FUZZ_PER_KEY), "6"], "fuzzer")
        robots = {i: procs.start(zf("robot", FIG5, "--id", i, "--json", *sets), f"robot {i}")
                  for i in IDS}
        fuzzer.wait_line(r"^fuzzer ready", 120, stream="stdout")
        # room for the whole flood (some 250 MB): the backlog's bound, which drops what comes
        # beyond it and says so in the log, is tests/test_recorder_backlog.py's; here, on a
        # loaded machine, it dropped tick 23's truth once among 64,073 of the flood's
        recorder = procs.start(zf("record", FIG5, "--out", out, "--json", *sets,
                                  "--set", "runtime.recorder_backlog=1024"), "recorder")

        def progress() -> str:  # the last truth tick the fuzzer saw
            ticks = re.findall(r"^tick \d+$", fuzzer.text("stdout"), re.MULTILINE)
            return ticks[-1] if ticks else "no tick"

        wait_unless_deadlocked(world, list(robots.values()), progress,
                               [world, recorder, fuzzer, *robots.values()], 240)
        summary_line = fuzzer.wait_line(r"^\{.*\}$", 10, stream="stdout")[0]
        codes = {"world": world.wait(10)}
        codes.update({f"robot {i}": r.wait(60) for i, r in robots.items()})
        codes["recorder"] = recorder.wait(60)
        codes["fuzzer"] = fuzzer.wait(60)
        summary = json.loads(summary_line)
        assert "error" not in summary, summary
        ends = {"world": world.wait_event("world", "end", 1),
                "recorder": recorder.wait_event("recorder", "end", 1),
                **{f"robot {i}": robot_end(r, i) for i, r in robots.items()}}
        return FuzzRun(summary["sent"], summary, ends, codes, read_run_log(out), batch)
    finally:
        procs.cleanup()


def rejected_by(run: FuzzRun, who: str) -> tuple[int, dict[str, int]]:
    """(N, {reason: count}) that `who` reported rejecting in its `end` status event."""
    counts = run.ends[who]["rejected"]
    return sum(counts.values()), counts


@pytest.mark.slow
def test_fuzzed_lockstep_run_survives_and_equals_batch(fuzz_run):
    sent, summary = fuzz_run.sent, fuzz_run.summary
    keys = [f"zf/{FLEET}/robot/{i}/{leaf}" for i in IDS for leaf in ("sense", "cmd")]
    keys += [state_key(i) for i in IDS]
    keys += [f"zf/{FLEET}/world/events", f"zf/{FLEET}/control/impair"]
    for key in keys:
        assert fuzz_total(sent, key) >= FUZZ_PER_KEY, (key, sent.get(key))
    assert not summary["ended_before"], "the run ended before the fuzzer was done"
    assert fuzz_run.codes == dict.fromkeys(fuzz_run.codes, 0), fuzz_run.codes
    end = [e for e in events_of(fuzz_run.log) if e.kind == "end"]
    assert len(end) == 1 and end[0].detail["completed"] is True, end
    assert not fuzz_run.log.truncated
    assert_same_trajectory(fuzz_run.log, fuzz_run.batch)
    print(f"\nfuzzer: {sum(fuzz_total(sent, k) for k in sent)} messages to {len(sent)} "
          f"keys in {summary['seconds']:.1f} s, during ticks {summary['first_tick']}.."
          f"{summary['last_tick']}")


@pytest.mark.slow
def test_fuzzed_processes_report_what_they_rejected_and_why(fuzz_run):
    """Every refusal counted under its reason, and the log says the same. Counts are
    bounded by what was sent, and the share counted is reported: the world and the robots
    have no fence (what the flood still had in flight to them when their run ended is never
    theirs to count), and the recorder, although the fuzzer's last query is its fence
    (zf/<fleet>/recorder/sync), counted 70,912 of 92,324 once on a loaded machine (issue
    20: a subscriber that cannot keep up with a flood; Zenoh closes a link whose queue
    stays full for 5 s under congestion control BLOCK, a likely, not shown, cause)."""
    sent, synced = fuzz_run.sent, fuzz_run.summary["synced"]
    assert synced, ("the recorder did not answer the fuzzer's sync query", fuzz_run.summary)
    impair, events = f"zf/{FLEET}/control/impair", f"zf/{FLEET}/world/events"
    # The world refuses every command and impair the fuzzer sent that reached it (also
    # after its last tick: WorldCore's tail); a few genuine commands for a tick just passed
    # (re-sent by a robot) come on top.
    most = sum(fuzz_total(sent, f"zf/{FLEET}/robot/{i}/cmd") for i in IDS)
    most += fuzz_total(sent, impair)
    total, reasons = rejected_by(fuzz_run, "world")
    assert total <= most + 2000, (most, total, reasons)
    for reason in ("undecodable", "not_a_map", "bad_version", "bad_field", "non_finite",
                   "id_mismatch", "wrong_tick", "bad_impair"):
        assert reasons.get(reason, 0) > 0, (reason, reasons)
    end = next(e for e in events_of(fuzz_run.log) if e.kind == "end")
    assert end.detail["rejected"] == reasons, (end.detail["rejected"], reasons)
    assert not [e for e in events_of(fuzz_run.log) if e.kind == "impair"], "logged a bad impair"
    report = [f"world: {total} of {most} sent ({total / most:.1%}) {reasons}"]

    # The recorder writes everything as it came and counts what does not decode as its key
    # says: all but the forgeries that only the receivers' state can tell.
    semantic = ("id_mismatch", "past_tick", "future_tick", "huge_value", "bad_change",
                "wrong_cell")
    must = sum(fuzz_total(sent, key, skip=semantic) for key in sent)
    total, reasons = rejected_by(fuzz_run, "recorder")
    assert total <= must, (must, total, reasons)
    report.append(f"recorder: {total} of {must} ({total / must:.1%}) {reasons}")
    for rid in IDS:
        # A robot silently drops states of ticks it is done with (genuine re-sends look the
        # same) and its own id looped back; everything else the fuzzer sent it must count.
        must = fuzz_total(sent, f"zf/{FLEET}/robot/{rid}/sense")
        must += fuzz_total(sent, events) + fuzz_total(sent, impair)
        for j in IDS:
            skip = ("past_tick",) if j != rid else ("past_tick", "future_tick")
            must += fuzz_total(sent, state_key(j), skip)
        most = must + sum(sent[state_key(j)].get("past_tick", 0) for j in IDS)
        total, reasons = rejected_by(fuzz_run, f"robot {rid}")
        assert total <= most + 200, (rid, must, total, most, reasons)
        for reason in ("undecodable", "not_a_map", "bad_version", "bad_field", "non_finite",
                       "id_mismatch", "old_tick", "future_tick", "bad_crc", "no_crc",
                       "bad_obstacle", "bad_impair", "wrong_cell"):
            assert reasons.get(reason, 0) > 0, (rid, reason, reasons)
        report.append(f"robot {rid}: {total} of {must}..{most} ({total / must:.1%}) {reasons}")
    # ... and the log says the same: robots in their last /links report, world, recorder
    in_log = rejections(fuzz_run.log)
    summary = format_summary(compute_metrics(fuzz_run.log))  # what `analyze` prints
    for who in ("world", "recorder", *(f"robot {rid}" for rid in IDS)):
        total, reasons = rejected_by(fuzz_run, who)
        assert in_log[who] == reasons, (who, in_log.get(who))
        assert f"messages rejected by {who}: {total} " in summary, summary
    print("\nrejected:\n  " + "\n  ".join(report))


MALFORMED = [  # (leaf key, payload): each one invalid for whoever reads that key
    ("robot/0/state", b"\xc1garbage"), ("robot/1/cmd", _p({"v": 2, "id": 1})),
    ("robot/2/sense", _p([1, 2, 3])), ("world/events", _p({"v": 1, "kind": 7})),
    ("control/impair", _p({"v": 1, "change": "loss=1"})), ("world/truth", b""),
]


def recorded_payloads(path: Path, topic: str) -> list[bytes]:
    """What a run log being written holds on `topic` so far (nothing before its header)."""
    try:
        return [data for _, data in read_raw(path).messages.get(topic, [])]
    except RunLogError:
        return []


def test_recorder_reports_what_it_rejected(processes, free_port, tmp_path):
    sets = net_set(free_port)
    out = tmp_path / "malformed.mcap"
    world = processes.start(zf("world", FIG5, *sets), "world")  # waits for robots meanwhile
    wait_listening(free_port, STARTUP)
    recorder = processes.start(zf("record", FIG5, "--out", out, "--json", *sets), "recorder")
    recorder.wait_event("recorder", "recording", STARTUP)
    with Observer(free_port) as obs:
        obs.wait_for("the recorder's token", lambda: f"zf/{FLEET}/alive/recorder" in obs.tokens,
                     STARTUP)
        for leaf, payload in MALFORMED:
            obs.bus.put(f"zf/{FLEET}/{leaf}", payload)
        marker = _p({"v": 1, "t": 0.0, "kind": "marker"})
        obs.bus.put(f"zf/{FLEET}/world/events", marker)
        deadline = time.monotonic() + STARTUP
        while marker not in recorded_payloads(out, f"zf/{FLEET}/world/events"):
            assert time.monotonic() < deadline, "the recorder did not write the marker"
            time.sleep(0.2)  # it flushes at least once a second
    recorder.stop()  # SIGTERM: finalise the file and report
    assert recorder.popen.returncode == 0, recorder.text()
    assert world.popen.poll() is None
    recorded = read_raw(out).messages
    for leaf, payload in MALFORMED:
        assert (payload in [d for _, d in recorded[f"zf/{FLEET}/{leaf}"]]), leaf
    reasons = recorder.wait_event("recorder", "end", 1)["rejected"]
    assert sum(reasons.values()) == len(MALFORMED), reasons


BAD_CHANGES = ({"loss": 1.5}, {"distribution": "cauchy"}, {"bogus": 1}, {"delay": -1.0},
               {"loss": float("nan")})
MARKER_CHANGE = {"clear": True}  # a valid impair, put after the bad ones
FORGED_AHEAD = {1: 10**6, 2: 30}  # robot -> ticks ahead of the world's: far, near


@dataclass
class InjectedRun:
    """A lockstep run into which an observer put bad impairs, then forged senses."""

    impairs: list[dict | None]  # the changes of the impair events the observer saw
    forged_at: int  # the world's tick the forged senses were made from
    end: Event  # the world's end event
    world_code: int
    world_text: str
    robot_codes: dict[int, int]
    robot_ends: dict[int, dict]  # each robot's `end` status event


@pytest.fixture(scope="module")
def injected_run() -> InjectedRun:
    """One lockstep run of paper_fig5 (10 s), world and robots 0..3 started by hand, watched
    by an Observer, which puts, once the run has started, impairs whose change the robots
    would reject and a valid one (MARKER_CHANGE), then, once that is logged, senses for
    robots 1 and 2 from FORGED_AHEAD ticks ahead of the world's newest truth. The tests
    below share it: each of them needs a fleet running, none what the other put in."""
    port = pick_free_port()
    sets = ["--set", "scenario.duration=10", *net_set(port)]
    procs = Processes()
    try:
        world = procs.start(zf("world", FIG5, "--clock", "lockstep", *sets), "world")
        wait_listening(port, STARTUP)
        key = f"zf/{FLEET}/control/impair"
        with Observer(port) as obs:
            obs.wait_connected()
            robots = {i: procs.start(zf("robot", FIG5, "--id", i, "--json", *sets),
                                     f"robot {i}") for i in IDS}
            obs.wait_event("start", STARTUP)
            for change in BAD_CHANGES:
                obs.bus.put(key, _p({"v": 1, "links": None, "change": change}))
            obs.bus.put(key, _p({"v": 1, "links": None, "change": MARKER_CHANGE}))
            obs.wait_for("the marker's impair event", lambda: any(
                e.kind == "impair" and e.detail.get("change") == MARKER_CHANGE
                for _, e in obs.events), STARTUP)
            with obs.cond:
                impairs = [e.detail.get("change") for _, e in obs.events if e.kind == "impair"]
            _, truth = obs.wait_tick(max(20, obs.last_tick()), STARTUP)
            for rid, ahead in FORGED_AHEAD.items():
                tick = truth.tick + ahead
                forged = Sense(rid, tick, tick * DT, pose_of(truth, rid), (), "lockstep", IDS)
                obs.bus.put(f"zf/{FLEET}/robot/{rid}/sense", forged.encode())
            obs.wait_tick(truth.tick + 60, 8.0)
            _, end = obs.wait_event("end", 60)
        world_code = world.wait(30)
        robot_codes = {rid: robot.wait(30) for rid, robot in robots.items()}
        return InjectedRun(impairs, truth.tick, end, world_code, world.text(), robot_codes,
                           {rid: robot_end(robot, rid) for rid, robot in robots.items()})
    finally:
        procs.cleanup()


def test_world_rejects_impairs_with_an_invalid_change(injected_run):
    """An impair whose change the robots would reject is not logged as a link change."""
    assert injected_run.impairs == [MARKER_CHANGE], (
        f"invalid link changes logged: {injected_run.impairs}")
    assert "bogus" not in injected_run.world_text, injected_run.world_text


def test_forged_sense_from_the_future_is_rejected(injected_run):
    """A sense from far (robot 1) or not so far (robot 2) ahead of the world is counted and
    dropped, and the lockstep run completes."""
    assert injected_run.end.detail["completed"] is True
    assert injected_run.world_code == 0
    assert injected_run.robot_codes == dict.fromkeys(IDS, 0), injected_run.robot_codes
    for rid in FORGED_AHEAD:
        rejected = injected_run.robot_ends[rid]["rejected"]
        assert rejected.get("future_tick", 0) >= 1, (rid, injected_run.forged_at, rejected)


def _log_with(tmp_path: Path, source: Path, extra: list[tuple[str, bytes]]) -> Path:
    """The run log `source` with `extra` messages appended (at the end of the run)."""
    raw = read_raw(source)
    out = tmp_path / "tampered.mcap"
    last = max(t for items in raw.messages.values() for t, _ in items)
    with RunLogWriter(out, raw.metadata["zformation.config"]["json"]) as log:
        for topic, items in raw.messages.items():
            for t, data in items:
                log.write(topic, t, data)
        for n, (topic, data) in enumerate(extra):
            log.write(topic, last + n + 1, data)
    return out


@pytest.fixture(scope="module")
def batch_file(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("batch")
    batch_log(tmp, ["--set", "scenario.duration=10"])
    return tmp / "batch.mcap"


LINKS = f"zf/{FLEET}/robot/0/links"
TRUTH = f"zf/{FLEET}/world/truth"
TAMPER = {
    "garbage_everywhere": [(TRUTH, b"\xc1\x00"), (TRUTH, _p([1, 2])), (LINKS, b""),
                           (TRUTH, _p({"v": 2, "t": 1.0, "tick": 3, "ids": [0], "poses": []})),
                           (TRUTH, _p({"v": 1, "t": 1.0, "tick": 5000, "ids": [0],
                                       "poses": [[float("nan"), 0.0, 0.0]]})),
                           (f"zf/{FLEET}/world/events", _p({"v": 1, "kind": 3})),
                           (f"zf/{FLEET}/world/obstacles", _p({"v": 1, "obstacles": 7}))],
    "links_of_wrong_types": [(LINKS, _p({"v": 1, "id": 0, "t": 1.0,
                                         "links": {"1": {"received": "x", "dropped": 1}}}))],
    "links_without_delay_std": [(LINKS, _p({"v": 1, "id": 0, "t": 1.0, "links": {
        "1": {"received": 3, "delay_mean": 0.1}}}))],
    "truth_of_a_tick_after_the_run": [(TRUTH, _p({"v": 1, "t": 5e4, "tick": 10**6,
                                                  "ids": list(IDS),
                                                  "poses": [[0.0, 0.0, 0.0]] * 4}))],
}


@pytest.mark.parametrize("case", list(TAMPER))
def test_analyze_is_not_misled_by_malformed_messages_in_the_log(case, batch_file, tmp_path):
    """The recorder stores whatever reached it; `analyze` must skip what is malformed."""
    from zformation.cli import main

    def analyze(path: Path, form: str = "json") -> tuple[int, str, str]:
        stdout, stderr = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            code = main(["analyze", str(path), *(["--json"] if form == "json" else [])])
        return code, stdout.getvalue(), stderr.getvalue()

    clean = analyze(batch_file)
    assert clean[0] == 0, clean
    tampered = _log_with(tmp_path, batch_file, TAMPER[case])
    code, out, err = analyze(tampered)
    assert code == 0, err
    assert json.loads(out) == json.loads(clean[1])
    code, _, err = analyze(tampered, "text")
    assert code == 0, err


# == 3. bad configuration and arguments ====================================================

# The command runs with zenoh.open and subprocess.Popen replaced by tripwires: a command
# that opens a session (or starts a child) before rejecting its input fails the test. In this
# process (cli.main) for every case, and through `python -m zformation` once per command.
GUARDED = r'''
import subprocess
import sys

import zenoh


def no_session(*args, **kwargs):
    print("GUARD: a Zenoh session was opened", file=sys.stderr, flush=True)
    sys.exit(97)


class NoChild(subprocess.Popen):
    def __init__(self, args, *rest, **kwargs):
        print(f"GUARD: a process was started: {args}", file=sys.stderr, flush=True)
        sys.exit(98)


zenoh.open = no_session
subprocess.Popen = NoChild
from zformation.cli import main  # noqa: E402

sys.exit(main(sys.argv[1:]))
'''


class Tripwire(BaseException):
    """Raised by a guarded zenoh.open or subprocess.Popen (cli.main catches no BaseException
    beyond KeyboardInterrupt, so it reaches the test)."""


@pytest.fixture
def guarded(monkeypatch):
    import zenoh

    def no_session(*args, **kwargs):
        raise Tripwire("a Zenoh session was opened")

    def no_child(args, *rest, **kwargs):
        raise Tripwire(f"a process was started: {args}")

    monkeypatch.setattr(zenoh, "open", no_session)
    monkeypatch.setattr(subprocess, "Popen", no_child)


BAD_CONFIG = {  # --set value -> the key the error line must name
    'network.world_listen=["tcp/nohost"]': "network.world_listen",
    'network.connect=["tcp/127.0.0.1:70000"]': "network.connect",
    'network.listen=["tcp/127.0.0.1:70000"]': "network.listen",
    'network.mode="mesh"': "network.mode",
    "network.bogus=1": "network.bogus",
    "links.loss=1.5": "links.loss",
    'links.distribution="cauchy"': "links.distribution",
    "links.bogus=1": "links.bogus",
    'formation.shape="star"': "formation.shape",
}
BAD_ARGS = {  # command-line network options -> the option the error line must name
    "--connect notanendpoint": "--connect",
    "--listen notanendpoint": "--listen",
    "--connect tcp/127.0.0.1:70000": "--connect",
    "--mode mesh": "--mode",
}
def _command(name: str, out: Path) -> list[str]:
    return {"sim": ["sim", str(FIG5), "--out", str(out)],
            "world": ["world", str(FIG5)],
            "robot": ["robot", str(FIG5), "--id", "0"],
            "record": ["record", str(FIG5), "--out", str(out)],
            "launch": ["launch", str(FIG5), "--out", str(out)]}[name]


def _bad_input_cases():
    for command in ("sim", "world", "robot", "record", "launch"):
        for value, key in BAD_CONFIG.items():
            yield pytest.param(command, ["--set", value], key, id=f"{command}-{value}")
        if command == "sim":
            continue  # sim opens no network: it has no network options
        for args, key in BAD_ARGS.items():
            yield pytest.param(command, args.split(), key, id=f"{command}-{args}")


def assert_rejected_before_any_session(command: str, code: int, stdout: str, stderr: str,
                                       key: str, out: Path, tmp_path: Path) -> None:
    lines = stderr.splitlines()
    assert "GUARD" not in stderr, stderr
    assert code == 2, (code, stderr)
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"zformation {command}: error: "), lines
    assert key in lines[0], lines
    assert stdout == ""
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [], list(tmp_path.iterdir())


@pytest.mark.parametrize(("command", "extra", "key"), list(_bad_input_cases()))
def test_bad_input_is_one_line_and_status_2_before_any_session(command, extra, key, free_port,
                                                               tmp_path, guarded,
                                                               zformation_main):
    out = tmp_path / "never.mcap"
    code, stdout, stderr = zformation_main(*_command(command, out), *net_set(free_port), *extra)
    assert_rejected_before_any_session(command, code, stdout, stderr, key, out, tmp_path)


@pytest.mark.parametrize("command", ["sim", "world", "robot", "record", "launch"])
def test_bad_input_through_the_real_entry_point(command, free_port, tmp_path):
    """One case per command in a new interpreter, the tripwires patched in there."""
    out = tmp_path / "never.mcap"
    extra = ["--set", "links.loss=1.5"] if command == "sim" else ["--connect", "notanendpoint"]
    key = "links.loss" if command == "sim" else "--connect"
    done = subprocess.run([sys.executable, "-c", GUARDED, *_command(command, out),
                           *net_set(free_port), *extra], capture_output=True, text=True,
                          timeout=60, cwd=tmp_path)
    assert_rejected_before_any_session(command, done.returncode, done.stdout, done.stderr, key,
                                       out, tmp_path)

"""The distributed runtime (issue 3): world, robots and recorder as separate OS processes.

Every test gives every process its own loopback port through `network.world_listen`,
synchronises on the processes' status events (with timeouts), and leaves no child behind:
the `processes` fixture (conftest.py) stops whatever a test started, and the launcher's
children, whose pids the tests read from its status events, are adopted for the same
cleanup.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import Processes, pick_free_port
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

from zformation.analysis.metrics import compute_metrics
from zformation.config import NetworkConfig
from zformation.net.messages import MessageError, Truth
from zformation.net.zenoh_session import Bus, NetOptions, zenoh_config
from zformation.runlog import read_run_log

RATE = 20.0  # control.rate of paper_fig5.toml
STARTUP = 30.0  # s for processes to start and find each other on a loaded machine
TRAJECTORY_TOL = 1e-6  # m: lockstep == batch


def cmdline(pid: int) -> list[str]:
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        return [a.decode() for a in f.read().split(b"\0") if a]


def proc_stat(pid: int) -> tuple[str, int]:
    """(state, parent pid) of a process, from /proc/<pid>/stat."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return fields[0], int(fields[1])


def zformation_role(argv: list[str]) -> tuple[str, ...]:
    """("world",), ("record",), ("robot", "K"), ... of a `python -m zformation` argv."""
    idx = next(n for n in range(1, len(argv)) if argv[n] == "zformation" and argv[n - 1] == "-m")
    command = argv[idx + 1]
    if command == "robot":
        return command, argv[argv.index("--id", idx) + 1]
    return (command,)


def assert_same_trajectory(run, batch) -> None:
    np.testing.assert_array_equal(run.ticks, batch.ticks)
    assert run.ids == batch.ids
    assert not np.isnan(run.poses).any(), "a tick lacks the truth of some robot"
    np.testing.assert_allclose(run.times, batch.times, rtol=0, atol=1e-9)
    gap = np.abs(run.poses[..., :2] - batch.poses[..., :2])
    worst = np.unravel_index(np.argmax(gap), gap.shape)
    assert gap.max() <= TRAJECTORY_TOL, (
        f"lockstep differs from batch by {gap.max():.3g} m at tick {run.ticks[worst[0]]}, "
        f"robot {run.ids[worst[1]]}")


def start_launch(processes, tmp_path: Path, out: Path, sets: list[str], clock: str = "lockstep"):
    """`zformation launch`; returns (launcher Proc, {role: pid}) once all six are started."""
    launch = processes.start(zf("launch", FIG5, "--out", out, "--clock", clock, "--json",
                                *sets), "launch", cwd=tmp_path)
    return launch, launched(processes, launch, STARTUP)


def start_fleet(processes, out: Path, sets: list[str], port: int, robots=IDS):
    """world (lockstep, waiting for the recorder), recorder and robots, each started by hand."""
    world = processes.start(zf("world", FIG5, "--clock", "lockstep", "--expect-recorder",
                               "--json", *sets), "world")
    wait_listening(port, STARTUP)
    recorder = processes.start(zf("record", FIG5, "--out", out, "--json", *sets), "recorder")
    recorder.wait_event("recorder", "recording", STARTUP, out=str(out))
    started = {i: processes.start(zf("robot", FIG5, "--id", i, *sets), f"robot {i}")
               for i in robots}
    return world, recorder, started


# -- 1. lockstep launch: six processes, the batch trajectory, states from the README -------
@dataclass
class LaunchedRun:
    """One lockstep `launch` of paper_fig5 (20 s), watched by the README subscriber
    (started first) and looked at in /proc while it runs."""

    code: int
    text: str  # the launcher's stderr
    pids: dict[str, int]
    launch_pid: int
    start: dict  # the world's start event
    running: dict[str, tuple[str, int, list[str]]]  # role -> (state, parent, argv), mid-run
    sets: list[str]
    out: Path
    tmp: Path
    watcher_code: int
    watcher_lines: list[dict]
    watcher_text: str


@pytest.fixture(scope="module")
def launched_run(tmp_path_factory) -> LaunchedRun:
    tmp = tmp_path_factory.mktemp("launched")
    port = pick_free_port()
    script = tmp / "watch_states.py"
    script.write_text(SUBSCRIBER)
    sets = ["--set", "scenario.duration=20", *net_set(port)]
    out = tmp / "run.mcap"
    procs = Processes()
    try:
        # started first: it retries until the fleet listens, so it is there before tick 0
        watcher = procs.start([sys.executable, str(script), endpoint(port), FLEET,
                               str(len(IDS)), "20"], "subscriber", cwd=tmp)
        launch, pids = start_launch(procs, tmp, out, sets)
        start = launch.wait_event("world", "start", STARTUP)
        running = {role: (*proc_stat(pid), cmdline(pid)) for role, pid in pids.items()}
        watcher_code = watcher.wait(90)
        code = launch.wait(120)
        return LaunchedRun(code, launch.text(), pids, launch.pid, start, running, sets, out,
                           tmp, watcher_code,
                           [json.loads(line) for line in watcher.text("stdout").splitlines()],
                           watcher.text())
    finally:
        procs.cleanup()


def test_lockstep_launch_runs_six_processes_and_equals_batch(launched_run):
    r = launched_run
    assert len(set(r.pids.values())) == 6
    assert r.launch_pid not in r.pids.values()
    assert (r.start["clock"], r.start["robots"], r.start["pid"]) == (
        "lockstep", list(IDS), r.pids["world"])
    expected = {"world": ("world",), "recorder": ("record",),
                **{f"robot {i}": ("robot", str(i)) for i in IDS}}
    for role, (state, parent, argv) in r.running.items():  # while the run was going
        pid = r.pids[role]
        assert state not in ("Z", "X"), f"{role} (pid {pid}) is not running"
        assert parent == r.launch_pid, f"{role} (pid {pid}) is not the launcher's child"
        assert zformation_role(argv) == expected[role], (role, argv)

    assert r.code == 0, r.text
    run = read_run_log(r.out)
    assert not run.truncated
    assert_same_trajectory(run, batch_log(r.tmp, r.sets))
    counts = run.raw.metadata["zformation.recorder"]
    assert counts["received"] == counts["written"] and int(counts["written"]) > 0, counts
    assert counts["pid"] == str(r.pids["recorder"])


@pytest.mark.slow
def test_a_peer_mesh_computes_the_batch_run(processes, free_port, tmp_path):
    """network.mode = "peer": no router; the world listens and is the hub, the others its
    peers (the default, "client", is the routed star of the test above)."""
    sets = ["--set", "scenario.duration=10", "--set", 'network.mode="peer"',
            *net_set(free_port)]
    out = tmp_path / "run.mcap"
    launch, _ = start_launch(processes, tmp_path, out, sets)
    assert launch.wait(120) == 0, launch.text()
    assert_same_trajectory(read_run_log(out), batch_log(tmp_path, sets))


# -- 2. real time ---------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.timeout(240)
def test_realtime_launch_reaches_the_batch_formation(processes, free_port, tmp_path):
    sets = net_set(free_port)  # the full 60 s of the paper's Fig. 5
    out = tmp_path / "realtime.mcap"
    launch, _ = start_launch(processes, tmp_path, out, sets, clock="realtime")
    assert launch.wait(180) == 0, launch.text()
    run = compute_metrics(read_run_log(out))
    batch = compute_metrics(batch_log(tmp_path, sets))
    assert set(run.final_distances) == set(batch.final_distances)
    for pair, d in batch.final_distances.items():
        assert abs(run.final_distances[pair] - d) <= 0.1, (pair, run.final_distances, d)
    # The law steers the offset points; the robots' centres (what the barycentre is computed
    # from) sit l = 0.2 m behind them, so even the batch run ends ~0.2 m off the goal.
    assert run.barycenter_error < 0.5, (run.barycenter_error, batch.barycenter_error)


# -- 3. a subscriber written from the README's wire protocol only ---------------------------
SUBSCRIBER = r'''
"""Watch a fleet's robot states: zenoh and msgpack only, from the README's wire protocol."""
import json
import math
import sys
import threading
import time
import zlib

import msgpack
import zenoh

OFFSET, CELL = 0.2, 5.0  # control.offset, and the cell side: control.interaction_range

endpoint, fleet, count, distinct = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
config = zenoh.Config()
config.insert_json5("mode", '"client"')
config.insert_json5("connect/endpoints", json.dumps([endpoint]))
config.insert_json5("scouting/multicast/enabled", "false")

lock = threading.Lock()
done = threading.Event()
seqs = {}
problems = []


def is_number(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def check(key, data, m):
    if not isinstance(m, dict) or m.get("v") != 1:
        return "not a v1 map"
    tail = len(b"\xa3crc\xc4\x04") + 4
    if m.get("crc") != zlib.crc32(data[:-tail]).to_bytes(4, "big"):
        return "crc"
    if not isinstance(m.get("id"), int) or key.split("/")[3] != str(m["id"]):
        return "id"
    if not isinstance(m.get("tick"), int):
        return "tick"
    if not is_number(m.get("t")):
        return "t"
    if not isinstance(m.get("seq"), int):
        return "seq"
    pose = m.get("pose")
    if not isinstance(pose, list) or len(pose) != 3 or not all(is_number(p) for p in pose):
        return "pose"
    if not isinstance(m.get("obstacles"), list):
        return "obstacles"
    x, y, theta = pose
    cell = [math.floor((x + OFFSET * math.cos(theta)) / CELL),
            math.floor((y + OFFSET * math.sin(theta)) / CELL)]
    if key.split("/")[5:] != [str(c) for c in cell]:
        return f"cell {key.split('/')[5:]} != {cell}"
    return None


def on_sample(sample):
    key = str(sample.key_expr)
    try:
        data = sample.payload.to_bytes()
        m = msgpack.unpackb(data, raw=False)
        problem = check(key, data, m)
    except Exception as exc:
        m, problem = None, f"undecodable: {exc!r}"
    with lock:
        if problem:
            problems.append(f"{key}: {problem}")
            return
        rid = m["id"]
        if rid not in seqs:
            seqs[rid] = []
            print(json.dumps({"id": rid, "key": key, "t": m["t"], "seq": m["seq"],
                              "pose": m["pose"]}), flush=True)
        seqs[rid].append(m["seq"])
        if len(seqs) >= count and all(len(set(s)) >= distinct for s in seqs.values()):
            done.set()


deadline = time.monotonic() + 30.0
while True:  # the world may not listen yet
    try:
        session = zenoh.open(config)
        break
    except zenoh.ZError:
        if time.monotonic() > deadline:
            raise
        time.sleep(0.1)
subscriber = session.declare_subscriber(f"zf/{fleet}/robot/*/state/*/*", on_sample)
print(json.dumps({"subscribed": True}), flush=True)
finished = done.wait(60.0)
subscriber.undeclare()
session.close()
with lock:
    print(json.dumps({"done": finished, "problems": problems[:20],
                      "seqs": {str(k): v for k, v in sorted(seqs.items())}}), flush=True)
sys.exit(0 if finished and not problems else 1)
'''


def test_readme_subscriber_decodes_every_robot_state(launched_run):
    lines = launched_run.watcher_lines
    assert launched_run.watcher_code == 0, (lines, launched_run.watcher_text)
    first = [line for line in lines if "id" in line]
    assert sorted(line["id"] for line in first) == list(IDS)  # one line per robot
    for line in first:
        assert line["key"].startswith(f"zf/{FLEET}/robot/{line['id']}/state/")
    summary = lines[-1]
    assert summary["done"] and not summary["problems"]
    assert sorted(summary["seqs"]) == [str(i) for i in IDS]
    for rid, seqs in summary["seqs"].items():
        # README: seq "increases by one per state"; a robot re-sends its state (same seq) while
    # it waits for its neighbours
        assert all(b >= a for a, b in zip(seqs, seqs[1:], strict=False)), (rid, seqs)
        distinct = sorted(set(seqs))
        assert distinct == list(range(distinct[0], distinct[-1] + 1)), (rid, seqs)  # +1 each
        assert seqs[-1] > seqs[0], (rid, seqs)


# -- 4. robots joining by hand, a robot leaving ---------------------------------------------
@dataclass
class HandRun:
    """One lockstep run of paper_fig5 (10 s), every process started by hand: world (with a
    join timeout of 20 s), recorder, robots 0..2, robot 3 once the world has the others;
    robot LEAVER SIGTERMed at tick LEAVE_AT (half way), seen by a client of our own."""

    started_early: bool  # a "start" among the world's events before robot 3 was started
    world_alive_early: bool  # the world still running then
    joined_at_start: list[int]  # the world's start event: its robots
    codes: dict[str, int]  # exit status of every process
    tails: dict[str, list[str]]  # the last lines of their stderr
    world_end: dict  # the world's end status event
    left_status: dict  # the world's "left" status event
    run: object  # RunLog
    batch: object  # RunLog


LEAVER, LEAVE_AT, HAND_DURATION = 2, 100, 10


@pytest.fixture(scope="module")
def hand_run(tmp_path_factory) -> HandRun:
    tmp = tmp_path_factory.mktemp("by-hand")
    port = pick_free_port()
    sets = ["--set", f"scenario.duration={HAND_DURATION}", "--set", "runtime.join_timeout=20",
            *net_set(port)]
    out = tmp / "run.mcap"
    procs = Processes()
    try:
        world, recorder, robots = start_fleet(procs, out, sets, port, robots=(0, 1, 2))
        for i in (0, 1, 2):
            world.wait_event("world", "joined", STARTUP, robot=i)
        world_alive_early = world.popen.poll() is None
        started_early = "start" in [e["event"] for e in world.events()]

        robots[3] = procs.start(zf("robot", FIG5, "--id", 3, *sets), "robot 3")
        world.wait_event("world", "joined", STARTUP, robot=3)
        start = world.wait_event("world", "start", STARTUP)

        ticks: queue.Queue[int] = queue.Queue()  # truth, seen by a client of our own

        def on_truth(key: str, payload: bytes) -> None:
            with contextlib.suppress(MessageError):
                ticks.put(Truth.decode(payload).tick)

        network = NetworkConfig(world_listen=(endpoint(port),))
        with Bus(zenoh_config(network, NetOptions(mode="client"), "test")) as bus:
            bus.subscribe(f"zf/{FLEET}/world/truth", on_truth)
            deadline = time.monotonic() + STARTUP
            tick = -1
            while tick < LEAVE_AT:
                assert time.monotonic() < deadline, f"no truth beyond tick {tick}"
                with contextlib.suppress(queue.Empty):
                    tick = max(tick, ticks.get(timeout=max(0.0, deadline - time.monotonic())))
            os.kill(robots[LEAVER].pid, signal.SIGTERM)

        left = world.wait_event("world", "left", 10, robot=LEAVER)  # within 10 s, or it fails
        codes = {"world": world.wait(60)}  # no deadlock waiting for the leaver's commands
        codes.update({f"robot {i}": robot.wait(20) for i, robot in robots.items()})
        codes["recorder"] = recorder.wait(20)
        tails = {p.name: p.text().splitlines()[-5:] for p in procs.children}
        return HandRun(started_early, world_alive_early, start["robots"], codes, tails,
                       world.wait_event("world", "end", 1), left, read_run_log(out),
                       batch_log(tmp, sets))
    finally:
        procs.cleanup()


def test_robot_started_by_hand_joins_the_run(hand_run):
    r = hand_run
    assert r.codes == dict.fromkeys(r.codes, 0), (r.codes, r.tails)
    assert r.world_alive_early
    assert not r.started_early, "started without robot 3"
    assert r.joined_at_start == list(IDS)
    end = r.world_end
    assert end["completed"] and end["t"] == pytest.approx(HAND_DURATION)
    assert end["ticks"] == HAND_DURATION * RATE

    run = r.run
    ticks = int(HAND_DURATION * RATE)
    np.testing.assert_array_equal(run.ticks, np.arange(ticks + 1))
    assert run.ids == IDS and not np.isnan(run.poses).any()
    events = events_of(run)
    assert sorted(e.id for e in events if e.kind == "joined") == list(IDS)
    assert [e.detail.get("robots") for e in events if e.kind == "start"] == [list(IDS)]
    # every robot took part from tick 0, so this is the batch trajectory until one left
    left = next(e for e in events if e.kind == "left")
    before = run.times < left.t
    assert before.sum() >= LEAVE_AT, (left.t, before.sum())
    np.testing.assert_array_equal(run.ticks[before], r.batch.ticks[before])
    np.testing.assert_allclose(run.times[before], r.batch.times[before], rtol=0, atol=1e-9)
    gap = np.abs(run.poses[before, :, :2] - r.batch.poses[before, :, :2]).max()
    assert gap <= TRAJECTORY_TOL, f"differs from batch by {gap:.3g} m before t = {left.t}"


def test_robot_that_exits_is_noticed_and_lockstep_goes_on(hand_run):
    """(The run of test_robot_started_by_hand...: robot LEAVER SIGTERMed half way.)"""
    r = hand_run
    assert r.codes == dict.fromkeys(r.codes, 0), (r.codes, r.tails)
    assert r.left_status["t"] < HAND_DURATION, r.left_status
    end = r.world_end
    assert end["completed"] and end["t"] == pytest.approx(HAND_DURATION)

    run = r.run
    n_ticks = int(HAND_DURATION * RATE)
    np.testing.assert_array_equal(run.ticks, np.arange(n_ticks + 1))
    events = events_of(run)
    left = [e for e in events if e.kind == "left"]
    assert [e.id for e in left] == [LEAVER], events
    assert 0.0 < left[0].t < HAND_DURATION
    end = [e for e in events if e.kind == "end"]
    assert len(end) == 1 and end[0].detail["completed"] is True
    assert end[0].detail["ticks"] == n_ticks
    # the world stopped the robot that left: it stays where it was
    col = run.ids.index(LEAVER)
    after = run.times >= left[0].t + 2.0 / RATE
    assert after.sum() > 10
    still = run.poses[after, col]
    np.testing.assert_allclose(still, np.broadcast_to(still[-1], still.shape), atol=1e-12)
    others = [run.ids.index(i) for i in IDS if i != LEAVER]
    moved = np.linalg.norm(run.poses[-1, others, :2] - run.poses[after][0, others, :2], axis=1)
    assert (moved > 0.05).all(), "the others should go on moving"


# -- bad starts --------------------------------------------------------------------------------
def test_world_without_robots_gives_up_with_a_clear_message(zformation_main, free_port):
    """In this process (cli.main): a world that opens its session, waits, and says why it
    gives up; the process would add only an interpreter's start."""
    code, _, err = zformation_main("world", FIG5, "--set", "runtime.join_timeout=1",
                                   *net_set(free_port))
    assert code != 0
    assert "no robot joined" in err, err


def test_robot_with_an_unknown_id_exits_2_naming_the_option(processes, free_port):
    robot = processes.start(zf("robot", FIG5, "--id", 99, *net_set(free_port)), "robot 99")
    assert robot.wait(30) == 2
    lines = [line for line in robot.text().splitlines() if line.strip()]
    assert len(lines) == 1, lines
    assert "--id" in lines[0] and "99" in lines[0], lines
    assert robot.text("stdout") == ""

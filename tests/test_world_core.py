"""The world as a pure state machine (no Zenoh): both clocks' rules, in-process, on a fake
clock. Nothing here waits: time is what a test sets."""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from fleet import FIG5, FLEET, IDS, FakeClock

from zformation.config import load_config
from zformation.cores import world_core
from zformation.cores.robot_core import RobotCore
from zformation.cores.world_core import (
    RESEND_AFTER,
    RESEND_MAX,
    SHARING_WINDOW,
    TAIL_MOST,
    TAIL_QUIET,
    Latencies,
    Put,
    WorldCore,
    sense_phases,
)
from zformation.net import cells, keys
from zformation.net.messages import Command, Event, Impair, Sense, Truth, decode_obstacles
from zformation.runlog import read_run_log
from zformation.sim.batch import run_batch

CONFIG = load_config(FIG5)
RATE = CONFIG.control.rate
DT = 1.0 / RATE
EVENTS = keys.world_key(FLEET, "events")
TRUTH = keys.world_key(FLEET, "truth")


def config(*sets: str):
    return load_config(FIG5, list(sets))


def world_of(clock_kind: str = "lockstep", *sets: str, expect_recorder: bool = False):
    clock = FakeClock()
    logged: list[str] = []
    core = WorldCore(config(*sets) if sets else CONFIG, clock_kind, clock, expect_recorder,
                     log=logged.append)
    return core, clock, logged


def token(rid: int | str) -> str:
    return keys.alive_key(FLEET, "robot", rid) if isinstance(rid, int) else \
        keys.alive_key(FLEET, rid)


def join(core: WorldCore, *ids: int) -> list[Put]:
    out = []
    for rid in ids:
        out += core.on_liveliness(token(rid), True)
    return out


def started(clock_kind: str = "lockstep", *sets: str):
    """A world whose four robots joined: the run started (lockstep: tick 0's senses out)."""
    core, clock, logged = world_of(clock_kind, *sets)
    out = join(core, *IDS)
    assert core.phase == "running"
    return core, clock, out, logged


def command(core: WorldCore, rid: int, tick: int, cmd=(0.5, 0.1), key_id=None) -> list[Put]:
    payload = Command(rid, tick, tick * DT, cmd).encode()
    return core.on_command(keys.robot_key(FLEET, rid if key_id is None else key_id, "cmd"),
                           payload)


def leaf(put: Put) -> str:
    """"sense 2", "truth", "events:start", ... of a put."""
    if put.key == EVENTS:
        return "events:" + Event.decode(put.payload).kind
    parsed = keys.parse_robot_key(put.key)
    if parsed is not None:
        return f"{parsed[1]} {parsed[0]}"
    return put.key.rsplit("/", 1)[1]


def leaves(puts) -> list[str]:
    return [leaf(p) for p in puts]


def senses(puts) -> dict[int, Sense]:
    return {s.id: s for s in (Sense.decode(p.payload) for p in puts if p.key.endswith("/sense"))}


def events(puts, kind: str | None = None) -> list[Event]:
    found = [Event.decode(p.payload) for p in puts if p.key == EVENTS]
    return [e for e in found if kind is None or e.kind == kind]


def tail(core: WorldCore, clock: FakeClock) -> list[Put]:
    """The run's tail: what its timer publishes at its time, until the end event."""
    assert core.phase == "ending", core.phase
    clock.now = max(clock.now, core.next_timer())
    return core.on_timer()


def timer_until(core: WorldCore, clock: FakeClock, t: float) -> list[tuple[float, Put]]:
    """Run the core's timers up to monotonic `t`, each at its time: (time, put) of all."""
    out = []
    while core.next_timer() <= t:
        clock.now = max(clock.now, core.next_timer())
        out += [(clock.now, p) for p in core.on_timer()]
    clock.now = max(clock.now, t)
    return out


# -- the rule of imports ------------------------------------------------------------------
def test_the_core_imports_no_zenoh():
    tree = ast.parse(Path(world_core.__file__).read_text(encoding="utf-8"))
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not {n for n in names if n.split(".")[0] == "zenoh" or "zenoh_session" in n}, names


# -- joining ------------------------------------------------------------------------------
def test_the_run_starts_when_the_fleet_is_up_with_the_early_events_before_start():
    core, clock, _ = world_of()
    assert join(core, 0, 1, 2) == []  # joins before the start wait for it
    assert core.phase == "joining"
    out = join(core, 3)
    assert leaves(out) == ["obstacles", *["events:joined"] * 4, "events:start",
                           "sense 0", "sense 1", "sense 2", "sense 3", "truth"]
    assert [e.id for e in events(out, "joined")] == [0, 1, 2, 3]
    assert events(out, "start")[0].detail == {"clock": "lockstep", "robots": [0, 1, 2, 3]}
    assert decode_obstacles(out[0].payload) == CONFIG.obstacles


def test_a_world_expecting_the_recorder_waits_for_its_token():
    core, _, _ = world_of(expect_recorder=True)
    assert join(core, *IDS) == [] and core.phase == "joining"
    out = core.on_liveliness(token("recorder"), True)
    assert "events:start" in leaves(out) and core.recorder_alive


def test_after_the_join_timeout_the_run_starts_with_those_up_or_not_at_all():
    core, clock, logged = world_of()
    join(core, 1, 3)
    assert core.next_timer() == clock.now + CONFIG.runtime.join_timeout
    assert timer_until(core, clock, clock.now + CONFIG.runtime.join_timeout - 0.01) == []
    out = [p for _, p in timer_until(core, clock, clock.now + 0.02)]
    assert sorted(senses(out)) == [1, 3]
    assert events(out, "start")[0].detail["robots"] == [1, 3]
    assert "starting with robots [1, 3] of [0, 1, 2, 3]" in logged

    core, clock, logged = world_of()
    assert timer_until(core, clock, clock.now + CONFIG.runtime.join_timeout) == []
    assert core.phase == "failed" and "no robot joined: nothing to run" in logged


def test_tokens_of_unknown_robots_and_other_roles():
    core, _, _ = world_of()
    assert core.on_liveliness(token(9), True) == []
    assert core.on_liveliness(keys.alive_key(FLEET, "viewer"), True) == []
    assert core.rejected.to_dict() == {"unknown_robot": 1}
    assert core.alive == set()


# -- lockstep -----------------------------------------------------------------------------
@pytest.mark.parametrize("far", [False, True])  # robot 3 far away from the others, or not
def test_lockstep_senses_list_the_members_in_each_cell_window(far):
    cfg = CONFIG
    if far:
        cfg = dataclasses.replace(cfg, robots=tuple(
            dataclasses.replace(r, pose=(20.0, 20.0, 0.0)) if r.id == 3 else r
            for r in cfg.robots))
    core = WorldCore(cfg, "lockstep", FakeClock())
    sensed = senses(join(core, *IDS))
    side = cfg.runtime.cell_side(cfg.control.interaction_range)
    cell = {rid: cells.pose_cell(s.pose, cfg.control.offset, side) for rid, s in sensed.items()}
    for rid, s in sensed.items():
        assert s.tick == 0 and s.t == 0.0 and s.clock == "lockstep"
        assert s.members == tuple(j for j in IDS if cells.hears(cell[rid], cell[j]))
    assert [sensed[rid].members for rid in IDS] == (
        [(0, 1, 2), (0, 1, 2), (0, 1, 2), (3,)] if far else [IDS] * 4)


def test_lockstep_advances_once_every_member_commanded_and_holds_the_commands():
    core, _, _, _ = started()
    for rid in (0, 1, 2):
        assert command(core, rid, 0) == []
    assert core.tick == 0
    out = command(core, 3, 0, (0.0, 0.0))
    assert core.tick == 1 and core.world.t == DT
    assert leaves(out) == ["sense 0", "sense 1", "sense 2", "sense 3", "truth"]  # no collision
    assert all(s.tick == 1 and s.t == DT for s in senses(out).values())
    truth = Truth.decode(out[-1].payload)
    assert truth.tick == 1 and truth.t == DT
    moved = np.array(truth.poses)[:, :2] - np.array([r.pose for r in CONFIG.robots])[:, :2]
    assert np.all(np.linalg.norm(moved[:3], axis=1) > 0.02) and not moved[3].any()
    np.testing.assert_array_equal(core.world.inputs[3], [0.0, 0.0])


def test_lockstep_rejects_commands_of_other_ticks_robots_and_keys():
    core, _, _, _ = started()
    for rid in IDS:
        command(core, rid, 0)
    assert command(core, 0, 0) == [] and core.rejected.total == 0  # a re-send: silent
    command(core, 0, 5)
    command(core, 1, 1, key_id=2)
    core.on_command(keys.robot_key(FLEET, 0, "cmd"), b"\x01garbage")
    core.on_liveliness(token(2), False)
    command(core, 2, 1)
    assert core.rejected.to_dict() == {"id_mismatch": 1, "not_alive": 1, "undecodable": 1,
                                       "wrong_tick": 1}


def test_lockstep_resends_the_senses_doubling_the_wait():
    core, clock, first, _ = started()
    t0 = clock.now
    command(core, 0, 0)
    out = timer_until(core, clock, t0 + 8.0)  # (lockstep_timeout is 10 s)
    at = sorted({round(t - t0, 9) for t, _ in out})
    assert at == [0.25, 0.75, 1.75, 3.75, 7.75]  # 0.25 s, then twice as long each time ...
    assert RESEND_MAX == 4.0 and core.next_timer() - t0 == pytest.approx(11.75)  # ... at most
    again = [p for t, p in out if round(t - t0, 9) == RESEND_AFTER]
    assert leaves(again) == ["sense 0", "sense 1", "sense 2", "sense 3"]  # no truth again
    assert [p.payload for p in again] == [p.payload for p in first if "sense" in leaf(p)]


def test_lockstep_resend_lists_only_the_members_still_alive():
    core, clock, _, _ = started()
    for rid in (0, 1):
        command(core, rid, 0)
    out = core.on_liveliness(token(3), False)
    assert [e.id for e in events(out, "left")] == [3]
    out = [p for _, p in timer_until(core, clock, clock.now + RESEND_AFTER)]
    sensed = senses(out)
    assert sorted(sensed) == [0, 1, 2]
    assert all(3 not in s.members for s in sensed.values())
    out = command(core, 2, 0)  # robot 3 gone: the tick is complete without it
    assert core.tick == 1 and sorted(senses(out)) == [0, 1, 2]


def test_a_robot_leaving_completes_the_tick_it_was_the_last_missing_of():
    core, _, _, _ = started()
    for rid in (0, 1, 2):
        command(core, rid, 0)
    out = core.on_liveliness(token(3), False)
    assert leaves(out) == ["events:left", "sense 0", "sense 1", "sense 2", "truth"]
    assert core.tick == 1
    np.testing.assert_array_equal(core.world.inputs[3], [0.0, 0.0])


def test_lockstep_slow_ticks_wait_longer_before_resending():
    core, clock, _, _ = started()
    clock.now += 1.0  # the tick took 1 s
    for rid in IDS:
        command(core, rid, 0)
    assert core.next_timer() - clock.now == pytest.approx(2.0)
    clock.now += 10.0
    for rid in IDS:
        command(core, rid, 1)
    assert core.next_timer() - clock.now == pytest.approx(RESEND_MAX)


def silent_member_run(sets=("runtime.lockstep_timeout=1.5",)):
    """Robots 0–2 command tick 0 at once; robot 3's token has nothing behind it."""
    core, clock, _, logged = started("lockstep", *sets)
    t0 = clock.now
    for rid in (0, 1, 2):
        command(core, rid, 0)
    return core, clock, t0, logged


def test_a_token_without_a_robot_is_left_out_after_the_timeout_and_a_listen():
    core, clock, t0, logged = silent_member_run()
    # the give-up is looked at when the resend timer fires: at 0.25, 0.75, 1.75 s
    out = timer_until(core, clock, t0 + 1.7)
    assert not core.listening and core.alive == set(IDS)
    out = timer_until(core, clock, t0 + 1.75)
    assert core.listening and core.next_timer() == pytest.approx(t0 + 1.75 + SHARING_WINDOW)
    assert leaves([p for t, p in out if t == clock.now]) == ["sense 3"]  # the waiting ones
    # robots 0-2 re-send their states; robot 3 shares nothing
    for rid in (0, 1, 2):
        core.on_state(keys.state_key(FLEET, rid, (0, 0)))
    out = [p for _, p in timer_until(core, clock, t0 + 1.75 + SHARING_WINDOW)]
    assert not core.listening
    left_out = events(out, "unresponsive")
    assert [(e.id, e.detail) for e in left_out] == [(3, {"tick": 0, "waited": 1.5})]
    assert core.alive == {0, 1, 2} and core.tick == 1  # then the tick completes without it
    assert leaves(out) == ["events:unresponsive", "sense 0", "sense 1", "sense 2",
                           "sense 0", "sense 1", "sense 2", "truth"]
    assert [Sense.decode(p.payload).tick for p in out[1:7]] == [0, 0, 0, 1, 1, 1]  # a resend,
    assert Sense.decode(out[1].payload).members == (0, 1, 2)                   # then tick 1
    assert any("left out of the run" in line for line in logged)
    # it stays out while its token is up, and may join again once the token went and came
    assert core.on_liveliness(token(3), True) == [] and 3 not in core.alive
    core.on_liveliness(token(3), False)
    out = core.on_liveliness(token(3), True)
    assert [e.id for e in events(out, "joined")] == [3] and 3 in core.alive


def test_a_silent_token_that_shares_its_state_is_waited_for():
    core, clock, t0, _ = silent_member_run()
    timer_until(core, clock, t0 + 1.75)
    assert core.listening
    core.on_state(keys.state_key(FLEET, 3, (0, 0)))
    out = [p for _, p in timer_until(core, clock, t0 + 1.75 + SHARING_WINDOW)]
    assert events(out, "unresponsive") == [] and 3 in core.alive and core.tick == 0
    assert not core.listening


def test_a_robot_that_commanded_before_is_waited_for_however_slow():
    core, clock, _, _ = started("lockstep", "runtime.lockstep_timeout=1.5")
    for rid in IDS:
        command(core, rid, 0)
    t0 = clock.now
    for rid in (0, 1, 2):
        command(core, rid, 1)
    out = timer_until(core, clock, t0 + 30.0)
    assert not core.listening and core.alive == set(IDS)
    assert events([p for _, p in out], "unresponsive") == []
    assert {s.tick for s in senses([p for _, p in out]).values()} == {1}


def test_lockstep_with_no_robot_waits_for_one_then_goes_on_or_ends():
    core, clock, _, _ = started()
    for rid in IDS:
        out = core.on_liveliness(token(rid), False)
    assert leaves(out) == ["events:left"]  # the last one gone completes tick 0, and then
    assert core.tick == 1 and core.next_timer() == clock.now + CONFIG.runtime.join_timeout
    out = core.on_liveliness(token(2), True)  # tick 1 goes on with robot 2 alone
    assert leaves(out) == ["events:joined", "sense 2", "truth"]
    assert senses(out)[2].tick == 1 and senses(out)[2].members == (2,)

    core.on_liveliness(token(2), False)
    out = [p for _, p in timer_until(core, clock, clock.now + CONFIG.runtime.join_timeout)]
    out += tail(core, clock)
    assert core.phase == "ended" and not core.completed
    assert leaves(out) == ["truth", "events:end"]
    assert events(out, "end")[0].detail["completed"] is False


def test_lockstep_ends_with_the_last_truth_and_the_end_event():
    core, clock, _, _ = started("lockstep", "scenario.duration=0.1")  # two ticks
    for tick in (0, 1):
        for rid in IDS:
            out = command(core, rid, tick)
    assert core.phase == "ending" and core.completed and core.tick == 2
    assert leaves(out)[-1:] == ["truth"] and Truth.decode(out[-1].payload).tick == 2
    assert core.next_timer() == pytest.approx(clock.now + TAIL_QUIET)
    out = tail(core, clock)
    assert leaves(out) == ["events:end"] and core.phase == "ended"
    end = events(out, "end")[0]
    assert end.detail == {"ticks": 2, "completed": True, "rejected": {}}
    assert command(core, 0, 2) == [] and core.on_timer() == []  # nothing after the end


def test_the_end_counts_the_tail_of_a_flood():
    """What is refused after the last tick still counts: the end event waits until
    TAIL_QUIET s pass with no refusal, or TAIL_MOST s after the last tick."""
    core, clock, _, _ = started("lockstep", "scenario.duration=0.05")  # one tick
    for rid in IDS:
        command(core, rid, 0)
    assert core.phase == "ending"
    finished = clock.now
    assert command(core, 1, 1, key_id=2) == []  # refused (id_mismatch) ...
    assert command(core, 1, 0) == []  # ... a genuine re-send of the last tick is not
    assert tail(core, clock) == [] and core.phase == "ending"  # a refusal: wait again
    assert core.next_timer() == pytest.approx(finished + 2 * TAIL_QUIET)
    out = tail(core, clock)
    assert events(out, "end")[0].detail["rejected"] == {"id_mismatch": 1}
    # a flood that never stops: the end comes TAIL_MOST s after the last tick all the same
    core, clock, _, _ = started("lockstep", "scenario.duration=0.05")
    for rid in IDS:
        command(core, rid, 0)
    finished, out = clock.now, []
    while not out:
        core.on_command(keys.robot_key(FLEET, 0, "cmd"), b"\xc1")
        out = tail(core, clock)
    assert clock.now - finished == pytest.approx(TAIL_MOST)
    assert events(out, "end")[0].detail["rejected"]["undecodable"] > 1


def test_stop_ends_the_run_where_it_is():
    core, _, _, _ = started()
    out = core.stop()
    assert leaves(out) == ["truth", "events:end"] and core.phase == "ended"
    assert events(out)[0].detail["completed"] is False and events(out)[0].detail["ticks"] == 0
    core, _, _ = world_of()
    join(core, 0)
    out = core.stop()  # a fleet still joining starts with those up, and ends
    assert leaves(out) == ["obstacles", "events:joined", "events:start", "sense 0", "truth",
                           "truth", "events:end"]


def test_impairs_are_events_and_bad_ones_are_counted():
    core, _, _, _ = started()
    good = Impair({"loss": 0.1}, [[1, 2]]).encode()
    out = core.on_impair(good)
    assert [(e.kind, e.detail) for e in events(out)] == [
        ("impair", {"links": [[1, 2]], "change": {"loss": 0.1}})]
    assert core.on_impair(Impair({"loss": 7.0}).encode()) == []
    assert core.on_impair(b"\x00") == []
    assert core.rejected.counts["bad_impair"] == 1 and core.rejected.total == 2


# -- the lockstep world with four robot cores: the batch run -------------------------------
@pytest.mark.parametrize("links", [(), ("links.loss=0.2", 'links.delay="100ms"',
                                         'links.jitter="20ms"')], ids=["perfect", "impaired"])
def test_lockstep_world_and_robot_cores_in_process_equal_the_batch_run(tmp_path, links):
    """WorldCore and four RobotCores exchanging their messages through one queue for all,
    in the order a router delivers them, compute exactly the batch run's truth: the
    vectorised fleet's over perfect links; over impaired ones (delays in simulated time)
    the cores' on the batch's bus, where each core takes its own inbox in turn: how the
    deliveries from different senders interleave does not change a lockstep run."""
    cfg = config("scenario.duration=3", *links)
    clock = FakeClock()
    world = WorldCore(cfg, "lockstep", clock)
    robots = {rid: RobotCore(cfg, rid, clock) for rid in cfg.ids}
    for robot in robots.values():
        robot.on_world(True)
    truths: list[Truth] = []
    queue: list[Put] = []
    for rid in cfg.ids:
        queue += world.on_liveliness(token(rid), True)
    while queue:
        put = queue.pop(0)
        if put.key == TRUTH:
            truths.append(Truth.decode(put.payload))
            continue
        parsed = keys.parse_robot_key(put.key)
        if parsed is None:
            continue
        rid, kind = parsed
        if kind == "cmd":
            queue += world.on_command(put.key, put.payload)
            continue
        if kind == "sense":
            outs = [(rid, out) for out in robots[rid].on_sense(put.payload)]
        else:  # a state, to every robot listening to its cell
            cell = (int(put.key.split("/")[-2]), int(put.key.split("/")[-1]))
            outs = [(other.id, out) for other in robots.values() if cell in other.cells
                    for out in other.on_state(put.payload, cell, rid)]
        for by, out in outs:
            if out.leaf == "state":
                assert out.cell is not None
                queue.append(Put(keys.state_key(cfg.scenario.name, by, out.cell), out.payload))
            elif out.leaf == "cmd":
                queue.append(Put(keys.robot_key(cfg.scenario.name, by, "cmd"), out.payload))
    assert world.phase == "ending" and world.completed
    batch = read_run_log(run_batch(cfg, tmp_path / "batch.mcap").path)
    poses = np.array([t.poses for t in truths])
    assert [t.tick for t in truths] == list(batch.ticks)
    gap = np.abs(poses[..., :2] - batch.poses[..., :2]).max()
    assert gap <= 1e-9, gap


# -- real time ----------------------------------------------------------------------------
@pytest.mark.parametrize(("sets", "phases"), [
    ((), [0, 0.25, 0.5, 0.75]),
    (("runtime.phase_groups=2",), [0, 0.5, 0, 0.5]),
    (('runtime.sense_phase="staggered"',), [0, 0.25, 0.5, 0.75]),
    (('runtime.sense_phase="together"',), [0, 0, 0, 0]),
])
def test_sense_phases(sets, phases):
    got = sense_phases(config(*sets))
    np.testing.assert_allclose([got[rid] for rid in IDS], [p * DT for p in phases])


def realtime_run(*sets: str, seconds: float = 1.0, commanding=(0, 1, 2, 3), latency=0.004,
                 pause: tuple[float, float] | None = None):
    """A real-time run on the fake clock; every robot in `commanding` commands `latency`
    after each of its senses; the world stopped from pause[0] to pause[1] s, if given.
    (time, put) of everything the world published."""
    core, clock, first, _ = started("realtime", f"scenario.duration={seconds:g}", *sets)
    t0 = clock.now
    log = [(clock.now, p) for p in first]
    pending: list[tuple[float, Sense]] = []
    while core.phase in ("running", "ending"):
        at = min([core.next_timer(), *(t for t, _ in pending)])
        clock.now = max(clock.now, at)
        if pause is not None and clock.now >= t0 + pause[0]:
            clock.now, pause = max(clock.now, t0 + pause[1]), None
        for when, s in [x for x in pending if x[0] <= clock.now]:
            pending.remove((when, s))
            log += [(clock.now, p) for p in command(core, s.id, s.tick)]
        if clock.now >= core.next_timer():
            outs = core.on_timer()
            log += [(clock.now, p) for p in outs]
            pending += [(clock.now + latency, s) for s in senses(outs).values()
                        if s.id in commanding]
    return core, clock, t0, log


def test_realtime_senses_each_robot_at_its_phase_every_period():
    core, _, t0, log = realtime_run("runtime.phase_groups=2")
    sensed = [(t, Sense.decode(p.payload)) for t, p in log if p.key.endswith("/sense")]
    assert len(sensed) == 4 * CONFIG.control.rate
    for t, s in sensed:
        assert s.clock == "realtime" and s.members == ()
        assert t - t0 == pytest.approx(s.tick * DT + (s.id % 2) * DT / 2)
    truth_at = [t for t, p in log if p.key == TRUTH]
    assert np.allclose(np.diff(truth_at[:-1]), DT)  # each at its tick's start, the last at end


def test_realtime_truth_comes_before_the_tick_senses_and_physics_at_world_rate():
    core, _, t0, log = realtime_run(seconds=0.2)
    names = leaves([p for _, p in log])
    first_tick = names[names.index("events:start") + 1:names.index("sense 3") + 1]
    assert first_tick == ["truth", "sense 0", "sense 1", "sense 2", "sense 3"]
    assert core.world.t == pytest.approx(0.2) and core.tick == 4
    end = events([p for _, p in log], "end")[0].detail
    assert end["commands_expected"] == 16 and end["missed_periods"] == 0
    assert end["skipped_ticks"] == 0 and end["latency"]["count"] == 16
    assert end["latency"]["p50"] == pytest.approx(0.004)


def test_latencies_keep_bounded_bins_and_numpy_percentiles_within_one_percent():
    # a 30-minute 16-robot run's 576,000 latencies once grew the world by ~18 MiB as a list
    samples = np.random.default_rng(1).lognormal(math.log(0.01), 1.0, 100_000)
    lat = Latencies()
    for s in samples:
        lat.add(float(s))
    assert len(lat.bins) < 1_000 and lat.count == samples.size and lat.max == samples.max()
    for q in (50, 99):
        assert lat.percentile(q) == pytest.approx(np.percentile(samples, q), rel=0.01)
    few = Latencies()
    for s in (0.003, 0.5, 0.01):
        few.add(s)
    assert few.percentile(99) == pytest.approx(np.percentile([0.003, 0.5, 0.01], 99))


def test_realtime_commands_are_held_as_they_come():
    core, clock, _, _ = started("realtime")
    command(core, 2, 0, (0.3, -0.2))
    np.testing.assert_array_equal(core.world.inputs[core.world.index(2)], [0.3, -0.2])
    assert core.rejected.total == 0


def test_a_late_world_skips_whole_ticks_and_the_physics_goes_on():
    # paused from 0.51 s to 1.12 s: tick 10 (begun) goes on late, ticks 11-21 are a whole
    # period late (the world is past their end at their start), tick 22 is on time again
    core, _, t0, log = realtime_run(seconds=2.0, pause=(0.51, 1.12))
    assert core.phase == "ended" and core.completed and core.tick == 40
    assert core.world.t == pytest.approx(2.0)  # the physics went on through the pause
    sensed = sorted({Sense.decode(p.payload).tick for _, p in log if p.key.endswith("/sense")})
    assert sensed == [*range(0, 11), *range(22, 40)]
    truths = [Truth.decode(p.payload).tick for _, p in log if p.key == TRUTH]
    assert truths == list(range(41))  # every tick's, and the last
    end = events([p for _, p in log], "end")[0].detail
    assert end["skipped_ticks"] == 11
    assert end["commands_expected"] == 4 * 40
    assert end["missed_periods"] == 4 * 11  # each skipped sense is a missed period


def test_the_watchdog_stops_a_silent_robot_once_and_a_command_revives_it():
    core, clock, t0, log = realtime_run(seconds=1.0, commanding=(0, 1, 3))
    dogs = [(t - t0, Event.decode(p.payload)) for t, p in log if leaf(p) == "events:watchdog"]
    assert [(e.id, e.detail) for _, e in dogs] == [(2, {"silence": CONFIG.runtime.watchdog})]
    # silent since it joined (at 0): stopped at the first physics step after 0.5 s
    assert dogs[0][0] == pytest.approx(0.51) and dogs[0][1].t == pytest.approx(0.50)
    np.testing.assert_array_equal(core.world.inputs[2], [0.0, 0.0])
    end = events([p for _, p in log], "end")[0].detail
    assert end["missed_periods"] == 20  # robot 2's: a sense each period, no command


def test_a_watchdog_stop_ends_with_a_command_and_may_come_again():
    core, clock, _, _ = started("realtime", "scenario.duration=5")
    t0 = clock.now
    for rid in IDS:
        command(core, rid, 0)
    out = timer_until(core, clock, t0 + 1.0)
    assert sorted(e.id for e in events([p for _, p in out], "watchdog")) == list(IDS)
    command(core, 1, core.tick)
    out = timer_until(core, clock, t0 + 1.3)
    assert events([p for _, p in out], "watchdog") == []
    out = timer_until(core, clock, t0 + 2.0)
    assert [e.id for e in events([p for _, p in out], "watchdog")] == [1]


def test_a_robot_that_left_is_not_sensed_in_real_time():
    core, clock, _, _ = started("realtime")
    core.on_liveliness(token(1), False)
    out = timer_until(core, clock, clock.now + 0.5)
    assert 1 not in senses([p for _, p in out]) and len(senses([p for _, p in out])) == 3
    assert math.isfinite(core.next_timer())

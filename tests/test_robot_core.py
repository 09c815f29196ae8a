"""The robot as a pure state machine (no Zenoh): both clocks' rules, in-process and fast."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fleet import FIG5, FakeClock
from hypothesis import given, settings
from hypothesis import strategies as st

from zformation.agent.robot import NeighbourView, PushCache, RobotController
from zformation.config import load_config
from zformation.control.unicycle import offset_point
from zformation.cores.robot_core import (
    RESEND_AFTER,
    RESEND_MAX,
    Ask,
    Lockstep,
    Offer,
    Out,
    RealTime,
    Resend,
    RobotCore,
    Tick,
)
from zformation.net import cells, keys
from zformation.net.messages import Command, Event, Impair, LinkReport, Sense, State

CONFIG = load_config(FIG5)
SIDE = CONFIG.runtime.cell_side(CONFIG.control.interaction_range)
OFFSET = CONFIG.control.offset


def pose_of(rid: int) -> tuple[float, float, float]:
    return next(r.pose for r in CONFIG.robots if r.id == rid)


def sense(rid: int, tick: int, clock: str = "lockstep", members=(0, 1, 2, 3), pose=None):
    return Sense(rid, tick, tick / CONFIG.control.rate, pose or pose_of(rid), (), clock,
                 tuple(members) if clock == "lockstep" else ()).encode()


def state(rid: int, tick: int, pose=None, stamp: float = 0.0) -> tuple[bytes, cells.Cell]:
    pose = pose or pose_of(rid if rid in CONFIG.ids else 0)
    payload = State(rid, tick, tick / CONFIG.control.rate, tick + 1, pose, (), (0.0, 0.0),
                    stamp).encode()
    return payload, cells.pose_cell(pose, OFFSET, SIDE)


def core_of(rid: int = 0, clock: FakeClock | None = None) -> RobotCore:
    core = RobotCore(CONFIG, rid, clock or FakeClock())
    core.on_world(True)
    return core


def leaves(outs) -> list[str]:
    return [o.leaf for o in outs]


# -- cells ------------------------------------------------------------------------------------
@settings(max_examples=300, deadline=None)
@given(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(0, 2 * math.pi),
       st.floats(0, 2 * math.pi), st.floats(0, 0.999), st.floats(1.0, 20.0))
def test_a_window_hears_every_robot_within_c(x, y, heading, theta, frac, side):
    """‖p_j − p_i‖ < c ≤ s puts j's cell in i's 3 × 3 window (eq. 1 is always heard)."""
    c = side  # the smallest side allowed
    xj, yj = x + frac * c * math.cos(heading), y + frac * c * math.sin(heading)
    assert cells.hears(cells.cell_of(x, y, side), cells.cell_of(xj, yj, side))
    assert cells.cell_of(xj, yj, side) in cells.window(cells.cell_of(x, y, side))


@settings(max_examples=200, deadline=None)
@given(st.floats(-100, 100), st.floats(-100, 100), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5))
def test_subscription_covers_next_ticks_window(x, y, dx, dy):
    """A move shorter than the margin stays inside the cells already subscribed."""
    now = cells.subscription(x, y, 5.0, 0.5)
    assert cells.window(cells.cell_of(x + dx, y + dy, 5.0)) <= now


def test_state_keys_carry_the_cell_and_parse_back():
    key = keys.state_key("f", 3, (-2, 7))
    assert key == "zf/f/robot/3/state/-2/7"
    assert keys.parse_robot_key(key) == (3, "state")
    assert keys.parse_alive("zf/f/alive/robot/12") == ("robot", 12)
    assert keys.parse_alive("zf/f/alive/world") == ("world", None)
    assert keys.parse_alive("zf/f/alive/robot/x") is None


# -- lockstep ---------------------------------------------------------------------------------
def test_lockstep_waits_for_every_member_the_world_lists_even_without_their_tokens():
    """The world's member list is the only truth: a robot that has seen no token of its
    neighbours (the order a flood of messages once produced) still waits for them."""
    core = core_of(0)
    outs = core.on_sense(sense(0, 0))
    assert leaves(outs) == ["state"]  # no command yet: states of 1, 2, 3 missing
    for rid in (1, 2):
        assert core.on_state(*state(rid, 0)) == []
    outs = core.on_state(*state(3, 0))
    assert leaves(outs) == ["cmd"]
    cmd = Command.decode(outs[0].payload)
    ref = RobotController(0, CONFIG)
    views = [NeighbourView(j, pose_of(j), ()) for j in (1, 2, 3)]
    expected = ref.step(np.array(pose_of(0)), (), views, 0.0)
    assert cmd.tick == 0 and np.allclose(cmd.cmd, expected, atol=1e-12)


def test_lockstep_uses_only_this_ticks_members_and_states_of_its_window():
    core = core_of(0)
    far = (pose_of(1)[0] + 3 * SIDE, pose_of(1)[1], 0.0)
    core.on_sense(sense(0, 0, members=(0, 2)))
    core.on_state(*state(1, 0, pose=far))  # not a member, and out of the window
    outs = core.on_state(*state(2, 0))
    assert leaves(outs) == ["cmd"]
    assert sorted(core.receiver.latest) == [2]


def test_lockstep_keeps_early_states_for_their_tick():
    core = core_of(0)
    core.on_sense(sense(0, 0, members=(0, 1)))
    core.on_state(*state(1, 1))  # tick 1 before our tick-0 command
    assert "cmd" in leaves(core.on_state(*state(1, 0)))
    outs = core.on_sense(sense(0, 1, members=(0, 1)))
    assert leaves(outs) == ["state", "cmd"]  # the early state was already there


def test_lockstep_takes_the_states_that_came_before_its_first_sense():
    """Joining a running world: each robot's newest ticks wait for the sense, which uses
    those of its tick at once and keeps the later ones for theirs."""
    core = core_of(0)
    for tick in range(6):
        core.on_state(*state(1, tick))
    core.on_state(*state(2, 4))
    core.on_state(*state(2, 4))  # a re-send
    assert leaves(core.on_sense(sense(0, 4, members=(0, 1, 2)))) == ["state", "cmd"]
    assert leaves(core.on_sense(sense(0, 5, members=(0, 1)))) == ["state", "cmd"]
    assert core.counts.rejected.total == 0


def test_lockstep_uses_a_listed_robots_state_after_its_token_went():
    """The world's member list, not the tokens, says whose states the command uses."""
    core = core_of(0)
    core.on_sense(sense(0, 0, members=(0, 1, 2)))
    core.on_state(*state(1, 0))
    core.on_peer(1, False)  # robot 1 left after sharing its state of tick 0
    cmd = Command.decode(core.on_state(*state(2, 0))[0].payload)
    views = [NeighbourView(j, pose_of(j), ()) for j in (1, 2)]
    expected = RobotController(0, CONFIG).step(np.array(pose_of(0)), (), views, 0.0)
    assert np.allclose(cmd.cmd, expected, atol=1e-12)


def test_lockstep_rejects_what_a_world_cannot_send():
    core = core_of(0)
    core.on_sense(sense(0, 0, members=(0,)))
    assert core.tick is not None and core.tick.cmd is not None
    core.on_sense(sense(0, 5))
    core.on_sense(sense(1, 1))
    core.on_state(*state(1, 9))
    core.on_state(state(1, 0)[0], (9, 9))  # published in a cell its pose is not in
    core.on_state(*state(7, 0))
    core.on_state(b"\x93garbage", (0, 0))
    core.on_state(*state(1, 0), sender=2)  # robot 1's state on robot 2's key
    assert core.counts.rejected.to_dict() == {"future_tick": 2, "id_mismatch": 2, "wrong_cell": 1,
                                       "unknown_robot": 1, "undecodable": 1}


def test_lockstep_repeated_sense_resends_state_and_command_with_new_members():
    core = core_of(0)
    core.on_sense(sense(0, 0, members=(0, 1)))
    assert core.tick is not None and core.tick.cmd is None
    outs = core.on_sense(sense(0, 0, members=(0,)))  # robot 1 gone: the world says so
    assert leaves(outs) == ["state", "cmd"]
    assert leaves(core.on_sense(sense(0, 0, members=(0,)))) == ["state", "cmd"]


def test_lockstep_resends_its_state_while_it_waits():
    clock = FakeClock()
    core = core_of(0, clock)
    assert core.next_timer() == math.inf  # nothing to wait for before a sense
    core.on_sense(sense(0, 0))
    assert core.next_timer() == pytest.approx(clock.now + RESEND_AFTER)
    assert core.on_timer() == []
    clock.now += RESEND_AFTER + 1e-3
    assert leaves(core.on_timer()) == ["state"]
    assert core.next_timer() == pytest.approx(clock.now + 2 * RESEND_AFTER)
    assert core.on_timer() == []
    clock.now += RESEND_AFTER + 1e-3  # the wait has doubled: a slow tick is not a loss
    assert core.on_timer() == []
    clock.now += RESEND_AFTER
    assert leaves(core.on_timer()) == ["state"]
    for rid in (1, 2, 3):
        core.on_state(*state(rid, 0))
    assert core.tick is not None and core.tick.cmd is not None  # done waiting
    assert core.next_timer() == math.inf


def test_state_cell_follows_the_offset_point_and_subscription_its_window():
    core = core_of(0)
    pose = (12.3, -4.1, 0.5)
    outs = core.on_sense(sense(0, 0, members=(0,), pose=pose))
    assert outs[0].cell == cells.pose_cell(pose, OFFSET, SIDE)
    assert cells.window(outs[0].cell) <= core.cells


def test_end_event_sends_a_final_link_report():
    core = core_of(0)
    core.on_sense(sense(0, 0, members=(0,)))
    core.on_state(b"junk", (0, 0))
    outs = core.on_event(Event(0.05, "end").encode())
    assert core.done and leaves(outs) == ["links"]
    assert LinkReport.decode(outs[0].payload).rejected == {"undecodable": 1}


# -- real time --------------------------------------------------------------------------------
def test_realtime_commands_at_once_with_what_came_and_forgets_a_robot_that_left():
    clock = FakeClock()
    core = core_of(0, clock)
    core.on_sense(sense(0, 0, "realtime"))
    assert core.coalesce  # perfect links: states may wait in rings
    core.on_states([(*state(1, 0, stamp=clock.wall()), 1), (*state(2, 0, stamp=clock.wall()), 2)])
    clock.now += 0.05
    outs = core.on_sense(sense(0, 1, "realtime"))
    assert leaves(outs) == ["state", "cmd"]
    assert sorted(core.receiver.latest) == [1, 2]
    core.on_peer(2, False)
    assert sorted(core.receiver.latest) == [1]


def test_realtime_rejects_old_and_far_future_senses():
    clock = FakeClock()
    core = core_of(0, clock)
    core.on_sense(sense(0, 10, "realtime"))
    core.on_sense(sense(0, 9, "realtime"))
    core.on_sense(sense(0, 40, "realtime"))
    assert core.counts.rejected.to_dict() == {"old_tick": 1, "future_tick": 1}
    clock.now += 1.0  # 20 periods later: tick 30 is due
    assert "cmd" in leaves(core.on_sense(sense(0, 30, "realtime")))


def recording_core(clock: FakeClock) -> tuple[RobotCore, list[tuple[str, dict]]]:
    """A core whose status events (what `zformation robot --json` prints) are kept."""
    events: list[tuple[str, dict]] = []
    core = RobotCore(CONFIG, 0, clock, emit=lambda event, **fields: events.append((event,
                                                                                   fields)))
    return core, events


def test_realtime_says_when_the_world_goes_silent_and_comes_back():
    clock = FakeClock()
    core, events = recording_core(clock)
    core.on_world(True)
    core.on_sense(sense(0, 0, "realtime"))
    assert core.next_timer() == pytest.approx(clock.now + CONFIG.runtime.world_timeout)
    clock.now += CONFIG.runtime.world_timeout + 0.1
    core.on_timer()
    assert core.next_timer() == math.inf  # silent: the next sense wakes the node
    clock.now += 0.05
    core.on_sense(sense(0, 23, "realtime"))
    core.on_timer()
    timeout = CONFIG.runtime.world_timeout
    assert events[1:] == [("senses", {"silent": True, "timeout": timeout}),
                          ("senses", {"silent": False, "timeout": timeout})]


def test_world_and_link_changes_are_status_events():
    core, events = recording_core(FakeClock())
    core.on_world(True)
    core.on_impair(Impair({"loss": "100%"}).encode())  # every link
    core.on_impair(Impair({"delay": "50ms"}, [[1, 0], [2, 3]]).encode())  # 1 -> 0 is ours
    core.on_impair(Impair({"delay": "50ms"}, [[2, 3]]).encode())  # not ours: no event
    core.on_impair(Impair({"loss": 1.5}).encode())  # rejected: no event
    core.on_world(False)
    assert events == [("world", {"alive": True}),
                      ("impair", {"links": None, "change": {"loss": "100%"}}),
                      ("impair", {"links": [1], "change": {"delay": "50ms"}}),
                      ("world", {"alive": False})]
    assert core.counts.rejected.to_dict() == {"bad_impair": 1}


@pytest.mark.parametrize("clock_kind", ["lockstep", "realtime"])
def test_no_command_without_a_world(clock_kind):
    core = RobotCore(CONFIG, 0, FakeClock())
    assert leaves(core.on_sense(sense(0, 0, clock_kind, members=(0,)))) == ["state"]


def test_realtime_uses_the_states_that_came_before_its_first_sense():
    """A state before the first sense does not choose the clock: the sense does, and the
    states that came meanwhile are the neighbours of its command."""
    clock = FakeClock()
    core = core_of(0, clock)
    for rid in (1, 2):
        assert core.on_state(*state(rid, 0, stamp=clock.wall()), rid) == []
    outs = core.on_sense(sense(0, 0, "realtime"))
    assert leaves(outs) == ["state", "cmd"]
    assert sorted(core.receiver.latest) == [1, 2]
    ref = RobotController(0, CONFIG)
    views = [NeighbourView(j, pose_of(j), (), (0.0, 0.0), 0.0) for j in (1, 2)]
    expected = ref.step(np.array(pose_of(0)), (), views, 0.0)
    assert np.allclose(Command.decode(outs[1].payload).cmd, expected, atol=1e-12)


def test_a_sense_of_another_clock_does_not_flip_the_policy():
    """One world, one clock: its first sense chooses the rules until the world goes."""
    core = core_of(0)
    core.on_sense(sense(0, 0, members=(0, 1)))
    assert core.on_sense(sense(0, 1, "realtime")) == []
    assert core.counts.rejected.to_dict() == {"wrong_clock": 1}
    assert leaves(core.on_state(*state(1, 0))) == ["cmd"]  # still lockstep: it waited for 1
    core.on_world(False)
    core.on_world(True)
    assert leaves(core.on_sense(sense(0, 0, "realtime"))) == ["state", "cmd"]  # a new world


# -- the policies' rules ----------------------------------------------------------------------
def tick_of(rid: int, k: int, clock: str = "lockstep", members=(0, 1, 2, 3)) -> Tick:
    """The tick a core would be in at its sense `k`."""
    s = Sense.decode(sense(rid, k, clock, members))
    cell = cells.pose_cell(s.pose, OFFSET, SIDE)
    return Tick(s, cell, Out("state", State(rid, k, s.t, k + 1, s.pose, s.obstacles), cell),
                k + 1)


def test_lockstep_offers_its_windows_states_at_their_t_and_asks_once_all_members_are_in():
    policy = Lockstep(FakeClock())
    tick = tick_of(0, 3, members=(0, 1, 2))
    assert policy.start(tick) == []
    far, far_cell = state(1, 3, pose=(pose_of(1)[0] + 3 * SIDE, pose_of(1)[1], 0.0))
    assert policy.take_state(State.decode(far), far, far_cell, tick, 0.0) == []  # arrived
    assert policy.ask(tick) is None  # robot 2's state is missing
    near, near_cell = state(2, 3)
    s = State.decode(near)
    assert policy.take_state(s, near, near_cell, tick, 123.0) == [Offer(s, near, s.t)]
    assert policy.take_state(s, near, near_cell, tick, 123.0) is None  # a re-send
    assert policy.ask(tick) == Ask(s.t, s.t, frozenset({1, 2}), None)


def test_lockstep_waits_before_a_resend_twice_as_long_as_its_last_tick_took():
    clock = FakeClock()
    policy = Lockstep(clock)
    policy.start(tick_of(0, 0))
    clock.now += 0.4  # a slow tick
    tick = tick_of(0, 1)
    policy.start(tick)
    assert policy.next_timer(tick, True) == pytest.approx(clock.now + 0.8)
    clock.now += 0.81
    assert isinstance(policy.timer(tick, True), Resend)
    assert policy.next_timer(tick, True) == pytest.approx(clock.now + 1.6)
    clock.now += 10.0
    tick = tick_of(0, 2)
    policy.start(tick)
    assert policy.next_timer(tick, True) == pytest.approx(clock.now + RESEND_MAX)
    done = tick._replace(cmd=Out("cmd", Command(0, 2, tick.sense.t, (0.0, 0.0))))
    assert policy.next_timer(done, True) == math.inf
    clock.now += RESEND_MAX
    assert policy.timer(done, True) is None


def test_realtime_offers_a_state_as_it_came_and_asks_for_all_aged_at_the_wall_clock():
    clock = FakeClock()
    policy = RealTime(clock, CONFIG.control.rate, CONFIG.runtime.world_timeout)
    tick = tick_of(0, 5, "realtime")
    payload, cell = state(1, 4)
    s = State.decode(payload)
    assert policy.take_state(s, payload, cell, tick, 42.0) == [Offer(s, payload, 42.0)]
    assert policy.ask(tick) == Ask(clock.now, tick.sense.t, None, clock.wall())


@pytest.mark.parametrize("clock_kind", ["lockstep", "realtime"])
def test_what_a_robot_decodes_skips_and_coalesces_is_its_clocks(clock_kind):
    """Real time: the newest of the senses that came together, states only from its
    window, and in rings over perfect links; lockstep: every sense and every state."""
    realtime = clock_kind == "realtime"
    core = core_of(0)
    assert core.skip_stale(3) == 0 and not core.coalesce  # no clock before the first sense
    core.on_sense(sense(0, 0, clock_kind))
    assert core.tick is not None
    assert core.skip_stale(3) == (2 if realtime else 0) and core.skip_stale(0) == 0
    assert core.counts.stale_senses == (2 if realtime else 0)
    far = (core.tick.cell[0] + 2, core.tick.cell[1])  # listened to, ahead of need
    core.on_state(b"junk", far)
    core.on_state(b"junk", core.tick.cell)
    assert core.counts.delivered == 2
    assert core.counts.rejected.total == (1 if realtime else 2)  # the far one not decoded
    assert core.coalesce == realtime
    core.on_impair(Impair({"delay": "50ms"}).encode())
    assert not core.coalesce  # the links' queue takes every state


def test_realtime_takes_a_world_that_skipped_ahead_at_its_second_sense_beyond_reach():
    clock = FakeClock()
    core = core_of(0, clock)
    core.on_sense(sense(0, 0, "realtime"))
    clock.now += 0.05
    assert core.on_sense(sense(0, 10, "realtime")) == []  # ten ticks in one period
    clock.now += 0.05
    assert "cmd" in leaves(core.on_sense(sense(0, 11, "realtime")))  # the world is there
    clock.now += 0.05
    assert "cmd" in leaves(core.on_sense(sense(0, 12, "realtime")))  # reach from 11 on
    assert core.counts.rejected.to_dict() == {"future_tick": 1}


def test_realtime_ages_a_state_from_its_senders_stamp():
    """An old stamp is an old state, whatever its t: past neighbour_timeout it is not used."""
    clock = FakeClock()
    core = core_of(0, clock)
    core.on_sense(sense(0, 0, "realtime"))
    timeout = CONFIG.runtime.neighbour_timeout
    core.on_state(*state(1, 0, stamp=clock.wall() - timeout - 0.5), 1)
    core.on_state(*state(2, 0, stamp=clock.wall() - 0.2), 2)
    clock.now += 0.05
    core.on_sense(sense(0, 1, "realtime"))
    links = core.receiver.diagnostics()
    assert links["1"]["used"] == 0
    assert links["2"]["used"] == 1 and links["2"]["age_mean"] == pytest.approx(0.25)


def test_realtime_delays_a_state_held_before_the_first_sense_from_when_it_came():
    clock = FakeClock()
    core = RobotCore(load_config(FIG5, ['links.delay="50ms"']), 0, clock)
    core.on_world(True)
    core.on_state(*state(1, 0, stamp=clock.wall()), 1)
    clock.now += 0.03
    core.on_sense(sense(0, 0, "realtime"))
    assert core.receiver.latest == {}  # due 50 ms after it came: in 20 ms
    clock.now += 0.03
    core.on_sense(sense(0, 1, "realtime"))
    assert sorted(core.receiver.latest) == [1]


def test_robots_sharing_a_push_cache_command_as_with_their_own():
    """A batch's robots share the obstacle pushes of the states they hear: the same
    commands, bit for bit, as each computing every push itself."""
    config = load_config(FIG5)
    shared = PushCache(config)
    alone = {rid: RobotController(rid, config) for rid in config.ids}
    together = {rid: RobotController(rid, config, shared) for rid in config.ids}
    rng = np.random.default_rng(5)
    obstacles = config.obstacles  # one circle at (3.8, -1.8), d′ = 1.5 m: poses around it
    pushed = 0
    for k in range(40):
        poses = {rid: (float(x), float(y), float(th)) for rid, (x, y, th) in zip(
            config.ids, rng.uniform([1.0, -4.5, -3.0], [6.5, 1.0, 3.0], (len(config.ids), 3)),
            strict=True)}
        for rid in config.ids:
            views = [NeighbourView(j, poses[j], obstacles, (0.1, 0.0), 0.05)
                     for j in config.ids if j != rid]
            np.testing.assert_array_equal(
                together[rid].step(poses[rid], obstacles, views, k * 0.05),
                alone[rid].step(poses[rid], obstacles, views, k * 0.05))
        p = offset_point(np.array(list(poses.values())), config.control.offset)
        pushed += int(np.any(shared.push(p, obstacles) != 0.0))
    assert pushed > 20

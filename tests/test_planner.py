"""The planner (beyond the paper): configs/planner_*.toml without and with it, its geometry,
its agreement across robots, and kind = "none" leaving the paper's runs as they were."""

from __future__ import annotations

import importlib.util
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
import shapely
from conftest import NO_VIEWER
from fleet import net_set, zf

from zformation.agent.paths import grown, shortest_path
from zformation.agent.planner import initial_plan
from zformation.agent.robot import NeighbourView, RobotController
from zformation.analysis.metrics import compute_metrics
from zformation.config import load_config, parse_config
from zformation.control.geometry import Circle, Polygon, Segment
from zformation.errors import ConfigError
from zformation.net.messages import MessageError, pack
from zformation.net.plan_message import PlanMessage
from zformation.runlog import read_run_log
from zformation.sim.batch import run_batch

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
PASSABLE = ("planner_fig5", "planner_dead_ahead", "planner_u_trap", "planner_unknown_u")
GOAL_TOL = 0.3  # m: the "goal within 0.3 m"
STALL = 1.0  # m: "without the planner, the known stalls (metres)"

_spec = importlib.util.spec_from_file_location("bench_planner", ROOT / "bench/bench_planner.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def plans_of(log) -> list[PlanMessage]:
    return [PlanMessage.decode(data) for _, items in log.topic("/world/plan") for _, data in items]


# --- the scenarios, without and with the planner ---------------------------------------------


# Each case is a full run of 80-120 s of simulated time (2-4 s here); the quick suite keeps
# one of each kind and `-m slow` runs the others. Without the planner, planner_fig5 shows the
# law alone stopping short of an obstacle on its way; unknown_u without the planner is
# u_trap's run (`known` only changes the planner's map: the first 90 s are equal to the bit),
# and test_unknown_obstacle_is_passed... shows the U trapping a fleet that does not replan.
# With the planner, planner_fig5 and unknown_u (planned round the U once it is on the map:
# test_unknown_obstacle_is_passed...) stay quick.
SLOW = pytest.mark.slow
WITHOUT = [pytest.param(n, marks=SLOW) if n != "planner_fig5" else n for n in PASSABLE]
WITH = [pytest.param(n, marks=SLOW) if n in ("planner_dead_ahead", "planner_u_trap") else n
        for n in PASSABLE]


@pytest.mark.parametrize("name", WITHOUT)
def test_without_the_planner_the_fleet_stalls_metres_short(run, name):
    """Measured: planner_fig5 6.49 m, dead_ahead 10.18 m, u_trap and unknown_u 8.43 m."""
    _, _, m = run(name, "planner.kind=none")
    assert m.barycenter_error > STALL
    assert m.time_to_goal is None
    assert m.plans is None


@pytest.mark.parametrize("name", WITH)
def test_with_the_planner_the_fleet_reaches_the_goal_without_collision(run, name):
    """Measured: barycentre error 0.20 m everywhere (the centres sit l = 0.2 m behind the
    offset points at the goal); min clearance 0.79-0.88 m; shape distortion 0.08-0.25 m."""
    config, log, m = run(name)
    assert m.barycenter_error < GOAL_TOL
    assert m.time_to_goal is not None and m.time_to_goal < config.scenario.duration
    assert m.collisions == 0 and m.min_obstacle_clearance > 0.0
    assert m.shape_distortion < 0.5
    first = plans_of(log)[0]
    assert first.cause == "start" and first.reachable
    np.testing.assert_allclose(first.points[-1], config.control.goal)


def test_unknown_obstacle_is_passed_after_a_replan_that_puts_it_on_the_map(run):
    config, log, m = run("planner_unknown_u")
    assert config.known_obstacles == ()
    first, *later = plans_of(log)
    assert first.obstacles == () and len(first.points) == 2  # straight at the hidden U
    assert [p.cause for p in later] == ["replan"]
    assert later[0].obstacles == config.obstacles and len(later[0].points) > 2
    assert later[0].t > config.planner.stall_time
    assert m.barycenter_error < GOAL_TOL


@pytest.mark.slow
def test_without_a_replan_the_unknown_u_holds_the_fleet(run):
    """A stall time longer than the run: the first plan leads into the U and the fleet stays
    there (another full run of 120 s: `-m slow`; the quick suite has planner_fig5 stalling
    without the planner, and the replan that gets out of the U, above)."""
    _, _, stuck = run("planner_unknown_u", "planner.stall_time=1000")
    assert stuck.barycenter_error > STALL


def test_door_narrower_than_the_square_is_reported_unreachable_and_the_fleet_holds(run):
    """The square cannot pass a 1.8 m door; the plan says so and the fleet stops short of
    the wall instead of pressing against it (no collision, nothing looping)."""
    config, log, m = run("planner_door")
    plans = plans_of(log)
    assert len(plans) == 1 and not plans[0].reachable
    assert "unreachable" in plans[0].note and "(10, 0)" in plans[0].note
    assert any("UNREACHABLE" in line for line in m.plans)
    assert m.collisions == 0 and m.min_obstacle_clearance > 0.5
    bary = np.nanmean(log.poses[-1, :, :2], axis=0)
    assert bary[0] < 6.0 - 1.0  # outside the room, a formation radius from its wall
    # measured 0.52 m short of the plan's end: the wall's pushes (d′ = 1.5 m) hold it back
    assert np.linalg.norm(bary - plans[0].points[-1]) < 1.0


def test_kind_none_written_out_leaves_the_paper_run_bit_for_bit(tmp_path):
    text = (CONFIGS / "paper_fig5.toml").read_text()
    explicit = tmp_path / "explicit.toml"
    explicit.write_text(text + '\n[planner]\nkind = "none"\n')
    logs = []
    for n, path in enumerate((CONFIGS / "paper_fig5.toml", explicit)):
        out = tmp_path / f"{n}.mcap"
        run_batch(load_config(path, [NO_VIEWER, "scenario.duration=20"]), out)
        logs.append(read_run_log(out))
    np.testing.assert_array_equal(logs[0].poses, logs[1].poses)
    assert logs[0].config == logs[1].config  # the same resolved config in the log
    assert not any(t.endswith("/plan") for t in logs[1].raw.messages)


def test_per_robot_planners_equal_the_batch_fleet_through_a_replan(run, tmp_path):
    """Each robot's own RobotController (``local=True``) plans, follows and replans from its
    local view; for 40 s, past the replan at 24.5 s, they agree with the vectorised fleet's
    single planner: the session's full run of planner_unknown_u (a run's first 40 s do not
    depend on its duration)."""
    config, fleet, _ = run("planner_unknown_u")
    out = tmp_path / "local.mcap"
    run_batch(load_config(CONFIGS / "planner_unknown_u.toml",
                          [NO_VIEWER, "scenario.duration=40"]), out, local=True)
    local = read_run_log(out)
    ticks = len(local.ticks)
    assert ticks == 40 * config.control.rate + 1
    assert [p.cause for p in plans_of(local)] == ["start", "replan"]
    assert [p for p in plans_of(fleet) if p.t <= 40.0] == plans_of(local)
    np.testing.assert_array_equal(fleet.ticks[:ticks], local.ticks)
    np.testing.assert_allclose(fleet.poses[:ticks], local.poses, rtol=0, atol=1e-9)


# --- agreement from shared information -------------------------------------------------------


def test_robots_that_see_different_obstacles_replan_the_same_path():
    """A fleet at rest in front of two obstacles, each seen by one robot only: every robot
    gets the others' sightings in their states, so all replan alike after stall_time."""
    raw = tomllib.loads((CONFIGS / "planner_unknown_u.toml").read_text())
    raw["obstacles"] = []
    config = parse_config(raw)
    left, right = Circle((4.0, 2.0), 0.8), Segment((4.0, -1.0), (4.0, -3.0))
    sees = {0: (right,), 1: (right,), 2: (left,), 3: ()}
    poses = {r.id: np.array(r.pose) for r in config.robots}
    robots = {i: RobotController(i, config) for i in config.ids}
    dt = 1.0 / config.control.rate
    for k in range(int((config.planner.stall_time + 1.0) * config.control.rate)):
        for i, ctl in robots.items():
            others = [NeighbourView(j, tuple(poses[j]), sees[j]) for j in config.ids if j != i]
            ctl.step(poses[i], sees[i], others, k * dt)
    plans = [ctl.reference.plans for ctl in robots.values()]
    assert [p.cause for p in plans[0]] == ["start", "replan"]
    assert set(plans[0][-1].obstacles) == {left, right}
    for other in plans[1:]:
        assert len(other) == len(plans[0])
        np.testing.assert_array_equal(other[-1].points, plans[0][-1].points)
        assert other[-1].obstacles == plans[0][-1].obstacles


def test_every_process_computes_the_same_first_plan():
    config = load_config(CONFIGS / "planner_u_trap.toml")
    a, b = initial_plan(config), initial_plan(load_config(CONFIGS / "planner_u_trap.toml"))
    np.testing.assert_array_equal(a.points, b.points)
    assert PlanMessage.decode(PlanMessage.of(a).encode()) == PlanMessage.of(a)


# --- geometry ------------------------------------------------------------------------------------


def test_shortest_path_keeps_clear_of_the_grown_obstacles_and_is_shortest_round_a_circle():
    circle = Circle((5.0, 0.0), 1.0)
    points, ok, note = shortest_path(np.zeros(2), np.array([10.0, 0.0]), (circle,), 1.0)
    assert ok and note == ""
    region = grown((circle,), 1.0).buffer(-1e-3)
    assert not shapely.intersects(region, shapely.linestrings(points))
    # tangents to a circle of radius R = 2 from 5 m away, and the arc between them
    r, d = 2.0, 5.0
    exact = 2.0 * np.sqrt(d**2 - r**2) + r * (np.pi - 2.0 * np.arccos(r / d))
    length = np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1))
    assert exact <= length < exact * 1.01  # the arc is a circumscribed polygon


def test_a_start_inside_the_grown_map_leaves_it_by_the_nearest_way_out():
    wall = Segment((2.0, -5.0), (2.0, 5.0))
    points, ok, _ = shortest_path(np.array([1.5, 0.0]), np.array([-3.0, 0.0]), (wall,), 1.0)
    assert ok
    assert points[1][0] == pytest.approx(2.0 - 1.0 / np.cos(np.pi / 16), abs=0.01)
    np.testing.assert_allclose(points[-1], [-3.0, 0.0])


def test_a_goal_inside_the_grown_map_is_unreachable_with_a_reason():
    box = Polygon(((4.0, -1.0), (6.0, -1.0), (6.0, 1.0), (4.0, 1.0)))
    points, ok, note = shortest_path(np.zeros(2), np.array([7.0, 0.0]), (box,), 1.5)
    assert not ok and "within 1.50 m" in note
    np.testing.assert_array_equal(points, [[0.0, 0.0]])


def test_hand_waypoints_are_planned_between_and_keep_their_times(run):
    """square_fig5's detour point until t = 20 s, then the goal: the reference stops at the
    detour point until its time is up, and the legs between are planned."""
    config, log, m = run("square_fig5", "planner.kind=path")
    plan = plans_of(log)[0]
    assert any(np.allclose(p, (3.0, -5.0)) for p in plan.points)
    np.testing.assert_allclose(plan.points[-1], config.control.final_goal)
    t = log.times
    bary = np.nanmean(log.poses[..., :2], axis=1)
    assert np.min(np.linalg.norm(bary[t <= 22.0] - [3.0, -5.0], axis=1)) < 1.0
    assert np.all(bary[t <= 20.0][:, 0] < 3.5)  # not yet off to the goal
    assert m.barycenter_error < GOAL_TOL and m.collisions == 0


# --- config and wire --------------------------------------------------------------------------


@pytest.mark.parametrize(("extra", "key"), [
    ('[planner]\nkind = "rrt"\n', "planner.kind"),
    ("[planner]\nlookahead = 0\n", "planner.lookahead"),
    ("[planner]\ninflation = -1\n", "planner.inflation"),
    ("[planner]\nhorizon = 3\n", "planner.horizon"),
    ('[[obstacles]]\ntype = "circle"\ncenter = [1.0, 1.0]\nradius = 1.0\nknown = "no"\n',
     "obstacles[1].known"),
])
def test_bad_planner_config_names_the_key(tmp_path, extra, key):
    path = tmp_path / "bad.toml"
    path.write_text((CONFIGS / "paper_fig5.toml").read_text() + "\n" + extra)
    with pytest.raises(ConfigError, match=rf"{key.replace('[', '.').replace(']', '.')}"):
        load_config(path)


def test_unknown_obstacles_round_trip_through_the_logged_config():
    config = load_config(CONFIGS / "planner_unknown_u.toml")
    assert config.unknown_obstacles == (0,)
    again = parse_config(config.to_dict())
    assert again == config
    assert again.to_dict()["obstacles"][0]["known"] is False


@pytest.mark.parametrize("change", [{"cause": "later"}, {"points": []}, {"points": [[0, "x"]]},
                                    {"reachable": 1}, {"inflation": float("nan")}])
def test_malformed_plan_message_is_rejected(change):
    good = PlanMessage(0.0, "start", ((0.0, 0.0), (1.0, 1.0)), True, "", 2.0, ())
    obj = {"v": 1, "t": 0.0, "cause": "start", "points": [[0, 0], [1, 1]],
                               "reachable": True, "note": "", "inflation": 2.0, "obstacles": []}
    assert PlanMessage.decode(pack(obj)) == good
    with pytest.raises(MessageError):
        PlanMessage.decode(pack(obj | change))


# --- robustness and the distributed runtime (slow) ---------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", PASSABLE)
def test_random_starts_reach_the_goal(name):
    """One random start per scenario here; bench/bench_planner.py runs ten (README)."""
    for seed in (101,):
        r = bench.run(bench.random_start(bench.raw_config(name), seed))
        assert r["barycentre_error"] < GOAL_TOL and r["collisions"] == 0, (seed, r)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_lockstep_processes_plan_and_replan_as_the_batch_does(processes, free_port, tmp_path):
    """Six processes in lockstep on planner_unknown_u, past its replan (at 24.5 s): every
    robot plans and replans on its own, the world publishes the first plan, and the
    trajectory is the batch run's (which test_with_the_planner... follows to the goal)."""
    from test_runtime import assert_same_trajectory

    name = "planner_unknown_u"
    sets = ["--set", "scenario.duration=40", *net_set(free_port)]
    out = tmp_path / "run.mcap"
    launch = processes.start(zf("launch", CONFIGS / f"{name}.toml", "--out", out,
                                "--clock", "lockstep", *sets), "launch", cwd=tmp_path)
    assert launch.wait(280) == 0, launch.text()
    lockstep = read_run_log(out)
    config = load_config(CONFIGS / f"{name}.toml", sets[1::2])
    batch_out = tmp_path / "batch.mcap"
    run_batch(config, batch_out)
    batch = read_run_log(batch_out)
    assert [p.cause for p in plans_of(batch)] == ["start", "replan"]
    assert_same_trajectory(lockstep, batch)
    assert [p.cause for p in plans_of(lockstep)] == ["start"]  # replans stay with the robots
    assert json.loads(lockstep.raw.metadata["zformation.recorder"]["rejected"]) == {}
    assert compute_metrics(lockstep).collisions == 0

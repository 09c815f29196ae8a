"""The batch run's router (zformation.sim.memory_bus): the lockstep WorldCore and a
RobotCore per robot, each message delivered to whom a router delivers it, in simulated
time; the vectorised fleet computes the same run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fleet import FIG5

from zformation.config import Config, load_config
from zformation.cores.core_kit import ManualClock
from zformation.cores.robot_core import RobotCore
from zformation.cores.world_core import WorldCore
from zformation.net import keys
from zformation.net.cells import pose_cell
from zformation.net.messages import Command, Event, LinkReport, Sense, State, Truth
from zformation.net.receiver import report_due
from zformation.runlog import read_run_log
from zformation.sim.batch import run_batch
from zformation.sim.memory_bus import MemoryBus

TRAJECTORY_TOL = 1e-6  # m: the cores' run and the vectorised fleet's


def grid(tmp_path: Path, count: int, spacing: float, *sets: str) -> Config:
    """A grid fleet without obstacles or viewer channels, going 10 m east."""
    path = tmp_path / "grid.toml"
    path.write_text(f'[scenario]\nname = "grid"\nduration = 10.0\n[control]\ngoal = [10.0, 0.0]\n'
                    f"[fleet]\ncount = {count}\nspacing = {spacing}\n[viewer]\nenabled = false\n")
    return load_config(path, list(sets))


def bus_run(config: Config) -> tuple[WorldCore, list[RobotCore], list[tuple[str, float, bytes]]]:
    clock = ManualClock()
    world = WorldCore(config, "lockstep", clock)
    robots = [RobotCore(config, rid, clock) for rid in config.ids]
    recorded: list[tuple[str, float, bytes]] = []
    MemoryBus(world, robots, clock,
              lambda key, t, item: recorded.append((key, t, item.payload))).run()
    return world, robots, recorded


@pytest.mark.parametrize("sets", [
    (), ("runtime.cell_margin=0",)], ids=["margin", "no-margin"])
def test_the_cores_on_the_bus_equal_the_vectorised_fleet(tmp_path, sets):
    """16 robots under law (18), c = 2.5 m: their cells' windows, not the whole fleet, are
    what each hears. Without a cell margin a robot's subscription comes a tick late for
    the states published before its sense: the lockstep re-sends make up for it, as they
    would between processes, and the run is the same."""
    config = grid(tmp_path, 16, 2.0, 'control.avoidance="individual"',
                  "control.interaction_range=2.5", *sets)
    fleet = read_run_log(run_batch(config, tmp_path / "fleet.mcap").path)
    cores = read_run_log(run_batch(config, tmp_path / "cores.mcap", local=True).path)
    np.testing.assert_array_equal(cores.ticks, fleet.ticks)
    gap = np.abs(cores.poses[..., :2] - fleet.poses[..., :2]).max()
    assert gap <= TRAJECTORY_TOL, gap
    states = sum(len(items) for topic, items in cores.raw.messages.items() if "/state/" in topic)
    assert (states > 16 * config.ticks) == bool(sets), states  # re-sends, without a margin


def test_every_message_is_recorded_once_at_its_publishers_time():
    """Tick k: every sense, the truth, every state (on the key of its pose's cell) and every
    command at t = k Δt; the last truth, then the end event; the link reports at the tick
    they follow, and a final one after the end for a robot whose last was not due."""
    config = load_config(FIG5, ["scenario.duration=2", "links.loss=0.2"])
    world, robots, recorded = bus_run(config)
    assert world.phase == "ended" and world.completed
    dt, n, fleet = 1.0 / config.control.rate, len(config.ids), config.scenario.name
    by_leaf: dict[str, list[tuple[str, float, bytes]]] = {}
    for key, t, payload in recorded:
        parsed = keys.parse_robot_key(key)
        by_leaf.setdefault(parsed[1] if parsed else key.rsplit("/", 1)[1], []).append(
            (key, t, payload))
    for leaf, kind in (("sense", Sense), ("state", State), ("cmd", Command)):
        messages = [(key, t, kind.decode(payload)) for key, t, payload in by_leaf[leaf]]
        assert [m.tick for _, _, m in messages] == [k for k in range(config.ticks)
                                                   for _ in range(n)], leaf
        assert all(t == m.tick * dt == m.t for _, t, m in messages), leaf
    side = config.runtime.cell_side(config.control.interaction_range)
    for key, _, payload in by_leaf["state"]:
        state = State.decode(payload)
        cell = pose_cell(state.pose, config.control.offset, side)
        assert key == keys.state_key(fleet, state.id, cell)
    truths = [Truth.decode(payload) for _, _, payload in by_leaf["truth"]]
    assert [truth.tick for truth in truths] == list(range(config.ticks + 1))
    events = [(t, Event.decode(payload)) for _, t, payload in by_leaf["events"]]
    assert [e.kind for _, e in events] == ["joined"] * n + ["start", "end"]
    assert events[-1][0] == config.ticks * dt == events[-1][1].t
    assert recorded.index(by_leaf["events"][-1]) > recorded.index(by_leaf["truth"][-1])
    reports = [(t, LinkReport.decode(payload)) for _, t, payload in by_leaf["links"]]
    assert all(t == report.t for t, report in reports)
    last = (config.ticks - 1) * dt
    finals = {r.id for t, r in reports if t == last}
    assert finals == set(config.ids)  # due at the last tick, or the final one after the end
    for robot in robots:
        due = [k for k in range(config.ticks) if report_due(k, robot.id, robot.report_every)]
        assert len([r for _, r in reports if r.id == robot.id]) == len(due) + (
            config.ticks - 1 not in due)


@pytest.mark.parametrize(("spacing", "heard"), [(2.0, 2), (20.0, 1)])
def test_a_state_reaches_the_robots_whose_cells_hold_its_cell(tmp_path, spacing, heard):
    """Two robots 2 m apart share a cell window: each gets both states a tick (its own
    looped back, as a router does); 20 m apart (cells of 5 m) each gets only its own."""
    config = grid(tmp_path, 2, spacing, "scenario.duration=1")
    _, robots, _ = bus_run(config)
    for robot in robots:
        assert robot.counts.delivered == heard * config.ticks, robot.id

"""Formation templates (SPEC §6) and the scenarios of configs/, on batch runs.

The law steers the offset points h_i = centre + l (cos θ, sin θ), l = 0.2 m; the metrics are
on robot centres, which can differ from the template by up to 2l when the headings differ at
the end. Template convergence is therefore checked on the offset points; the centre figures
(``compute_metrics``) are given in the comments.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from zformation.config import load_config
from zformation.control.formation import template_offsets
from zformation.control.unicycle import offset_point

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SCENARIOS = sorted(p.stem for p in CONFIGS.glob("*.toml")
                   if not p.stem.startswith("planner_"))  # those: tests/test_planner.py
# The long scenarios (100-160 s of simulated time, 2-4 s each here, 9 and 16 robots) run with
# `-m slow`. The quick suite keeps a run of every other config: the square (paper_fig5's
# fleet, square_fig5 with its waypoint, square_corridor), hexagon7, grid16 and ros2_fig5;
# test_every_template_puts_neighbours_spacing_apart checks the circle, wedge and grid
# templates in this process.
LONG = {"circle16", "fleet_grid", "grid9_field", "waypoints", "wedge_polygon"}


def params(names: list[str]) -> list:
    return [pytest.param(n, marks=pytest.mark.slow) if n in LONG else n for n in names]


TEMPLATES = [n for n in SCENARIOS
             if load_config(CONFIGS / f"{n}.toml").formation.is_template]


def final_offset_points(config, log) -> np.ndarray:
    """h_i (N, 2) at the end, in the config's id order."""
    columns = [log.ids.index(i) for i in config.ids]
    return offset_point(log.poses[-1][columns], config.control.offset)


def pair_errors(config, log) -> np.ndarray:
    """|‖h_i − h_j‖ − d*_ij| at the end, every pair i < j, on offset points."""
    h = final_offset_points(config, log)
    dist = np.linalg.norm(h[:, None] - h[None], axis=-1)
    iu = np.triu_indices(len(h), 1)
    return np.abs(dist - config.desired_distances())[iu]


def saturation_shift(config, h: np.ndarray) -> np.ndarray:
    """Where the fleet's barycentre comes to rest, relative to the goal, for its final shape.

    At rest, the α terms and the integrals cancel in the sum over robots (antisymmetric), so
    the goal pulls must too: Σ_i sat(c₁^γ (q_i + b)) = 0 per axis, q_i = h_i − h̄ the shape
    and b = h̄ − p_r. Without saturation b = 0; a template wider than 2·0.3/c₁^γ = 2.4 m that
    is not centrally symmetric (the wedge) has some pulls clamped and rests off the goal.
    """
    c = config.control
    q = h - h.mean(axis=0)
    reach = float(np.abs(q).max()) + 2.0 * max(abs(s) for s in c.saturation) / c.c1_gamma

    def pull(b: float, axis: int) -> float:
        return float(np.clip(c.c1_gamma * (q[:, axis] + b), *c.saturation).sum())

    return np.array([brentq(pull, -reach, reach, args=(axis,)) for axis in (0, 1)])


# --- the square template against the paper's single distance ------------------------------


def test_square_fig5_sides_converge_to_d_and_diagonals_to_d_sqrt2(run):
    config, log, m = run("square_fig5")
    d = config.formation.spacing
    h = final_offset_points(config, log)
    side = [np.linalg.norm(h[i] - h[(i + 1) % 4]) for i in range(4)]
    diagonal = [np.linalg.norm(h[0] - h[2]), np.linalg.norm(h[1] - h[3])]
    np.testing.assert_allclose(side, d, atol=0.05)
    np.testing.assert_allclose(diagonal, d * math.sqrt(2.0), atol=0.05)
    # measured: largest offset-point error 0.001 m; on centres (template_error) 0.026 m
    assert m.template_error < 2.0 * config.control.offset


def test_square_fig5_keeps_its_shape_better_than_paper_fig5_while_passing(run):
    config, _, square = run("square_fig5")
    _, _, paper = run("paper_fig5")
    # the paper's fleet led the same way as square_fig5 (its detour point, then the goal)
    _, _, paper_detour = run("paper_fig5", f"control.goal={list(config.control.goal)}",
                             f"control.waypoints={[list(w) for w in config.control.waypoints]}",
                             f"scenario.duration={config.scenario.duration}")
    # measured: square_fig5 0.161 m (against d and d√2); paper_fig5 0.344 m, 0.317 m with
    # the detour (against its own final distances, having no template)
    assert square.passing_distortion is not None
    assert square.passing_distortion < paper.passing_distortion
    assert square.passing_distortion < paper_detour.passing_distortion


# --- every scenario ------------------------------------------------------------------------


@pytest.mark.parametrize("name", params(SCENARIOS))
def test_scenario_ends_at_its_goal_without_collision(run, name):
    """Barycentre at the goal: the offset points' barycentre where the goal pulls balance
    (``saturation_shift``, 0 but for the wedge), the centres' within l + 0.1 m of that:
    centres sit up to l behind the offset points the law steers.

    Measured (centres: barycentre error, min obstacle clearance; shift):
    paper_fig4 0.208, 0.178 (the fleet splits round the obstacle, as in the paper);
    paper_fig5 0.208, 0.576; square_fig5 0.205, 0.648; square_corridor 0.211, 0.654;
    grid9_field 0.227, 0.741; circle16 0.229, none; wedge_polygon 0.396, 0.675, shift 0.22;
    waypoints 0.200, 0.979; hexagon7 0.203, 0.816; grid16 0.202, 0.579.
    """
    config, log, m = run(name)
    assert m.duration == pytest.approx(config.scenario.duration, abs=1e-6)
    assert m.collisions == 0
    if config.obstacles:
        assert m.min_obstacle_clearance > 0.0
    goal = config.control.final_goal
    h = final_offset_points(config, log)
    shift = saturation_shift(config, h)
    assert np.linalg.norm(h.mean(axis=0) - goal - shift) < 0.1
    assert m.barycenter_error < config.control.offset + 0.1 + np.linalg.norm(shift)
    if np.linalg.norm(shift) < 0.01:
        assert m.barycenter_error < 0.3


# --- larger templates hold their shape -------------------------------------------------------


@pytest.mark.parametrize("name", ["hexagon7", "grid16"])
def test_larger_template_is_held_within_5_percent_of_the_spacing(run, name):
    config, log, m = run(name)
    assert config.formation.shape in name
    # measured on offset points: hexagon7 0.0006 m, grid16 0.0003 m (every pair);
    # on centres (template_error): hexagon7 0.024 m, grid16 0.014 m
    assert pair_errors(config, log).max() < 0.05 * config.formation.spacing
    assert m.template_error < 2.0 * config.control.offset


@pytest.mark.parametrize("name", params(TEMPLATES))
def test_template_scenarios_converge_on_offset_points(run, name):
    """Every template scenario ends with its pairs at the template distances (offset points)."""
    config, log, _ = run(name)
    assert config.formation.is_template
    assert pair_errors(config, log).max() < 0.05 * config.formation.spacing, name


@pytest.mark.parametrize(("shape", "n"), [("square", 4), ("line", 5), ("wedge", 5),
                                          ("wedge", 8), ("circle", 16), ("circle", 3),
                                          ("grid", 9), ("grid", 16), ("grid", 7),
                                          ("hexagon", 7), ("hexagon", 19)])
def test_every_template_puts_neighbours_spacing_apart(shape, n):
    """n distinct offsets, none closer than the spacing, each with a neighbour at exactly the
    spacing, and the graph of those neighbour pairs connected (the shape is one body)."""
    spacing = 1.7
    offsets = template_offsets(shape, n, spacing)
    assert offsets.shape == (n, 2)
    dist = np.linalg.norm(offsets[:, None] - offsets[None], axis=-1) + np.diag(np.full(n, np.inf))
    assert dist.min() == pytest.approx(spacing)
    neighbours = np.isclose(dist, spacing)
    assert neighbours.any(axis=1).all(), offsets
    reached, frontier = {0}, [0]
    while frontier:
        frontier = [j for i in frontier for j in np.flatnonzero(neighbours[i]) if j not in reached]
        reached.update(frontier)
    assert reached == set(range(n)), (shape, n, offsets)
    if shape == "circle":  # on one circle round the origin
        radii = np.linalg.norm(offsets, axis=1)
        np.testing.assert_allclose(radii, radii[0])
        np.testing.assert_allclose(offsets.mean(axis=0), 0.0, atol=1e-12)
    if shape == "wedge":  # the apex first, the arms 45° behind it, mirror images
        np.testing.assert_array_equal(offsets[0], 0.0)
        assert (offsets[1:, 0] < 0).all()
        np.testing.assert_allclose(np.abs(offsets[1:, 1]), -offsets[1:, 0])
        pairs = (n - 1) // 2  # robots 1 and 2, 3 and 4, ...: one on each arm
        np.testing.assert_allclose(offsets[1:2 * pairs:2], offsets[2:2 * pairs + 1:2] * [1, -1])


# --- validation ------------------------------------------------------------------------------

BASE = """
[scenario]
duration = 5.0

[control]
avoidance = "consensus"
interaction_range = {c}

[world]
robot_radius = 0.3

[formation]
{formation}

[[robots]]
id = 0
pose = [0.0, 0.0, 0.0]

[[robots]]
id = 1
pose = [2.0, 0.0, 0.0]

[[robots]]
id = 2
pose = [2.0, 2.0, 0.0]

[[robots]]
id = 3
pose = [0.0, 2.0, 0.0]
"""

BAD_TEMPLATES = [
    ("three-offsets-four-robots", 5.0, "offsets = [[0, 0], [2, 0], [2, 2]]",
     "formation.offsets"),
    ("offsets-closer-than-two-radii", 5.0, "offsets = [[0, 0], [0.5, 0], [2, 2], [0, 2]]",
     "formation.offsets"),
    ("spacing-closer-than-two-radii", 5.0, 'shape = "square"\nspacing = 0.5',
     "formation.spacing"),
    ("graph-split-by-range", 5.0, "offsets = [[0, 0], [2, 0], [10, 0], [12, 0]]",
     "control.interaction_range"),
]


@pytest.mark.parametrize(("c", "formation", "key"), [b[1:] for b in BAD_TEMPLATES],
                         ids=[b[0] for b in BAD_TEMPLATES])
def test_bad_template_is_a_one_line_config_error_naming_the_key(zformation_main, tmp_path, c,
                                                                formation, key):
    """In this process (cli.main); test_config.py runs a bad config through the real entry
    point."""
    path = tmp_path / "bad.toml"
    path.write_text(BASE.format(c=c, formation=formation), encoding="utf-8")
    out = tmp_path / "run.mcap"
    code, stdout, stderr = zformation_main("sim", path, "--out", out)
    assert code == 2, stderr
    assert stdout == ""
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert str(path) in lines[0]
    assert f" {key}: " in lines[0].split(str(path), 1)[1], lines[0]
    assert not out.exists()

"""Configuration loading and validation (zformation.config) and how the CLI reports errors.

Every broken config runs the command line (`cli.main`, in this process; one case and the
valid config also through a real `python -m zformation`): exit status 2, exactly one line
on stderr naming the file and the dotted key, and never a traceback.
"""

import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from zformation.config import (
    DEFAULT_RANGE,
    config_from_json,
    load_config,
    parse_config,
)
from zformation.errors import ConfigError

CONFIGS = Path(__file__).resolve().parent.parent / "configs"

BASE = """\
[scenario]
name = "cfgtest"
duration = 1.0
seed = 3

[control]
avoidance = "consensus"
rate = 20.0
goal = [8.0, -3.0]

[world]
rate = 100.0

[[robots]]
id = 0
pose = [0.0, 1.0, 0.0]

[[robots]]
id = 1
pose = [1.5, 0.4, 0.3]

[[robots]]
id = 2
pose = [0.3, -1.2, -0.2]

[[obstacles]]
type = "circle"
center = [4.2, -1.3]
radius = 0.5
"""


def edit(old: str, new: str) -> str:
    assert old in BASE
    return BASE.replace(old, new, 1)


def without_robots() -> str:
    head, rest = BASE.split("[[robots]]", 1)
    return head + "[[obstacles]]" + rest.split("[[obstacles]]", 1)[1]


# (case id, config text or None for "no file", extra CLI args, key that the error must name)
BROKEN = [
    ("viewer-rate-above-control", BASE, ["--set", "viewer.rate=50"], "viewer.rate"),
    ("viewer-enabled-not-bool", BASE, ["--set", "viewer.enabled=1"], "viewer.enabled"),
    ("unknown-key", edit("rate = 20.0", "rate = 20.0\nkq = 0.2"), [], "control.kq"),
    ("unknown-section", BASE + "\n[controll]\nkp = 0.2\n", [], "controll"),
    ("wrong-type", edit("rate = 20.0", 'rate = 20.0\nkp = "fast"'), [], "control.kp"),
    ("wrong-type-vector", edit("goal = [8.0, -3.0]", "goal = [8.0]"), [], "control.goal"),
    ("wrong-type-bool", edit("rate = 20.0", "rate = true"), [], "control.rate"),
    ("negative-rate", edit("rate = 20.0", "rate = -20.0"), [], "control.rate"),
    ("negative-world-rate", edit("[world]\nrate = 100.0", "[world]\nrate = -100.0"), [],
     "world.rate"),
    ("h-zero", edit("rate = 20.0", "rate = 20.0\nh = 0"), [], "control.h"),
    ("h-above-one", edit("rate = 20.0", "rate = 20.0\nh = 1.2"), [], "control.h"),
    ("h-one", edit("rate = 20.0", "rate = 20.0\nh = 1.0"), [], "control.h"),
    ("a-zero", edit("rate = 20.0", "rate = 20.0\na = 0.0"), [], "control.a"),
    ("a-negative", edit("rate = 20.0", "rate = 20.0\na = -1.0"), [], "control.a"),
    ("a-above-b", edit("rate = 20.0", "rate = 20.0\na = 2.0\nb = 1.0"), [], "control.a"),
    ("c-equal-d", edit("rate = 20.0", "rate = 20.0\nd = 2.0\ninteraction_range = 2.0"), [],
     "control.interaction_range"),
    ("c-below-d", edit("rate = 20.0", "rate = 20.0\nd = 3.0\ninteraction_range = 2.5"), [],
     "control.interaction_range"),
    ("unknown-avoidance", edit('avoidance = "consensus"', 'avoidance = "both"'), [],
     "control.avoidance"),
    ("duplicate-id", edit("id = 1", "id = 0"), [], "robots[1].id"),
    ("robot-pose-short", edit("pose = [1.5, 0.4, 0.3]", "pose = [1.5, 0.4]"), [],
     "robots[1].pose"),
    ("empty-fleet", without_robots(), [], "robots"),
    ("fleet-count-zero", without_robots() + "\n[fleet]\ncount = 0\n", [], "fleet.count"),
    ("unknown-obstacle", edit('type = "circle"', 'type = "blob"'), [], "obstacles[0].type"),
    ("polygon-2-vertices",
     BASE + '\n[[obstacles]]\ntype = "polygon"\nvertices = [[0.0, 0.0], [1.0, 0.0]]\n', [],
     "obstacles[1].vertices"),
    ("segment-degenerate",
     BASE + '\n[[obstacles]]\ntype = "segment"\nstart = [1.0, 1.0]\nend = [1.0, 1.0]\n', [],
     "obstacles[1].end"),
    ("world-rate-not-multiple", edit("[world]\nrate = 100.0", "[world]\nrate = 30.0"), [],
     "world.rate"),
    ("world-rate-below-control", edit("[world]\nrate = 100.0", "[world]\nrate = 10.0"), [],
     "world.rate"),
    ("bad-set-no-equals", BASE, ["--set", "control.kp"], "control.kp"),
    ("bad-set-no-section", BASE, ["--set", "kp=0.3"], "kp"),
    ("bad-set-value", BASE, ["--set", "control.kp=fast"], "control.kp"),
    ("bad-set-unknown-key", BASE, ["--set", "control.kpp=0.3"], "control.kpp"),
    ("malformed-toml", BASE.replace("rate = 20.0", "rate = = 20.0"), [], None),
    ("missing-file", None, [], None),
]


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "zformation", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=60)


def assert_one_line_naming(code: int, stdout: str, stderr: str, path: Path, key: str | None):
    assert code == 2, stderr
    assert "Traceback" not in stderr and "Traceback" not in stdout
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    line = lines[0]
    assert line.startswith("zformation sim: error: "), line
    assert str(path) in line, line
    if key is not None:
        after_file = line.split(str(path), 1)[1]
        assert f" {key}: " in after_file, line


@pytest.mark.parametrize(("text", "extra", "key"), [c[1:] for c in BROKEN],
                         ids=[c[0] for c in BROKEN])
def test_broken_config_is_one_line_and_status_2(zformation_main, tmp_path, text, extra, key):
    path = tmp_path / "scenario.toml"
    if text is not None:
        path.write_text(text, encoding="utf-8")
    out = tmp_path / "run.mcap"
    assert_one_line_naming(*zformation_main("sim", path, "--out", out, *extra), path, key)
    assert not out.exists()


def test_broken_config_through_the_real_entry_point(tmp_path):
    """The same, from a new interpreter: what a user sees (no traceback, status 2)."""
    path = tmp_path / "scenario.toml"
    path.write_text(edit("rate = 20.0", "rate = 20.0\nh = 1.2"), encoding="utf-8")
    out = tmp_path / "run.mcap"
    result = run_cli("sim", str(path), "--out", str(out), cwd=tmp_path)
    assert_one_line_naming(result.returncode, result.stdout, result.stderr, path, "control.h")
    assert not out.exists()


def test_sections_left_out_take_their_defaults():
    """Every key of [scenario], [control], [world], [viewer] has a default: a config of
    robots alone is the paper's Table I."""
    config = parse_config({"robots": [{"id": 0, "pose": [0.0, 0.0, 0.0]}]})
    assert config.world.rate == 100.0 and config.control.kp == 0.2
    assert config.scenario.name == "paper" and config.viewer.enabled
    without_world = tomllib.loads(BASE.replace("[world]\nrate = 100.0\n", ""))
    assert parse_config(without_world).world.robot_radius == 0.3


def test_without_robots_is_otherwise_valid():
    raw = tomllib.loads(without_robots())
    assert "robots" not in raw and raw["obstacles"] == tomllib.loads(BASE)["obstacles"]
    raw["fleet"] = {"count": 2}
    assert len(parse_config(raw).robots) == 2


def test_malformed_and_missing_files_say_why(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[scenario\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="malformed TOML") as error:
        load_config(path)
    assert error.value.path == str(path)
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "absent.toml")


def test_the_base_config_is_valid_and_runs(tmp_path):
    """The control for the broken cases: the same file unbroken runs to exit 0."""
    path = tmp_path / "scenario.toml"
    path.write_text(BASE, encoding="utf-8")
    out = tmp_path / "run.mcap"
    result = run_cli("sim", str(path), "--out", str(out), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert out.stat().st_size > 0
    assert "Traceback" not in result.stderr


def test_errors_carry_the_key(tmp_path):
    path = tmp_path / "scenario.toml"
    path.write_text(edit("rate = 20.0", "rate = 20.0\nh = 1.2"), encoding="utf-8")
    with pytest.raises(ConfigError) as error:
        load_config(path)
    assert error.value.key == "control.h"
    assert error.value.path == str(path)
    assert str(error.value).startswith(f"{path}: control.h: ")


ONE_ROBOT = {"robots": [{"id": 0, "pose": [0.0, 0.0, 0.0]}]}
CIRCLE = {"type": "circle", "center": [1.0, 1.0], "radius": 0.5}


@pytest.mark.parametrize(("raw", "message"), [
    ({"controll": {}}, "controll: unknown section; did you mean 'control'?"),
    ({"control": {"kpp": 0.3}}, "control.kpp: unknown key; did you mean 'kp'?"),
    ({"control": {"zzz": 0.3}}, "control.zzz: unknown key"),  # nothing close: no guess
    ({"robots": [{"id": 0, "pose": [0.0, 0.0, 0.0], "namespce": "/a"}]},
     "robots[0].namespce: unknown key; did you mean 'namespace'?"),
    ({"obstacles": [CIRCLE | {"knwon": False}]},
     "obstacles[0].knwon: unknown key; did you mean 'known'?"),
    ({"obstacles": [CIRCLE | {"radus": 0.5}]},
     "obstacles[0].radus: unknown key; did you mean 'radius'?"),
    ({"links": {"lost": 0.1}}, "links.lost: unknown key; did you mean 'loss'?"),
    ({"links": {"override": [{"from": 0, "to": 1, "dealy": "1ms"}]}},
     "links.override[0].dealy: unknown key; did you mean 'delay'?"),
])
def test_unknown_keys_name_the_closest_known_one(raw, message):
    with pytest.raises(ConfigError) as error:
        parse_config(ONE_ROBOT | raw)
    assert str(error.value) == message


def test_the_command_line_says_the_close_match(zformation_main, tmp_path):
    path = tmp_path / "scenario.toml"
    path.write_text(BASE, encoding="utf-8")
    code, _, err = zformation_main("sim", path, "--out", tmp_path / "run.mcap",
                                   "--set", "control.kpp=0.3")
    assert code == 2 and err.strip().endswith(
        f"{path}: control.kpp: unknown key; did you mean 'kp'?"), err


# --- overrides -----------------------------------------------------------------------------


def test_set_changes_a_number():
    config = load_config(CONFIGS / "paper_fig5.toml", ["control.kp=0.3"])
    assert config.control.kp == 0.3
    assert load_config(CONFIGS / "paper_fig5.toml").control.kp == 0.2
    assert config.control.law_params().kp == 0.3


def test_set_list_gives_a_tuple():
    config = load_config(CONFIGS / "paper_fig5.toml", ["control.goal=[1.0, 2.0]"])
    assert config.control.goal == (1.0, 2.0)
    assert isinstance(config.control.goal, tuple)
    np.testing.assert_array_equal(config.control.goal_at(0.0), [1.0, 2.0])


def test_set_plain_string():
    config = load_config(CONFIGS / "paper_fig5.toml", ["control.avoidance=individual"])
    assert config.control.avoidance == "individual"
    quoted = load_config(CONFIGS / "paper_fig5.toml", ['control.avoidance="individual"'])
    assert quoted == config


def test_set_later_assignment_wins_and_creates_sections():
    config = load_config(CONFIGS / "paper_fig5.toml",
                         ["control.kp=0.3", "control.kp=0.4", "runtime.watchdog=0.25"])
    assert config.control.kp == 0.4
    assert config.runtime.watchdog == 0.25


def test_default_interaction_range_follows_the_law(tmp_path):
    assert DEFAULT_RANGE == {"individual": 2.5, "consensus": 5.0}
    path = tmp_path / "scenario.toml"
    path.write_text(BASE, encoding="utf-8")
    assert load_config(path).control.interaction_range == 5.0
    assert load_config(path, ["control.avoidance=individual"]).control.interaction_range == 2.5
    explicit = load_config(path, ["control.avoidance=individual",
                                  "control.interaction_range=4.0"])
    assert explicit.control.interaction_range == 4.0


def test_defaults_are_table_one():
    """On a config that sets nothing but one robot: every value below is a default."""
    config = parse_config({"scenario": {}, "control": {}, "world": {},
                           "robots": [{"id": 0, "pose": [0.0, 0.0, 0.0]}]})
    c = config.control
    assert (c.a, c.b, c.h, c.epsilon, c.kp, c.ki) == (1.0, 1.0, 0.2, 0.1, 0.2, 0.05)
    assert (c.c1_beta, c.c1_gamma, c.d, c.d_obstacle, c.offset) == (0.3, 0.25, 2.0, 1.5, 0.2)
    assert c.saturation == (-0.3, 0.3)
    assert c.goal == (8.0, -3.0)
    assert c.v_max is None and c.omega_max is None
    assert (c.avoidance, c.interaction_range, c.rate) == ("consensus", 5.0, 20.0)
    assert config.world.rate == 100.0 and config.world.sensor_range == 5.0
    assert config.ticks == 1200 and config.substeps == 5


# --- generated fleets ----------------------------------------------------------------------


def _fleet_raw(count: int, layout: str, spacing: float = 2.0) -> dict:
    raw = tomllib.loads(BASE)
    del raw["robots"]
    raw["fleet"] = {"count": count, "layout": layout, "spacing": spacing}
    return raw


def _min_gap(config) -> float:
    xy = np.array([r.pose[:2] for r in config.robots])
    gap = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    return float(np.min(gap + np.diag(np.full(len(xy), np.inf))))


@pytest.mark.parametrize("layout", ["grid", "random"])
def test_fleet_of_64(layout):
    config = parse_config(_fleet_raw(64, layout))
    assert len(config.robots) == 64
    assert config.ids == tuple(range(64))
    xy = {r.pose[:2] for r in config.robots}
    assert len(xy) == 64
    gap = _min_gap(config)
    if layout == "grid":
        assert gap == pytest.approx(2.0)
    else:
        assert gap >= 1.0  # half the spacing, as _random_layout promises
    # the layout is a function of the seed
    assert parse_config(_fleet_raw(64, layout)) == config


def test_random_fleet_depends_on_seed():
    raw = _fleet_raw(16, "random")
    other = _fleet_raw(16, "random")
    other["scenario"]["seed"] = 4
    assert parse_config(raw).robots != parse_config(other).robots


def test_large_random_fleet_keeps_min_spacing():
    config = parse_config(_fleet_raw(300, "random"))
    assert len(config.robots) == 300
    assert _min_gap(config) >= 1.0


def test_fleet_and_robots_together_is_an_error():
    raw = tomllib.loads(BASE)
    raw["fleet"] = {"count": 4}
    with pytest.raises(ConfigError) as error:
        parse_config(raw)
    assert error.value.key == "fleet"


# --- JSON round trip -----------------------------------------------------------------------


def _round_trip_configs():
    fig5 = load_config(CONFIGS / "paper_fig5.toml")
    fig4 = load_config(CONFIGS / "paper_fig4.toml")
    tuned = load_config(CONFIGS / "paper_fig5.toml", [
        "control.v_max=0.8", "control.omega_max=2.0", "control.saturation=[-0.2, 0.4]",
        "control.waypoints=[[5.0, 1.0, 1.0], [20.0, 8.0, -3.0]]",
        "control.delay_compensation=extrapolate", "world.integrator=rk4",
        'network.listen=["tcp/127.0.0.1:7600"]', "links.delay=0.01", "links.jitter=0.002",
        "formation.shape=square"])
    fleet = parse_config(_fleet_raw(20, "random"))
    return [fig5, fig4, tuned, fleet]


@pytest.mark.parametrize("config", _round_trip_configs(),
                         ids=["fig5", "fig4", "tuned", "fleet"])
def test_to_json_round_trips(config):
    text = config.to_json()
    again = config_from_json(text)
    assert again == config
    assert again.to_json() == text

"""Scenario configuration: TOML parsed and validated once into frozen dataclasses.

Every key is named in the README, whose configuration table states the same defaults as
the code (``tests/test_readme.py`` checks it). An unknown key (with the closest known one),
a wrong type or an out-of-range value raises ``ConfigError`` naming the key;
``load_config`` adds the file. Defaults are the paper's Table I (SPEC §5).

One style for every section, with each default written once, in the dataclass:

* a frozen dataclass whose field defaults *are* the defaults (no default: required);
* a parser table ``{key: parser}`` with exactly the dataclass's fields, each parser a
  ``(value, dotted_key) -> value`` function that raises ``ConfigError(dotted_key, …)``
  (the toolkit of ``config/schema.py``, the unit parsers of ``config/units.py``, or one of
  a section's own below);
* ``parse_section(Cls, raw, "name", TABLE)`` builds ``Cls(**parsed)`` from the keys that
  are present, so absent keys take the dataclass defaults, as ``config/links.py`` does; the
  section's ``_name`` function then checks what involves several keys.

To add a section ``[name]`` (``[viewer]`` was added so): write ``NameConfig`` and
``_NAME``, return ``parse_section(NameConfig, raw, "name", _NAME)`` from ``_name``, add it to
``SECTIONS``, ``TABLES``, ``Config``, ``parse_config`` and ``Config.to_dict``, and give it a
row in the README's table (the tests fail until the row states the defaults).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from zformation.config.endpoints import endpoint_list
from zformation.config.links import LinksConfig, parse_links
from zformation.config.schema import (
    ANY_NUMBER,
    NON_NEGATIVE,
    POSITIVE,
    Parser,
    boolean,
    check_keys,
    integer,
    number,
    parse_section,
    string,
    vector,
    vectors,
)
from zformation.control.formation import (
    SHAPES,
    FormationConfig,
    desired_distances,
    desired_sigma_distances,
    validate_template,
)
from zformation.control.geometry import Circle, Obstacle, Polygon, Segment
from zformation.control.laws import AVOIDANCE_LAWS, LawParams
from zformation.errors import ConfigError

SECTIONS = ("scenario", "control", "world", "fleet", "robots", "obstacles", "network",
            "runtime", "links", "formation", "viewer", "log", "planner", "body")
DEFAULT_RANGE = {"individual": 2.5, "consensus": 5.0}  # Table I: c for law (18) and (20)


@dataclass(frozen=True)
class ScenarioConfig:
    name: str = "paper"
    duration: float = 60.0
    seed: int = 0
    settle_time: float = 10.0


@dataclass(frozen=True)
class ControlConfig:
    avoidance: str = "consensus"
    rate: float = 20.0
    a: float = 1.0
    b: float = 1.0
    h: float = 0.2
    epsilon: float = 0.1
    kp: float = 0.2
    ki: float = 0.05
    c1_beta: float = 0.3
    c1_gamma: float = 0.25
    d: float = 2.0
    d_obstacle: float = 1.5
    interaction_range: float = DEFAULT_RANGE[avoidance]  # absent in a file: the law's c
    offset: float = 0.2
    saturation: tuple[float, float] = (-0.3, 0.3)
    goal: tuple[float, float] = (8.0, -3.0)
    waypoints: tuple[tuple[float, float, float], ...] = ()  # (t, x, y): goal from time t on
    v_max: float | None = None
    omega_max: float | None = None
    delay_compensation: str = "none"

    def law_params(self) -> LawParams:
        return LawParams(
            avoidance=self.avoidance, a=self.a, b=self.b, h=self.h, epsilon=self.epsilon,
            kp=self.kp, ki=self.ki, c1_beta=self.c1_beta, c1_gamma=self.c1_gamma, d=self.d,
            d_obstacle=self.d_obstacle, interaction_range=self.interaction_range,
            sat_min=self.saturation[0], sat_max=self.saturation[1])

    def goal_at(self, t: float) -> np.ndarray:
        """p_r at time t: the last waypoint whose time has come, else ``goal``."""
        goal = self.goal
        for t_w, x, y in self.waypoints:
            if t + 1e-9 >= t_w:
                goal = (x, y)
        return np.array(goal, dtype=float)

    @property
    def final_goal(self) -> np.ndarray:
        return self.goal_at(math.inf)


@dataclass(frozen=True)
class WorldConfig:
    rate: float = 100.0
    sensor_range: float = 5.0
    robot_radius: float = 0.3
    integrator: str = "arc"
    pose_noise: float = 0.0
    heading_noise: float = 0.0
    obstacle_noise: float = 0.0


@dataclass(frozen=True)
class BodyConfig:
    """``[body]``: where a robot gets its sense and sends its command (issue 18).

    "world": the world process simulates it. "ros2": a ROS 2 robot over rmw_zenoh, its
    odometry in and its command out on its topics (names relative to `namespace` unless
    they start with "/"; `{id}` in the namespace is the robot's id)."""

    kind: str = "world"
    namespace: str = "/robot{id}"
    odom: str = "odom"  # nav_msgs/msg/Odometry
    cmd_vel: str = "cmd_vel"  # geometry_msgs/msg/TwistStamped or Twist (cmd_type)
    cmd_type: str = "TwistStamped"
    scan: str = ""  # sensor_msgs/msg/LaserScan; empty: obstacles from the config's map
    frame: str = "odom"  # "odom": odometry moves the configured pose; "map": shared frame
    domain_id: int = 0
    use_sim_time: bool = False  # stamps from the robot's /clock (Gazebo's use_sim_time)
    tf: bool = True  # publish map -> <namespace>/base_link on /tf from the shared pose

    def resolved(self, robot_id: int) -> BodyConfig:
        """This body with `{id}` in its namespace replaced by the robot's id."""
        return dataclasses.replace(self, namespace=self.namespace.replace("{id}", str(robot_id)))

    @property
    def base_frame(self) -> str:
        """The robot's frame in /tf: <namespace without its leading "/">/base_link."""
        prefix = self.namespace.strip("/")
        return f"{prefix}/base_link" if prefix else "base_link"


@dataclass(frozen=True)
class RobotConfig:
    id: int
    pose: tuple[float, float, float]


@dataclass(frozen=True)
class FleetConfig:
    """``[fleet]``: a generated start layout instead of ``[[robots]]``."""

    count: int
    layout: str = "grid"
    spacing: float = 2.0
    origin: tuple[float, float] = (0.0, 0.0)
    heading: float = 0.0


@dataclass(frozen=True)
class NetworkConfig:
    mode: str = "client"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    world_listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    zenoh_config: str | None = None


@dataclass(frozen=True)
class RuntimeConfig:
    watchdog: float = 0.5
    neighbour_timeout: float = 1.0
    world_timeout: float = 1.0
    on_world_lost: str = "wait"
    join_timeout: float = 30.0
    sense_phase: str = "groups"
    phase_groups: int = 4
    cell_size: float | None = None  # None: control.interaction_range
    cell_margin: float = 1.0
    lockstep_timeout: float = 10.0
    recorder_backlog: float = 64.0  # MiB the recorder holds unwritten; beyond, it drops

    def cell_side(self, interaction_range: float) -> float:
        """Side of the state keys' cells [m]: at least c, so that a window hears N_i^α."""
        return self.cell_size if self.cell_size is not None else interaction_range


@dataclass(frozen=True)
class ViewerConfig:
    """The Foxglove/PlotJuggler channels of the run log (zformation/viz/viewer.py)."""

    enabled: bool = True
    rate: float | None = None  # Hz of /viz/tf and /plot/*: None = every control tick
    scene_rate: float = 2.0  # Hz of /viz/scene (neighbour graph, trails)
    trail: float = 10.0  # s of trail behind each robot
    max_edges: int = 1000  # neighbour-graph lines drawn, at most (the shortest)
    max_pairs: int = 100  # d_ij plotted, at most (the first judged pairs)


@dataclass(frozen=True)
class LogConfig:
    """What a batch run's log holds (zformation/sim/batch.py)."""

    lean: bool = False  # truth, events, obstacles, plans, link reports: no states, no viewer


@dataclass(frozen=True)
class PlannerConfig:
    """A planned reference p_r (beyond the paper; zformation.agent.planner)."""

    kind: str = "none"  # "none": p_r is goal/waypoints, as in the paper; "path": planned
    inflation: float | None = None  # m; None: formation radius + robot radius + margin
    margin: float = 0.5
    lookahead: float | None = None  # m; None: x_max / c1_gamma + formation radius
    stall_time: float = 5.0  # s without progress along the path before a replan


@dataclass(frozen=True)
class Config:
    scenario: ScenarioConfig
    control: ControlConfig
    world: WorldConfig
    robots: tuple[RobotConfig, ...]
    obstacles: tuple[Obstacle, ...]
    network: NetworkConfig = field(default_factory=NetworkConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    links: LinksConfig = field(default_factory=LinksConfig)
    formation: FormationConfig = field(default_factory=FormationConfig)
    viewer: ViewerConfig = field(default_factory=ViewerConfig)
    log: LogConfig = field(default_factory=LogConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    body: BodyConfig = field(default_factory=BodyConfig)
    # the [body] keys a [[robots]] entry overrides: (id, ((key, value), ...)), in id order
    body_overrides: tuple[tuple[int, tuple[tuple[str, Any], ...]], ...] = ()
    unknown_obstacles: tuple[int, ...] = ()  # indices of the obstacles with known = false

    def body_of(self, robot_id: int) -> BodyConfig:
        """Robot `robot_id`'s body: [body] with its [[robots]] overrides, namespace resolved."""
        own = dict(dict(self.body_overrides).get(robot_id, ()))
        return dataclasses.replace(self.body, **own).resolved(robot_id)

    @property
    def ros2_ids(self) -> tuple[int, ...]:
        """The robots with a ROS 2 body."""
        return tuple(rid for rid in self.ids if self.body_of(rid).kind == "ros2")

    @property
    def known_obstacles(self) -> tuple[Obstacle, ...]:
        """The planner's map: obstacles not marked known = false."""
        return tuple(o for k, o in enumerate(self.obstacles) if k not in self.unknown_obstacles)

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(r.id for r in self.robots)

    @property
    def ticks(self) -> int:
        """Number of control ticks in the run."""
        return int(round(self.scenario.duration * self.control.rate))

    @property
    def substeps(self) -> int:
        """World physics steps per control tick."""
        return int(round(self.world.rate / self.control.rate))

    def desired_distances(self) -> np.ndarray:
        """d*_ij (N, N) in ascending id order (control/formation.py)."""
        return desired_distances(self.formation, len(self.robots), self.control.d)

    def desired_sigma_distances(self) -> np.ndarray | None:
        """‖d_ij‖_σ (N, N) of a template, None without one (control/formation.py)."""
        return desired_sigma_distances(self.formation, len(self.robots), self.control.d,
                                       self.control.epsilon)

    def to_dict(self) -> dict:
        """The resolved config as a TOML-shaped dict (fleet expanded into robots)."""
        out: dict[str, Any] = {
            "scenario": asdict(self.scenario),
            "control": _drop_none(asdict(self.control)),
            "world": asdict(self.world),
            "robots": [{"id": r.id, "pose": list(r.pose),
                        **dict(dict(self.body_overrides).get(r.id, ()))} for r in self.robots],
            "obstacles": [o.to_dict() | ({"known": False} if k in self.unknown_obstacles else {})
                          for k, o in enumerate(self.obstacles)],
            "network": _drop_none(asdict(self.network)),
            "runtime": _drop_none(asdict(self.runtime)),
            "links": self.links.to_dict(),
            "viewer": _drop_none(asdict(self.viewer)),
        }
        if self.log.lean:  # a full log's config as before [log] existed
            out["log"] = asdict(self.log)
        if self.formation.is_template:
            out["formation"] = _drop_none(asdict(self.formation))
        if self.planner.kind != "none":
            out["planner"] = _drop_none(asdict(self.planner))
        if self.body != BodyConfig() or self.body_overrides:
            out["body"] = asdict(self.body)
        return json.loads(json.dumps(out))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def _drop_none(d: dict) -> dict:
    return {k: v for k, v in d.items() if v is not None}


# --- the sections ---------------------------------------------------------------------------


def _fleet_name(value: Any, key: str) -> str:
    name = string()(value, key)
    if not name or any(c in name for c in "/*$?#@ "):
        raise ConfigError(key, f"must be a non-empty key chunk without '/', '*', '$', '?', "
                               f"'#', '@' or spaces, got {name!r}")
    return name


_SCENARIO: dict[str, Parser] = {
    "name": _fleet_name,
    "duration": POSITIVE,
    "seed": integer(0),
    "settle_time": NON_NEGATIVE,
}

_CONTROL: dict[str, Parser] = {
    "avoidance": string(AVOIDANCE_LAWS),
    "rate": POSITIVE,
    "a": POSITIVE,
    "b": POSITIVE,
    "h": number(0.0, 1.0, low_open=True, high_open=True),
    "epsilon": POSITIVE,
    "kp": NON_NEGATIVE,
    "ki": NON_NEGATIVE,
    "c1_beta": NON_NEGATIVE,
    "c1_gamma": NON_NEGATIVE,
    "d": POSITIVE,
    "d_obstacle": POSITIVE,
    "interaction_range": POSITIVE,
    "offset": POSITIVE,
    "saturation": vector(2),
    "goal": vector(2),
    "waypoints": vectors(3, "[t, x, y]"),
    "v_max": POSITIVE,
    "omega_max": POSITIVE,
    "delay_compensation": string(("none", "extrapolate")),
}

_WORLD: dict[str, Parser] = {
    "rate": POSITIVE,
    "sensor_range": POSITIVE,
    "robot_radius": POSITIVE,
    "integrator": string(("arc", "rk4")),
    "pose_noise": NON_NEGATIVE,
    "heading_noise": NON_NEGATIVE,
    "obstacle_noise": NON_NEGATIVE,
}

_ROBOT: dict[str, Parser] = {"id": integer(0), "pose": vector(3)}


def ros_name(absolute: bool = False, empty: bool = False) -> Parser:
    """A ROS 2 name (REP 144: letters, digits, "_" and "/" separators; no "//", no trailing
    "/"; a token does not start with a digit); `absolute`: it starts with "/"."""
    def parse(value: Any, key: str) -> str:
        name = string()(value, key)
        if empty and name == "":
            return name
        body = name[1:] if name.startswith("/") else name
        tokens = body.replace("{id}", "0").split("/")
        ok = (name == "/" and absolute) or (
            all(t and (t[0].isalpha() or t[0] == "_") and all(c.isalnum() or c == "_" for c in t)
                for t in tokens) and name.isascii())
        if not ok or (absolute and not name.startswith("/")):
            kind = "an absolute ROS 2 name such as /robot{id}" if absolute else \
                "a ROS 2 topic name such as odom or /robot1/odom"
            raise ConfigError(key, f"must be {kind}, got {name!r}")
        return name
    return parse


_BODY: dict[str, Parser] = {
    "kind": string(("world", "ros2")),
    "namespace": ros_name(absolute=True),
    "odom": ros_name(),
    "cmd_vel": ros_name(),
    "cmd_type": string(("TwistStamped", "Twist")),
    "scan": ros_name(empty=True),
    "frame": string(("odom", "map")),
    "domain_id": integer(0),
    "use_sim_time": boolean,
    "tf": boolean,
}

_FLEET: dict[str, Parser] = {
    "count": integer(1),
    "layout": string(("grid", "random")),
    "spacing": POSITIVE,
    "origin": vector(2),
    "heading": ANY_NUMBER,
}

_OBSTACLES: dict[str, tuple[type, dict[str, Parser]]] = {
    "circle": (Circle, {"center": vector(2), "radius": POSITIVE}),
    "segment": (Segment, {"start": vector(2), "end": vector(2)}),
    "polygon": (Polygon, {"vertices": vectors(2, "[x, y]", minimum=3)}),
}

_NETWORK: dict[str, Parser] = {
    "mode": string(("client", "peer")),
    "listen": endpoint_list(listen=True),
    "connect": endpoint_list(listen=False),
    "world_listen": endpoint_list(listen=True),
    "zenoh_config": string(),
}

_RUNTIME: dict[str, Parser] = {
    "watchdog": POSITIVE,
    "neighbour_timeout": POSITIVE,
    "world_timeout": POSITIVE,
    "on_world_lost": string(("wait", "exit")),
    "join_timeout": POSITIVE,
    "sense_phase": string(("groups", "staggered", "together")),
    "phase_groups": integer(1),
    "cell_size": POSITIVE,
    "cell_margin": NON_NEGATIVE,
    "lockstep_timeout": POSITIVE,
    "recorder_backlog": POSITIVE,
}

_VIEWER: dict[str, Parser] = {
    "enabled": boolean,
    "rate": POSITIVE,
    "scene_rate": POSITIVE,
    "trail": NON_NEGATIVE,
    "max_edges": integer(0),
    "max_pairs": integer(0),
}

_LOG: dict[str, Parser] = {
    "lean": boolean,
}

_PLANNER: dict[str, Parser] = {
    "kind": string(("none", "path")),
    "inflation": NON_NEGATIVE,
    "margin": NON_NEGATIVE,
    "lookahead": POSITIVE,
    "stall_time": POSITIVE,
}

_FORMATION: dict[str, Parser] = {
    "shape": string(SHAPES),
    "spacing": POSITIVE,
    "offsets": vectors(2, "[x, y]"),
}

# Every section's dataclass and parser table, for the tests that hold them to one another
# and to the README. [links] has its own table in config/links.py; [[obstacles]] one per type.
TABLES: dict[str, tuple[type, dict[str, Parser]]] = {
    "scenario": (ScenarioConfig, _SCENARIO),
    "control": (ControlConfig, _CONTROL),
    "world": (WorldConfig, _WORLD),
    "robots": (RobotConfig, _ROBOT),
    "fleet": (FleetConfig, _FLEET),
    "network": (NetworkConfig, _NETWORK),
    "runtime": (RuntimeConfig, _RUNTIME),
    "formation": (FormationConfig, _FORMATION),
    "viewer": (ViewerConfig, _VIEWER),
    "log": (LogConfig, _LOG),
    "planner": (PlannerConfig, _PLANNER),
    "body": (BodyConfig, _BODY),
}


def _control(raw: Any) -> ControlConfig:
    c = parse_section(ControlConfig, raw, "control", _CONTROL)
    if "interaction_range" not in raw:
        c = dataclasses.replace(c, interaction_range=DEFAULT_RANGE[c.avoidance])
    if c.a > c.b:
        raise ConfigError("control.a", f"must be ≤ control.b (0 < a ≤ b), got a={c.a:g}, "
                                       f"b={c.b:g}")
    if c.interaction_range <= c.d:
        raise ConfigError("control.interaction_range", f"must be greater than control.d "
                                                       f"({c.d:g}), got {c.interaction_range:g}")
    if not c.saturation[0] < c.saturation[1]:
        raise ConfigError("control.saturation", f"needs min < max, got {list(c.saturation)}")
    if any(b[0] <= a[0] for a, b in zip(c.waypoints, c.waypoints[1:], strict=False)):
        raise ConfigError("control.waypoints", "times must increase")
    return c


def _world(raw: Any, control_rate: float) -> WorldConfig:
    w = parse_section(WorldConfig, raw, "world", _WORLD)
    ratio = w.rate / control_rate
    if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-9:
        raise ConfigError("world.rate", f"must be a whole multiple of control.rate "
                                        f"({control_rate:g} Hz), got {w.rate:g}")
    return w


def _body(raw: Any, name: str = "body") -> BodyConfig:
    body = parse_section(BodyConfig, raw, name, _BODY)
    if body.domain_id > 232:
        raise ConfigError(f"{name}.domain_id", f"must be a ROS 2 domain id, 0 to 232, got "
                                               f"{body.domain_id}")
    return body


Overrides = tuple[tuple[int, tuple[tuple[str, Any], ...]], ...]


def _robots(raw: Any) -> tuple[tuple[RobotConfig, ...], Overrides]:
    """[[robots]]: id, pose and any [body] key this robot has of its own (the overrides)."""
    if not isinstance(raw, list):
        raise ConfigError("robots", "must be an array of tables ([[robots]])")
    robots: list[RobotConfig] = []
    seen: set[int] = set()
    overrides: dict[int, tuple[tuple[str, Any], ...]] = {}
    for k, item in enumerate(raw):
        name = f"robots[{k}]"
        if not isinstance(item, dict):
            raise ConfigError(name, f"must be a table, got {type(item).__name__}")
        check_keys(item, (*_ROBOT, *_BODY), name)
        own = {key: v for key, v in item.items() if key in _BODY}
        robot = parse_section(RobotConfig, {key: v for key, v in item.items() if key not in own},
                              name, _ROBOT)
        if own:
            parsed = _body(own, name)
            overrides[robot.id] = tuple((key, getattr(parsed, key)) for key in _BODY
                                        if key in own)
        if robot.id in seen:
            raise ConfigError(f"robots[{k}].id", f"duplicate robot id {robot.id}")
        seen.add(robot.id)
        robots.append(robot)
    return tuple(sorted(robots, key=lambda r: r.id)), tuple(sorted(overrides.items()))


def _fleet(raw: Any, seed: int) -> tuple[RobotConfig, ...]:
    """A generated start layout: `count` robots on a grid or at seeded random places."""
    f = parse_section(FleetConfig, raw, "fleet", _FLEET)
    origin = np.array(f.origin)
    if f.layout == "grid":
        cols = math.ceil(math.sqrt(f.count))
        k = np.arange(f.count)
        xy = origin + f.spacing * np.stack([k % cols, k // cols], axis=-1)
    else:
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
        side = f.spacing * math.ceil(math.sqrt(f.count))
        xy = _random_layout(rng, f.count, side, 0.5 * f.spacing, origin)
    return tuple(RobotConfig(i, (float(x), float(y), f.heading)) for i, (x, y) in enumerate(xy))


def _random_layout(rng: np.random.Generator, count: int, side: float, min_gap: float,
                   origin: np.ndarray) -> np.ndarray:
    """Uniform points in a square, resampled until no two are closer than min_gap."""
    points = np.empty((0, 2))
    while len(points) < count:
        q = origin + rng.uniform(0.0, side, size=2)
        if not len(points) or np.min(np.sum((points - q) ** 2, axis=1)) >= min_gap**2:
            points = np.vstack([points, q])
    return points


def _obstacles(raw: Any) -> tuple[tuple[Obstacle, ...], tuple[int, ...]]:
    """The obstacles, and the indices of those with known = false (not on the planner's map)."""
    if not isinstance(raw, list):
        raise ConfigError("obstacles", "must be an array of tables ([[obstacles]])")
    out: list[Obstacle] = []
    unknown: list[int] = []
    for k, item in enumerate(raw):
        name = f"obstacles[{k}]"
        if not isinstance(item, dict):
            raise ConfigError(name, f"must be a table, got {type(item).__name__}")
        if "type" not in item:
            raise ConfigError(f"{name}.type", "is required (circle, segment or polygon)")
        if not boolean(item.get("known", True), f"{name}.known"):
            unknown.append(k)
        kind = string(tuple(_OBSTACLES))(item["type"], f"{name}.type")
        cls, parsers = _OBSTACLES[kind]
        check_keys(item, ("type", "known", *parsers), name)
        fields = {key: v for key, v in item.items() if key not in ("type", "known")}
        obstacle: Obstacle = parse_section(cls, fields, name, parsers)
        if isinstance(obstacle, Segment) and obstacle.start == obstacle.end:
            raise ConfigError(f"{name}.end", "must differ from start")
        out.append(obstacle)
    return tuple(out), tuple(unknown)


def _viewer(raw: Any, control_rate: float) -> ViewerConfig:
    v = parse_section(ViewerConfig, raw, "viewer", _VIEWER)
    for key in ("rate", "scene_rate"):
        rate = getattr(v, key)
        if rate is not None and rate > control_rate:
            raise ConfigError(f"viewer.{key}", f"must be at most control.rate "
                                               f"({control_rate:g} Hz), got {rate:g}")
    return v


def _formation(raw: Any) -> FormationConfig:
    f = parse_section(FormationConfig, raw, "formation", _FORMATION)
    if f.shape is not None and f.offsets:
        raise ConfigError("formation.offsets", "give either formation.shape or offsets, not both")
    if not f.is_template:
        raise ConfigError("formation.shape", "is required (or give formation.offsets)")
    return f


def parse_config(raw: dict) -> Config:
    """Validate a TOML-shaped dict into a Config; raises ConfigError naming the key."""
    check_keys(raw, SECTIONS, "", "section")
    # a section left out takes all its defaults
    scenario = parse_section(ScenarioConfig, raw.get("scenario", {}), "scenario", _SCENARIO)
    control = _control(raw.get("control", {}))
    world = _world(raw.get("world", {}), control.rate)
    if "robots" in raw and "fleet" in raw:
        raise ConfigError("fleet", "give either [[robots]] or [fleet], not both")
    overrides: Overrides = ()
    if "fleet" in raw:
        robots = _fleet(raw["fleet"], scenario.seed)
    else:
        robots, overrides = _robots(raw.get("robots", []))
    if not robots:
        raise ConfigError("robots", "the fleet is empty: list [[robots]] or set [fleet] count")
    formation = _formation(raw["formation"]) if "formation" in raw else FormationConfig()
    body = _body(raw.get("body", {}))
    obstacles, unknown_obstacles = _obstacles(raw.get("obstacles", []))
    config = Config(
        scenario=scenario, control=control, world=world, robots=robots,
        obstacles=obstacles, unknown_obstacles=unknown_obstacles,
        planner=parse_section(PlannerConfig, raw.get("planner", {}), "planner", _PLANNER),
        network=parse_section(NetworkConfig, raw.get("network", {}), "network", _NETWORK),
        runtime=parse_section(RuntimeConfig, raw.get("runtime", {}), "runtime", _RUNTIME),
        links=parse_links(raw.get("links")),
        formation=formation, body=body, body_overrides=overrides,
        viewer=_viewer(raw.get("viewer", {}), control.rate),
        log=parse_section(LogConfig, raw.get("log", {}), "log", _LOG))
    _distinct_namespaces(config)
    cell = config.runtime.cell_side(control.interaction_range)
    if cell < control.interaction_range:
        raise ConfigError("runtime.cell_size", f"must be at least control.interaction_range "
                                               f"({control.interaction_range:g} m): {cell:g}")
    if formation.is_template:
        validate_template(formation, config.ids, world.robot_radius, control.interaction_range)
    return config


def _distinct_namespaces(config: Config) -> None:
    """Two ROS 2 bodies in one namespace of one domain would share their topics."""
    seen: dict[tuple[int, str], int] = {}
    for rid in config.ros2_ids:
        body = config.body_of(rid)
        other = seen.setdefault((body.domain_id, body.namespace), rid)
        if other != rid:
            raise ConfigError("body.namespace", f"robots {other} and {rid} are both in "
                                                f"{body.namespace} (domain {body.domain_id}): "
                                                f"every ROS 2 body needs its own namespace")


def apply_overrides(raw: dict, assignments: list[str] | tuple[str, ...]) -> dict:
    """Apply `--set SECTION.KEY=VALUE` to a raw dict; VALUE is TOML, else a plain string."""
    raw = json.loads(json.dumps(raw))
    for item in assignments:
        path, sep, text = item.partition("=")
        keys = path.strip().split(".")
        if not sep or len(keys) < 2 or not all(keys):
            raise ConfigError(path or item, "--set needs SECTION.KEY=VALUE")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text
        table = raw
        for k in keys[:-1]:
            table = table.setdefault(k, {})
            if not isinstance(table, dict):
                raise ConfigError(path, "--set can only change keys of tables")
        table[keys[-1]] = value
    return raw


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Read, override and validate a TOML scenario file; errors name the file and the key."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("", "no such file", str(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("", f"cannot read: {exc}", str(path)) from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"malformed TOML: {exc}", str(path)) from None
    try:
        return parse_config(apply_overrides(raw, overrides))
    except ConfigError as exc:
        raise exc.with_path(str(path)) from None


def config_from_json(text: str) -> Config:
    """Rebuild the Config stored in a run log (``Config.to_json``)."""
    return parse_config(json.loads(text))

"""Scenario configuration: TOML parsed and validated once into frozen dataclasses.

Every key is named in the README. An unknown key, a wrong type or an out-of-range value
raises ``ConfigError`` naming the key; ``load_config`` adds the file. Defaults are the
paper's Table I (SPEC §5).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from zformation.control.geometry import Circle, Obstacle, Polygon, Segment
from zformation.control.laws import AVOIDANCE_LAWS, LawParams
from zformation.errors import ConfigError
from zformation.net.links import LinksConfig, link_params_to_dict, parse_links

SECTIONS = ("scenario", "control", "world", "fleet", "robots", "obstacles", "network",
            "runtime", "links", "formation", "planner")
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
    interaction_range: float = 5.0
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
class RobotConfig:
    id: int
    pose: tuple[float, float, float]


@dataclass(frozen=True)
class NetworkConfig:
    mode: str = "peer"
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
    sense_phase: str = "staggered"


@dataclass(frozen=True)
class FormationConfig:
    shape: str | None = None
    spacing: float = 2.0
    offsets: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class PlannerConfig:
    """A planned reference p_r (beyond the paper; zformation.control.planner)."""

    kind: str = "none"  # "none": p_r is goal/waypoints, as in the paper; "path": planned
    inflation: float | None = None  # m; None: formation radius + robot radius + margin
    margin: float = 0.5
    lookahead: float | None = None  # m; None: x_max / c1_gamma + formation radius
    stall_time: float = 5.0  # s without progress along the path before a replan
    unknown: tuple[int, ...] = ()  # indices of obstacles with known = false


@dataclass(frozen=True)
class Config:
    scenario: ScenarioConfig
    control: ControlConfig
    world: WorldConfig
    robots: tuple[RobotConfig, ...]
    obstacles: tuple[Obstacle, ...]
    network: NetworkConfig = field(default_factory=NetworkConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    links: LinksConfig = field(default_factory=lambda: parse_links(None))
    formation: FormationConfig = field(default_factory=FormationConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)

    @property
    def known_obstacles(self) -> tuple[Obstacle, ...]:
        """The planner's map: obstacles not marked known = false."""
        return tuple(o for k, o in enumerate(self.obstacles) if k not in self.planner.unknown)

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

    def to_dict(self) -> dict:
        """The resolved config as a TOML-shaped dict (fleet expanded into robots)."""
        out: dict[str, Any] = {
            "scenario": asdict(self.scenario),
            "control": _drop_none(asdict(self.control)),
            "world": asdict(self.world),
            "robots": [{"id": r.id, "pose": list(r.pose)} for r in self.robots],
            "obstacles": [o.to_dict() | ({"known": False} if k in self.planner.unknown else {})
                          for k, o in enumerate(self.obstacles)],
            "network": _drop_none(asdict(self.network)),
            "runtime": asdict(self.runtime),
            "links": _links_to_dict(self.links),
        }
        if self.formation.shape is not None or self.formation.offsets:
            out["formation"] = _drop_none(asdict(self.formation))
        if self.planner.kind != "none":
            out["planner"] = _drop_none(asdict(self.planner))
            del out["planner"]["unknown"]
        return json.loads(json.dumps(out))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def _drop_none(d: dict) -> dict:
    return {k: v for k, v in d.items() if v is not None}


def _links_to_dict(links: LinksConfig) -> dict:
    out = link_params_to_dict(links.default)
    if links.overrides:
        out["override"] = [{"from": src, "to": dst, **link_params_to_dict(p)}
                           for (src, dst), p in sorted(links.overrides.items())]
    return out


class _Table:
    """Reads one TOML table, checking types and ranges; ``done`` rejects unknown keys."""

    def __init__(self, raw: Any, name: str):
        if not isinstance(raw, dict):
            raise ConfigError(name, f"must be a table, got {type(raw).__name__}")
        self.raw, self.name, self.used = raw, name, set()

    def key(self, key: str) -> str:
        return f"{self.name}.{key}"

    def get(self, key: str, default: Any) -> Any:
        self.used.add(key)
        return self.raw.get(key, default)

    def number(self, key: str, default: float | None, *, low: float | None = None,
               high: float | None = None, low_open: bool = False, high_open: bool = False,
               required: bool = False) -> float | None:
        if required and key not in self.raw:
            raise ConfigError(self.key(key), "is required")
        value = self.get(key, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(self.key(key), f"must be a number, got {_show(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(self.key(key), f"must be finite, got {value}")
        if low is not None and (value <= low if low_open else value < low):
            raise ConfigError(self.key(key), f"must be {'>' if low_open else '≥'} {low}, "
                                             f"got {value:g}")
        if high is not None and (value >= high if high_open else value > high):
            raise ConfigError(self.key(key), f"must be {'<' if high_open else '≤'} {high}, "
                                             f"got {value:g}")
        return value

    def integer(self, key: str, default: int | None, *, low: int | None = None,
                required: bool = False) -> int:
        if required and key not in self.raw:
            raise ConfigError(self.key(key), "is required")
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(self.key(key), f"must be an integer, got {_show(value)}")
        if low is not None and value < low:
            raise ConfigError(self.key(key), f"must be ≥ {low}, got {value}")
        return value

    def string(self, key: str, default: str | None, choices: tuple[str, ...] | None = None
               ) -> str | None:
        value = self.get(key, default)
        if value is None:
            return None
        if not isinstance(value, str):
            raise ConfigError(self.key(key), f"must be a string, got {_show(value)}")
        if choices is not None and value not in choices:
            raise ConfigError(self.key(key), f"must be one of {', '.join(choices)}; "
                                             f"got {value!r}")
        return value

    def vector(self, key: str, default: Any, length: int, *, required: bool = False
               ) -> tuple[float, ...]:
        if required and key not in self.raw:
            raise ConfigError(self.key(key), "is required")
        return _vector(self.get(key, default), length, self.key(key))

    def strings(self, key: str, default: tuple[str, ...]) -> tuple[str, ...]:
        value = self.get(key, default)
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
            raise ConfigError(self.key(key), f"must be a list of strings, got {_show(value)}")
        return tuple(value)

    def done(self) -> None:
        unknown = sorted(set(self.raw) - self.used)
        if unknown:
            raise ConfigError(self.key(unknown[0]), "unknown key")


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _vector(value: Any, length: int, key: str) -> tuple[float, ...]:
    if (not isinstance(value, list | tuple) or len(value) != length
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
        raise ConfigError(key, f"must be a list of {length} numbers, got {_show(value)}")
    if not all(math.isfinite(v) for v in value):
        raise ConfigError(key, "must be finite")
    return tuple(float(v) for v in value)


def _scenario(raw: dict) -> ScenarioConfig:
    t = _Table(raw, "scenario")
    name = t.string("name", "paper")
    if not name or any(c in name for c in "/*$?#@ "):
        raise ConfigError("scenario.name", f"must be a non-empty key chunk without '/', '*', "
                                           f"'$', '?', '#', '@' or spaces, got {name!r}")
    out = ScenarioConfig(
        name=name,
        duration=t.number("duration", 60.0, low=0.0, low_open=True),
        seed=t.integer("seed", 0, low=0),
        settle_time=t.number("settle_time", 10.0, low=0.0))
    t.done()
    return out


def _control(raw: dict) -> ControlConfig:
    t = _Table(raw, "control")
    avoidance = t.string("avoidance", "consensus", AVOIDANCE_LAWS)
    a = t.number("a", 1.0, low=0.0, low_open=True)
    b = t.number("b", 1.0, low=0.0, low_open=True)
    if a > b:
        raise ConfigError("control.a", f"must be ≤ control.b (0 < a ≤ b), got a={a:g}, b={b:g}")
    d = t.number("d", 2.0, low=0.0, low_open=True)
    c = t.number("interaction_range", DEFAULT_RANGE[avoidance], low=0.0, low_open=True)
    if c <= d:
        raise ConfigError("control.interaction_range",
                          f"must be greater than control.d ({d:g}), got {c:g}")
    saturation = t.vector("saturation", (-0.3, 0.3), 2)
    if not saturation[0] < saturation[1]:
        raise ConfigError("control.saturation", f"needs min < max, got {list(saturation)}")
    waypoints = t.get("waypoints", [])
    if not isinstance(waypoints, list):
        raise ConfigError("control.waypoints", "must be a list of [t, x, y]")
    wp = tuple(_vector(w, 3, f"control.waypoints[{k}]") for k, w in enumerate(waypoints))
    if any(b_[0] <= a_[0] for a_, b_ in zip(wp, wp[1:], strict=False)):
        raise ConfigError("control.waypoints", "times must increase")
    out = ControlConfig(
        avoidance=avoidance,
        rate=t.number("rate", 20.0, low=0.0, low_open=True),
        a=a, b=b,
        h=t.number("h", 0.2, low=0.0, high=1.0, low_open=True, high_open=True),
        epsilon=t.number("epsilon", 0.1, low=0.0, low_open=True),
        kp=t.number("kp", 0.2, low=0.0),
        ki=t.number("ki", 0.05, low=0.0),
        c1_beta=t.number("c1_beta", 0.3, low=0.0),
        c1_gamma=t.number("c1_gamma", 0.25, low=0.0),
        d=d,
        d_obstacle=t.number("d_obstacle", 1.5, low=0.0, low_open=True),
        interaction_range=c,
        offset=t.number("offset", 0.2, low=0.0, low_open=True),
        saturation=saturation,
        goal=t.vector("goal", (8.0, -3.0), 2),
        waypoints=wp,
        v_max=t.number("v_max", None, low=0.0, low_open=True),
        omega_max=t.number("omega_max", None, low=0.0, low_open=True),
        delay_compensation=t.string("delay_compensation", "none", ("none", "extrapolate")))
    t.done()
    return out


def _world(raw: dict, control_rate: float) -> WorldConfig:
    t = _Table(raw, "world")
    rate = t.number("rate", 100.0, low=0.0, low_open=True)
    ratio = rate / control_rate
    if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-9:
        raise ConfigError("world.rate", f"must be a whole multiple of control.rate "
                                        f"({control_rate:g} Hz), got {rate:g}")
    out = WorldConfig(
        rate=rate,
        sensor_range=t.number("sensor_range", 5.0, low=0.0, low_open=True),
        robot_radius=t.number("robot_radius", 0.3, low=0.0, low_open=True),
        integrator=t.string("integrator", "arc", ("arc", "rk4")),
        pose_noise=t.number("pose_noise", 0.0, low=0.0),
        heading_noise=t.number("heading_noise", 0.0, low=0.0),
        obstacle_noise=t.number("obstacle_noise", 0.0, low=0.0))
    t.done()
    return out


def _robots(raw: Any) -> tuple[RobotConfig, ...]:
    if not isinstance(raw, list):
        raise ConfigError("robots", "must be an array of tables ([[robots]])")
    robots, seen = [], set()
    for k, item in enumerate(raw):
        t = _Table(item, f"robots[{k}]")
        rid = t.integer("id", None, low=0, required=True)
        if rid in seen:
            raise ConfigError(f"robots[{k}].id", f"duplicate robot id {rid}")
        seen.add(rid)
        robots.append(RobotConfig(rid, t.vector("pose", None, 3, required=True)))
        t.done()
    return tuple(sorted(robots, key=lambda r: r.id))


def _fleet(raw: dict, seed: int) -> tuple[RobotConfig, ...]:
    """A generated start layout: `count` robots on a grid or at seeded random places."""
    t = _Table(raw, "fleet")
    count = t.integer("count", None, low=1, required=True)
    layout = t.string("layout", "grid", ("grid", "random"))
    spacing = t.number("spacing", 2.0, low=0.0, low_open=True)
    origin = np.array(t.vector("origin", (0.0, 0.0), 2))
    heading = t.number("heading", 0.0)
    t.done()
    if layout == "grid":
        cols = math.ceil(math.sqrt(count))
        k = np.arange(count)
        xy = origin + spacing * np.stack([k % cols, k // cols], axis=-1)
    else:
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
        side = spacing * math.ceil(math.sqrt(count))
        xy = _random_layout(rng, count, side, 0.5 * spacing, origin)
    return tuple(RobotConfig(i, (float(x), float(y), heading)) for i, (x, y) in enumerate(xy))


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
        t = _Table(item, f"obstacles[{k}]")
        known = t.get("known", True)
        if not isinstance(known, bool):
            raise ConfigError(t.key("known"), f"must be true or false, got {_show(known)}")
        if not known:
            unknown.append(k)
        kind = t.string("type", None, ("circle", "segment", "polygon"))
        if kind is None:
            raise ConfigError(t.key("type"), "is required (circle, segment or polygon)")
        if kind == "circle":
            out.append(Circle(t.vector("center", None, 2, required=True),
                              t.number("radius", None, low=0.0, low_open=True, required=True)))
        elif kind == "segment":
            start, end = (t.vector("start", None, 2, required=True),
                          t.vector("end", None, 2, required=True))
            if start == end:
                raise ConfigError(t.key("end"), "must differ from start")
            out.append(Segment(start, end))
        else:
            vertices = t.get("vertices", None)
            if not isinstance(vertices, list) or len(vertices) < 3:
                raise ConfigError(t.key("vertices"), "must be a list of at least 3 [x, y]")
            out.append(Polygon(tuple(_vector(v, 2, f"{t.key('vertices')}[{i}]")
                                     for i, v in enumerate(vertices))))
        t.done()
    return tuple(out), tuple(unknown)


def _network(raw: dict) -> NetworkConfig:
    t = _Table(raw, "network")
    out = NetworkConfig(
        mode=t.string("mode", "peer", ("peer", "client")),
        listen=_endpoints(t, "listen"),
        connect=_endpoints(t, "connect"),
        world_listen=_endpoints(t, "world_listen", ("tcp/127.0.0.1:7447",)),
        zenoh_config=t.string("zenoh_config", None))
    t.done()
    return out


def _endpoints(t: _Table, key: str, default: tuple[str, ...] = ()) -> tuple[str, ...]:
    values = t.strings(key, default)
    for value in values:
        check_endpoint(value, t.key(key), listen=key != "connect")
    return values


def check_endpoint(value: str, key: str, listen: bool = False) -> str:
    """A Zenoh locator `proto/address[:port]`, e.g. `tcp/127.0.0.1:7447`.

    Port 0 (any free port) is allowed only where the endpoint is listened on.
    """
    proto, _, address = value.partition("/")
    if proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream") or not address:
        raise ConfigError(key, f"not a Zenoh endpoint (like tcp/127.0.0.1:7447): {value!r}")
    if proto in ("tcp", "udp", "tls", "quic", "ws"):
        host, sep, port = address.rpartition(":")
        low = 0 if listen else 1
        if not sep or not host or not port.isdigit() or not low <= int(port) < 65536:
            raise ConfigError(key, f"endpoint needs host:port with a port in {low}..65535: "
                                   f"{value!r}")
    return value


def _runtime(raw: dict) -> RuntimeConfig:
    t = _Table(raw, "runtime")
    out = RuntimeConfig(
        watchdog=t.number("watchdog", 0.5, low=0.0, low_open=True),
        neighbour_timeout=t.number("neighbour_timeout", 1.0, low=0.0, low_open=True),
        world_timeout=t.number("world_timeout", 1.0, low=0.0, low_open=True),
        on_world_lost=t.string("on_world_lost", "wait", ("wait", "exit")),
        join_timeout=t.number("join_timeout", 30.0, low=0.0, low_open=True),
        sense_phase=t.string("sense_phase", "staggered", ("staggered", "together")))
    t.done()
    return out


def _formation(raw: dict) -> FormationConfig:
    from zformation.control.formation import SHAPES

    t = _Table(raw, "formation")
    shape = t.string("shape", None, SHAPES)
    spacing = t.number("spacing", 2.0, low=0.0, low_open=True)
    offsets_raw = t.get("offsets", [])
    if not isinstance(offsets_raw, list):
        raise ConfigError("formation.offsets", "must be a list of [x, y]")
    offsets = tuple(_vector(o, 2, f"formation.offsets[{k}]") for k, o in enumerate(offsets_raw))
    if shape is not None and offsets:
        raise ConfigError("formation.offsets", "give either formation.shape or offsets, not both")
    if shape is None and not offsets:
        raise ConfigError("formation.shape", "is required (or give formation.offsets)")
    t.done()
    return FormationConfig(shape=shape, spacing=spacing, offsets=offsets)


def _planner(raw: dict, unknown: tuple[int, ...]) -> PlannerConfig:
    t = _Table(raw, "planner")
    out = PlannerConfig(
        kind=t.string("kind", "none", ("none", "path")),
        inflation=t.number("inflation", None, low=0.0),
        margin=t.number("margin", 0.5, low=0.0),
        lookahead=t.number("lookahead", None, low=0.0, low_open=True),
        stall_time=t.number("stall_time", 5.0, low=0.0, low_open=True),
        unknown=unknown)
    t.done()
    return out


def parse_config(raw: dict) -> Config:
    """Validate a TOML-shaped dict into a Config; raises ConfigError naming the key."""
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(unknown[0], "unknown section")
    for name in ("scenario", "control", "world"):
        if name not in raw:
            raise ConfigError(name, f"missing section [{name}]")
    scenario = _scenario(raw["scenario"])
    control = _control(raw["control"])
    world = _world(raw["world"], control.rate)
    if "robots" in raw and "fleet" in raw:
        raise ConfigError("fleet", "give either [[robots]] or [fleet], not both")
    if "fleet" in raw:
        robots = _fleet(raw["fleet"], scenario.seed)
    else:
        robots = _robots(raw.get("robots", []))
    if not robots:
        raise ConfigError("robots", "the fleet is empty: list [[robots]] or set [fleet] count")
    formation = _formation(raw["formation"]) if "formation" in raw else FormationConfig()
    obstacles, unknown = _obstacles(raw.get("obstacles", []))
    config = Config(
        scenario=scenario, control=control, world=world, robots=robots,
        obstacles=obstacles, planner=_planner(raw.get("planner", {}), unknown),
        network=_network(raw.get("network", {})),
        runtime=_runtime(raw.get("runtime", {})),
        links=parse_links(raw.get("links")),
        formation=formation)
    if formation.shape is not None or formation.offsets:
        from zformation.control.formation import validate_template

        validate_template(config)
    return config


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

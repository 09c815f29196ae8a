"""The grid of a sweep: axes over any config key, every point resolved and validated first.

An axis is ``KEY=V1,V2,...`` with values in the config's own syntax, as ``--set`` reads
them (TOML, else a plain string: ``links.delay=0,100ms,0.2s``), or ``KEY=[V1, V2, ...]``, a
TOML array of the values (for list values: ``control.goal=[[8, -3], [9, -4]]``). Arrays of
tables (``[[robots]]``, ``[[obstacles]]``, ``[[links.override]]``) cannot be swept. Each
point is one resolved config; its run is named by a hash of that config and the code.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zformation.config import load_config
from zformation.errors import ConfigError

ARRAYS_OF_TABLES = ("robots", "obstacles", "links.override")
SEED_KEY = "scenario.seed"


@dataclass(frozen=True)
class Axis:
    """One swept key: the column it fills, the config key it sets, each value as TOML."""

    column: str
    key: str
    texts: tuple[str, ...]
    cells: tuple[Any, ...] | None = None  # the column's values; None: the resolved config's


@dataclass(frozen=True)
class Point:
    """One run of the sweep: what it sets, its resolved config and the names derived from it."""

    overrides: tuple[str, ...]  # --set assignments, the sweep's own first
    cells: dict[str, Any]  # column -> value, for metrics.csv
    seed: int  # 0 .. seeds-1
    config_json: str
    run: str  # hash of the resolved config and the code: the run's file name
    twin: str  # hash of the resolved config without [links]: its unimpaired twin has it too
    unimpaired: bool


def toml_value(value: Any) -> str:
    """`value` (as tomllib returns it) written back as a TOML inline value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return "nan" if math.isnan(value) else repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(v)}" for k, v in value.items()) \
            + "}"
    raise TypeError(f"not a TOML value: {value!r}")


def parse_axis(text: str) -> Axis:
    """``--grid KEY=V1,V2,...`` or ``--grid 'KEY=[V1, V2, ...]'``."""
    key, sep, values = (part.strip() for part in text.partition("="))
    if not sep or len(key.split(".")) < 2 or not all(key.split(".")) or not values:
        raise ConfigError("--grid", f"needs SECTION.KEY=V1,V2,... got {text!r}")
    if values.startswith("["):
        try:
            array = tomllib.loads(f"v = {values}")["v"]
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("--grid", f"{key}: {values!r} is not a TOML array ({exc}); "
                                        f"list values go in an array of them: "
                                        f"'{key}=[[8, -3], [9, -4]]'") from None
        texts = tuple(toml_value(v) for v in array)
    else:
        texts = tuple(v.strip() for v in values.split(","))
    if not texts or not all(texts):
        raise ConfigError("--grid", f"{key}: an empty value in {values!r}")
    if len(set(texts)) < len(texts):
        raise ConfigError("--grid", f"{key}: a value given twice in {values!r}")
    return Axis(key, key, texts)


def _given(text: str) -> Any:
    """A value as --set reads it: TOML, else the plain string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _lookup(resolved: dict, key: str) -> tuple[bool, Any]:
    node: Any = resolved
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


def _check_keys(axes: list[Axis], raw: dict, seeds: int) -> None:
    keys = [a.key for a in axes]
    for key in keys:
        if keys.count(key) > 1:
            raise ConfigError("--grid", f"{key} is swept twice (a --grid and a shorthand?)")
        node: Any = raw
        for depth, part in enumerate(key.split(".")[:-1], 1):
            prefix = ".".join(key.split(".")[:depth])
            node = node.get(part) if isinstance(node, dict) else None
            if prefix in ARRAYS_OF_TABLES or isinstance(node, list):
                raise ConfigError("--grid", f"{key}: [[{prefix}]] is an array of tables, "
                                            f"which a sweep cannot vary: write one config "
                                            f"file per variant")
    if SEED_KEY in keys and seeds > 1:
        raise ConfigError("--seeds", f"give either --seeds or --grid {SEED_KEY}, not both")


def _digest(*parts: str) -> str:
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def build_grid(config_path: str, overrides: list[str], axes: list[Axis], seeds: int,
               code: str) -> list[Point]:
    """Every point of the grid (the first axis slowest, the seed fastest), each config
    loaded and validated: a bad key or value raises ConfigError before anything runs."""
    if seeds < 1:
        raise ConfigError("--seeds", "must be at least 1")
    base = load_config(config_path, overrides)
    with open(config_path, "rb") as f:  # readable: load_config read it
        raw = tomllib.load(f)
    _check_keys(axes, raw, seeds)
    seeded = SEED_KEY not in [a.key for a in axes]
    points = []
    for values in itertools.product(*(range(len(a.texts)) for a in axes)):
        sets = tuple(f"{a.key}={a.texts[k]}" for a, k in zip(axes, values, strict=True))
        for seed in range(seeds if seeded else 1):
            own = (*sets, f"{SEED_KEY}={base.scenario.seed + seed}") if seeded else sets
            try:
                config = load_config(config_path, [*overrides, *own])
            except ConfigError as exc:
                raise ConfigError("--grid", f"{', '.join(sets) or 'the base config'}: "
                                            f"{exc}") from None
            resolved = config.to_dict()
            cells = {}
            for a, k in zip(axes, values, strict=True):
                found, cell = _lookup(resolved, a.key)
                cells[a.column] = a.cells[k] if a.cells is not None else \
                    cell if found else _given(a.texts[k])
            config_json = config.to_json()
            resolved.pop("links")
            points.append(Point(
                overrides=(*overrides, *own), cells=cells, seed=seed, config_json=config_json,
                run=_digest(code, config_json),
                twin=_digest(code, json.dumps(resolved, sort_keys=True)),
                unimpaired=config.links.is_perfect))
    return points


def source_version(version: str) -> str:
    """The code's version for run hashes: the release and a hash of the package's source."""
    package = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        digest.update(path.relative_to(package).as_posix().encode() + b"\0")
        digest.update(path.read_bytes())
    return f"{version}+{digest.hexdigest()[:12]}"

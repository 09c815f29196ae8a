"""The config's schema toolkit: parsers ``(raw value, dotted key) -> value`` and tables.

Every parser raises ``ConfigError(dotted_key, …)`` for a value it refuses; ``parse_section``
builds a frozen dataclass from a TOML table with one parser per field, and ``check_keys``
refuses an unknown key with the closest known one: ``control.kpp: unknown key; did you mean
'kp'?``. ``zformation.config`` and ``config/links.py`` parse every table through here.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any, TypeVar

from zformation.errors import ConfigError

Parser = Callable[[Any, str], Any]
T = TypeVar("T")


def show(value: Any) -> str:
    """A value as an error message quotes it: its repr, cut at 40 characters."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def number(low: float | None = None, high: float | None = None, *, low_open: bool = False,
           high_open: bool = False) -> Parser:
    """A finite number (int or float, never a bool) within the bounds, as a float."""

    def parse(value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(key, f"must be a number, got {show(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(key, f"must be finite, got {value}")
        if low is not None and (value <= low if low_open else value < low):
            raise ConfigError(key, f"must be {'>' if low_open else '≥'} {low}, got {value:g}")
        if high is not None and (value >= high if high_open else value > high):
            raise ConfigError(key, f"must be {'<' if high_open else '≤'} {high}, got {value:g}")
        return value

    return parse


POSITIVE = number(0.0, low_open=True)
NON_NEGATIVE = number(0.0)
ANY_NUMBER = number()


def integer(low: int | None = None) -> Parser:
    def parse(value: Any, key: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"must be an integer, got {show(value)}")
        if low is not None and value < low:
            raise ConfigError(key, f"must be ≥ {low}, got {value}")
        return value

    return parse


def string(choices: tuple[str, ...] | None = None) -> Parser:
    def parse(value: Any, key: str) -> str:
        if not isinstance(value, str):
            raise ConfigError(key, f"must be a string, got {show(value)}")
        if choices is not None and value not in choices:
            raise ConfigError(key, f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    return parse


def vector(length: int) -> Parser:
    """A list of `length` finite numbers, as a tuple of floats."""

    def parse(value: Any, key: str) -> tuple[float, ...]:
        if (not isinstance(value, list | tuple) or len(value) != length
                or not all(isinstance(v, int | float) and not isinstance(v, bool)
                           for v in value)):
            raise ConfigError(key, f"must be a list of {length} numbers, got {show(value)}")
        if not all(math.isfinite(v) for v in value):
            raise ConfigError(key, "must be finite")
        return tuple(float(v) for v in value)

    return parse


def vectors(length: int, shape: str, minimum: int = 0) -> Parser:
    """A list of at least `minimum` vectors (`shape` names one in errors: "[x, y]")."""
    item = vector(length)

    def parse(value: Any, key: str) -> tuple[tuple[float, ...], ...]:
        if not isinstance(value, list) or len(value) < minimum:
            least = f"at least {minimum} " if minimum else ""
            raise ConfigError(key, f"must be a list of {least}{shape}")
        return tuple(item(v, f"{key}[{k}]") for k, v in enumerate(value))

    return parse


def boolean(value: Any, key: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(key, f"must be true or false, got {show(value)}")
    return value


def check_keys(raw: Mapping, known: Iterable[str], name: str, what: str = "key") -> None:
    """Refuse the first key of the table `raw` (named `name`; "" for the file's top level)
    that is not `known`, naming the known one closest to it if any is close."""
    known = list(known)
    unknown = sorted(str(k) for k in raw if k not in known)
    if unknown:
        close = difflib.get_close_matches(unknown[0], known, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"{name}.{unknown[0]}" if name else unknown[0], f"unknown {what}{hint}")


def _required(cls: type, name: str) -> bool:
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def parse_section(cls: type[T], raw: Any, name: str, parsers: Mapping[str, Parser]) -> T:
    """``cls(**parsed)`` from the TOML table `raw`: keys the table does not know are
    errors, the keys present go through their parsers (in table order), absent keys take
    the dataclass defaults, and a field without a default is required."""
    if not isinstance(raw, dict):
        raise ConfigError(name, f"must be a table, got {type(raw).__name__}")
    check_keys(raw, parsers, name)
    values = {}
    for key, parse in parsers.items():
        if key in raw:
            values[key] = parse(raw[key], f"{name}.{key}")
        elif _required(cls, key):
            raise ConfigError(f"{name}.{key}", "is required")
    return cls(**values)

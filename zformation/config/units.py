"""Parse configuration quantities with units: durations, probabilities and lengths.

Every parser takes the raw TOML/JSON value and the dotted config key that holds it, returns
a float in SI units (seconds, a fraction in [0, 1], metres) and raises `ConfigError` naming
that key for anything else. Booleans are never numbers here, even though Python says so.

* Durations: a number of seconds (``0.1``) or a string with a unit: ``"100ms"``, ``"1.5s"``,
  ``"250us"`` (also ``"250µs"``), ``"20ns"``. A bare numeric string is refused, because `tc`
  reads ``"100"`` as microseconds and nobody should have to remember that.
* Probabilities: a fraction (``0.2``) or a percentage string (``"20%"``).
* Lengths: a number of metres (``50``, ``inf``) or a string ``"50m"`` / ``"1.5km"``.
"""

import math
import re

from zformation.errors import ConfigError

_NUMBER_WITH_UNIT = re.compile(r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([^\d\s.+-]*)\s*")

_SECONDS_PER = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9}
_METRES_PER = {"m": 1.0, "km": 1e3}


def _number(value: object) -> float | None:
    """`value` as a float if it is a real number (not a bool), else None."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value)


def _split_unit(text: str, key: str, example: str) -> tuple[float, str]:
    match = _NUMBER_WITH_UNIT.fullmatch(text)
    if match is None:
        raise ConfigError(key, f"cannot read {text!r}; write e.g. {example!r}")
    return float(match.group(1)), match.group(2)


def _quantity(value: object, key: str, units: dict[str, float], what: str, unit_kind: str,
              example: str) -> float:
    """A plain number (already in SI units) or a string with one of `units`, in SI units."""
    amount = _number(value)
    if amount is not None:
        return amount
    if not isinstance(value, str):
        raise ConfigError(key, f"must be {what}, got {value!r}")
    number, unit = _split_unit(value, key, example)
    if unit not in units:
        raise ConfigError(key, f"{value!r} needs a {unit_kind} unit ({', '.join(units)}), "
                               f"e.g. {example!r}")
    return number * units[unit]


def parse_duration(value: object, key: str) -> float:
    """A non-negative, finite duration in seconds (see the module docstring for the forms)."""
    seconds = _quantity(value, key, _SECONDS_PER, "a duration like '100ms' or seconds", "time",
                        "100ms")
    if not math.isfinite(seconds) or seconds < 0:
        raise ConfigError(key, f"must be a finite duration >= 0, got {value!r}")
    return seconds


def parse_probability(value: object, key: str) -> float:
    """A probability in [0, 1], given as a fraction or as a percentage string like '20%'."""
    fraction = _number(value)
    if fraction is None:
        if not isinstance(value, str) or not value.strip().endswith("%"):
            raise ConfigError(
                key, f"must be a probability in [0, 1] or a percentage like '20%', got {value!r}"
            )
        amount, unit = _split_unit(value, key, "20%")
        if unit != "%":
            raise ConfigError(key, f"cannot read {value!r}; write e.g. '20%'")
        fraction = amount / 100.0
    if not 0.0 <= fraction <= 1.0:
        raise ConfigError(key, f"must be a probability in [0, 1], got {value!r}")
    return fraction


def parse_length(value: object, key: str) -> float:
    """A length >= 0 in metres (may be infinite), given as a number or as '50m' / '1.5km'."""
    metres = _quantity(value, key, _METRES_PER, "a length in metres", "length", "50m")
    if math.isnan(metres) or metres < 0:
        raise ConfigError(key, f"must be a length >= 0 in metres, got {value!r}")
    return metres

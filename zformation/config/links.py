"""Link settings: every robot-to-robot link's impairments, parsed and validated.

The ``[links]`` table is the default for every link; each ``[[links.override]]``
entry (``from``, ``to``: robot ids) changes one directed link, and keys it leaves out come
from ``[links]``. Unknown keys, wrong types and out-of-range values raise `ConfigError`.
Times are seconds or strings with a unit (``"100ms"``, ``"1.5s"``, ``"250us"``); probabilities
and correlations are fractions or percentages (``0.2`` or ``"20%"``); the range is metres.
The ``ge_*`` keys act only with ``loss_model = "gemodel"``, the ``state_*`` keys only with
``"state"``, ``loss`` and ``loss_correlation`` only with ``"random"``. In JSON (the stored
config, live changes) ``null`` means the default for ``ge_r``, ``state_p31`` and ``range``::

    [links]
    delay = "50ms"
    jitter = "10ms"
    distribution = "normal"
    loss = "2%"

    [[links.override]]        # robot 1 hears robot 3 badly
    from = 3
    to = 1
    loss_model = "gemodel"
    ge_p = "5%"
    ge_r = "30%"

=========================  =========  ======================================================
key                        default    meaning (netem option)
=========================  =========  ======================================================
``delay``                  0          base delay (``delay TIME``)
``jitter``                 0          delay spread (``delay TIME JITTER``); see net/links.py
``delay_correlation``      0          lag-1 correlation of the jitter draws (``... CORR``)
``distribution``           "uniform"  "uniform" | "normal" | "pareto" | "paretonormal"
``loss_model``             "random"   "random" | "gemodel" | "state"
``loss``                   0          random loss probability (``loss random PERCENT``)
``loss_correlation``       0          correlation of the random-loss draws
``ge_p``                   0          Gilbert-Elliott: P(good -> bad) (``loss gemodel p``)
``ge_r``                   1 - ge_p   Gilbert-Elliott: P(bad -> good)
``ge_1_h``                 1          Gilbert-Elliott: loss probability in the bad state
``ge_1_k``                 0          Gilbert-Elliott: loss probability in the good state
``state_p13``              0          4-state: P(1 -> 3), start of a loss burst
``state_p31``              1 - p13    4-state: P(3 -> 1), end of the burst period
``state_p32``              0          4-state: P(3 -> 2), received packet inside a burst
``state_p23``              1          4-state: P(2 -> 3), lost again inside a burst
``state_p14``              0          4-state: P(1 -> 4), isolated loss
``duplicate``              0          duplication probability (``duplicate PERCENT``)
``duplicate_correlation``  0          correlation of the duplication draws
``reorder``                0          probability to deliver at once (``reorder PERCENT``)
``reorder_correlation``    0          correlation of the reorder draws
``reorder_gap``            1          ``gap G``: only after G - 1 delayed messages
``corrupt``                0          probability to flip one random bit (``corrupt PERCENT``)
``corrupt_correlation``    0          correlation of the corruption draws
``range``                  inf        metres; a sender farther away is never heard
=========================  =========  ======================================================

What the settings do, and how closely netem is followed: ``zformation/net/links.py``.
"""

import dataclasses
import math
from dataclasses import dataclass, field

from zformation.config.schema import Parser, boolean, integer, parse_section, string
from zformation.config.units import parse_duration, parse_length, parse_probability
from zformation.errors import ConfigError

DISTRIBUTIONS = ("uniform", "normal", "pareto", "paretonormal")
LOSS_MODELS = ("random", "gemodel", "state")


@dataclass(frozen=True)
class LinkParams:
    """One directed link's impairments, in seconds, fractions and metres (see module docs;
    what they do: ``zformation/net/links.py``)."""

    delay: float = 0.0
    jitter: float = 0.0
    delay_correlation: float = 0.0
    distribution: str = "uniform"
    loss_model: str = "random"
    loss: float = 0.0
    loss_correlation: float = 0.0
    ge_p: float = 0.0
    ge_r: float | None = None  # None: 1 - ge_p
    ge_1_h: float = 1.0
    ge_1_k: float = 0.0
    state_p13: float = 0.0
    state_p31: float | None = None  # None: 1 - state_p13
    state_p32: float = 0.0
    state_p23: float = 1.0
    state_p14: float = 0.0
    duplicate: float = 0.0
    duplicate_correlation: float = 0.0
    reorder: float = 0.0
    reorder_correlation: float = 0.0
    reorder_gap: int = 1
    corrupt: float = 0.0
    corrupt_correlation: float = 0.0
    range: float = math.inf

    @classmethod
    def perfect(cls) -> "LinkParams":
        """A link that delivers everything at once and intact (all defaults)."""
        return cls()

    @property
    def is_perfect(self) -> bool:
        return (
            self.delay == 0.0
            and self.jitter == 0.0
            and not self.can_lose
            and self.duplicate == 0.0
            and self.reorder == 0.0
            and self.corrupt == 0.0
            and self.range == math.inf
        )

    @property
    def can_lose(self) -> bool:
        """Whether the loss model can ever drop a message (both chains start in state 1)."""
        if self.loss_model == "gemodel":
            return self.ge_p > 0.0 or self.ge_1_k > 0.0
        if self.loss_model == "state":
            return self.state_p13 > 0.0 or self.state_p14 > 0.0
        return self.loss > 0.0

    @property
    def ge_r_value(self) -> float:
        return 1.0 - self.ge_p if self.ge_r is None else self.ge_r

    @property
    def state_p31_value(self) -> float:
        return 1.0 - self.state_p13 if self.state_p31 is None else self.state_p31


@dataclass(frozen=True)
class LinksConfig:
    """Impairments of every directed link: a default and per-(from_id, to_id) overrides."""

    default: LinkParams = field(default_factory=LinkParams)
    overrides: dict[tuple[int, int], LinkParams] = field(default_factory=dict)

    def for_link(self, src: int, dst: int) -> LinkParams:
        return self.overrides.get((src, dst), self.default)

    @property
    def is_perfect(self) -> bool:
        return self.default.is_perfect and all(p.is_perfect for p in self.overrides.values())

    def to_dict(self) -> dict:
        """The ``[links]`` table of these settings (JSON-able, overrides in link order)."""
        out = link_params_to_dict(self.default)
        if self.overrides:
            out["override"] = [{"from": src, "to": dst, **link_params_to_dict(p)}
                               for (src, dst), p in sorted(self.overrides.items())]
        return out


# --- parsing -----------------------------------------------------------------------------


def _optional_probability(value: object, key: str) -> float | None:
    return None if value is None else parse_probability(value, key)


def _range(value: object, key: str) -> float:
    return math.inf if value is None else parse_length(value, key)


_PARSERS: dict[str, Parser] = {
    "delay": parse_duration,
    "jitter": parse_duration,
    "delay_correlation": parse_probability,
    "distribution": string(DISTRIBUTIONS),
    "loss_model": string(LOSS_MODELS),
    "loss": parse_probability,
    "loss_correlation": parse_probability,
    "ge_p": parse_probability,
    "ge_r": _optional_probability,
    "ge_1_h": parse_probability,
    "ge_1_k": parse_probability,
    "state_p13": parse_probability,
    "state_p31": _optional_probability,
    "state_p32": parse_probability,
    "state_p23": parse_probability,
    "state_p14": parse_probability,
    "duplicate": parse_probability,
    "duplicate_correlation": parse_probability,
    "reorder": parse_probability,
    "reorder_correlation": parse_probability,
    "reorder_gap": integer(1),
    "corrupt": parse_probability,
    "corrupt_correlation": parse_probability,
    "range": _range,
}
_ROBOT_ID = integer(0)


def _params_from_table(table: dict, prefix: str) -> LinkParams:
    """Validated `LinkParams` from a flat table of link keys; errors name ``prefix.key``."""
    params = parse_section(LinkParams, table, prefix, _PARSERS)
    if params.reorder > 0.0 and params.delay == 0.0:
        raise ConfigError(f"{prefix}.reorder", "needs a delay > 0 (as in netem)")
    if params.state_p13 + params.state_p14 > 1.0 + 1e-12:
        raise ConfigError(f"{prefix}.state_p14", "state_p13 + state_p14 must be <= 1")
    if params.state_p31_value + params.state_p32 > 1.0 + 1e-12:
        raise ConfigError(f"{prefix}.state_p32", "state_p31 + state_p32 must be <= 1")
    return params


def _robot_id(entry: dict, name: str, prefix: str) -> int:
    if name not in entry:
        raise ConfigError(f"{prefix}.{name}", "is required (a robot id)")
    return _ROBOT_ID(entry[name], f"{prefix}.{name}")


def parse_links(table: dict | None) -> LinksConfig:
    """The `LinksConfig` of a parsed ``[links]`` TOML table (None: every link perfect)."""
    if table is None:
        return LinksConfig()
    if not isinstance(table, dict):
        raise ConfigError("links", "must be a table")
    base = {k: v for k, v in table.items() if k != "override"}
    default = _params_from_table(base, "links")
    entries = table.get("override", [])
    if not isinstance(entries, list):
        raise ConfigError("links.override", "must be an array of tables ([[links.override]])")
    overrides: dict[tuple[int, int], LinkParams] = {}
    for index, entry in enumerate(entries):
        prefix = f"links.override[{index}]"
        if not isinstance(entry, dict):
            raise ConfigError(prefix, "must be a table with from, to and link settings")
        link = (_robot_id(entry, "from", prefix), _robot_id(entry, "to", prefix))
        if link[0] == link[1]:
            raise ConfigError(f"{prefix}.to", f"a robot has no link to itself ({link[0]})")
        if link in overrides:
            raise ConfigError(prefix, f"second override for link {link[0]} -> {link[1]}")
        changes = {k: v for k, v in entry.items() if k not in ("from", "to")}
        overrides[link] = _params_from_table(base | changes, prefix)
    return LinksConfig(default, overrides)


def link_params_to_dict(p: LinkParams) -> dict:
    """The config keys of `p` as a JSON-able dict (an infinite range becomes None)."""
    values = dataclasses.asdict(p)
    if values["range"] == math.inf:
        values["range"] = None
    return values


def apply_change(params: LinkParams, change: dict) -> LinkParams:
    """`params` with the keys of `change` replaced (validated); ``clear = true`` starts from a
    perfect link, so ``{"clear": true}`` alone removes every impairment."""
    if not isinstance(change, dict):
        raise ConfigError("impair", "must be a table of link settings")
    settings = dict(change)
    clear = boolean(settings.pop("clear", False), "impair.clear")
    base = {} if clear else link_params_to_dict(params)
    return _params_from_table(base | settings, "impair")

"""Link impairments, like Linux ``tc netem`` but inside the application (pure: no I/O, no clocks).

Each directed robot-to-robot link j -> i has a `Link` on the receiving side. For every message
that arrives from j, `Link.offer` decides, as netem does and in netem's order, whether to
duplicate it, lose it, corrupt one bit of it, and when to deliver it (delay with jitter, or
"reorder": deliver at once). A message from a robot farther away than the link's range is not
received at all. Each delivery carries its own time, so jitter reorders messages as in netem;
`LinkQueue` holds them until they are due. Randomness comes only from the numpy Generator the
caller passes per link, so equal seeds give equal decisions.

Configuration: the ``[links]`` table is the default for every link; each ``[[links.override]]``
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
``jitter``                 0          delay spread (``delay TIME JITTER``); see below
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

Semantics, with the netem source they follow (Linux ``net/sched/sch_netem.c``: `netem_enqueue`,
`tabledist`, `loss_gilb_ell`, `loss_4state`; iproute2 ``tc/q_netem.c``, ``netem/*.c``, and
tc-netem(8)):

* Order: duplicate, then loss, then corruption, then delay or reorder. A duplicate is made by
  counting copies (1 + duplicated - lost), so a lost duplicated message still delivers one
  copy; the extra copy goes through loss, corruption and delay again on its own, as netem
  re-enqueues the clone at the root qdisc with duplication switched off.
* Delay = ``delay + jitter * T(u)`` with u uniform and T netem's table: uniform T = 2u - 1
  (delay +- jitter, std jitter/sqrt(3)); normal T = Phi^-1(u) (std jitter); pareto
  T = 4/3 ((1-u)^(-1/3) - 1.5), a Pareto of shape 3 centred (>= delay - 2/3 jitter);
  paretonormal T = (normal + 3 pareto) / 4 at the same u, as ``paretonormal.c`` builds it
  (>= delay - 1.5 jitter). We compute T analytically instead of from 4096-entry tables but
  keep the tables' clipping to +-32767/8192 (so a delay never exceeds delay + 4 jitter).
  Without a distribution netem's kernel uses uniform, so that is the default here too. A
  negative result is sent at once (delay 0), as netem sends packets whose time is past.
* Reorder (``reorder P [CORR] gap G``): once at least G - 1 messages were delayed since the
  last reordered one, a message is delivered at once with probability P, else delayed; G
  defaults to 1 (every message is a candidate), as in tc. As tc does, reorder needs delay > 0.
* Gilbert-Elliott: in the good state move to bad with p, then lose with 1-k; in the bad state
  move to good with r, then lose with 1-h (the loss uses the state before the move). Defaults
  r = 1 - p, 1-h = 1, 1-k = 0, as tc. Mean burst 1/r and loss p/(p+r) for the simple model.
* 4-state model (states 1: received in gap, 2: received in burst, 3: lost in burst,
  4: isolated loss): a message is lost iff the chain enters state 3 or 4. Defaults p31 =
  1 - p13, p32 = 0, p23 = 1, p14 = 0, as tc. Needs p13 + p14 <= 1 and p31 + p32 <= 1.
* Correlation (deliberate difference): netem mixes ``next = (1-rho) fresh + rho last`` on the
  uniform, which keeps lag-1 correlation rho but narrows the distribution, so ``loss 20% 50%``
  in netem loses about 3 %, not 20 %. We apply the same AR(1) idea on a Gaussian scale and map
  back with Phi (a Gaussian copula), scaled so the uniforms' lag-1 correlation is exactly
  rho: rates, means and spreads stay as configured and only the memory changes.
* Corruption flips one bit of a random byte (an empty payload is left alone). The receiver's
  decoder must reject it; the model only reports the changed bytes.
* Range: checked first, before any random draw; out-of-range messages count as dropped.
"""

import dataclasses
import difflib
import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any, Generic, TypeVar

import numpy as np

from zformation.config.units import parse_duration, parse_length, parse_probability
from zformation.errors import ConfigError

DISTRIBUTIONS = ("uniform", "normal", "pareto", "paretonormal")
LOSS_MODELS = ("random", "gemodel", "state")


@dataclass(frozen=True)
class LinkParams:
    """One directed link's impairments, in seconds, fractions and metres (see module docs)."""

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


# --- parsing -----------------------------------------------------------------------------


def _choice(options: tuple[str, ...]) -> Callable[[object, str], str]:
    def parse(value: object, key: str) -> str:
        if value not in options:
            raise ConfigError(key, f"must be one of {', '.join(options)}; got {value!r}")
        return str(value)

    return parse


def _optional_probability(value: object, key: str) -> float | None:
    return None if value is None else parse_probability(value, key)


def _gap(value: object, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(key, f"must be a whole number of messages >= 1, got {value!r}")
    return value


def _range(value: object, key: str) -> float:
    return math.inf if value is None else parse_length(value, key)


_PARSERS: dict[str, Callable[[object, str], Any]] = {
    "delay": parse_duration,
    "jitter": parse_duration,
    "delay_correlation": parse_probability,
    "distribution": _choice(DISTRIBUTIONS),
    "loss_model": _choice(LOSS_MODELS),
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
    "reorder_gap": _gap,
    "corrupt": parse_probability,
    "corrupt_correlation": parse_probability,
    "range": _range,
}


def _params_from_table(table: dict, prefix: str) -> LinkParams:
    """Validated `LinkParams` from a flat table of link keys; errors name ``prefix.key``."""
    for key in table:
        if key not in _PARSERS:
            close = difflib.get_close_matches(str(key), _PARSERS, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"{prefix}.{key}", f"unknown link setting{hint}")
    params = LinkParams(**{k: _PARSERS[k](v, f"{prefix}.{k}") for k, v in table.items()})
    if params.reorder > 0.0 and params.delay == 0.0:
        raise ConfigError(f"{prefix}.reorder", "needs a delay > 0 (as in netem)")
    if params.state_p13 + params.state_p14 > 1.0 + 1e-12:
        raise ConfigError(f"{prefix}.state_p14", "state_p13 + state_p14 must be <= 1")
    if params.state_p31_value + params.state_p32 > 1.0 + 1e-12:
        raise ConfigError(f"{prefix}.state_p32", "state_p31 + state_p32 must be <= 1")
    return params


def _robot_id(entry: dict, name: str, prefix: str) -> int:
    value = entry.get(name)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigError(f"{prefix}.{name}", f"must be a robot id (an int >= 0), got {value!r}")
    return value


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
    clear = settings.pop("clear", False)
    if not isinstance(clear, bool):
        raise ConfigError("impair.clear", f"must be true or false, got {clear!r}")
    base = {} if clear else link_params_to_dict(params)
    return _params_from_table(base | settings, "impair")


# --- the per-link state machine ------------------------------------------------------------

_TABLE_MAX = 32767 / 8192  # netem tables are s16 scaled by NETEM_DIST_SCALE = 8192
_STANDARD_NORMAL = NormalDist()
_U_LOW = _STANDARD_NORMAL.cdf(-4.0)  # SHRT_MIN / 8192
_U_HIGH = _STANDARD_NORMAL.cdf(_TABLE_MAX)


def _normal_quantile(u: float) -> float:
    return _STANDARD_NORMAL.inv_cdf(min(max(u, _U_LOW), _U_HIGH))


def _pareto_quantile(u: float) -> float:
    return min(4.0 / 3.0 * ((1.0 - u) ** (-1.0 / 3.0) - 1.5), _TABLE_MAX)


_QUANTILES: dict[str, Callable[[float], float]] = {
    "uniform": lambda u: 2.0 * u - 1.0,
    "normal": _normal_quantile,
    "pareto": _pareto_quantile,
    "paretonormal": lambda u: (_normal_quantile(u) + 3.0 * _pareto_quantile(u)) / 4.0,
}


class _CorrelatedUniform:
    """Uniform(0, 1) draws with lag-1 correlation rho: an AR(1) Gaussian mapped through Phi.

    The Gaussian coefficient 2 sin(pi rho / 6) makes the uniforms' own correlation rho."""

    __slots__ = ("_z",)

    def __init__(self) -> None:
        self._z: float | None = None

    def draw(self, rng: np.random.Generator, rho: float) -> float:
        if rho == 0.0:
            return rng.random()
        fresh = rng.standard_normal()
        if self._z is None:
            self._z = fresh
        else:
            a = 2.0 * math.sin(math.pi * rho / 6.0)
            self._z = a * self._z + math.sqrt(1.0 - a * a) * fresh
        return 0.5 * math.erfc(-self._z / math.sqrt(2.0))


_LOSS_KEYS = ("loss_model", *(k for k in _PARSERS if k.startswith(("ge_", "state_"))))
_REORDER_KEYS = ("reorder", "reorder_gap")


def _changed(old: LinkParams, new: LinkParams, keys: tuple[str, ...]) -> bool:
    return any(getattr(old, key) != getattr(new, key) for key in keys)


class Link:
    """One directed link's impairment state machine; `offer` decides each message's fate."""

    def __init__(self, params: LinkParams, rng: np.random.Generator):
        self.params = params
        self._perfect = params.is_perfect
        self._rng = rng
        self._delay_rnd = _CorrelatedUniform()
        self._loss_rnd = _CorrelatedUniform()
        self._duplicate_rnd = _CorrelatedUniform()
        self._reorder_rnd = _CorrelatedUniform()
        self._corrupt_rnd = _CorrelatedUniform()
        self._loss_state = 1  # Gilbert-Elliott: 1 good, 2 bad; 4-state: 1..4 (module docs)
        self._delayed_since_reorder = 0  # netem's q->counter
        self.received = 0  # messages offered
        self.dropped = 0  # copies lost (out of range, or by the loss model)
        self.out_of_range = 0  # of the dropped, those beyond the range
        self.duplicated = 0
        self.reordered = 0
        self.corrupted = 0

    def set_params(self, params: LinkParams) -> None:
        """Change the impairments live; counters, RNG and correlation memory are kept.

        The loss chain restarts in state 1 when its settings change, and the reorder gap
        count restarts when the reorder settings change (netem resets both on a change)."""
        if _changed(self.params, params, _LOSS_KEYS):
            self._loss_state = 1
        if _changed(self.params, params, _REORDER_KEYS):
            self._delayed_since_reorder = 0
        self.params = params
        self._perfect = params.is_perfect

    def counters(self) -> dict[str, int]:
        return {
            "received": self.received,
            "dropped": self.dropped,
            "out_of_range": self.out_of_range,
            "duplicated": self.duplicated,
            "reordered": self.reordered,
            "corrupted": self.corrupted,
        }

    def offer(self, payload: bytes, now: float, distance: float = 0.0) -> list[tuple[float, bytes]]:
        """The deliveries ``(deliver_at, payload)`` of one message arriving at `now` from a
        sender `distance` metres away: none if lost, two if duplicated, bytes changed if
        corrupted. Times are in the caller's clock (seconds)."""
        self.received += 1
        if self._perfect:
            return [(now, payload)]
        p = self.params
        if distance > p.range:
            self.dropped += 1
            self.out_of_range += 1
            return []
        copies = 1
        if p.duplicate > 0.0 and (
            self._duplicate_rnd.draw(self._rng, p.duplicate_correlation) < p.duplicate
        ):
            copies += 1
        if self._loss_event():
            copies -= 1
        if copies == 0:
            self.dropped += 1
            return []
        deliveries = []
        if copies == 2:
            self.duplicated += 1
            if self._loss_event():  # the clone passes loss, corruption and delay again
                self.dropped += 1
            else:
                deliveries.append(self._corrupt_and_schedule(payload, now))
        deliveries.append(self._corrupt_and_schedule(payload, now))
        return deliveries

    def _loss_event(self) -> bool:
        p = self.params
        if p.loss_model == "gemodel":
            return self._gilbert_elliott_loss(p)
        if p.loss_model == "state":
            return self._four_state_loss(p)
        return p.loss > 0.0 and self._loss_rnd.draw(self._rng, p.loss_correlation) < p.loss

    def _gilbert_elliott_loss(self, p: LinkParams) -> bool:
        rng = self._rng
        if self._loss_state == 1:
            if rng.random() < p.ge_p:
                self._loss_state = 2
            return rng.random() < p.ge_1_k
        if rng.random() < p.ge_r_value:
            self._loss_state = 1
        return rng.random() < p.ge_1_h

    def _four_state_loss(self, p: LinkParams) -> bool:
        u = self._rng.random()
        state = self._loss_state
        if state == 1:
            if u < p.state_p14:
                state = 4
            elif u < p.state_p14 + p.state_p13:
                state = 3
        elif state == 2:
            if u < p.state_p23:
                state = 3
        elif state == 3:
            if u < p.state_p32:
                state = 2
            elif u < p.state_p32 + p.state_p31_value:
                state = 1
        else:
            state = 1
        self._loss_state = state
        return state >= 3

    def _corrupt_and_schedule(self, payload: bytes, now: float) -> tuple[float, bytes]:
        p = self.params
        if (
            p.corrupt > 0.0
            and self._corrupt_rnd.draw(self._rng, p.corrupt_correlation) < p.corrupt
            and payload
        ):
            corrupted = bytearray(payload)
            corrupted[int(self._rng.integers(len(payload)))] ^= 1 << int(self._rng.integers(8))
            payload = bytes(corrupted)
            self.corrupted += 1
        return self._deliver_at(now), payload

    def _deliver_at(self, now: float) -> float:
        p = self.params
        if (
            p.reorder > 0.0
            and self._delayed_since_reorder >= p.reorder_gap - 1
            and self._reorder_rnd.draw(self._rng, p.reorder_correlation) < p.reorder
        ):
            self._delayed_since_reorder = 0
            self.reordered += 1
            return now
        self._delayed_since_reorder += 1
        delay = p.delay
        if p.jitter > 0.0:
            u = self._delay_rnd.draw(self._rng, p.delay_correlation)
            delay += p.jitter * _QUANTILES[p.distribution](u)
        return now + max(delay, 0.0)


T = TypeVar("T")


class LinkQueue(Generic[T]):
    """Pending deliveries of one receiver, released in delivery-time order.

    Equal times come out in `seq_tiebreak` order, then in push order: deterministic."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, int, T]] = []
        self._pushed = 0

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, deliver_at: float, seq_tiebreak: int, payload: T) -> None:
        heapq.heappush(self._heap, (deliver_at, seq_tiebreak, self._pushed, payload))
        self._pushed += 1

    def pop_due(self, now: float) -> list[T]:
        """Every payload due at or before `now`, earliest first."""
        due = []
        while self._heap and self._heap[0][0] <= now:
            due.append(heapq.heappop(self._heap)[3])
        return due

    def next_due(self) -> float | None:
        return self._heap[0][0] if self._heap else None

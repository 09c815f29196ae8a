"""Link impairments, like Linux ``tc netem`` but inside the application (pure: no I/O, no clocks).

Each directed robot-to-robot link j -> i has a `Link` on the receiving side. For every message
that arrives from j, `Link.offer` decides, as netem does and in netem's order, whether to
duplicate it, lose it, corrupt one bit of it, and when to deliver it (delay with jitter, or
"reorder": deliver at once). A message from a robot farther away than the link's range is not
received at all. Each delivery carries its own time, so jitter reorders messages as in netem;
`LinkQueue` holds them until they are due. Randomness comes only from the numpy Generator the
caller gives per link (made on the link's first draw, so that a process whose links stay
perfect never loads ``numpy.random``), so equal seeds give equal decisions.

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

The settings, their defaults and how ``[links]`` gives them: ``zformation/config/links.py``.
"""

from __future__ import annotations

import dataclasses
import functools
import heapq
import math
from collections.abc import Callable
from statistics import NormalDist
from typing import Generic, TypeVar

import numpy as np

from zformation.config.links import LinkParams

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


_LOSS_KEYS = ("loss_model", *(f.name for f in dataclasses.fields(LinkParams)
                              if f.name.startswith(("ge_", "state_"))))
_REORDER_KEYS = ("reorder", "reorder_gap")


def _changed(old: LinkParams, new: LinkParams, keys: tuple[str, ...]) -> bool:
    return any(getattr(old, key) != getattr(new, key) for key in keys)


def _fixed(p: LinkParams) -> bool:
    """Only a fixed delay and uncorrelated random loss: each message one draw at most."""
    return (p.loss_model == "random" and p.loss_correlation == 0.0 and not (
        p.duplicate > 0.0 or p.corrupt > 0.0 or p.reorder > 0.0 or p.jitter > 0.0))


class Link:
    """One directed link's impairment state machine; `offer` decides each message's fate."""

    def __init__(self, params: LinkParams, make_rng: Callable[[], np.random.Generator]):
        self.params = params
        self._perfect = params.is_perfect
        self._fixed = _fixed(params)
        self._make_rng = make_rng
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

    @functools.cached_property
    def _rng(self) -> np.random.Generator:
        return self._make_rng()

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
        self._fixed = _fixed(params)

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
        if self._fixed:  # what the steps below come to, with the same draw
            if p.loss > 0.0 and self._rng.random() < p.loss:
                self.dropped += 1
                return []
            self._delayed_since_reorder += 1
            return [(now + max(p.delay, 0.0), payload)]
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

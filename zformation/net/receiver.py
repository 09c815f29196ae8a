"""Robot i's receiving side of the links j → i: impairments, delivery, latest states, diagnostics.

Pure (no zenoh, no clock): the robot process and the batch simulation both feed it the
states they receive and ask it, at each control tick, which neighbour states to use.
Times are the caller's clock: simulated seconds in lockstep and batch, wall-clock seconds
in real time.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Sequence
from collections.abc import Set as AbstractSet

import numpy as np

from zformation.agent.robot import NeighbourView
from zformation.config import Config
from zformation.config.links import apply_change
from zformation.net.links import Link, LinkQueue
from zformation.net.messages import MessageError, State

LINK_STREAM = 0x11AC  # SeedSequence key that separates link randomness from the world's
DUE_SLACK = 1e-9  # s: a delivery due at t_k up to rounding is delivered at t_k


AGE_WINDOW = 256  # age_p95 is over the last this many states used from a link


def report_due(tick: int, robot_id: int, every: int) -> bool:
    """Whether robot `robot_id` sends its /links report after `tick`: once every `every`
    ticks, at a phase set by its id so that a fleet does not report all at once."""
    return (tick + 1 + robot_id) % every == 0


class Moments:
    """Running count, mean and population standard deviation (Welford): O(1) per value,
    so a report costs the same at any point of a run."""

    def __init__(self) -> None:
        self.count, self.mean, self._m2 = 0, 0.0, 0.0

    def add(self, x: float) -> None:
        self.count += 1
        delta = x - self.mean
        self.mean += delta / self.count
        self._m2 += delta * (x - self.mean)

    @property
    def std(self) -> float:
        return math.sqrt(self._m2 / self.count) if self.count else 0.0


class Tally:
    """Running count and mean (as ``Moments`` has them), the max, and the last AGE_WINDOW
    values for a percentile: what a report says of the ages of the states used."""

    def __init__(self) -> None:
        self.count, self.mean, self.max = 0, 0.0, -math.inf
        self.recent: deque[float] = deque(maxlen=AGE_WINDOW)

    def add(self, x: float) -> None:
        self.count += 1
        self.mean += (x - self.mean) / self.count
        if x > self.max:
            self.max = x
        self.recent.append(x)

    def p95(self) -> float:
        """95th percentile of the recent values, linearly interpolated as numpy's default."""
        values = sorted(self.recent)
        pos = 0.95 * (len(values) - 1)
        lo = int(pos)
        hi = min(lo + 1, len(values) - 1)
        return values[lo] + (values[hi] - values[lo]) * (pos - lo)


def link_rng(seed: int, src: int, dst: int) -> np.random.Generator:
    """The Generator of link src → dst: the same in every process for the same seed."""
    return np.random.default_rng(np.random.SeedSequence([seed, LINK_STREAM, src, dst]))


class Receiver:
    """Robot `robot_id`'s view of the others through their links."""

    def __init__(self, config: Config, robot_id: int):
        self.config, self.id = config, robot_id
        self.links: dict[int, Link] = {
            j: Link(config.links.for_link(j, robot_id),
                    functools.partial(link_rng, config.scenario.seed, j, robot_id))
            for j in config.ids if j != robot_id}
        self.perfect = config.links.is_perfect
        self.queue: LinkQueue[tuple[int, bytes, bytes, State]] = LinkQueue()
        self.latest: dict[int, State] = {}
        self.rejected: dict[int, int] = {j: 0 for j in self.links}
        self.ages: dict[int, Tally] = {j: Tally() for j in self.links}
        self.delays: dict[int, Moments] = {j: Moments() for j in self.links}
        self._pushed = 0

    def offer(self, state: State, payload: bytes, now: float, own: Sequence[float]) -> None:
        """A state from robot j reached us from the network at `now`, at our pose `own`
        (x, y first)."""
        link = self.links.get(state.id)
        if link is None:
            return
        if self.perfect:  # delivered as it came: no queue to go through
            link.received += 1
            self.delays[state.id].add(0.0)
            self._take(state)
            return
        distance = math.hypot(state.pose[0] - own[0], state.pose[1] - own[1])
        for deliver_at, data in link.offer(payload, now, distance):
            self.delays[state.id].add(deliver_at - now)
            self.queue.push(deliver_at, self._pushed, (state.id, data, payload, state))
            self._pushed += 1

    def deliver(self, now: float) -> None:
        """Take in every delivery due by `now`; corrupted ones fail their CRC and are dropped."""
        for sender, data, offered, state in self.queue.pop_due(now + DUE_SLACK):
            if data is not offered:  # the link flipped a bit
                try:
                    state = State.decode(data)
                except MessageError:
                    self.rejected[sender] += 1
                    continue
                if state.id != sender:
                    self.rejected[sender] += 1
                    continue
            self._take(state)

    def _take(self, state: State) -> None:
        """Keep `state` as its sender's latest unless a newer tick came already."""
        previous = self.latest.get(state.id)
        if previous is None or state.tick >= previous.tick:
            self.latest[state.id] = state

    def next_due(self) -> float | None:
        return self.queue.next_due()

    def forget(self, robot_id: int) -> None:
        self.latest.pop(robot_id, None)

    def views(self, now: float, members: AbstractSet[int] | None,
              ages: dict[int, float] | None = None) -> list[NeighbourView]:
        """Neighbour views for a command at `now`: latest state of each robot in `members`
        (all if None) no older than the neighbour timeout. `ages` overrides the age of a
        state (real time: from its sender's stamp); else age = now − its t."""
        timeout = self.config.runtime.neighbour_timeout
        out = []
        for rid in sorted(self.latest):
            if members is not None and rid not in members:
                continue
            state = self.latest[rid]
            age = ages[rid] if ages is not None and rid in ages else now - state.t
            if age > timeout + DUE_SLACK:
                continue
            self.ages[rid].add(age)
            out.append(NeighbourView(rid, state.pose, state.obstacles, state.velocity, age))
        return out

    def change(self, sources: list[int] | None, change: dict) -> None:
        """Apply a live impairment change to the links from `sources` (all if None)."""
        for j, link in self.links.items():
            if sources is None or j in sources:
                link.set_params(apply_change(link.params, change))
        self.perfect = all(link.params.is_perfect for link in self.links.values())

    def diagnostics(self) -> dict[str, dict]:
        """The /links message body: cumulative counters, delays applied by the link model,
        and the ages of the states used (age_p95 over the last AGE_WINDOW of them)."""
        out = {}
        for j, link in self.links.items():
            ages, delays = self.ages[j], self.delays[j]
            c = link.counters()
            out[str(j)] = {
                "received": c["received"], "dropped": c["dropped"],
                "duplicated": c["duplicated"], "reordered": c["reordered"],
                "corrupted": c["corrupted"], "rejected": self.rejected[j],
                "used": ages.count,
                "delay_mean": delays.mean if delays.count else None,
                "delay_std": delays.std if delays.count else None,
                "age_mean": ages.mean if ages.count else None,
                "age_p95": ages.p95() if ages.count else None,
                "age_max": ages.max if ages.count else None}
        return out

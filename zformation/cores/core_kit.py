"""What the pure cores (robot_core, world_core) share, with no Zenoh: the clock they are
given, the count of what they reject and what they hand out to publish."""

from __future__ import annotations

import time
from collections import Counter
from typing import Protocol


class Message(Protocol):
    def encode(self) -> bytes: ...


class Published:
    """A message to publish, its bytes (``payload``) made on first use: a shell publishes
    them, an in-process bus may hand ``message`` itself to the core it is for. Made from
    bytes, there is no message."""

    __slots__ = ("message", "payload")
    message: Message | None
    payload: bytes

    def __getattr__(self, name: str) -> bytes:
        """Only for an attribute not set: ``payload``, encoded once; then it is set."""
        if name != "payload" or self.message is None:
            raise AttributeError(name)
        self.payload = self.message.encode()
        return self.payload


class Clock:
    """Monotonic seconds for timers, wall seconds for state stamps: the real ones."""

    monotonic = staticmethod(time.monotonic)
    wall = staticmethod(time.time)


class ManualClock(Clock):
    """Seconds that whoever drives the cores sets (``now``), for both clocks, the wall
    `wall_offset` ahead: an in-process bus's simulated time, a test's or a benchmark's."""

    def __init__(self, now: float = 0.0, wall_offset: float = 0.0):
        self.now, self.wall_offset = now, wall_offset

    def monotonic(self) -> float:
        return self.now

    def wall(self) -> float:
        return self.now + self.wall_offset


class Rejections:
    """Malformed or unexpected messages, counted by reason and dropped."""

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()

    def add(self, reason: str) -> None:
        self.counts[reason] += 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def to_dict(self) -> dict[str, int]:
        return dict(sorted(self.counts.items()))

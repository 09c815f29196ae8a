"""What the pure cores (robot_core, world_core) share, with no Zenoh: the clock they are
given and the count of what they reject."""

from __future__ import annotations

import time
from collections import Counter


class Clock:
    """Monotonic seconds for timers, wall seconds for state stamps: the real ones."""

    monotonic = staticmethod(time.monotonic)
    wall = staticmethod(time.time)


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

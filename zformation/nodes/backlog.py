"""The recorder's backlog: what it has taken from Zenoh and not yet written, bounded in bytes.

The recorder copies every sample out of Zenoh as soon as its loop comes round (a sample
held inside Zenoh keeps the whole receive buffer it came in alive, up to 64 KiB, where its
payload is a few hundred bytes), and writes from here at its own pace. A sample that would
take the backlog beyond its limit is dropped and counted, by key, in the current drop
episode (from the first drop to the moment the backlog is empty again), so that the log
says how much was lost and where. Fences (the sync queries of nodes about to leave) keep
their place among the samples: one is answered once what came before it is written.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

ITEM_OVERHEAD = 120  # bytes a queued sample costs beyond its payload (tuple, bytes header)
FLEET, ROS2, FENCE = 0, 1, 2  # what an item is: a fleet sample, a ROS 2 tap sample, a fence


@dataclass
class Episode:
    """Drops from the first to the backlog's next emptying: when (ns since the epoch),
    how many messages and bytes, by key."""

    first_ns: int
    last_ns: int = 0
    messages: int = 0
    bytes: int = 0
    keys: Counter[str] = field(default_factory=Counter)

    def to_dict(self) -> dict[str, Any]:
        return {"from_ns": self.first_ns, "to_ns": self.last_ns, "messages": self.messages,
                "bytes": self.bytes, "keys": dict(sorted(self.keys.items()))}


class Backlog:
    """A FIFO of (kind, key, payload, log_time_ns) items of at most `limit` bytes of samples."""

    def __init__(self, limit: int):
        self.limit = limit
        self.items: deque[tuple[int, str, Any, int]] = deque()
        self.size = 0  # bytes of the samples queued, overhead included
        self.peak = 0  # the largest size reached
        self.peak_messages = 0
        self.dropped: Counter[str] = Counter()  # by key, over the run
        self.dropped_bytes = 0
        self.episode: Episode | None = None  # drops since the backlog was last empty

    def add(self, kind: int, samples: list[tuple[str, bytes]], log_time_ns: int) -> list[str]:
        """Queue samples taken at `log_time_ns`; returns the keys of those dropped."""
        lost = []
        for key, payload in samples:
            cost = len(payload) + ITEM_OVERHEAD
            if self.size + cost > self.limit:
                self._drop(key, cost - ITEM_OVERHEAD, log_time_ns)
                lost.append(key)
                continue
            self.items.append((kind, key, payload, log_time_ns))
            self.size += cost
        if self.size > self.peak:
            self.peak = self.size
        if len(self.items) > self.peak_messages:
            self.peak_messages = len(self.items)
        return lost

    def fence(self, queries: list[Any]) -> None:
        """Queries to answer once every sample queued before them is written."""
        if queries:
            self.items.append((FENCE, "", queries, 0))

    def pop(self) -> tuple[int, str, Any, int]:
        item = self.items.popleft()
        if item[0] != FENCE:
            self.size -= len(item[2]) + ITEM_OVERHEAD
        return item

    def close_episode(self) -> Episode | None:
        """The drop episode under way, ended (None if there is none)."""
        episode, self.episode = self.episode, None
        return episode

    def _drop(self, key: str, size: int, now: int) -> None:
        if self.episode is None:
            self.episode = Episode(now)
        episode = self.episode
        episode.last_ns = now
        episode.messages += 1
        episode.bytes += size
        episode.keys[key] += 1
        self.dropped[key] += 1
        self.dropped_bytes += size

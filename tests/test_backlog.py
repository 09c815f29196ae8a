"""The recorder's backlog (zformation/nodes/backlog.py): bounded in bytes, drops counted by
key in episodes, fences kept in their place among the samples."""

from __future__ import annotations

from zformation.nodes.backlog import FENCE, FLEET, ITEM_OVERHEAD, ROS2, Backlog


def test_fences_keep_their_place_and_the_size_comes_back_to_zero():
    backlog = Backlog(10_000)
    backlog.add(FLEET, [("a", b"1"), ("b", b"22")], 5)
    backlog.fence(["query"])
    backlog.fence([])  # no query: no fence
    backlog.add(ROS2, [("c", b"333")], 6)
    assert backlog.size == 6 + 3 * ITEM_OVERHEAD == backlog.peak
    popped = [backlog.pop() for _ in range(len(backlog.items))]
    assert popped == [(FLEET, "a", b"1", 5), (FLEET, "b", b"22", 5), (FENCE, "", ["query"], 0),
                      (ROS2, "c", b"333", 6)]
    assert backlog.size == 0 and backlog.peak_messages == 4 and backlog.episode is None


def test_what_does_not_fit_is_dropped_and_counted_by_key_in_an_episode():
    backlog = Backlog(2 * (100 + ITEM_OVERHEAD))
    lost = backlog.add(FLEET, [("a", b"x" * 100), ("b", b"x" * 100), ("b", b"x" * 50),
                               ("a", b"x" * 100)], 7)
    assert lost == ["b", "a"] and len(backlog.items) == 2
    backlog.pop()
    assert backlog.add(FLEET, [("c", b"x" * 100)], 9) == []  # room again
    assert backlog.add(FLEET, [("c", b"y")], 11) == ["c"]
    assert dict(backlog.dropped) == {"a": 1, "b": 1, "c": 1} and backlog.dropped_bytes == 151
    episode = backlog.close_episode()
    assert episode is not None and backlog.episode is None
    assert episode.to_dict() == {"from_ns": 7, "to_ns": 11, "messages": 3, "bytes": 151,
                                 "keys": {"a": 1, "b": 1, "c": 1}}
    assert backlog.peak <= backlog.limit

"""Soak, short (issue 20): a 4-robot fleet in real time for 2 minutes keeps its memory and
its missed periods flat. The 30-minute version is `bench/bench_soak.py` (README, Soak).

The run is bench_soak's own (`zformation launch` of a grid fleet, /proc sampled every 2 s,
missed periods per 20 s from the MCAP log), so the test checks what the benchmark measures.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("bench_soak", ROOT / "bench/bench_soak.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

ROBOTS, MINUTES, INTERVAL, BUCKET = 4, 2.0, 2.0, 20.0
# A process's RSS may grow by this much between the first sample after warm-up (20 s in)
# and the last (about 100 s later). Steady processes here move by under 1 MiB in that time
# (Python's allocator, Zenoh's buffers); a process keeping one 200-byte message per robot
# per tick (4 × 20 Hz × 100 s = 8,000 objects, a few hundred bytes each with their dict
# entry) grows by 2-4 MiB, and the recorder's overload growth the issue measured was
# gigabytes a minute.
RSS_GROWTH_MIB = 3.0
# Missed periods in the second half of the run (after warm-up) may exceed the first half's
# by at most this many percentage points: the bar for a fleet the machine holds is
# 1 % missed; 2 points leave room for another helper's tests starting meanwhile, while a
# queue that grows (the world or the recorder falling behind) takes the share far above.
MISSED_RISE_POINTS = 2.0


@pytest.mark.slow
def test_short_soak_is_flat():
    result = bench.soak(ROBOTS, MINUTES, INTERVAL, BUCKET)
    assert result["launch_status"] == 0
    assert result["totals"]["world"]["completed"] is True
    roles = sorted(p["role"] for p in result["processes"].values())
    assert roles == sorted(["launch", "router", "world", "recorder",
                            *(f"robot {i}" for i in range(ROBOTS))]), roles
    grown = {p["role"]: p["rss_end_mib"] - p["rss_warm_mib"]
             for p in result["processes"].values()}
    assert max(grown.values()) <= RSS_GROWTH_MIB, grown
    rows = result["rows"][1:]  # the first 20 s (start-up) left out
    assert len(rows) == MINUTES * 60 / BUCKET - 1, rows
    half = len(rows) // 2
    first, second = (100 * sum(r["missed"] for r in part) / sum(r["expected"] for r in part)
                     for part in (rows[:half], rows[half:]))
    assert second <= first + MISSED_RISE_POINTS, rows
    # the measurement saw the run: every sense of the recorder's is the world's
    assert (result["totals"]["at_recorder"]["senses"]
            == result["totals"]["world"]["commands_expected"]
            - ROBOTS * result["totals"]["world"]["skipped_ticks"])

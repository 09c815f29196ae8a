"""The /links report's running statistics and its phasing across a fleet."""

from __future__ import annotations

import numpy as np
import pytest
from fleet import FLEET, IDS, batch_log

from zformation.net.messages import LinkReport
from zformation.net.receiver import AGE_WINDOW, Tally, report_due


@pytest.mark.parametrize("n", [1, 2, 17, AGE_WINDOW, 3 * AGE_WINDOW + 5])
def test_tally_matches_numpy(n):
    x = np.random.default_rng(n).exponential(0.05, size=n)
    tally = Tally()
    for value in x:
        tally.add(float(value))
    assert tally.count == n
    assert tally.mean == pytest.approx(np.mean(x), rel=1e-12)
    assert tally.max == x.max()
    # the percentile is over the most recent AGE_WINDOW values only
    assert tally.p95() == pytest.approx(np.percentile(x[-AGE_WINDOW:], 95), rel=1e-12)


def test_reports_are_phased_by_robot_id():
    every = 20
    for rid in IDS:
        due = [k for k in range(100) if report_due(k, rid, every)]
        assert np.all(np.diff(due) == every)
        assert due[0] == every - 1 - rid
    assert len({next(k for k in range(every) if report_due(k, rid, every)) for rid in IDS}) == 4


def test_batch_reports_each_robot_on_its_phase_and_once_more_at_the_end(tmp_path):
    log = batch_log(tmp_path, ["--set", "links.loss=0.1", "--set", "scenario.duration=3"])
    for rid in IDS:
        reports = [LinkReport.decode(data)
                   for _, data in log.raw.messages[f"zf/{FLEET}/robot/{rid}/links"]]
        ticks = [round(r.t * 20) for r in reports]
        expected = [k for k in range(60) if report_due(k, rid, 20)]
        if expected[-1] != 59:
            expected.append(59)  # the final report, with the whole run
        assert ticks == expected, (rid, ticks)
        last = reports[-1].links
        assert all(stats["received"] == 60 for stats in last.values()), last

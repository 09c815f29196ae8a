"""The run's authority for robots with a ROS 2 body, which no world paces: it fixes the
run's start t0 (wall clock) and serves it on zf/<fleet>/run/start, put once and answered
to every later query (a robot started late asks), so that every robot's tick k falls at
t0 + k / control.rate. The stand-in world is the authority; without a world,
``launch --no-world`` is.
"""

from __future__ import annotations

import time

from zformation.config import Config
from zformation.net import keys
from zformation.net.messages import RunStart
from zformation.net.zenoh_session import Bus, Requests

START_LEAD = 1.0  # s between fixing t0 and t0 itself: time for the start to reach every robot


class RunAuthority:
    def __init__(self, config: Config, bus: Bus):
        self.config, self.bus = config, bus
        self.key = keys.run_key(config.scenario.name, "start")
        self.start: RunStart | None = None
        self.requests: Requests | None = None

    def begin(self, lead: float = START_LEAD) -> RunStart:
        """Fix t0 `lead` s from now, and tell the fleet."""
        self.start = RunStart(time.time() + lead, self.config.scenario.duration)
        self.requests = self.bus.serve(self.key)
        self.bus.put(self.key, self.start.encode())
        return self.start

    def answer(self) -> None:
        """Reply to the queries that came since the last call."""
        if self.requests is not None and self.start is not None:
            self.requests.acknowledge(self.start.encode())

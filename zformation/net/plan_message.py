"""`zf/<fleet>/world/plan`: the planner's path, for the log and viewers (never for control).

Every robot computes its plan itself (``zformation.agent.planner``); the world publishes
the first plan once, the batch simulation every plan and replan its fleet made. Fields:
``t``, ``cause`` ("start", "replan" or "stuck"), ``points`` [[x, y], …], ``reachable``,
``note`` (why a target is unreachable, or why the fleet is stuck), ``inflation`` [m] and
``obstacles`` (the map planned on).
"""

from __future__ import annotations

from dataclasses import dataclass

from zformation.agent.planner import Plan, initial_plan
from zformation.config import Config
from zformation.control.geometry import Obstacle
from zformation.net.messages import (
    MAX_VERTICES,
    VERSION,
    MessageError,
    pack,
    read_number,
    read_obstacles,
    read_vector,
    unpack,
)

CAUSES = ("start", "replan", "stuck")
MAX_POINTS = 64 * MAX_VERTICES


@dataclass(frozen=True)
class PlanMessage:
    t: float
    cause: str
    points: tuple[tuple[float, float], ...]
    reachable: bool
    note: str
    inflation: float
    obstacles: tuple[Obstacle, ...]

    @classmethod
    def of(cls, plan: Plan) -> PlanMessage:
        return cls(plan.t, plan.cause, tuple(map(tuple, plan.points.tolist())), plan.reachable,
                   plan.note, plan.inflation, plan.obstacles)

    def encode(self) -> bytes:
        return pack({"v": VERSION, "t": self.t, "cause": self.cause,
                     "points": [list(p) for p in self.points], "reachable": self.reachable,
                     "note": self.note, "inflation": self.inflation,
                     "obstacles": [o.to_dict() for o in self.obstacles]})

    @classmethod
    def decode(cls, data: bytes) -> PlanMessage:
        o = unpack(data)
        cause, points, note = o.get("cause"), o.get("points"), o.get("note")
        if cause not in CAUSES:
            raise MessageError("bad_field", "cause")
        if not isinstance(points, list) or not 1 <= len(points) <= MAX_POINTS:
            raise MessageError("bad_field", "points")
        if not isinstance(o.get("reachable"), bool) or not isinstance(note, str):
            raise MessageError("bad_field", "reachable/note")
        path = tuple((x, y) for x, y in (read_vector(p, 2, "points") for p in points))
        return cls(read_number(o, "t"), cause, path, o["reachable"], note,
                   read_number(o, "inflation"), read_obstacles(o))

    def summary(self) -> str:
        """One line: what `zformation analyze` and the world print of a plan."""
        where = " → ".join(f"({x:.2f}, {y:.2f})" for x, y in (self.points[0], self.points[-1]))
        state = "reachable" if self.reachable else "UNREACHABLE"
        return (f"plan at t = {self.t:.2f} s ({self.cause}): {where}, {len(self.points)} points, "
                f"{state}{': ' + self.note if self.note else ''}")


def first_plan(config: Config) -> PlanMessage | None:
    """The plan every robot computes from the config, or None without a planner."""
    return None if config.planner.kind == "none" else PlanMessage.of(initial_plan(config))

"""A planned reference p_r for the fleet's barycentre (beyond the paper).

The paper, Section I: law (20) "would be subject to local minima in many cases if used
without a motion planner. However, it can be used as a steering function in classical
planning algorithms." With ``[planner] kind = "path"`` the p_r of eq. (19) comes from here:

* **Plan.** A shortest path for the barycentre on the visibility graph of the known
  obstacles, each grown by ``inflation`` (the formation's radius, the robot radius and a
  margin), through the config's goal and waypoints in order. A target the inflated map
  cuts off is reported unreachable and the path ends at the reachable graph node nearest
  to it (``zformation.agent.paths``).
* **Follow.** p_r is the point ``lookahead`` ahead, along the path, of the projection s of
  the barycentre p̄ of the offset points (pure pursuit). s only grows, is searched within
  two lookaheads of its last value, and stops at the current target until the next
  waypoint's time comes (``control.waypoints`` keep their meaning).
* **Replan.** When s has not grown by ``PROGRESS`` for ``stall_time`` while p̄ is away from
  p_r (a local minimum: an obstacle the map did not have), the obstacles that the fleet's
  shared states carried in the last RECENT seconds and the map lacks are added, and the
  rest of the route is planned again from p̄. With no new obstacle the stall is reported
  once, without a loop.

Every robot runs a ``Reference`` on the same inputs: the config (the first plan), the
simulated time t, and what the fleet shares each tick (poses, hence p̄, and detected
obstacles, taken in id order). Robots that hear the same states of a tick (lockstep, batch,
perfect links) therefore hold the same plan and p_r bit for bit, without any process
sending a plan; nothing new is needed from a robot node beyond what ``RobotController.step``
gets already.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from zformation.config import Config
from zformation.control.formation import offsets_for
from zformation.control.geometry import Obstacle
from zformation.control.unicycle import offset_point

PROGRESS = 0.05  # m along the path that counts as progress
RECENT = 1.0  # s: a replan adds the obstacles shared this long before it


@dataclass(frozen=True)
class Plan:
    """A path for p̄: vertices (P, 2), the arc length at each target, and what became of it."""

    t: float
    cause: str  # "start", "replan" or "stuck" (a report: no new obstacle to plan round)
    points: np.ndarray
    target_s: tuple[float, ...]  # arc length at which each target is reached
    reachable: bool
    note: str
    obstacles: tuple[Obstacle, ...]  # the map planned on
    inflation: float


def formation_radius(config: Config) -> float:
    """Largest distance of a robot from the barycentre in the desired formation: the
    template's, or without one a regular polygon of side d (the paper's single distance)."""
    n = len(config.robots)
    offsets = offsets_for(config.formation, n)
    if offsets is not None:
        return float(np.max(np.linalg.norm(offsets - offsets.mean(axis=0), axis=1)))
    return 0.0 if n < 2 else config.control.d / (2.0 * math.sin(math.pi / n))


def inflation(config: Config) -> float:
    p = config.planner
    if p.inflation is not None:
        return p.inflation
    return formation_radius(config) + config.world.robot_radius + p.margin


def lookahead(config: Config) -> float:
    """Default: x_max / c₁^γ (where eq. 19 saturates) plus the formation radius, so that
    every robot's navigation term, the foremost one's too, is saturated on the way."""
    c = config.control
    if config.planner.lookahead is not None:
        return config.planner.lookahead
    return c.saturation[1] / max(c.c1_gamma, 1e-9) + formation_radius(config)


def targets(config: Config) -> list[tuple[float, np.ndarray]]:
    """(release time, point) of every target in order: ``goal``, then each waypoint, from
    the one in force at t = 0 (eq. 19's p_r as ``ControlConfig.goal_at`` gives it)."""
    c = config.control
    out = [(0.0, np.array(c.goal, float))] + [(t, np.array((x, y))) for t, x, y in c.waypoints]
    first = max(k for k, (t, _) in enumerate(out) if t <= 1e-9)
    return out[first:]


def plan_route(start: np.ndarray, route: list[tuple[float, np.ndarray]],
               obstacles: tuple[Obstacle, ...], grow: float, t: float, cause: str) -> Plan:
    """One path through every target of `route` in order, leg by leg."""
    points, target_s, notes = [np.asarray(start, float)], [], []
    reachable = True
    s = 0.0
    # The geometry (shapely, ~10 MiB) loads with the first plan: a robot without a planner
    # never loads it. The one lazy import of an optional heavy dependency (test_imports).
    from zformation.agent.paths import shortest_path

    for _, goal in route:
        leg, ok, note = shortest_path(points[-1], goal, obstacles, grow)
        s += float(np.sum(np.linalg.norm(np.diff(leg, axis=0), axis=1)))
        points.extend(leg[1:])
        target_s.append(s)
        if not ok:
            reachable = False
            notes.append(note)
            break
    return Plan(t, cause, np.array(points), tuple(target_s), reachable, "; ".join(notes),
                obstacles, grow)


def initial_plan(config: Config) -> Plan:
    """The plan every robot and the world compute alike from the config alone."""
    poses = np.array([r.pose for r in config.robots], float)
    start = offset_point(poses, config.control.offset).mean(axis=0)
    return plan_route(start, targets(config), config.known_obstacles, inflation(config),
                      0.0, "start")


class Reference:
    """p_r along the plan, advanced and replanned from shared information only."""

    def __init__(self, config: Config):
        self.config = config
        self.lookahead = lookahead(config)
        self.route = targets(config)
        self.plans: list[Plan] = []
        self._recent: dict[Obstacle, float] = {}  # obstacle -> when a state last carried it
        self._use(initial_plan(config), 0.0)

    def _use(self, plan: Plan, t: float) -> None:
        self.plan = plan
        self.plans.append(plan)
        pts = plan.points
        self._a, self._ab = pts[:-1], np.diff(pts, axis=0)
        self._len = np.linalg.norm(self._ab, axis=1)
        self._s0 = np.concatenate([[0.0], np.cumsum(self._len)])
        self.s = 0.0
        self.best, self.since = 0.0, t
        self.stuck = False

    def point_at(self, s: float) -> np.ndarray:
        if len(self._len) == 0:
            return self.plan.points[0].copy()
        k = int(np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self._len) - 1))
        frac = 0.0 if self._len[k] == 0.0 else (s - self._s0[k]) / self._len[k]
        return self._a[k] + min(max(frac, 0.0), 1.0) * self._ab[k]

    def _cap(self, t: float) -> float:
        """Arc length of the target in force at t (later ones wait for their time)."""
        released = [k for k, (t_k, _) in enumerate(self.route) if t + 1e-9 >= t_k]
        k = min(released[-1] if released else 0, len(self.plan.target_s) - 1)
        return self.plan.target_s[k]

    def _project(self, q: np.ndarray, low: float, high: float) -> float:
        """Arc length in [low, high] of the path point nearest to q (ties: the smaller)."""
        if len(self._len) == 0 or high <= low:
            return low
        safe = np.where(self._len > 0.0, self._len, 1.0)
        start = np.clip(self._s0[:-1], low, high)  # each segment's part of the window
        end = np.clip(self._s0[1:], low, high)
        frac = np.einsum("sk,sk->s", q - self._a, self._ab) / safe**2
        s = np.clip(self._s0[:-1] + frac * self._len, start, end)
        points = self._a + ((s - self._s0[:-1]) / safe)[:, None] * self._ab
        return float(s[np.argmin(np.sum((points - q) ** 2, axis=1))])

    def update(self, t: float, p: np.ndarray, detected: tuple[Obstacle, ...]) -> np.ndarray:
        """p_r at t from the fleet's offset points p (M, 2) in id order and the obstacles
        its states carry (in id order)."""
        bary = p.mean(axis=0)
        self._recent.update(dict.fromkeys(detected, t))
        if len(self._recent) > len(detected):
            self._recent = {o: t_o for o, t_o in self._recent.items() if t - t_o <= RECENT}
        cap = self._cap(t)
        self.s = max(self.s, self._project(bary, self.s, min(self.s + 2 * self.lookahead, cap)))
        if self.s > self.best + PROGRESS:
            self.best, self.since = self.s, t
        goal = self.point_at(min(self.s + self.lookahead, cap))
        stalled = (t - self.since >= self.config.planner.stall_time
                   and np.linalg.norm(bary - goal) > 0.5 * self.lookahead)
        if stalled:
            self._replan(t, bary)
            goal = self.point_at(min(self.s + self.lookahead, self._cap(t)))
        return goal

    def _replan(self, t: float, bary: np.ndarray) -> None:
        """Plan the rest of the route again, with what the states carried within RECENT
        that the map lacks, in a canonical order (robots that heard them in another order,
        or missed a state, agree)."""
        known = set(self.plan.obstacles)
        new = tuple(sorted((o for o in self._recent if o not in known), key=repr))
        if not new:  # nothing new to plan around: said once, checked again later
            if not self.stuck:
                self.plans.append(Plan(t, "stuck", self.plan.points, self.plan.target_s,
                                       self.plan.reachable, "no progress and no obstacle the "
                                       "map lacks: holding the plan", self.plan.obstacles,
                                       self.plan.inflation))
            self.stuck, self.since = True, t
            return
        ahead = [k for k, s_k in enumerate(self.plan.target_s) if s_k > self.s + PROGRESS]
        route = self.route[ahead[0]:] if ahead else self.route[-1:]
        plan = plan_route(bary, route, self.plan.obstacles + new, self.plan.inflation,
                          t, "replan")
        self.route = route
        self._use(plan, t)


def fleet_view(ids: list[int], poses: np.ndarray, obstacles: list[tuple[Obstacle, ...]],
               offset: float) -> tuple[np.ndarray, tuple[Obstacle, ...]]:
    """Offset points (M, 2) and the detected obstacles, both in ascending id order, so
    that every robot (and the batch fleet) feeds a ``Reference`` the same arrays."""
    order = np.argsort(ids, kind="stable")
    p = offset_point(np.asarray(poses, float)[order], offset)
    seen = tuple(dict.fromkeys(o for k in order for o in obstacles[k]))
    return p, seen

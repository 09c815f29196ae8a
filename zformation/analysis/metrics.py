"""How a run is judged (SPEC §7), from the ground truth of a run log (or, in a log with no
truth, from the poses the robots shared: ``RunLog.source``). Pure numpy.

Fleets of up to ALL_PAIRS_LIMIT robots are judged on every pair; larger ones on the pairs
the formation holds (template edges, or pairs closer than c at the end).
"""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from zformation.config import Config, parse_config
from zformation.control.geometry import ObstacleSet, norms
from zformation.control.pairs import close_pairs
from zformation.net import keys
from zformation.net.messages import Event, MessageError, is_counts
from zformation.net.plan_message import PlanMessage
from zformation.runlog import STATES, TRUTH, RunLog

ALL_PAIRS_LIMIT = 16
CONVERGENCE_BAND = 0.05
GOAL_BAND = 0.3  # m: the barycentre "at the goal"
NO_TRUTH_LINE = "poses from the robots' shared states: no truth in this log"


@dataclass
class Metrics:
    pairs: list[str]
    final_distances: dict[str, float]
    convergence_time: float | None
    shape_distortion: float
    passing_distortion: float | None
    template_error: float | None
    min_inter_robot_distance: float
    min_obstacle_clearance: float | None
    collisions: int
    barycenter_error: float
    duration: float
    robots: int
    time_to_goal: float | None = None  # first t after which p̄ stays within GOAL_BAND of it
    plans: list[str] | None = None  # one line per zf/<fleet>/world/plan message
    links: dict[str, dict] | None = None  # "j->i": the last /links diagnostics of that link
    rejected: dict[str, dict[str, int]] | None = None  # process -> reason -> messages
    poses_from: str = TRUTH  # "truth", or "states": the robots' shared poses (no truth)
    dropped: dict | None = None  # what the recorder dropped, its backlog full (None: nothing)

    def to_dict(self) -> dict:
        return asdict(self)


def judged_pairs(config: Config, final_xy: np.ndarray) -> np.ndarray:
    """Pairs (P, 2) of column indices i < j that the metrics follow."""
    n = len(final_xy)
    if n <= ALL_PAIRS_LIMIT:
        return np.array([(i, j) for i in range(n) for j in range(i + 1, n)],
                        dtype=int).reshape(-1, 2)
    if config.formation.is_template:
        d_star = config.desired_distances()
        nearest = np.min(d_star + np.diag(np.full(n, np.inf)), axis=1)
        return np.argwhere(np.triu(d_star <= 1.01 * nearest[:, None], 1))
    present = np.flatnonzero(~np.isnan(final_xy).any(axis=1))  # absent robots: no pair
    return present[close_pairs(final_xy[present], config.control.interaction_range)]


def pair_distances(xy: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """d_ij(t) for xy (T, N, 2) -> (T, P)."""
    return norms(xy[:, pairs[:, 1]] - xy[:, pairs[:, 0]])


def convergence_time(times: np.ndarray, dist: np.ndarray, final: np.ndarray) -> float | None:
    """First t after which every d_ij stays within ±5 % of its final value."""
    outside = np.any(np.abs(dist - final) > CONVERGENCE_BAND * np.abs(final), axis=1)
    if not outside.any():
        return float(times[0])
    last = int(np.flatnonzero(outside)[-1])
    return float(times[last + 1]) if last + 1 < len(times) else None


def compute_metrics(log: RunLog) -> Metrics:
    config = parse_config(log.config)
    xy = log.poses[..., :2]
    times = log.times
    final_xy = xy[-1]
    pairs = judged_pairs(config, final_xy)
    ids = log.ids
    names = [f"{ids[i]}-{ids[j]}" for i, j in pairs]
    dist = pair_distances(xy, pairs)
    final = dist[-1]
    radius = config.world.robot_radius
    settled = times >= config.scenario.settle_time
    template = config.formation.is_template
    reference = final
    template_error = None
    if template:
        column = [config.ids.index(i) for i in ids]
        d_star = config.desired_distances()[np.ix_(column, column)]
        reference = d_star[pairs[:, 0], pairs[:, 1]]
        template_error = float(np.nanmax(np.abs(final - reference))) if len(pairs) else 0.0
    deviation = np.abs(dist - reference)
    shape = float(np.nanmax(deviation[settled])) if settled.any() and len(pairs) else 0.0

    clearance_min, passing = None, None
    collisions = 0
    if config.obstacles:
        obstacles = ObstacleSet(config.obstacles)
        flat = np.nan_to_num(xy.reshape(-1, 2), nan=1e12)
        clearance = obstacles.clearance(flat, math.inf).reshape(len(times), len(ids), -1) - radius
        clearance_min = float(np.min(clearance))
        near = np.min(clearance + radius, axis=(1, 2)) < config.control.d_obstacle
        window = near & settled
        if window.any() and len(pairs):
            passing = float(np.nanmax(deviation[window]))
        collisions += _onsets(clearance.reshape(len(times), -1) < 0.0)

    min_gap, robot_hits = _inter_robot(xy, 2.0 * radius)
    collisions += robot_hits
    barycentre = np.nanmean(final_xy, axis=0)
    return Metrics(
        pairs=names,
        final_distances={n: round(float(v), 6) for n, v in zip(names, final, strict=True)},
        convergence_time=convergence_time(times, dist, final) if len(pairs) else None,
        shape_distortion=shape,
        passing_distortion=passing,
        template_error=template_error,
        min_inter_robot_distance=min_gap,
        min_obstacle_clearance=clearance_min,
        collisions=collisions,
        barycenter_error=float(np.linalg.norm(barycentre - config.control.final_goal)),
        duration=float(times[-1]),
        robots=len(ids),
        time_to_goal=time_to_goal(times, np.nanmean(xy, axis=1), config.control.final_goal),
        plans=plan_lines(log),
        links=link_diagnostics(log),
        rejected=rejections(log),
        poses_from=log.source,
        dropped=recorder_drops(log))


def time_to_goal(times: np.ndarray, barycentre: np.ndarray, goal: np.ndarray) -> float | None:
    """First t after which the barycentre stays within GOAL_BAND of the final goal."""
    away = np.flatnonzero(~(np.linalg.norm(barycentre - goal, axis=1) <= GOAL_BAND))
    if not len(away):
        return float(times[0])
    return float(times[away[-1] + 1]) if away[-1] + 1 < len(times) else None


def plan_messages(log: RunLog) -> list[PlanMessage]:
    """The planner's plans in the log (zf/<fleet>/world/plan), malformed ones skipped."""
    plans = []
    for _, items in log.topic("/world/plan"):
        for _, data in items:
            with contextlib.suppress(MessageError):
                plans.append(PlanMessage.decode(data))
    return plans


def plan_lines(log: RunLog) -> list[str] | None:
    """One summary line per plan in the log (None: no planner)."""
    return [plan.summary() for plan in plan_messages(log)] or None


def rejections(log: RunLog) -> dict[str, dict[str, int]] | None:
    """Messages each process rejected, by reason, where the log says: each robot's last
    /links report, the world's "end" event, the recorder's metadata. None if none did."""
    out: dict[str, dict[str, int]] = {}
    for _, report in log.decoded("/links"):
        if isinstance(report.get("id"), int) and is_counts(report.get("rejected")):
            out[f"robot {report['id']}"] = report["rejected"]
    for _, event in log.decoded("/world/events"):
        detail = event.get("detail")
        if (event.get("kind") == "end" and isinstance(detail, dict)
                and is_counts(detail.get("rejected"))):
            out["world"] = detail["rejected"]
    with contextlib.suppress(KeyError, TypeError, ValueError):
        recorder = json.loads(log.raw.metadata["zformation.recorder"]["rejected"])
        if is_counts(recorder):
            out["recorder"] = recorder
    out = {name: counts for name, counts in sorted(out.items()) if sum(counts.values())}
    return out or None


def recorder_drops(log: RunLog) -> dict | None:
    """What the recorder dropped, its backlog full, as its metadata says: messages of
    received, bytes, by topic (keys.TOPICS leaf, "other" for the rest) and by key; and its
    "dropped" events (zf/<fleet>/recorder/drops): each episode's t [s], messages, span [s].
    None if it dropped nothing (or the log predates the count)."""
    meta = log.raw.metadata.get("zformation.recorder", {})
    try:
        dropped, by_key = int(meta["dropped"]), json.loads(meta["dropped_keys"])
        received, size = int(meta["received"]), int(meta["dropped_bytes"])
    except (KeyError, TypeError, ValueError):
        return None
    if not dropped or not is_counts(by_key):
        return None
    topics: dict[str, int] = {}
    for key, count in by_key.items():
        topic = keys.parse_key(key)
        leaf = topic.leaf if topic is not None else "other"
        topics[leaf] = topics.get(leaf, 0) + count
    episodes = []
    for _, data in log.raw.messages.get(keys.recorder_drops_key(log.fleet), []):
        with contextlib.suppress(MessageError):
            event = Event.decode(data)
            detail = event.detail
            if event.kind == "dropped" and all(isinstance(detail.get(k), int) for k in
                                               ("messages", "from_ns", "to_ns")):
                episodes.append({"t": event.t, "messages": detail["messages"],
                                 "seconds": (detail["to_ns"] - detail["from_ns"]) / 1e9})
    return {"messages": dropped, "received": received, "bytes": size,
            "topics": dict(sorted(topics.items())), "keys": by_key, "episodes": episodes}


def link_diagnostics(log: RunLog) -> dict[str, dict] | None:
    """The last report of every link j → i (cumulative since the start), or None."""
    out: dict[str, dict] = {}
    for _, report in log.decoded("/links"):
        links, receiver = report.get("links"), report.get("id")
        if not isinstance(links, dict) or not isinstance(receiver, int):
            continue
        for sender, stats in links.items():
            if isinstance(stats, dict) and _valid_link_stats(stats):
                out[f"{sender}->{receiver}"] = stats
    return dict(sorted(out.items())) or None


def _onsets(flags: np.ndarray) -> int:
    """Number of False→True transitions per column of flags (T, M), a start counting too."""
    padded = np.vstack([np.zeros((1, flags.shape[1]), dtype=bool), flags])
    return int(np.count_nonzero(padded[1:] & ~padded[:-1]))


def _inter_robot(xy: np.ndarray, collide: float) -> tuple[float, int]:
    """Smallest inter-robot distance over the run and the number of collision onsets."""
    n = xy.shape[1]
    if n < 2:
        return float("inf"), 0
    if n <= 64:
        delta = xy[:, None, :, :] - xy[:, :, None, :]
        gap = norms(delta)
        iu = np.triu_indices(n, 1)
        gaps = gap[:, iu[0], iu[1]]
        return float(np.nanmin(gaps)), _onsets(gaps < collide)
    # every frame at once: one k-d tree over the present robots of all frames, stacked
    # apart in z (no pair across two frames is nearer than `reach`), pairs (frame, i, j)
    # keyed f·N² + i·N + j; the smallest gap among them, or, when none is within `reach`,
    # of each robot's nearest in its frame
    index = np.flatnonzero(~np.isnan(xy).any(axis=2).reshape(-1))  # f·N + i, absent left out
    if len(index) < 2:
        return float("inf"), 0
    flat = xy.reshape(-1, 2)
    points, frame = flat[index], index // n
    reach = max(collide, 1e-9) * 4.0
    pairs = _stacked_tree(points, frame, reach).query_pairs(reach, output_type="ndarray")
    pairs = np.sort(index[pairs.reshape(-1, 2)], axis=1)
    gaps = norms(flat[pairs[:, 0]] - flat[pairs[:, 1]])
    near = gaps < reach
    smallest = float(gaps[near].min()) if near.any() else _nearest(points, frame)
    hits = pairs[gaps < collide]
    frame, i, j = hits[:, 0] // n, hits[:, 0] % n, hits[:, 1] % n
    key = (frame * n + i) * n + j
    onsets = np.count_nonzero((frame == 0) | ~np.isin(key - n * n, key))
    return smallest, int(onsets)


def _stacked(points: np.ndarray, frame: np.ndarray, apart: float) -> np.ndarray:
    """Points (P, 2) as (P, 3), their frames stacked in z, 2·`apart` between two."""
    return np.hstack([points, (frame * 2.0 * apart)[:, None]])


def _stacked_tree(points: np.ndarray, frame: np.ndarray, apart: float) -> Any:
    """A k-d tree of points (P, 2) with their frames stacked in z (``_stacked``)."""
    from scipy.spatial import cKDTree

    return cKDTree(_stacked(points, frame, apart))


def _nearest(points: np.ndarray, frame: np.ndarray) -> float:
    """The smallest distance between two points (P, 2) of one frame (inf: no frame has two):
    each point's nearest, with the frames stacked farther apart than any two of a frame."""
    span = float(np.hypot(*np.ptp(points, axis=0))) + 1.0
    gaps, _ = _stacked_tree(points, frame, span).query(_stacked(points, frame, span), k=2)
    within = gaps[:, 1] <= span
    return float(gaps[within, 1].min()) if within.any() else float("inf")


LINK_COUNTS = ("received", "dropped", "duplicated", "reordered", "corrupted")
LINK_TIMES = ("delay_mean", "delay_std", "age_mean", "age_p95", "age_max")


def _valid_link_stats(stats: dict) -> bool:
    """A /links entry with integer counters and numeric (or null) times; others are skipped."""
    counts_ok = all(isinstance(stats.get(k), int) and not isinstance(stats.get(k), bool)
                    for k in LINK_COUNTS)
    times_ok = all(stats.get(k) is None or (isinstance(stats.get(k), int | float)
                                            and not isinstance(stats.get(k), bool))
                   for k in LINK_TIMES)
    return counts_ok and times_ok


def format_summary(m: Metrics) -> str:
    """The human-readable summary `zformation analyze` prints."""
    lines = [f"robots {m.robots}, duration {m.duration:.2f} s"]
    if m.poses_from == STATES:
        lines.append(NO_TRUTH_LINE)
    if len(m.pairs) <= 16:
        lines.append("final inter-distances [m]: " + ", ".join(
            f"d{k.replace('-', '')}={v:.3f}" for k, v in m.final_distances.items()))
    else:
        values = np.array(list(m.final_distances.values()))
        lines.append(f"final inter-distances over {len(values)} held pairs [m]: "
                     f"min {values.min():.3f}, median {np.median(values):.3f}, "
                     f"max {values.max():.3f}")
    conv = "not reached" if m.convergence_time is None else f"{m.convergence_time:.2f} s"
    lines.append(f"convergence time (±5 %): {conv}")
    lines.append(f"shape distortion after settle time: {m.shape_distortion:.3f} m")
    if m.passing_distortion is not None:
        lines.append(f"shape distortion while passing obstacles: {m.passing_distortion:.3f} m")
    if m.template_error is not None:
        lines.append(f"largest template pair error at the end: {m.template_error:.3f} m")
    lines.append(f"min inter-robot distance: {m.min_inter_robot_distance:.3f} m")
    if m.min_obstacle_clearance is not None:
        lines.append(f"min obstacle clearance: {m.min_obstacle_clearance:.3f} m")
    lines.append(f"collisions: {m.collisions}")
    lines.append(f"barycentre error at the end: {m.barycenter_error:.3f} m")
    arrival = "never" if m.time_to_goal is None else f"{m.time_to_goal:.2f} s"
    lines.append(f"time to goal (barycentre within {GOAL_BAND:g} m for good): {arrival}")
    lines.extend(m.plans or ())
    if m.links:
        lines.append("links j->i: received, dropped %, duplicated, reordered, corrupted, "
                     "delay mean±std [ms], age of states used mean/p95/max [ms]")
        for name, st in m.links.items():
            received = st.get("received") or 0
            dropped = 100.0 * (st.get("dropped") or 0) / received if received else 0.0
            ages = "/".join("-" if st.get(k) is None else f"{1e3 * st[k]:.0f}"
                            for k in ("age_mean", "age_p95", "age_max"))
            delay = ("-" if st.get("delay_mean") is None or st.get("delay_std") is None
                     else f"{1e3 * st['delay_mean']:.0f}±{1e3 * st['delay_std']:.0f}")
            lines.append(f"  {name}: {received}, {dropped:.1f} %, {st.get('duplicated')}, "
                         f"{st.get('reordered')}, {st.get('corrupted')}, {delay}, {ages}")
    if m.dropped:
        d = m.dropped
        lines.append(f"recorder dropped {d['messages']} of {d['received']} messages "
                     f"({d['bytes']} bytes), its backlog full, in {len(d['episodes'])} "
                     f"episode(s)" + "".join(f"; at t = {e['t']:.2f} s, {e['messages']} over "
                                             f"{e['seconds']:.2f} s" for e in d["episodes"][:5])
                     + "; by topic " + ", ".join(f"{k} {n}" for k, n in d["topics"].items()))
    for name, counts in (m.rejected or {}).items():
        lines.append(f"messages rejected by {name}: {sum(counts.values())} "
                     + ", ".join(f"{reason} {n}" for reason, n in counts.items()))
    return "\n".join(lines)

"""Figures of a run log: what the paper's Figs. 4–5 show. The only module importing matplotlib."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle as CirclePatch  # noqa: E402
from matplotlib.patches import Polygon as PolygonPatch  # noqa: E402

from zformation.analysis.metrics import judged_pairs, pair_distances, plan_messages  # noqa: E402
from zformation.config import parse_config  # noqa: E402
from zformation.control.geometry import Circle, Obstacle, Polygon, Segment  # noqa: E402
from zformation.runlog import TRUTH, RunLog  # noqa: E402

MAX_CURVES = 12


def plot_run(log: RunLog, out: str | Path, title: str | None = None) -> Path:
    """Inter-distances d_ij(t) (left) and trajectories with obstacles and goal (right)."""
    config = parse_config(log.config)
    xy = log.poses[..., :2]
    pairs = judged_pairs(config, xy[-1])
    fig, (ax_d, ax_xy) = plt.subplots(1, 2, figsize=(15, 5.2))
    law = {"consensus": "consensus avoidance, law (20)",
           "individual": "individual avoidance, law (18)"}[config.control.avoidance]
    fig.suptitle(title or f"{config.scenario.name}: {len(log.ids)} robots, {law}, "
                          f"c = {config.control.interaction_range:g} m")

    dist = pair_distances(xy, pairs)
    for col, (i, j) in enumerate(pairs[:MAX_CURVES]):
        ax_d.plot(log.times, dist[:, col], lw=1.4, label=f"d{log.ids[i]}{log.ids[j]}")
    if len(pairs) > MAX_CURVES:
        ax_d.plot(log.times, dist.min(axis=1), "k--", lw=1, label="min over held pairs")
        ax_d.plot(log.times, dist.max(axis=1), "k:", lw=1, label="max over held pairs")
    ax_d.axhline(config.control.d, color="grey", ls="--", lw=0.8,
                 label=f"d = {config.control.d:g} m")
    ax_d.axvline(config.scenario.settle_time, color="grey", ls=":", lw=0.8,
                 label="settle time")
    ax_d.set_xlabel("time [s]")
    ax_d.set_ylabel("inter-distance d_ij [m]")
    ax_d.set_title("Inter-robot distances" + ("" if log.source == TRUTH else " (shared states)"))
    ax_d.grid(alpha=0.3)
    ax_d.legend(fontsize=8, ncol=2)

    _draw_obstacles(ax_xy, config.obstacles)
    colours = plt.cm.tab10(np.arange(len(log.ids)) % 10)
    for col, rid in enumerate(log.ids):
        label = f"robot {rid}" if len(log.ids) <= 10 else None
        ax_xy.plot(xy[:, col, 0], xy[:, col, 1], color=colours[col], lw=1.2, label=label)
        ax_xy.plot(*xy[0, col], "o", color=colours[col], ms=5, mfc="white")
        ax_xy.plot(*xy[-1, col], "o", color=colours[col], ms=5)
    for frac in (0.0, 0.5, 1.0):
        row = min(int(frac * (len(log.times) - 1)), len(log.times) - 1)
        _draw_shape(ax_xy, xy[row], pairs)
    bary = np.nanmean(xy, axis=1)
    ax_xy.plot(bary[:, 0], bary[:, 1], "k--", lw=1, label="barycentre")
    for n, plan in enumerate(p for p in plan_messages(log) if p.cause != "stuck"):
        path = np.array(plan.points)
        ax_xy.plot(path[:, 0], path[:, 1], ":", color="purple", lw=1.4,
                   label="planned path (every plan)" if n == 0 else None)
    goal = config.control.final_goal
    for _, gx, gy in config.control.waypoints:
        ax_xy.plot(gx, gy, "x", color="black", ms=7)
    ax_xy.plot(*goal, "*", color="gold", mec="black", ms=16, label="goal of the barycentre")
    ax_xy.plot([], [], "o", color="grey", mfc="white", label="start")
    ax_xy.plot([], [], "o", color="grey", label="end")
    ax_xy.plot([], [], "-", color="grey", lw=0.6, alpha=0.6, label="formation at start/mid/end")
    ax_xy.set_aspect("equal")
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ax_xy.set_title("Trajectories of the robot centres" + (
        "" if log.source == TRUTH else "\n(as the robots shared them: no truth in this log)"))
    ax_xy.grid(alpha=0.3)
    ax_xy.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return _save(fig, out)


def _draw_obstacles(ax: Axes, obstacles: Iterable[Obstacle]) -> None:
    first = True
    for o in obstacles:
        label = "obstacle" if first else None
        first = False
        if isinstance(o, Circle):
            ax.add_patch(CirclePatch(o.center, o.radius, color="dimgrey", alpha=0.6, label=label))
        elif isinstance(o, Segment):
            ax.plot([o.start[0], o.end[0]], [o.start[1], o.end[1]], color="dimgrey", lw=4,
                    label=label)
        elif isinstance(o, Polygon):
            ax.add_patch(PolygonPatch(np.array(o.vertices), color="dimgrey", alpha=0.6,
                                      label=label))


def _draw_shape(ax: Axes, xy: np.ndarray, pairs: np.ndarray) -> None:
    for i, j in pairs:
        ax.plot([xy[i, 0], xy[j, 0]], [xy[i, 1], xy[j, 1]], "-", color="grey", lw=0.6,
                alpha=0.6)


SWEEP_LABELS = {"shape_distortion": "shape distortion [m]",
                "template_error": "largest template pair error [m]",
                "convergence_time": "convergence time [s] (±5 %)",
                "time_to_goal": "time to goal [s]",
                "min_inter_robot_distance": "min inter-robot distance [m]",
                "min_obstacle_clearance": "min obstacle clearance [m]",
                "collisions": "collisions",
                "barycenter_error": "barycentre error at the end [m]"}
LINE_STYLES = ("o-", "s--", "^:", "D-.")


def _axis_value(value: object) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def plot_sweep(rows: list[dict], keys: list[str], metrics: list[str], out: str | Path,
               title: str) -> Path:
    """Each metric (a panel) against the sweep's first key: one colour per value of the
    second, one line style per value of the rest. A point is the mean over seeds; a run
    with no value (never converged, never at the goal) counts at the largest one seen."""
    cols = min(3, len(metrics))
    nrows = -(-len(metrics) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(6.4 * cols, 4.6 * nrows), squeeze=False)
    for ax in axes.flat[len(metrics):]:
        ax.axis("off")
    rows = [{k: str(v) if isinstance(v, list | dict) else v for k, v in r.items()}
            for r in rows]  # list values (control.goal) as their text
    first, rest = (keys[0], keys[1:]) if keys else ("seed", [])
    xs = list(dict.fromkeys(r[first] for r in rows))
    numeric = all(isinstance(x, int | float) and not isinstance(x, bool) for x in xs)
    where = {x: (x if numeric else k) for k, x in enumerate(xs)}
    curves = list(dict.fromkeys(tuple(r[k] for k in rest) for r in rows))
    seconds = list(dict.fromkeys(c[:1] for c in curves))
    colour_of = dict(zip(seconds, plt.cm.viridis(np.linspace(0.0, 0.85, len(seconds))),
                         strict=True))
    style_of = {v: LINE_STYLES[k % len(LINE_STYLES)]
                for k, v in enumerate(dict.fromkeys(c[1:] for c in curves))}
    for ax, metric in zip(axes.flat, metrics, strict=False):
        horizon = max((float(r[metric]) for r in rows if r[metric] is not None), default=0.0)
        for curve in curves:
            sel = [r for r in rows if tuple(r[k] for k in rest) == curve]
            x = sorted({r[first] for r in sel}, key=lambda v: where[v])
            y = [np.mean([horizon if r[metric] is None else float(r[metric])
                          for r in sel if r[first] == v]) for v in x]
            label = ", ".join(f"{k} {_axis_value(v)}" for k, v in zip(rest, curve, strict=True))
            ax.plot([where[v] for v in x], y, style_of[curve[1:]], color=colour_of[curve[:1]],
                    lw=1.4, ms=4, label=label or None)
        if not numeric:
            ax.set_xticks(range(len(xs)), [_axis_value(x) for x in xs])
        ax.set_xlabel(first)
        ax.set_ylabel(SWEEP_LABELS.get(metric, metric))
        ax.grid(alpha=0.3)
    if rest:
        axes.flat[len(metrics) - 1].legend(fontsize=8, title="mean over seeds")
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, out)


def plot_runtime(rows: list[dict], out: str | Path, title: str) -> Path:
    """Real-time runs of `bench/bench_runtime.py`: robots against robot CPU per control
    tick, sense → command p99 and missed periods, one line per code (current, baseline)."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    panels = (("robot CPU per control tick [ms]", lambda r: r["robot_cpu_ms_per_tick"]),
              ("sense → command p99 [ms]",
               lambda r: 1e3 * r["latency"]["p99"] if r.get("latency") else None),
              ("missed control periods [%]",
               lambda r: (100.0 * r["missed_periods"] / r["commands_expected"]
                          if r.get("commands_expected") else None)))
    realtime = [r for r in rows if r["clock"] == "realtime"]
    for ax, (label, value) in zip(axes, panels, strict=True):
        for code, style in (("current", "o-"), ("baseline", "s--")):
            sel = sorted((r for r in realtime if r.get("code", "current") == code),
                         key=lambda r: r["robots"])
            points = [(r["robots"], value(r)) for r in sel if value(r) is not None]
            if points:
                ax.plot(*zip(*points, strict=True), style, label=code, lw=1.5)
        ax.set_xscale("log", base=2)
        if "p99" in label:
            ax.set_yscale("log")
        ax.set_xlabel("robot processes (real time, 20 Hz)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, out)


def _save(fig: Figure, out: str | Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

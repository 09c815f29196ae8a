"""Soak (issue 20): a grid fleet in real time for many minutes, looking for a leak or a drift.

`zformation launch --json` of the fleet of bench_runtime (a 2 m grid, consensus law,
20 Hz) for `--minutes`; every few seconds each process's VmRSS and CPU from /proc; per
minute, from the run's MCAP log, the sense → command latency and the missed control
periods as the recorder saw them (a command logged more than a control period after its
sense, or none; a skipped tick misses every robot's period), beside the world's own totals
(its "end" event). Reports each process's RSS growth between 1/6 of the run (minute 5 of
30) and its end, and the slopes of missed periods and p99 latency per minute.
The log goes to a temporary directory, removed afterwards; only the JSON and figure stay.
`--find 4,8,12,16` first measures the largest fleet the machine holds in real time with
under 1 % missed periods (bench_runtime's 60 s launches, one per size, to
bench/results/soak_fleet.json); 16 here, the default.
Usage: python bench/bench_soak.py [--robots 16] [--minutes 30] [--interval 5]
       [--bucket 60] [--out bench/results/soak.json] [--figure docs/soak.png]
       python bench/bench_soak.py --find 4,8,12,16,20,24 [--out bench/results/soak_fleet.json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_runtime import free_port, launch, scenario, sizes  # noqa: E402
from machine import machine_facts  # noqa: E402

from zformation.net import keys  # noqa: E402
from zformation.net.messages import Command, Event, MessageError, Sense, Truth  # noqa: E402
from zformation.runlog import read_raw  # noqa: E402

FLEET = "bench"  # scenario.name of bench_runtime's config
PERIOD = 0.05  # s: its control period (20 Hz)
FLEET_OUT = "bench/results/soak_fleet.json"


def proc_sample(pid: int) -> tuple[float, float] | None:
    """(CPU seconds so far, all threads; VmRSS MiB) of a process, None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        rss = re.search(r"VmRSS:\s+(\d+)", Path(f"/proc/{pid}/status").read_text())
    except OSError:
        return None
    if rss is None:  # a zombie
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), int(rss[1]) / 1024


class Sampler(threading.Thread):
    """Every `interval` s: each known process's RSS and CPU share since the last sample."""

    def __init__(self, interval: float):
        super().__init__(daemon=True)
        self.interval, self.t0 = interval, time.monotonic()
        self.roles: dict[int, str] = {}
        self.samples: list[dict] = []
        self.halt = threading.Event()
        self.last: dict[int, tuple[float, float]] = {}

    def run(self) -> None:
        while not self.halt.wait(self.interval):
            now, row = time.monotonic(), {}
            for pid in list(self.roles):
                got = proc_sample(pid)
                if got is None:
                    continue
                cpu, rss = got
                before = self.last.get(pid)
                share = (100 * (cpu - before[0]) / (now - before[1])) if before else None
                self.last[pid] = (cpu, now)
                row[str(pid)] = {"rss_mib": rss, "cpu_percent": share}
            self.samples.append({"t": now - self.t0, "load": os.getloadavg()[0],
                                 "processes": row})


def run_fleet(n: int, minutes: float, interval: float, tmp: Path) -> dict:
    """Launch the fleet, sample it until it ends; the samples, the status events' times
    and the log's path."""
    port = free_port()
    config = tmp / "soak.toml"
    config.write_text(scenario(n, 60 * minutes, port, 2.0))
    out = tmp / "run.mcap"
    sampler = Sampler(interval)
    launch = subprocess.Popen([sys.executable, "-m", "zformation", "launch", str(config),
                               "--out", str(out), "--clock", "realtime", "--json"],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                              cwd=tmp)  # not the checkout: `-m zformation` would import it
    sampler.roles[launch.pid] = "launch"
    sampler.start()
    marks: dict[str, float] = {}
    for line in launch.stdout:
        if not line.startswith("{"):
            continue
        with contextlib.suppress(json.JSONDecodeError):
            e = json.loads(line)
            if e.get("role") == "launch" and e.get("event") == "started":
                sampler.roles[e["child_pid"]] = e["child"]
            elif e.get("role") == "world" and e.get("event") in ("start", "end"):
                marks[e["event"]] = time.monotonic() - sampler.t0
    launch.wait()
    sampler.halt.set()
    sampler.join()
    return {"code": launch.returncode, "roles": sampler.roles, "samples": sampler.samples,
            "marks": marks, "log": out}


def decoded(raw: dict, key: str, decode) -> list[tuple[int, object]]:
    out = []
    for t, data in raw.get(key, []):
        with contextlib.suppress(MessageError):
            out.append((t, decode(data)))
    return out


def per_bucket(log: Path, n: int, bucket: float) -> tuple[list[dict], dict, dict]:
    """Per `bucket` s of the run (by the recorder's clock, from the world's start event):
    the senses, the periods missed (no command within a period of its sense at the
    recorder, or a skipped tick), the latency percentiles; the world's own totals beside
    the recorder's view of the whole run; the log's facts."""
    raw = read_raw(log)
    msgs = raw.messages
    events = decoded(msgs, keys.world_key(FLEET, "events"), Event.decode)
    start = next(t for t, e in events if e.kind == "start")
    world = next((e.detail for _, e in events if e.kind == "end"), {})
    sent: dict[tuple[int, int], int] = {}
    answered: dict[tuple[int, int], int] = {}
    for rid in range(n):
        for t, s in decoded(msgs, keys.robot_key(FLEET, rid, "sense"), Sense.decode):
            sent.setdefault((s.id, s.tick), t)
        for t, c in decoded(msgs, keys.robot_key(FLEET, rid, "cmd"), Command.decode):
            answered.setdefault((c.id, c.tick), t)
    sensed_ticks = {tick for _, tick in sent}
    truths = decoded(msgs, keys.world_key(FLEET, "truth"), Truth.decode)
    buckets: dict[int, dict] = {}

    def row(t: int) -> dict:
        return buckets.setdefault(int((t - start) / (bucket * 1e9)),
                                  {"senses": 0, "missed": 0, "skipped_ticks": 0, "lat": []})

    for (rid, tick), t in sent.items():
        r = row(t)
        r["senses"] += 1
        got = answered.get((rid, tick))
        if got is None or got - t >= PERIOD * 1e9:
            r["missed"] += 1
        if got is not None:
            r["lat"].append((got - t) / 1e9)
    last_tick = max(tr.tick for _, tr in truths)
    for t, tr in truths:
        if 0 < tr.tick < last_tick and tr.tick not in sensed_ticks and t >= start:
            r = row(t)
            r["skipped_ticks"] += 1
            r["missed"] += n
    rows = [{"minute": k * bucket / 60, **summary(buckets[k], n)} for k in sorted(buckets)]
    whole = summary({f: sum((b[f] for b in buckets.values()), [] if f == "lat" else 0)
                     for f in ("senses", "missed", "skipped_ticks", "lat")}, n)
    facts = {"bytes": log.stat().st_size, "truncated": raw.truncated,
             "recorder": raw.metadata.get("zformation.recorder")}
    totals = {"world": {k: world.get(k) for k in ("latency", "missed_periods", "completed",
                                                  "commands_expected", "skipped_ticks")},
              "at_recorder": whole}
    return rows, totals, facts


def summary(r: dict, n: int) -> dict:
    """A bucket's counts, its missed share and its latency percentiles (ms)."""
    lat = np.array(r["lat"] or [np.nan])
    expected = r["senses"] + n * r["skipped_ticks"]
    return {"senses": r["senses"], "missed": r["missed"], "skipped_ticks": r["skipped_ticks"],
            "expected": expected, "missed_percent": 100 * r["missed"] / max(1, expected),
            "latency_p50_ms": float(np.percentile(lat, 50) * 1e3),
            "latency_p99_ms": float(np.percentile(lat, 99) * 1e3),
            "latency_max_ms": float(lat.max() * 1e3)}


def growth(run: dict, span: tuple[float, float]) -> dict:
    """Per process: RSS at the first sample after 1/6 of the run and at its last sample
    in the run, the growth in %, the fitted slope (MiB/min) after warm-up and the mean CPU."""
    start, end = span
    warm = start + (end - start) / 6
    out = {}
    for pid, role in run["roles"].items():
        pts = [(s["t"], s["processes"][str(pid)]) for s in run["samples"]
               if str(pid) in s["processes"] and warm <= s["t"] <= end]
        if len(pts) < 2:
            continue
        t = np.array([p[0] for p in pts])
        rss = np.array([p[1]["rss_mib"] for p in pts])
        cpu = [p[1]["cpu_percent"] for p in pts if p[1]["cpu_percent"] is not None]
        out[str(pid)] = {"role": role, "rss_warm_mib": float(rss[0]),
                         "rss_end_mib": float(rss[-1]),
                         "rss_peak_mib": float(rss.max()),
                         "growth_percent": float(100 * (rss[-1] / rss[0] - 1)),
                         "slope_mib_per_min": float(np.polyfit(t / 60, rss, 1)[0]),
                         "cpu_percent_mean": float(np.mean(cpu)) if cpu else None}
    return out


def slope(rows: list[dict], field: str) -> float | None:
    """Least-squares slope per minute of `field` over `rows`."""
    if len(rows) < 2:
        return None
    m, v = np.array([(r["minute"], r[field]) for r in rows], dtype=float).T
    return float(np.polyfit(m, v, 1)[0])


def series(run: dict) -> tuple[list[str], list[dict]]:
    """The samples, compact for the JSON: each one's RSS and CPU lists in the order of the
    returned process list (None where a process was not up)."""
    pids = list(run["roles"])
    out = []
    for s in run["samples"]:
        got = [s["processes"].get(str(pid)) for pid in pids]
        out.append({"t": round(s["t"], 2), "load": round(s["load"], 2),
                    "rss_mib": [round(g["rss_mib"], 2) if g else None for g in got],
                    "cpu_percent": [round(g["cpu_percent"], 1) if g and g["cpu_percent"]
                                    is not None else None for g in got]})
    return [run["roles"][pid] for pid in pids], out


def figure(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b, c) = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    start, end = result["world_span_s"]
    colours = {"router": "C0", "world": "C1", "recorder": "C2", "launch": "C4"}
    labelled = set()
    for k, role in enumerate(result["sampled"]):
        pts = [(s["t"], s["rss_mib"][k]) for s in result["samples"]
               if s["rss_mib"][k] is not None and start <= s["t"] <= end]
        if not pts:
            continue
        t, rss = np.array(pts).T
        kind = role.split()[0]
        a.plot((t - start) / 60, rss, color=colours.get(kind, "0.6"),
               lw=0.8 if kind == "robot" else 1.6, label=None if kind in labelled else kind)
        labelled.add(kind)
    a.axvline((end - start) / 360, color="k", ls=":", lw=1)  # where the growth is taken from
    a.set_ylabel("VmRSS [MiB]")
    a.legend(loc="best", ncol=5, fontsize=8)
    m = result["machine"]
    a.set_title(f"Soak: {result['robots']} robots in real time for {result['minutes']:g} min "
                f"({m['cpu_model']}, {m['cores']} cores, {m['date']})", fontsize=10)
    rows = result["rows"]
    width = result["bucket_s"] / 60
    mid = [r["minute"] + width / 2 for r in rows]
    b.bar(mid, [r["missed_percent"] for r in rows], width=0.8 * width, color="C3")
    b.set_ylabel("missed periods [%]")
    load = b.twinx()  # the machine is shared: its load beside the misses
    load.plot(mid, [r["load_1min_mean"] for r in rows], "k.-", lw=0.8, ms=3)
    load.set_ylabel("load average (1 min)")
    c.plot(mid, [r["latency_p99_ms"] for r in rows], "o-", ms=3, label="p99")
    c.plot(mid, [r["latency_p50_ms"] for r in rows], "s-", ms=3, label="p50")
    c.set_ylabel("sense → command [ms]\n(at the recorder)")
    c.set_xlabel("minute of the run")
    c.legend()
    for ax in (a, b, c):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def cpu_model() -> str:
    text = Path("/proc/cpuinfo").read_text()
    found = re.search(r"model name\s*:\s*(.+)", text)
    return found[1].strip() if found else "?"


def soak(robots: int, minutes: float, interval: float, bucket: float) -> dict:
    """The whole measurement: run, per-bucket rows, growth and slopes (all as JSON)."""
    uptime_start = subprocess.check_output(["uptime"], text=True).strip()
    facts = machine_facts(cpu_model=cpu_model(), load_at_start=os.getloadavg(),
                          uptime_at_start=uptime_start)
    tmp = Path(tempfile.mkdtemp(prefix="zf-soak-"))
    try:
        run = run_fleet(robots, minutes, interval, tmp)
        facts["uptime_at_end"] = subprocess.check_output(["uptime"], text=True).strip()
        rows, totals, log = per_bucket(run["log"], robots, bucket)
    finally:
        shutil.rmtree(tmp)
    marks = run["marks"]
    span = (marks.get("start", 0.0), marks.get("end", run["samples"][-1]["t"]))
    whole = [r for r in rows if (r["minute"] * 60 + bucket) <= minutes * 60 + 1e-6]
    after = whole[max(1, len(whole) // 6):]  # the first sixth (start-up) out of the slopes
    procs = growth(run, span)
    sampled, samples = series(run)
    for r in whole:  # the machine's load average (1 min) over the row: other jobs show
        loads = [s["load"] for s in samples
                 if 0 <= s["t"] - span[0] - 60 * r["minute"] < bucket]
        r["load_1min_mean"] = float(np.mean(loads)) if loads else None
    return {"machine": facts, "robots": robots, "minutes": minutes, "interval_s": interval,
            "bucket_s": bucket, "launch_status": run["code"], "log": log,
            "world_span_s": span, "totals": totals, "processes": procs,
            "worst_rss_growth": max(procs.values(), key=lambda p: p["growth_percent"]),
            "slopes_after_warmup": {
                "from_minute": after[0]["minute"] if after else None,
                "missed_percent_per_min": slope(after, "missed_percent"),
                "latency_p99_ms_per_min": slope(after, "latency_p99_ms")},
            "rows": whole, "sampled": sampled, "samples": samples}


def report(result: dict) -> None:
    for r in result["rows"]:
        print(f"minute {r['minute']:5.1f}: missed {r['missed']:5d}/{r['expected']:6d} "
              f"({r['missed_percent']:5.2f} %), skipped ticks {r['skipped_ticks']:3d}, "
              f"latency p50 {r['latency_p50_ms']:6.2f} p99 {r['latency_p99_ms']:7.2f} ms",
              flush=True)
    for p in sorted(result["processes"].values(), key=lambda p: p["role"]):
        print(f"{p['role']:10s} RSS {p['rss_warm_mib']:7.1f} -> {p['rss_end_mib']:7.1f} MiB "
              f"({p['growth_percent']:+5.1f} %, {p['slope_mib_per_min']:+.3f} MiB/min), "
              f"CPU {p['cpu_percent_mean'] or 0:5.1f} %")
    print(json.dumps({k: result[k] for k in ("totals", "log", "slopes_after_warmup",
                                             "worst_rss_growth")}), flush=True)


def find_fleet(counts: tuple[int, ...], seconds: float) -> dict:
    """bench_runtime's real-time launch of each fleet size; the largest under 1 % missed."""
    rows = []
    facts = machine_facts(cpu_model=cpu_model(), load_at_start=os.getloadavg())
    for n in counts:
        row = launch(n, "realtime", seconds)
        row["missed_percent"] = (100 * row["missed_periods"] / row["commands_expected"]
                                 if row.get("commands_expected") else None)
        row["load_after"] = os.getloadavg()
        print(f"{n:3d} robots: missed {row['missed_periods']} of {row['commands_expected']} "
              f"periods, {row['skipped_ticks']} ticks skipped", flush=True)
        rows.append(row)
    held = [r["robots"] for r in rows if r["missed_percent"] is not None
            and r["missed_percent"] < 1]
    return {"machine": facts, "seconds": seconds, "rows": rows,
            "largest_under_1_percent": max(held, default=None)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--robots", type=int, default=16,
                        help="the largest fleet held here (bench/results/soak_fleet.json)")
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--interval", type=float, default=5.0, help="s between /proc samples")
    parser.add_argument("--bucket", type=float, default=60.0,
                        help="s per row of missed periods and latency")
    parser.add_argument("--out", default="bench/results/soak.json")
    parser.add_argument("--figure", default="docs/soak.png")
    parser.add_argument("--find", type=sizes, default=None, metavar="N,N,...",
                        help="measure the largest fleet held instead (60 s launches)")
    args = parser.parse_args()
    if args.find:
        found = find_fleet(args.find, 60.0)
        out = args.out if args.out != parser.get_default("out") else FLEET_OUT
        Path(out).write_text(json.dumps(found, indent=1) + "\n")
        return
    result = soak(args.robots, args.minutes, args.interval, args.bucket)
    report(result)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    if args.figure:
        figure(result, Path(args.figure))


if __name__ == "__main__":
    main()

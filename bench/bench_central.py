"""The central processes against fleet size (issue 20): recorder, world, router and robot CPU.

A real-time `zformation launch` of a grid fleet (2 m apart, consensus law) per size, for
`--seconds` s each, with the current code and with an older revision (`git archive REV
zformation` into a temporary directory, on PYTHONPATH), one after the other per size, so
that both meet the same machine state. Sampled from /proc every 0.5 s: each process's CPU
(user + system, every thread; the Python main thread apart from Zenoh's threads) between
the world's "run of" line and its "finished" line; the recorder's peak RSS (VmHWM). From
the log: ticks (truths) and the messages recorded. Reported per size and code:

* recorder: CPU per recorded message [µs], and the share of a core;
* world: CPU per simulated robot per tick [µs];
* robot (mean over the fleet) and router: CPU per tick [ms];
* whether the recorder kept up: its lag at the end, the time between the last truth's
  arrival at the recorder and the tick's due time (growing when it queues), and, for the
  current code, its backlog's peak (the recorder's metadata).

Usage: python bench/bench_central.py [--sizes 4,8,16,32,64] [--seconds 20]
       [--baseline b7e7767] [--out bench/results/central.json] [--figure docs/central_cpu.png]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench_runtime import free_port, scenario
from machine import machine_facts

ROOT = Path(__file__).resolve().parent.parent
TICK = os.sysconf("SC_CLK_TCK")


def old_code(rev: str, into: Path) -> Path:
    """The zformation package of `rev`, unpacked under `into` (a PYTHONPATH entry)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "zformation"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def threads_cpu(pid: int) -> tuple[float, float]:
    """(main thread, all threads) CPU seconds of a process; (0, 0) once it is gone."""
    main = total = 0.0
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            cpu = (int(fields[11]) + int(fields[12])) / TICK
            total += cpu
            if task.name == str(pid):
                main = cpu
    except OSError:
        pass
    return main, total


def peak_rss(pid: int) -> float | None:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    found = re.search(r"VmHWM:\s+(\d+)", text)  # none in a zombie
    return int(found.group(1)) / 1024 if found else None


class Sampler:
    """CPU of every child, read every 0.5 s; `mark(name)` keeps the latest reading."""

    def __init__(self) -> None:
        self.roles: dict[int, str] = {}
        self.latest: dict[int, tuple[float, float]] = {}
        self.rss: dict[int, float] = {}
        self.marks: dict[str, dict[int, tuple[float, float]]] = {}
        self.times: dict[str, float] = {}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        while not self.stop.wait(0.5):
            self.read()

    def read(self) -> None:
        for pid in list(self.roles):
            cpu = threads_cpu(pid)
            if cpu[1] > 0.0:
                self.latest[pid] = cpu
            rss = peak_rss(pid)
            if rss is not None:
                self.rss[pid] = rss

    def mark(self, name: str) -> None:
        self.read()
        self.marks[name] = dict(self.latest)
        self.times[name] = time.monotonic()


def run_one(n: int, seconds: float, pythonpath: str | None) -> dict:
    """One real-time launch of `n` robots; the CPU of each role over the run."""
    from zformation.runlog import read_raw

    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "bench.toml"
        config.write_text(scenario(n, seconds, free_port(), 2.0))
        out = Path(tmp) / "run.mcap"
        proc = subprocess.Popen([sys.executable, "-m", "zformation", "launch", str(config),
                                 "--out", str(out), "--clock", "realtime"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                cwd=tmp, env=env)
        sampler = Sampler()
        sampler.thread.start()
        for line in proc.stderr:
            for m in re.finditer(r"started (\w+)[ \d]*: pid (\d+)", line):
                sampler.roles[int(m.group(2))] = m.group(1)
            if "start" not in sampler.marks and re.search(r"\[world \d+\] \w+ run of", line):
                sampler.mark("start")
            if "end" not in sampler.marks and re.search(r"\[world \d+\] (finished|stopped)",
                                                        line):
                sampler.mark("end")
        proc.wait()
        sampler.stop.set()
        raw = read_raw(out)
    truth = raw.messages["zf/bench/world/truth"]
    ticks = len(truth) - 1
    meta = raw.metadata.get("zformation.recorder", {})
    written = int(meta.get("written", 0))
    start, end = sampler.marks["start"], sampler.marks["end"]
    cpu: dict[str, list[tuple[float, float]]] = {}
    for pid, role in sampler.roles.items():
        if pid in start and pid in end:
            cpu.setdefault(role, []).append((end[pid][0] - start[pid][0],
                                             end[pid][1] - start[pid][1]))
    wall = sampler.times["end"] - sampler.times["start"]

    def mean(role: str, which: int) -> float:
        return sum(c[which] for c in cpu[role]) / len(cpu[role])

    dt = 0.05
    lag = (truth[-1][0] - truth[0][0]) / 1e9 - ticks * dt
    recorder_pid = next(p for p, r in sampler.roles.items() if r == "recorder")
    row = {
        "robots": n, "ticks": ticks, "recorded": written, "wall_s": wall,
        "recorder_us_per_message": 1e6 * mean("recorder", 1) / max(1, written),
        "recorder_main_us_per_message": 1e6 * mean("recorder", 0) / max(1, written),
        "recorder_core_percent": 100 * mean("recorder", 1) / wall,
        "world_us_per_robot_tick": 1e6 * mean("world", 1) / max(1, n * ticks),
        "world_main_us_per_robot_tick": 1e6 * mean("world", 0) / max(1, n * ticks),
        "world_core_percent": 100 * mean("world", 1) / wall,
        "robot_ms_per_tick": 1e3 * mean("robot", 1) / max(1, ticks),
        "router_ms_per_tick": (1e3 * mean("router", 1) / max(1, ticks)) if "router" in cpu
        else None,
        "recorder_cpu_s": mean("recorder", 1), "world_cpu_s": mean("world", 1),
        "recorder_lag_at_end_s": lag,
        "recorder_peak_rss_mib": sampler.rss.get(recorder_pid),
        "recorder_metadata": meta,
    }
    return row


def plot(rows: list[dict], path: Path, machine: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    styles = {"baseline": "--", "current": "-"}
    for code in ("baseline", "current"):
        mine = sorted((r for r in rows if r["code"] == code), key=lambda r: r["robots"])
        if not mine:
            continue
        sizes = [r["robots"] for r in mine]
        for key, label, colour in (("recorder", "recorder", "tab:red"),
                                   ("world", "world", "tab:blue"),
                                   ("robot", "one robot", "tab:green")):
            if key == "robot":
                values = [r["robot_ms_per_tick"] for r in mine]
            else:
                values = [1e3 * r[f"{key}_cpu_s"] / r["ticks"] for r in mine]
            ax.plot(sizes, values, styles[code], color=colour, marker="o",
                    label=f"{label} ({'before' if code == 'baseline' else 'after'})")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("robots (real time, 20 Hz)")
    ax.set_ylabel("CPU per control tick [ms]")
    ax.set_title(f"Central processes against fleet size ({machine['cpu']}, "
                 f"{machine['cores']} cores, {machine['date']})", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="4,8,16,32,64")
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--baseline", default="b7e7767", help="git revision of the old code "
                        "('' for none)")
    parser.add_argument("--out", default="bench/results/central.json")
    parser.add_argument("--figure", default="docs/central_cpu.png")
    args = parser.parse_args()
    load = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        codes = [("current", None)]
        if args.baseline:
            codes.insert(0, ("baseline", str(old_code(args.baseline, Path(tmp)))))
        for n in (int(s) for s in args.sizes.split(",")):
            for code, path in codes:
                row = {"code": code, **run_one(n, args.seconds, path)}
                rows.append(row)
                print(f"{code:8s} {n:3d} robots: recorder {row['recorder_us_per_message']:.0f}"
                      f" µs/message ({row['recorder_core_percent']:.0f} % of a core, lag "
                      f"{row['recorder_lag_at_end_s']:.2f} s, {row['recorder_peak_rss_mib']:.0f}"
                      f" MiB), world {row['world_us_per_robot_tick']:.0f} µs/robot/tick "
                      f"({row['world_core_percent']:.0f} %), robot "
                      f"{row['robot_ms_per_tick']:.2f} ms/tick; backlog peak "
                      f"{row['recorder_metadata'].get('backlog_peak_messages', '-')} messages",
                      flush=True)
    machine = machine_facts(load_average_at_start=load, load_average_at_end=os.getloadavg(),
                            baseline=args.baseline)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"machine": machine, "seconds": args.seconds,
                                          "rows": rows}, indent=2))
    plot(rows, Path(args.figure), machine)


if __name__ == "__main__":
    main()

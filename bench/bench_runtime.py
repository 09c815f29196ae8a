"""Benchmark of the distributed runtime, beside a bare Zenoh ping-pong measured in the same run.

* lockstep ticks per second with 4 and 16 robot processes;
* real time at 20 Hz with 4, 16 and 32 robot processes on a compact grid (2 m apart: each
  robot within c = 5 m of up to about 20 others) and 64 on a sparse one (a 4 m grid
  template): sense → command latency (p50, p99, max, measured by the world), missed control
  periods, CPU per robot per control tick (all threads, from /proc) and peak memory.
Every run is `zformation launch` on a grid fleet (consensus law) with a free port.
`--baseline PYTHON` runs the same rows, in the same run, with another interpreter whose
`zformation` is an older checkout (e.g. a git worktree of the previous commit with its own
venv), so that old and new code meet the same machine state.
Usage: python bench/bench_runtime.py [--out bench/results/runtime.json] [--quick]
       [--baseline /path/to/old/.venv/bin/python] [--seconds 60]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
from machine import machine_facts

PING = r"""
import sys, time, threading, zenoh
role, port, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
c = zenoh.Config()
c.insert_json5("scouting/multicast/enabled", "false")
if role == "pong":
    c.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
else:
    c.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
s = zenoh.open(c)
if role == "pong":
    pub = s.declare_publisher("bench/pong")
    sub = s.declare_subscriber("bench/ping", lambda x: pub.put(x.payload.to_bytes()))
    print("ready", flush=True)
    sys.stdin.readline()
else:
    got = threading.Event()
    pub = s.declare_publisher("bench/ping")
    sub = s.declare_subscriber("bench/pong", lambda x: got.set())
    time.sleep(1.0)
    rtts = []
    for _ in range(n):
        got.clear(); t = time.perf_counter(); pub.put(b"x" * 200)
        if got.wait(2.0):
            rtts.append(time.perf_counter() - t)
    rtts.sort()
    print(rtts[len(rtts) // 2] / 2, rtts[int(len(rtts) * 0.99)] / 2, flush=True)
sub.undeclare(); pub.undeclare(); s.close()
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ping_pong(n: int = 2000) -> dict:
    """One-way latency (RTT/2) between two Python processes over Zenoh, p50 and p99."""
    port = free_port()
    pong = subprocess.Popen([sys.executable, "-c", PING, "pong", str(port), "0"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        pong.stdout.readline()
        out = subprocess.check_output([sys.executable, "-c", PING, "ping", str(port), str(n)],
                                      text=True, timeout=120)
    finally:
        pong.communicate("\n", timeout=10)
    p50, p99 = map(float, out.split())
    return {"p50": p50, "p99": p99}


def scenario(n: int, duration: float, port: int, spacing: float) -> str:
    """A grid fleet `spacing` apart; beyond 2 m, a grid template of that spacing too (the
    fleet keeps its density instead of closing up to the paper's d)."""
    template = (f'[formation]\nshape = "grid"\nspacing = {spacing}\n' if spacing > 2.0
                else "")
    return f"""
[scenario]
name = "bench"
duration = {duration}
[control]
avoidance = "consensus"
goal = [30.0, -10.0]
[world]
rate = 100.0
[fleet]
count = {n}
layout = "grid"
spacing = {spacing}
{template}[network]
world_listen = ["tcp/127.0.0.1:{port}"]
[runtime]
join_timeout = 180.0
"""


def _cpu(pid: int) -> float:
    """CPU seconds (user + system, all threads) of a process so far; 0 once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _sample(pids: dict[int, str], usage: dict[int, dict], stop: threading.Event) -> None:
    """CPU seconds and peak RSS of each child, read from /proc until they exit."""
    tick = os.sysconf("SC_CLK_TCK")
    while not stop.wait(0.5):
        for pid in list(pids):
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                rss = int(re.search(r"VmHWM:\s+(\d+)", Path(f"/proc/{pid}/status")
                                    .read_text()).group(1)) / 1024
            except (OSError, AttributeError):
                continue
            usage[pid] = {"role": pids[pid], "cpu_s": (int(fields[11]) + int(fields[12])) / tick,
                          "peak_rss_mib": rss}


def launch(n: int, clock: str, duration: float, python: str = sys.executable,
           spacing: float = 2.0, sets: tuple[str, ...] = ()) -> dict:
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "bench.toml"
        config.write_text(scenario(n, duration, port, spacing))
        out = Path(tmp) / "run.mcap"
        proc = subprocess.Popen([python, "-m", "zformation", "launch", str(config),
                                 "--out", str(out), "--clock", clock,
                                 *(arg for a in sets for arg in ("--set", a))],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                cwd=tmp)  # not the checkout: `-m zformation` would import it
        pids: dict[int, str] = {}
        usage: dict[int, dict] = {}
        stop = threading.Event()
        sampler = threading.Thread(target=_sample, args=(pids, usage, stop), daemon=True)
        sampler.start()
        started = time.monotonic()
        sent, last, at_start = 0, [], {}
        # the human lines, not --json status events: the baseline's code has none
        for line in proc.stderr:  # lines of several processes may run together
            last = [*last[-4:], line.rstrip()]
            for m in re.finditer(r"started (\w+)[ \d]*: pid (\d+)", line):
                pids[int(m.group(2))] = m.group(1)
            if not at_start and re.search(r"\[world \d+\] \w+ run of", line):
                at_start = {pid: _cpu(pid) for pid in pids}  # start-up (imports) left out
            for m in re.finditer(r"\[(?:world|robot \d+) \d+\][^\[]*? sent (\d+) messages",
                                 line):
                sent += int(m.group(1))
        proc.wait()
        wall = time.monotonic() - started
        stop.set()
        sampler.join()
        from zformation.runlog import read_raw

        if not out.exists():  # e.g. a port taken between free_port() and the bind: say why
            raise RuntimeError(f"launch of {n} robots wrote no log (status {proc.returncode}): "
                               + " | ".join(last))
        raw = read_raw(out)
        truth = raw.messages["zf/bench/world/truth"]
        end = [msgpack.unpackb(d) for _, d in raw.messages["zf/bench/world/events"]]
        ends = [e for e in end if e["kind"] == "end"]
        end = ends[-1]["detail"] if ends else {}  # an overloaded run may lose it: say so
    span = (truth[-1][0] - truth[0][0]) / 1e9
    by_role: dict[str, list[dict]] = {}
    for u in usage.values():
        by_role.setdefault(u["role"], []).append(u)
    per_role = {role: {"processes": len(us),
                       "cpu_percent_mean": 100 * sum(u["cpu_s"] for u in us) / len(us) / wall,
                       "peak_rss_mib_mean": sum(u["peak_rss_mib"] for u in us) / len(us)}
                for role, us in by_role.items()}
    ticks = len(truth) - 1
    run_cpu = [u["cpu_s"] - at_start.get(pid, 0.0) for pid, u in usage.items()
               if u["role"] == "robot"]
    row = {"robots": n, "clock": clock, "spacing": spacing, "ticks": ticks, "wall_s": wall,
           "ticks_per_second": ticks / span, "processes": per_role,
           "robot_cpu_ms_per_tick": (1e3 * sum(run_cpu) / len(run_cpu) / max(1, ticks))
           if run_cpu else None}
    row["end_event_recorded"] = bool(end)
    row["sent_by_world_and_robots"] = sent
    row["recorder"] = raw.metadata.get("zformation.recorder")
    if clock == "realtime":
        row["latency"] = end.get("latency")
        row["missed_periods"] = end.get("missed_periods")
        row["commands_expected"] = end.get("commands_expected")
        row["skipped_ticks"] = end.get("skipped_ticks")
    return row


def sizes(text: str) -> tuple[int, ...]:
    return tuple(int(n) for n in text.split(",") if n)


def describe(code: str, row: dict, pp: dict) -> str:
    n, cpu = row["robots"], row["robot_cpu_ms_per_tick"]
    head = f"{code:8s} {row['clock']:8s} {n:3d} robots ({row['spacing']:g} m):"
    if row["clock"] == "lockstep":
        return f"{head} {row['ticks_per_second']:.0f} ticks/s, robot CPU {cpu:.2f} ms/tick"
    lat = row["latency"]
    if lat is None:
        return (f"{head} the world's end event never reached the log (overloaded); "
                f"recorder {row['recorder']}")
    return (f"{head} latency p50 {lat['p50'] * 1e3:.2f} ms ({lat['p50'] / pp['p50']:.0f}x "
            f"ping-pong), p99 {lat['p99'] * 1e3:.2f} ms, max {lat['max'] * 1e3:.1f} ms; missed "
            f"{row['missed_periods']} of {row['commands_expected']} periods "
            f"({row['skipped_ticks']} ticks skipped); robot CPU {cpu:.2f} ms/tick, "
            f"{row['processes']['robot']['peak_rss_mib_mean']:.0f} MiB each")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="bench/results/runtime.json")
    parser.add_argument("--quick", action="store_true", help="shorter runs, fewer sizes")
    parser.add_argument("--lockstep", default="4,16", help="robot counts for lockstep")
    parser.add_argument("--realtime", default="4,16,32", help="real time, compact grid")
    parser.add_argument("--sparse", default="64", help="real time, 4 m grid template")
    parser.add_argument("--seconds", type=float, default=60.0, help="real-time run length")
    parser.add_argument("--baseline", help="interpreter of the older code to run beside")
    parser.add_argument("--baseline-seconds", type=float, default=30.0)
    parser.add_argument("--set", action="append", default=[], dest="sets",
                        help="a --set for the current code's launches (a variant to compare)")
    args = parser.parse_args()
    load_at_start = os.getloadavg()
    pp = ping_pong()
    print(f"bare Zenoh ping-pong, one way: p50 {pp['p50'] * 1e3:.3f} ms, "
          f"p99 {pp['p99'] * 1e3:.3f} ms", flush=True)
    quick = args.quick
    plan = [("lockstep", n, 2.0) for n in ((4,) if quick else sizes(args.lockstep))]
    plan += [("realtime", n, 2.0) for n in ((4,) if quick else sizes(args.realtime))]
    plan += [("realtime", n, 4.0) for n in (() if quick else sizes(args.sparse))]
    codes = [("current", sys.executable, 10.0 if quick else args.seconds)]
    if args.baseline:
        codes.append(("baseline", args.baseline, 10.0 if quick else args.baseline_seconds))
    rows = []
    for clock, n, spacing in plan:
        for code, python, seconds in codes:  # old and new one after the other, per size
            sets = tuple(args.sets) if code == "current" else ()
            try:
                row = launch(n, clock, 30.0 if clock == "lockstep" else seconds, python,
                             spacing, sets)
            except RuntimeError as exc:  # once more, on another port
                print(f"{code}: {exc}; again", flush=True)
                row = launch(n, clock, 30.0 if clock == "lockstep" else seconds, python,
                             spacing, sets)
            row["code"], row["sets"] = code, list(sets)
            rows.append(row)
            print(describe(code, row, pp), flush=True)
    machine = machine_facts(load_average_at_start=load_at_start)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"machine": machine, "ping_pong": pp, "rows": rows},
                                         indent=2))


if __name__ == "__main__":
    main()

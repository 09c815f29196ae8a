"""Floods (issue 20): a 4-robot run of paper_fig5 in the routed star while one
client floods every fleet key it can reach (bench/flooder.py), with and without the
router's shedding (zformation/net/shedding.py), and through a router that admits only the
fleet's members on its keys (a fleet secret the flooder does not hold, as launch's router
does: zformation/net/members.py), beside the same run without a flood.
With `--robots N`, the fleet is instead bench_runtime's grid of N robots (the soak's,
bench/bench_soak.py).

Reports per case: the run's wall time (the world's start to end status events), whether
its truth equals the batch run's (1e-6 m), what the world and the robots refused, what
the flooder put, and the run's fastest tick and closest same-key states at the recorder
(what LOCKSTEP_RATE must allow). With --tls the fleet runs over mutual TLS with the
router's access control (deploy/tls/, deploy/zenoh/router-tls.json5, throwaway
certificates) and the flooder authenticates as robot 1: the cases are then the clean run
and its flood, and each row counts the forgeries that reached the recorder, per key.
Usage:

    python bench/bench_flood.py [--clock lockstep|realtime] [--duration 20] [--repeat 1] \
        [--nice 0] [--robots N] [--tls] [--out bench/results/flood.json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from bench_runtime import scenario  # noqa: E402
from machine import machine_facts  # noqa: E402

from zformation.config import load_config  # noqa: E402
from zformation.net import keys  # noqa: E402
from zformation.net.members import SECRET_ENV  # noqa: E402
from zformation.net.messages import Command, Event, MessageError, Sense, State, Truth  # noqa: E402
from zformation.runlog import read_raw, read_run_log  # noqa: E402
from zformation.sim.batch import run_batch  # noqa: E402

FIG5 = ROOT / "configs" / "paper_fig5.toml"
FLOODER_ID = 1  # with --tls, the robot whose certificate the flooder holds
Fleet = tuple[Path, str, tuple[int, ...]]  # config, scenario.name, robot ids


def grid_fleet(robots: int, tmp: Path) -> Fleet:
    """bench_runtime's grid of `robots` (2 m apart, consensus law) as a config file."""
    path = tmp / "grid.toml"
    path.write_text(scenario(robots, 20.0, free_port(), 2.0))  # duration and port: --set
    return path, "bench", tuple(range(robots))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zf(*args: object) -> list[str]:
    return [sys.executable, "-m", "zformation", *map(str, args)]


def status_events(text: str) -> list[dict]:
    events = []
    for line in text.splitlines():
        if line.startswith("{"):
            with contextlib.suppress(json.JSONDecodeError):
                events.append(json.loads(line))
    return events


def stop(procs: dict[str, subprocess.Popen]) -> None:
    for p in procs.values():
        if p.poll() is None:
            p.terminate()
    for p in procs.values():
        p.wait(timeout=30)


class Tls:
    """Throwaway certificates for the fleet and each node's Zenoh config file."""

    def __init__(self, tmp: Path, ids: tuple[int, ...]):
        self.dir = tmp / "tls"
        subprocess.run(["bash", str(ROOT / "deploy" / "tls" / "make_certs.sh"), str(self.dir),
                        "localhost", *map(str, ids)], check=True, capture_output=True)

    def router(self, endpoint: str) -> Path:
        import zenoh

        config = zenoh.Config.from_file(ROOT / "deploy" / "zenoh" / "router-tls.json5")
        config.insert_json5("listen/endpoints", json.dumps([endpoint]))
        for key, name in (("root_ca_certificate", "ca.crt"), ("listen_certificate",
                          "router.crt"), ("listen_private_key", "router.key")):
            config.insert_json5(f"transport/link/tls/{key}", json.dumps(str(self.dir / name)))
        path = self.dir / "router.json"
        path.write_text(str(config))
        return path

    def node(self, cert: str, endpoint: str) -> Path:
        import zenoh

        config = zenoh.Config.from_file(ROOT / "deploy" / "zenoh" / "client-tls.json5")
        config.insert_json5("connect/endpoints", json.dumps([endpoint]))
        for key, name in (("root_ca_certificate", "ca.crt"),
                          ("connect_certificate", f"{cert}.crt"),
                          ("connect_private_key", f"{cert}.key")):
            config.insert_json5(f"transport/link/tls/{key}", json.dumps(str(self.dir / name)))
        path = self.dir / f"{cert}.json"
        path.write_text(str(config))
        return path


def run_case(clock: str, flood: bool, shed: bool, duration: float, nice: int,
             tmp: Path, fleet: Fleet, tls: Tls | None = None, members: bool = False) -> dict:
    """One run; `members`: the router admits only the fleet's members on its keys (a
    fleet secret, zformation/net/members.py), which the flooder does not hold."""
    config, fleet_name, ids = fleet
    port = free_port()
    ep = f"{'tls' if tls else 'tcp'}/127.0.0.1:{port}"
    sets = ["--set", f"scenario.duration={duration:g}",
            "--set", f'network.world_listen=["{ep}"]']
    out = tmp / f"run-{flood}-{shed}.mcap"
    procs: dict[str, subprocess.Popen] = {}
    files = contextlib.ExitStack()

    def node(cert: str) -> list[str]:
        return ["--zenoh-config", tls.node(cert, ep), "--mode", "client"] if tls else []

    stranger = {k: v for k, v in os.environ.items() if k != SECRET_ENV}
    member = {**stranger, SECRET_ENV: "bench-flood"} if members else stranger

    def start(name: str, argv: list[str], env: dict = member, **kw) -> None:
        output = files.enter_context((tmp / f"{name}.out").open("w"))
        procs[name] = subprocess.Popen(argv, stdout=output, stderr=subprocess.STDOUT,
                                       stdin=subprocess.DEVNULL, env=env, **kw)

    with files:
        files.callback(stop, procs)  # last: once every output file is closed
        router = ["router", config, *sets] if shed else ["router"]
        tls_router = ["--zenoh-config", tls.router(ep)] if tls else []
        start("router", zf(*router, "--listen", ep, *tls_router))
        time.sleep(1.0)
        start("recorder", zf("record", config, "--out", out, *sets, *node("recorder")))
        for rid in ids:
            start(f"robot{rid}", zf("robot", config, "--id", rid, "--expect-recorder", "--json",
                                    *sets, *node(f"robot-{rid}")))
        if flood:
            identity = [str(tls.node(f"robot-{FLOODER_ID}", ep))] if tls else []
            start("flooder", [sys.executable, str(ROOT / "bench" / "flooder.py"), ep, fleet_name,
                              ",".join(map(str, ids)), str(10 * duration), *identity],
                  env=stranger, preexec_fn=lambda: os.nice(nice))
        start("world", zf("world", config, "--clock", clock, "--expect-recorder",
                          "--json", "--connect", ep, *sets, *node("world")))
        procs["world"].wait(timeout=1200)
        for name in ("flooder", *(f"robot{rid}" for rid in ids), "recorder"):
            if name in procs:
                procs[name].wait(timeout=120)
    texts = {name: (tmp / f"{name}.out").read_text() for name in procs}
    world = {e["event"]: e for e in status_events(texts["world"]) if e.get("role") == "world"}
    robots = [next((e for e in status_events(texts[f"robot{rid}"]) if e.get("event") == "end"),
                   {}) for rid in ids]
    log = read_run_log(out)
    row = {"clock": clock, "flood": flood, "shed": shed, "members": members, "nice": nice,
           "completed": world["end"]["completed"],
           "world_rejected": sum(world["end"]["rejected"].values()),
           "robots_rejected": [sum(r.get("rejected", {}).values()) for r in robots],
           "log": log, "forged_at_recorder": forgeries(out)}
    row.update(tick_spacing(out, fleet_name))
    if flood:
        flooded = json.loads(texts["flooder"].strip().splitlines()[-1])
        row["flooder"] = {"total": flooded.get("total"), "seconds": flooded.get("seconds")}
    return row


def genuine(raw: dict, key: str, decode) -> list[tuple[float, object]]:
    """(log time s, message) of what decodes on `key`: the flood's forgeries left out."""
    out = []
    for t, data in raw.get(key, []):
        with contextlib.suppress(MessageError):
            out.append((t / 1e9, decode(data)))
    return out


def forgeries(path: Path) -> dict[str, int]:
    """Per key, the messages the recorder logged that are not the genuine run's: ones that
    do not decode, or decode as another robot's (the flooder's; a genuine message of robot
    k on its own key always decodes, with id k)."""
    decoders = {"sense": Sense.decode, "cmd": Command.decode, "state": State.decode}
    counts: dict[str, int] = {}
    for key, messages in read_raw(path).messages.items():
        robot = keys.parse_robot_key(key)
        decode = decoders.get(robot[1]) if robot else None
        if decode is None:
            continue
        bad = 0
        for _, data in messages:
            try:
                bad += decode(data).id != robot[0]
            except MessageError:
                bad += 1
        if bad:
            counts[key] = bad
    return counts


def tick_spacing(path: Path, fleet_name: str) -> dict:
    """At the recorder: the run's wall time (its start event to its end event), its
    fastest tick (between two truths) and the closest two states of one robot (what a rate
    cap of a lockstep router must let by); the flood's forgeries left out."""
    raw = read_raw(path).messages
    events = genuine(raw, keys.world_key(fleet_name, "events"), Event.decode)
    start = next(t for t, e in events if e.kind == "start")
    end, detail = next((t, e.detail) for t, e in events if e.kind == "end")
    truth = np.array([t for t, _ in genuine(raw, keys.world_key(fleet_name, "truth"),
                                                Truth.decode)])
    closest = math.inf
    for key in raw:
        robot = keys.parse_robot_key(key)
        if robot is not None and robot[1] == "state":
            times = [t for t, s in genuine(raw, key, State.decode) if s.id == robot[0]]
            if len(times) > 1:
                closest = min(closest, float(np.diff(times).min()))
    return {"ticks": int(truth.size) - 1, "wall_s": end - start,
            "min_tick_s": float(np.diff(truth).min()),
            "median_tick_s": float(np.median(np.diff(truth))), "closest_states_s": closest,
            **{k: detail[k] for k in ("missed_periods", "commands_expected", "skipped_ticks",
                                      "latency") if k in detail}}


# (flood, shed, members): clean; flooded through a plain router, through its shedding, and
# through a router admitting only the fleet's members
CASES = ((False, True, True), (True, False, False), (True, True, False), (True, True, True))
CASES_TLS = ((False, True, False), (True, True, False))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--nice", type=int, default=0, help="the flooder's niceness")
    parser.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--robots", type=int, default=None,
                        help="bench_runtime's grid of N robots instead of paper_fig5")
    parser.add_argument("--tls", action="store_true",
                        help="mutual TLS and the ACL; the flooder authenticates as robot 1")
    parser.add_argument("--out", default="bench/results/flood.json")
    args = parser.parse_args()
    facts = machine_facts(load_at_start=os.getloadavg())
    with tempfile.TemporaryDirectory() as tmp:
        fleet = (grid_fleet(args.robots, Path(tmp)) if args.robots
                 else (FIG5, "paper", (0, 1, 2, 3)))
        if args.clock == "lockstep":  # what each run must equal
            config = load_config(fleet[0], [f"scenario.duration={args.duration:g}"])
            batch = read_run_log(run_batch(config, Path(tmp) / "batch.mcap").path)
        tls = Tls(Path(tmp), fleet[2]) if args.tls else None
        cases = CASES_TLS if tls else CASES
        rows = []
        for _ in range(args.repeat):
            for flood, shed, members in cases:
                row = run_case(args.clock, flood, shed, args.duration, args.nice, Path(tmp),
                               fleet, tls, members)
                log = row.pop("log")
                row["equals_batch"] = None if args.clock == "realtime" else bool(
                    np.asarray(log.poses).shape == np.asarray(batch.poses).shape
                    and np.abs(np.asarray(log.poses) - np.asarray(batch.poses)).max() < 1e-6)
                print(json.dumps(row), flush=True)
                rows.append(row)
    measure = "missed_periods" if args.clock == "realtime" else "wall_s"
    summary = {f"{'flood' if f else 'clean'}{'+shed' if s else ''}{'+members' if m else ''}":
               float(np.median([r[measure] for r in rows
                                if (r["flood"], r["shed"], r["members"]) == (f, s, m)]))
               for f, s, m in cases}
    result = {"machine": facts, "clock": args.clock, "duration": args.duration,
              "robots": len(fleet[2]), "fleet": fleet[1], "tls": args.tls, "rows": rows,
              f"median_{measure}": summary}
    print(json.dumps(summary))
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()

"""What a stranger's flood costs the members' router (zformation/net/members.py): the
router's CPU while one client that is not a member puts on a fleet key as fast as it can
for SECONDS, with the router's ACL as launch's router has it (strangers are not told who
subscribes), and without that one rule (the router reads every put and refuses it).
A member subscribes to the key throughout. Usage:

    python bench/bench_acl_flood.py [--seconds 5] [--repeat 3] \
        [--out bench/results/acl_flood.json]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from machine import machine_facts  # noqa: E402

from zformation.net.members import access_control, member_zid  # noqa: E402

FLEET, SECRET, KEY = "bench", "bench-acl", "zf/bench/robot/1/state/0/0"
ROUTER = ("import sys, time, zenoh; s = zenoh.open(zenoh.Config.from_file(sys.argv[1])); "
          "time.sleep(3600)")  # a bare Zenoh router of a config file, for its CPU alone


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def client(endpoint: str, zid: str | None = None) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    if zid is not None:
        config.insert_json5("id", json.dumps(zid))
    return zenoh.open(config)


def run(hidden: bool, seconds: float, tmp: Path) -> dict:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    acl = access_control(FLEET, (0, 1), SECRET)
    if not hidden:  # the rule that keeps a stranger from learning who subscribes
        acl["rules"] = [r for r in acl["rules"] if r["id"] != "unseen"]
        acl["policies"][0]["rules"] = ["strangers"]
    path = tmp / f"router-{hidden}.json5"
    path.write_text(json.dumps({"mode": "router", "listen": {"endpoints": [endpoint]},
                                "scouting": {"multicast": {"enabled": False}},
                                "access_control": acl}))
    router = subprocess.Popen([sys.executable, "-c", ROUTER, str(path)])
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), 0.2).close()
                break
            except OSError:
                assert time.monotonic() < deadline, "the router does not listen"
                time.sleep(0.05)
        got = [0]
        with client(endpoint, member_zid(SECRET, FLEET, "robot-2")) as member, \
                client(endpoint) as stranger:
            member.declare_subscriber(KEY, lambda sample: got.__setitem__(0, got[0] + 1))
            pub = stranger.declare_publisher(KEY,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(1.0)  # the subscription reaches the router (and the stranger, if told)
            large, small, puts = b"x" * 60 * 1024, b"y" * 100, 0
            before, t0 = cpu_seconds(router.pid), time.monotonic()
            while time.monotonic() - t0 < seconds:
                pub.put(large if puts % 4 == 0 else small)
                puts += 1
            spent = cpu_seconds(router.pid) - before
            matching = pub.matching_status.matching
        return {"hidden": hidden, "puts": puts, "router_cpu_s": spent,
                "stranger_saw_subscriber": matching, "member_received": got[0]}
    finally:
        router.kill()
        router.wait()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", default="bench/results/acl_flood.json")
    args = parser.parse_args()
    facts = machine_facts(load_at_start=os.getloadavg())
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeat):
            for hidden in (False, True):
                row = run(hidden, args.seconds, Path(tmp))
                print(json.dumps(row), flush=True)
                rows.append(row)
    summary = {("hidden" if h else "refused"): statistics.median(
        r["router_cpu_s"] for r in rows if r["hidden"] == h) for h in (False, True)}
    print(json.dumps({"median_router_cpu_s": summary}))
    Path(args.out).write_text(json.dumps({"machine": facts, "seconds": args.seconds,
                                          "rows": rows, "median_router_cpu_s": summary},
                                         indent=2) + "\n")


if __name__ == "__main__":
    main()

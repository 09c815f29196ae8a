"""What one Zenoh message costs in CPU between Python processes on this machine.

A publisher process puts 2,000 messages of 300 bytes (a state's size) to `--subscribers`
subscriber processes, in bursts of `b` messages every b × 2 ms. CPU time is
`time.process_time()`, which counts every thread of a process (Zenoh's Rust threads
included). The publisher's figure has the CPU of the same loop without puts subtracted;
a subscriber takes the messages from a FIFO channel, without a Python callback.
These per-message costs bound what the runtime can do on 2 cores (see the README).
Usage: python bench/bench_messages.py [--out bench/results/messages.json]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from machine import machine_facts

N = 2000
CHILD = r"""
import sys, time, zenoh
port, n = int(sys.argv[1]), int(sys.argv[2])
c = zenoh.Config()
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
s = zenoh.open(c)
sub = s.declare_subscriber("bench/x", zenoh.handlers.FifoChannel(4 * n))
print("ready", flush=True)
sub.recv()
c0 = time.process_time()
for _ in range(n - 1):
    sub.recv()
print((time.process_time() - c0) / (n - 1), flush=True)
sys.stdin.readline()
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _loop(put, burst: int) -> float:
    """CPU seconds of N puts in bursts of `burst`, one burst every burst × 2 ms."""
    c0 = time.process_time()
    for i in range(N):
        put()
        if (i + 1) % burst == 0:
            time.sleep(0.002 * burst)
    return time.process_time() - c0


def measure(subscribers: int, burst: int) -> dict:
    import zenoh

    port = free_port()
    c = zenoh.Config()
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    session = zenoh.open(c)
    children = [subprocess.Popen([sys.executable, "-c", CHILD, str(port), str(N)],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                for _ in range(subscribers)]
    try:
        for child in children:
            child.stdout.readline()
        time.sleep(1.0)  # let the subscriptions reach the publisher
        pub = session.declare_publisher("bench/x", express=True,
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        payload = b"x" * 300
        idle = _loop(lambda: None, burst)
        busy = _loop(lambda: pub.put(payload), burst)
        per_sub = [float(child.stdout.readline()) for child in children]
    finally:
        for child in children:
            child.communicate("\n", timeout=30)
        session.close()
    return {"subscribers": subscribers, "burst": burst,
            "publisher_cpu_us_per_put": 1e6 * (busy - idle) / N,
            "subscriber_cpu_us_per_message": 1e6 * sorted(per_sub)[len(per_sub) // 2]}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="bench/results/messages.json")
    args = parser.parse_args()
    rows = []
    for subscribers, burst in ((1, 1), (1, 8), (1, 32), (4, 1), (4, 32)):
        row = measure(subscribers, burst)
        rows.append(row)
        print(f"{subscribers} subscriber(s), bursts of {burst:2d}: publisher "
              f"{row['publisher_cpu_us_per_put']:.0f} us CPU per put, subscriber "
              f"{row['subscriber_cpu_us_per_message']:.0f} us CPU per message", flush=True)
    machine = machine_facts(load_average_at_start=os.getloadavg()[0])
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()

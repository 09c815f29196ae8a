"""A client that floods every fleet key it can reach, as fast as one Python process puts.

    python bench/flooder.py ENDPOINT FLEET IDS SECONDS [ZENOH_CONFIG]

Waits for the run's first truth, then puts round the keys (each robot's sense, state, cmd
and links, the world's events and truth, control/impair) until the run's end event or
SECONDS: malformed payloads, and well-formed ones every receiver must refuse (a wrong CRC,
a wrong id or cell, a stale tick), small and 60 KiB large; never a copy of a genuine
message. Prints one JSON line: what it put, per key, and for how long. ZENOH_CONFIG: a
client config file to start from (with TLS, the certificate it authenticates with).
"""

from __future__ import annotations

import itertools
import json
import sys
import threading
import time
from pathlib import Path

import msgpack
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from zformation.net.messages import Command, Event, MessageError, Sense, State  # noqa: E402

LARGE = 60 * 1024


def payloads(key: str, rid: int) -> list[bytes]:
    """What the flood puts on `key` (robot `rid`'s, or 0 for the world's), in turn."""
    state = State(rid, 0, 0.0, 0, (0.0, 0.0, 0.0), ()).encode()
    wrong_crc = state[:-4] + bytes(4)
    other = (rid + 1) % 1000
    return [b"\xc1garbage", msgpack.packb({"v": 1, "id": rid}), wrong_crc,
            State(other, 0, 0.0, 0, (60.0, 40.0, 0.0), ()).encode(),  # another id, cell
            Command(other, 0, 0.0, (0.5, 0.0)).encode(),  # another robot's command
            Sense(other, 0, 0.0, (0.0, 0.0, 0.0), ()).encode(),  # stale, another id
            b"\x00" * LARGE, msgpack.packb({"v": 1, "pad": "x" * LARGE})]


def main() -> int:
    endpoint, fleet, ids_text, seconds = sys.argv[1:5]
    ids = [int(i) for i in ids_text.split(",")]
    config = zenoh.Config.from_file(sys.argv[5]) if len(sys.argv) > 5 else zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    started, ended = threading.Event(), threading.Event()
    keys = [(f"zf/{fleet}/robot/{i}/{leaf}", i) for i in ids
            for leaf in ("sense", "state/0/0", "cmd", "links")]
    keys += [(f"zf/{fleet}/world/events", 0), (f"zf/{fleet}/world/truth", 0),
             (f"zf/{fleet}/control/impair", 0)]
    with zenoh.open(config) as session:
        session.declare_subscriber(f"zf/{fleet}/world/truth", lambda s: started.set())

        def on_event(sample: zenoh.Sample) -> None:
            try:
                if Event.decode(sample.payload.to_bytes()).kind == "end":
                    ended.set()
            except MessageError:
                pass  # ours

        session.declare_subscriber(f"zf/{fleet}/world/events", on_event)
        pubs = {key: session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK) for key, _ in keys}
        turns = {key: itertools.cycle(payloads(key, rid)) for key, rid in keys}
        if not started.wait(120):
            print(json.dumps({"error": "no truth within 120 s"}), flush=True)
            return 1
        put = dict.fromkeys(pubs, 0)
        t0 = time.monotonic()
        deadline = t0 + float(seconds)
        while not ended.is_set() and time.monotonic() < deadline:
            for key, pub in pubs.items():
                pub.put(next(turns[key]))
                put[key] += 1
        print(json.dumps({"put": put, "total": sum(put.values()),
                          "seconds": time.monotonic() - t0}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

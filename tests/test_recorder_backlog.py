"""An overloaded recorder drops beyond its backlog bound and says so (issue 20, item 2).

Real processes on loopback: a publisher that is the recorder's router (the hub a world
is; `zformation router` would shed the burst), and a recorder whose backlog holds 16 KiB
(runtime.recorder_backlog). Once the recorder answers its sync query, the publisher puts
three truths and then a burst of 4 KiB messages as fast as it can, and leaves through the
recorder's sync fence. The log's
metadata, its "dropped" events and `zformation analyze` must account for every message:
received = what was sent, written + dropped = received, the drops on the burst's key.
"""

from __future__ import annotations

import json
import sys

import msgpack
from fleet import endpoint, wait_listening, zf

from zformation.runlog import read_raw

BURST, SIZE = 3000, 4096
PUBLISHER = r"""
import sys, time
from zformation.config import NetworkConfig
from zformation.net import keys
from zformation.net.messages import Truth
from zformation.net.zenoh_session import Bus, NetOptions, zenoh_config
from zformation.nodes.common import sync_with_recorder
port, burst, size = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
net = NetworkConfig(world_listen=(f"tcp/127.0.0.1:{port}",))
with Bus(zenoh_config(net, NetOptions(), "world")) as bus:  # a router, as a world is
    print("listening", flush=True)
    deadline = time.monotonic() + 60.0
    while not bus.ask(keys.sync_key("over"), 1.0):  # the recorder up, its subscriber known
        if time.monotonic() > deadline:
            sys.exit("no recorder")
        time.sleep(0.1)
    for tick in range(3):
        bus.put(keys.world_key("over", "truth"),
                Truth(tick, 0.05 * tick, (0, 1), ((0.0, 0.0, 0.0), (3.0, 0.0, 0.0))).encode())
    for n in range(burst):
        bus.put(keys.robot_key("over", 0, "links"), bytes([n % 256]) * size)
    sync_with_recorder(bus, "over", "publisher")
    print("sent", bus.sent, flush=True)
"""


def test_overloaded_recorder_accounts_for_every_drop(processes, free_port, tmp_path):
    config = tmp_path / "over.toml"
    config.write_text(f"""
[scenario]
name = "over"
duration = 1.0
[fleet]
count = 2
[network]
world_listen = ["{endpoint(free_port)}"]
[runtime]
recorder_backlog = 0.015625
""")
    out = tmp_path / "over.mcap"
    publisher = processes.start([sys.executable, "-c", PUBLISHER, str(free_port), str(BURST),
                                 str(SIZE)], "publisher")
    publisher.wait_line("listening", 60, "stdout")
    wait_listening(free_port, 30)
    recorder = processes.start(zf("record", config, "--out", out, "--json"), "recorder")
    assert publisher.wait(120) == 0, publisher.text()
    sent = int(publisher.wait_line(r"sent (\d+)", 1, "stdout").group(1))
    assert sent == 3 + BURST
    assert "did not confirm" not in publisher.text()  # the fence held under overload
    recorder.popen.send_signal(2)  # SIGINT: finalise
    assert recorder.wait(30) == 0, recorder.text()

    raw = read_raw(out)
    meta = raw.metadata["zformation.recorder"]
    received, written, dropped = (int(meta[k]) for k in ("received", "written", "dropped"))
    assert received == sent  # every sample came off Zenoh ...
    assert written + dropped == received  # ... and was written or counted as dropped
    assert 0 < dropped < BURST
    links = "zf/over/robot/0/links"
    assert json.loads(meta["dropped_keys"]) == {links: dropped}
    assert int(meta["dropped_bytes"]) == dropped * SIZE
    assert int(meta["backlog_peak"]) <= int(meta["backlog_limit"]) == 16384
    assert len(raw.messages[links]) == BURST - dropped
    assert len(raw.messages["zf/over/world/truth"]) == 3
    episodes = [e for e in recorder.events() if e["event"] == "dropped"]
    assert sum(e["messages"] for e in episodes) == dropped
    logged = [msgpack.unpackb(d) for _, d in raw.messages["zf/over/recorder/drops"]]
    assert [e["kind"] for e in logged] == ["dropped"] * len(episodes)
    assert sum(e["detail"]["messages"] for e in logged) == dropped
    assert all(e["detail"]["keys"] == {links: e["detail"]["messages"]} for e in logged)

    analyze = processes.start(zf("analyze", out, "--json"), "analyze")
    assert analyze.wait(60) == 0, analyze.text()
    report = json.loads("\n".join(analyze.lines["stdout"]))["dropped"]
    assert (report["messages"], report["received"], report["topics"]) == (
        dropped, received, {"links": dropped})
    assert sum(e["messages"] for e in report["episodes"]) == dropped
    text = processes.start(zf("analyze", out), "analyze text")
    assert text.wait(60) == 0, text.text()
    assert any(line.startswith(f"recorder dropped {dropped} of {received} messages")
               for line in text.lines["stdout"]), text.lines["stdout"]

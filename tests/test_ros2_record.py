"""The recorder's ROS 2 tap, over a real Zenoh router on loopback (all in this process):
CDR samples published on rmw_zenoh data keys end up in the MCAP run log as typed cdr
channels named by their ROS 2 topics, with ros2msg schema records; the rest under the
domain is written untyped and counted. The file is read with the mcap package's reader,
and the schema records are checked to be enough to decode the payloads on their own.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from zformation.cli import _ros2_tap
from zformation.config import NetworkConfig, load_config
from zformation.config.endpoints import NetOptions
from zformation.net import keys
from zformation.net.messages import Event
from zformation.net.zenoh_session import Bus, zenoh_config
from zformation.nodes.recorder import RecorderNode
from zformation.ros2 import msgs
from zformation.ros2.rmw import topic_key
from zformation.ros2.tap import Ros2Tap
from zformation.runlog import read_raw

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
FIG5 = CONFIGS / "paper_fig5.toml"
FLEET = "paper"
STARTUP = 15.0
ODOM_KEY = topic_key(0, "/robot1/odom", msgs.ODOMETRY, msgs.type_hash(msgs.ODOMETRY))
TF_KEY = topic_key(0, "/tf", msgs.TF_MESSAGE, msgs.type_hash(msgs.TF_MESSAGE))
WRONG_HASH_KEY = topic_key(0, "/robot2/odom", msgs.ODOMETRY, "RIHS01_" + "ab" * 32)
UNKNOWN_TYPE_KEY = topic_key(0, "/robot1/thing", "my_pkg/msg/Thing", "RIHS01_" + "cd" * 32)
OTHER_DOMAIN_KEY = topic_key(1, "/robot1/odom", msgs.ODOMETRY, msgs.type_hash(msgs.ODOMETRY))
POSES = [(0.5 * k, -0.25 * k, 0.1 * k) for k in range(3)]


def client(port: int) -> Bus:
    return Bus(zenoh_config(NetworkConfig(), NetOptions(connect=(f"tcp/127.0.0.1:{port}",),
                                                        mode="client"), "test"), wait=5.0)


@pytest.fixture
def recorded(free_port, tmp_path):
    """Run a recorder with a ROS 2 tap of domain 0, publish to it, and return (the run
    log's path, what was published on each key in order)."""
    out = tmp_path / "ros2.mcap"
    config = load_config(FIG5, [f'network.world_listen=["tcp/127.0.0.1:{free_port}"]'])
    router = Bus(zenoh_config(NetworkConfig(), NetOptions(listen=(
        f"tcp/127.0.0.1:{free_port}",)), "router"))
    stop = threading.Event()
    sent: dict[str, list[bytes]] = {}
    with router, client(free_port) as recorder_bus, client(free_port) as bus:
        node = RecorderNode(config, recorder_bus, out, stop, ros2=Ros2Tap([0]))
        thread = threading.Thread(target=node.run, daemon=True)
        thread.start()
        try:
            up = threading.Event()
            bus.watch_liveliness(keys.alive_key(FLEET, "recorder"),
                                 lambda _key, alive: alive and up.set())
            assert up.wait(STARTUP), "the recorder's token never came"

            def put(key: str, payload: bytes) -> None:
                bus.put(key, payload)
                sent.setdefault(key, []).append(payload)

            for k, pose in enumerate(POSES):
                put(ODOM_KEY, msgs.encode_odometry(1_000_000_000 * (k + 1), "odom",
                                                   "robot1/base_link", pose, (0.2, 0.0)))
            put(ODOM_KEY, sent[ODOM_KEY][0][:30])  # cut short: not an Odometry
            put(TF_KEY, msgs.encode_tf([msgs.Transform(5, "map", "robot1/base_link",
                                                       POSES[-1])]))
            put(WRONG_HASH_KEY, sent[ODOM_KEY][1])
            put(UNKNOWN_TYPE_KEY, b"\x00\x01\x00\x00\x07\x00\x00\x00")
            put(keys.world_key(FLEET, "events"), Event(0.0, "marker", None, {}).encode())
            bus.put(OTHER_DOMAIN_KEY, sent[ODOM_KEY][2])  # not the tap's domain
            # the sync query travels behind what this session sent: once answered, all is in
            assert bus.ask(keys.sync_key(FLEET), 5.0), "the recorder did not answer the sync"
        finally:
            stop.set()
            thread.join(10.0)
        assert not thread.is_alive()
    return out, sent


def read_mcap(path: Path):
    """{topic: (channel, schema, [payloads])} and metadata, by the mcap package's reader."""
    channels: dict[str, tuple] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            entry = channels.setdefault(channel.topic, (channel, schema, []))
            entry[2].append(message.data)
        summary = reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return channels, metadata, summary


def test_ros2_topics_become_typed_cdr_channels(recorded):
    out, sent = recorded
    channels, _, _ = read_mcap(out)
    channel, schema, payloads = channels["/robot1/odom"]
    assert channel.message_encoding == "cdr"
    assert (schema.name, schema.encoding) == ("nav_msgs/msg/Odometry", "ros2msg")
    assert schema.data == msgs.msgdef(msgs.ODOMETRY).encode()
    assert payloads == sent[ODOM_KEY]  # as they came, the malformed one too, in order
    channel, schema, payloads = channels["/tf"]
    assert (channel.message_encoding, schema.name) == ("cdr", "tf2_msgs/msg/TFMessage")
    assert payloads == sent[TF_KEY]
    assert [t for t in channels if "robot1/odom" in t] == ["/robot1/odom"]  # not domain 1's
    assert channels[f"zf/{FLEET}/world/events"][0].message_encoding == "msgpack"


def test_the_schema_record_alone_decodes_the_payloads(recorded):
    """What Foxglove does with a ros2msg schema: build the type from the record's text."""
    out, _ = recorded
    channels, _, _ = read_mcap(out)
    _, schema, payloads = channels["/robot1/odom"]
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(schema.data.decode(), schema.name))
    assert store.hash_rihs01(schema.name) == ODOM_KEY.rsplit("/", 1)[1]
    for payload, (x, y, yaw) in zip(payloads, POSES, strict=False):
        msg = store.deserialize_cdr(payload, schema.name)
        assert (msg.pose.pose.position.x, msg.pose.pose.position.y) == (x, y)
        assert np.isclose(2 * np.arctan2(msg.pose.pose.orientation.z,
                                         msg.pose.pose.orientation.w), yaw)
        assert msg.child_frame_id == "robot1/base_link"


def test_unknown_types_and_hashes_are_written_untyped_and_counted(recorded):
    out, sent = recorded
    channels, metadata, summary = read_mcap(out)
    for key in (WRONG_HASH_KEY, UNKNOWN_TYPE_KEY):
        channel, schema, payloads = channels[key]  # named by the Zenoh key: type and hash
        assert channel.message_encoding == "cdr" and channel.schema_id == 0 and schema is None
        assert payloads == sent[key]
    assert "/robot2/odom" not in channels and "/robot1/thing" not in channels
    counts = metadata["zformation.recorder"]
    taken = sum(map(len, sent.values()))
    assert int(counts["received"]) == int(counts["written"]) == taken == 8
    assert int(counts["ros2"]) == taken - 1
    assert json.loads(counts["rejected"]) == {"ros2_malformed": 1, "ros2_hash_mismatch": 1,
                                              "ros2_unknown_type": 1}
    in_file = sum(summary.statistics.channel_message_counts.values())
    assert in_file == taken + int(counts["viewer"])  # + the viewer's /viz/log of the event


def test_the_reader_keeps_cdr_channels_apart(recorded):
    """analyze's reader: the ROS 2 topics are never taken for zf keys; listed, and with
    keep_cdr their payloads."""
    out, sent = recorded
    raw = read_raw(out)
    assert set(raw.messages) == {f"zf/{FLEET}/world/events"}
    listed = {c.topic: c for c in raw.cdr}
    assert set(listed) == {"/robot1/odom", "/tf", WRONG_HASH_KEY, UNKNOWN_TYPE_KEY}
    assert listed["/robot1/odom"].schema_name == msgs.ODOMETRY
    assert listed[WRONG_HASH_KEY].schema_name == "" and not listed["/tf"].messages
    kept = {c.topic: c for c in read_raw(out, keep_cdr=True).cdr}
    assert [data for _, data in kept["/robot1/odom"].messages] == sent[ODOM_KEY]
    times = [t for t, _ in kept["/robot1/odom"].messages]
    assert times == sorted(times) and abs(times[0] / 1e9 - time.time()) < 60


def test_a_bad_ros2_domain_is_one_line(zformation_main, tmp_path):
    for command in (["record", FIG5, "--out", tmp_path / "x.mcap"], ["launch", FIG5]):
        code, out, err = zformation_main(*command, "--ros2-domain", "-1")
        assert code == 2 and out == ""
        assert err.count("\n") == 1 and "--ros2-domain" in err, err
    assert not (tmp_path / "x.mcap").exists()


def test_the_main_job_loads_no_rosbags():
    """rosbags is the optional 'ros2' extra: what `launch`, `record` (without
    --ros2-domain), `analyze` and `plot` import does not load it."""
    code = ("import sys, zformation.cli, zformation.nodes.launch, zformation.nodes.recorder, "
            "zformation.analysis.metrics, zformation.analysis.plots, zformation.runlog; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'rosbags'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert out.strip() == "[]"


def test_the_tap_records_the_domains_of_the_config_ros2_bodies():
    """`record` taps the domains of the fleet's ROS 2 bodies unasked; --ros2-domain adds
    one; a fleet of world bodies has no tap unless asked."""
    ros2 = CONFIGS / "ros2_fig5.toml"
    assert _ros2_tap(load_config(FIG5), None) is None
    assert _ros2_tap(load_config(FIG5), 3).key_exprs == ("3/**",)
    assert _ros2_tap(load_config(ros2), None).key_exprs == ("0/**",)
    assert _ros2_tap(load_config(ros2, ["body.domain_id=7"]), 3).key_exprs == ("3/**", "7/**")

"""`zformation export RUN.mcap --rosbag2 DIR`: a batch run's log as a rosbag2, read back by
rosbags' own reader (and its MCAP file by the mcap package's): /tf equal to the truth for
every robot and tick, the markers rviz2 needs, metadata.yaml as rosbag2 writes it, the
recorded ROS 2 topics copied as they are, and bad input as one line with status 2.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader

from zformation.config import load_config
from zformation.net.messages import Truth
from zformation.ros2 import msgs
from zformation.ros2.bag import base_frame
from zformation.ros2.rmw import topic_key
from zformation.ros2.tap import Ros2Tap
from zformation.runlog import CONFIG_METADATA, RunLogWriter, read_raw, read_run_log
from zformation.sim.batch import run_batch

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
TRUTH_KEY = "zf/paper/world/truth"
SEGMENT = ((6.0, 3.0), (9.0, 3.5))
POLYGON = ((-4.0, -4.0), (-3.0, -4.0), (-3.5, -3.0))
ODOM_KEY = topic_key(0, "/robot1/odom", msgs.ODOMETRY, msgs.type_hash(msgs.ODOMETRY))
TF_KEY = topic_key(0, "/tf", msgs.TF_MESSAGE, msgs.type_hash(msgs.TF_MESSAGE))
UNTYPED_KEY = topic_key(0, "/robot1/thing", "my_pkg/msg/Thing", "RIHS01_" + "cd" * 32)


def config_with_every_obstacle(directory: Path) -> Path:
    """paper_fig5 with a segment and a polygon beside its circle, out of the fleet's way."""
    text = (CONFIGS / "paper_fig5.toml").read_text()
    text += (f'\n[[obstacles]]\ntype = "segment"\nstart = {list(SEGMENT[0])}\n'
             f'end = {list(SEGMENT[1])}\n'
             f'\n[[obstacles]]\ntype = "polygon"\nvertices = {[list(v) for v in POLYGON]}\n')
    path = directory / "every_obstacle.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def run_file(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("bag")
    out = d / "run.mcap"
    run_batch(load_config(config_with_every_obstacle(d), ["scenario.duration=5"]), out)
    return out


@pytest.fixture(scope="module")
def long_run_file(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("long") / "run.mcap"
    run_batch(load_config(CONFIGS / "paper_fig5.toml", ["scenario.duration=20"]), out,
              chunk_size=32 * 1024)
    return out


def read_bag(path: Path) -> dict[str, tuple[str, list[tuple[int, bytes]]]]:
    """{topic: (type, [(timestamp, cdr)])} through rosbags' rosbag2 reader."""
    out: dict[str, tuple[str, list[tuple[int, bytes]]]] = {}
    with Reader(path) as reader:
        for connection in reader.connections:
            out[connection.topic] = (connection.msgtype, [])
        for connection, timestamp, data in reader.messages():
            out[connection.topic][1].append((timestamp, bytes(data)))
    return out


def export(zformation_main, run: Path, bag: Path) -> str:
    code, out, err = zformation_main("export", run, "--rosbag2", bag)
    assert code == 0, err
    return out


def wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def test_tf_is_the_truth_for_every_robot_and_tick(run_file, tmp_path, zformation_main):
    bag = tmp_path / "bag"
    export(zformation_main, run_file, bag)
    topics = read_bag(bag)
    truths = [(t, Truth.decode(data)) for t, data in read_raw(run_file).messages[TRUTH_KEY]]
    kind, tf = topics["/tf"]
    assert kind == "tf2_msgs/msg/TFMessage" and len(tf) == len(truths) == 101
    for (timestamp, data), (log_time, truth) in zip(tf, truths, strict=True):
        assert timestamp == log_time == round(truth.t * 1e9)
        transforms = msgs.decode_tf(data)
        assert [tr.child for tr in transforms] == [f"robot{i}/base_link" for i in truth.ids]
        assert {tr.parent for tr in transforms} == {"map"}
        assert {tr.stamp_ns for tr in transforms} == {timestamp}
        got, want = np.array([tr.pose for tr in transforms]), np.array(truth.poses)
        np.testing.assert_allclose(got[:, :2], want[:, :2], rtol=0, atol=1e-9)
        assert np.abs(wrap(got[:, 2] - want[:, 2])).max() < 1e-9


def test_frames_follow_the_body_namespace(tmp_path, zformation_main):
    """A robot's /tf frame is the one its ROS 2 body publishes: <namespace>/base_link."""
    run = tmp_path / "named.mcap"
    config = load_config(CONFIGS / "paper_fig5.toml", ["scenario.duration=1",
                                                       'body.namespace="/a200_{id}"'])
    run_batch(config, run)
    export(zformation_main, run, tmp_path / "bag")
    topics = read_bag(tmp_path / "bag")
    children = {tr.child for _, d in topics["/tf"][1] for tr in msgs.decode_tf(d)}
    assert children == {f"a200_{i}/base_link" for i in range(4)}
    assert children == {base_frame(config, i) for i in range(4)}
    robots = msgs.decode_markers(topics["/zformation/robots"][1][0][1])
    assert {m.frame_id for m in robots} == children


def test_the_markers_rviz2_draws(run_file, tmp_path, zformation_main):
    bag = tmp_path / "bag"
    export(zformation_main, run_file, bag)
    topics = read_bag(bag)
    log = read_run_log(run_file)
    scene_ticks = list(range(0, 101, 10))  # viewer.scene_rate 2 Hz of a 20 Hz control
    for topic in ("/zformation/world", "/zformation/graph", "/zformation/robots"):
        kind, items = topics[topic]
        assert kind == "visualization_msgs/msg/MarkerArray"
        assert [t for t, _ in items] == [int(log.log_times[k]) for k in scene_ticks], topic
    world = msgs.decode_markers(topics["/zformation/world"][1][0][1])
    obstacles = {m.id: m for m in world if m.ns == "obstacles"}
    circle, segment, polygon = obstacles[0], obstacles[1], obstacles[2]
    assert circle.kind == "cylinder" and circle.frame_id == "map"
    assert circle.pose[:2] == (3.8, -1.8) and circle.scale[:2] == (0.8, 0.8)
    assert segment.kind == "line_strip" and [p[:2] for p in segment.points] == list(SEGMENT)
    assert polygon.kind == "line_strip"
    assert [p[:2] for p in polygon.points] == [*POLYGON, POLYGON[0]]  # closed
    goal = [m for m in world if m.ns == "goal" and m.kind == "sphere"]
    assert len(goal) == 1 and goal[0].pose[:2] == (8.0, -3.0)
    c = 5.0  # control.interaction_range of paper_fig5
    for (_, data), k in zip(topics["/zformation/graph"][1], scene_ticks, strict=True):
        (graph,) = msgs.decode_markers(data)
        xy = log.poses[k, :, :2]
        close = {(i, j) for i in range(4) for j in range(i + 1, 4)
                 if np.linalg.norm(xy[i] - xy[j]) < c}
        assert graph.kind == "line_list" and len(graph.points) == 2 * len(close) > 0
        ends = {tuple(sorted((tuple(a[:2]), tuple(b[:2]))))
                for a, b in zip(graph.points[::2], graph.points[1::2], strict=True)}
        assert ends == {tuple(sorted((tuple(xy[i]), tuple(xy[j])))) for i, j in close}
        assert len(graph.colors) == len(graph.points)
    robots = msgs.decode_markers(topics["/zformation/robots"][1][0][1])
    assert {m.frame_id for m in robots} == {f"robot{i}/base_link" for i in range(4)}
    assert all(m.frame_locked for m in robots)


def test_metadata_yaml_is_a_rosbag2s(run_file, tmp_path, zformation_main):
    bag = tmp_path / "bag"
    out = export(zformation_main, run_file, bag)
    assert "ros2 bag play" in out
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    files = info["relative_file_paths"]
    assert len(files) == 1 and (bag / files[0]).is_file()
    counts = {t["topic_metadata"]["name"]: t["message_count"]
              for t in info["topics_with_message_count"]}
    topics = read_bag(bag)
    assert counts == {topic: len(items) for topic, (_, items) in topics.items()}
    assert info["message_count"] == sum(counts.values())
    assert info["duration"]["nanoseconds"] == 5_000_000_000
    assert info["starting_time"]["nanoseconds_since_epoch"] == 0
    for entry in info["topics_with_message_count"]:
        meta = entry["topic_metadata"]
        assert meta["serialization_format"] == "cdr"
        assert meta["type_description_hash"] == msgs.type_hash(meta["type"])
    assert info["custom_data"]["zformation.source"] == "truth"
    assert (info["custom_data"]["zformation.config"]
            == read_raw(run_file).metadata[CONFIG_METADATA]["json"])
    with open(bag / files[0], "rb") as f:  # the storage file, by the mcap package
        reader = make_reader(f)
        channels = reader.get_summary().channels.values()
        schemas = reader.get_summary().schemas
        assert {c.message_encoding for c in channels} == {"cdr"}
        assert {schemas[c.schema_id].encoding for c in channels} == {"ros2msg"}
        assert sum(1 for _ in reader.iter_messages()) == info["message_count"]


def with_ros2_topics(src: Path, dst: Path) -> dict[str, list[tuple[int, bytes]]]:
    """`src` rewritten with ROS 2 samples taken by the recorder's tap (no Zenoh needed):
    odometry of robot 1 every 0.1 s, a /tf of the robots' own, an untyped topic."""
    raw = read_raw(src)
    taken: dict[str, list[tuple[int, bytes]]] = {}
    tap = Ros2Tap([0])
    with RunLogWriter(dst, raw.metadata[CONFIG_METADATA]["json"]) as log:
        for topic, items in raw.messages.items():
            for t, data in items:
                log.write(topic, t, data)
        for k in range(50):
            t = k * 100_000_000 + 1
            samples = [(ODOM_KEY, msgs.encode_odometry(t, "odom", "robot1/base_link",
                                                       (0.01 * k, 0.0, 0.0), (0.1, 0.0)))]
            if k % 10 == 0:
                samples += [(TF_KEY, msgs.encode_tf([msgs.Transform(t, "map", "robot1/"
                                                                    "base_link", (9, 9, 0))])),
                            (UNTYPED_KEY, b"\x00\x01\x00\x00")]
            for key, payload in samples:
                tap.take(log, key, payload, t)
                taken.setdefault(key, []).append((t, payload))
    return taken


def test_recorded_ros2_topics_are_copied_as_they_are(run_file, tmp_path, zformation_main):
    run = tmp_path / "ros2.mcap"
    taken = with_ros2_topics(run_file, run)
    bag = tmp_path / "bag"
    out = export(zformation_main, run, bag)
    topics = read_bag(bag)
    kind, odom = topics["/robot1/odom"]
    assert kind == msgs.ODOMETRY and odom == taken[ODOM_KEY]
    assert len(topics["/tf"][1]) == 101  # the export's, not doubled by the robots' own
    assert all(tr.pose[0] != 9 for _, d in topics["/tf"][1] for tr in msgs.decode_tf(d))
    assert UNTYPED_KEY not in topics and "/robot1/thing" not in topics
    assert "left out recorded /tf" in out and f"left out recorded {UNTYPED_KEY}" in out
    stamps = [t for topic in topics.values() for t, _ in topic[1]]
    with Reader(bag) as reader:  # the player's order: by time
        assert [t for _, t, _ in reader.messages()] == sorted(stamps)


def test_a_log_without_truth_exports_the_shared_states(run_file, tmp_path, zformation_main):
    raw = read_raw(run_file)
    run = tmp_path / "states.mcap"
    with RunLogWriter(run, raw.metadata[CONFIG_METADATA]["json"]) as log:
        for topic, items in raw.messages.items():
            for t, data in items if topic != TRUTH_KEY else ():
                log.write(topic, t, data)
    bag = tmp_path / "bag"
    out = export(zformation_main, run, bag)
    assert "shared states" in out
    shared = read_run_log(run)
    _, tf = read_bag(bag)["/tf"]
    assert len(tf) == len(shared.ticks) == 100
    for (_, data), poses in zip(tf, shared.poses, strict=True):
        got = np.array([tr.pose for tr in msgs.decode_tf(data)])
        np.testing.assert_allclose(got[:, :2], poses[:, :2], rtol=0, atol=1e-9)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["custom_data"]["zformation.source"] == "states"


def one_line_error(zformation_main, *args) -> str:
    code, out, err = zformation_main("export", *args)
    assert code == 2 and out == "", (code, out, err)
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_an_existing_directory_is_never_overwritten(run_file, tmp_path, zformation_main):
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    assert "not empty" in one_line_error(zformation_main, run_file, "--rosbag2", full)
    assert [p.name for p in full.iterdir()] == ["keep.txt"]
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert "not a directory" in one_line_error(zformation_main, run_file, "--rosbag2", a_file)
    empty = tmp_path / "empty"
    empty.mkdir()
    export(zformation_main, run_file, empty)  # an empty one is used
    assert (empty / "metadata.yaml").is_file()


def test_not_a_run_log_is_one_line(tmp_path, zformation_main):
    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(b"not an mcap file at all")
    bag = tmp_path / "bag"
    assert str(foreign) in one_line_error(zformation_main, foreign, "--rosbag2", bag)
    assert not bag.exists()
    assert "no such file" in one_line_error(zformation_main, tmp_path / "absent.mcap",
                                            "--rosbag2", bag)


def test_a_truncated_log_as_analyze_reads_it(run_file, long_run_file, tmp_path,
                                             zformation_main):
    """Cut inside its only chunk, nothing is left: one line. Cut after some chunks, what
    they hold is exported, and the output says the file was truncated."""
    with open(run_file, "rb") as f:
        first = min(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(run_file.read_bytes()[:first.chunk_start_offset + first.chunk_length // 2])
    assert "truncated" in one_line_error(zformation_main, cut, "--rosbag2", tmp_path / "b1")
    assert not (tmp_path / "b1").exists()
    data = long_run_file.read_bytes()
    cut.write_bytes(data[:int(len(data) * 0.6)])
    out = export(zformation_main, cut, tmp_path / "b2")
    assert "truncated" in out.splitlines()[0]
    _, tf = read_bag(tmp_path / "b2")["/tf"]
    assert 0 < len(tf) < 401

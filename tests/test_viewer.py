"""The viewer channels (zformation/viz/viewer.py) of a run log, and `zformation view` live.

Files are read with the mcap package's standard reader, and every viewer message is
validated against the JSON schema its channel's schema record holds, which must be the
official Foxglove schema (as vendored, byte for byte) under its official name, with the
`jsonschema` validator. Content is checked against the raw channels and `analyze`.
"""

from __future__ import annotations

import json
import math
import struct
import time
from collections import defaultdict
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
from conftest import pick_free_port
from fleet import FIG5, FLEET, IDS, net_set, wait_listening, zf
from mcap.reader import make_reader

from zformation.analysis.metrics import compute_metrics, judged_pairs, pair_distances
from zformation.config import load_config, parse_config
from zformation.runlog import read_raw, read_run_log
from zformation.sim.batch import run_batch

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
VENDORED = Path(__file__).resolve().parent.parent / "zformation" / "viz" / "schemas"
FOXGLOVE = {"foxglove.FrameTransforms", "foxglove.SceneUpdate", "foxglove.Log"}
EXTRA_OBSTACLES = """
[[obstacles]]
type = "segment"
start = [6.0, 1.0]
end = [7.0, 2.5]

[[obstacles]]
type = "polygon"
vertices = [[10.0, 2.0], [11.0, 2.0], [10.5, 3.0]]
"""
STARTUP = 30.0


def read_log(path: Path) -> tuple[dict[str, list], dict[str, list]]:
    """(viewer messages by topic: (log_time, schema name, decoded JSON), raw by topic:
    (log_time, decoded msgpack)), each validated against its channel's schema record."""
    viewer, raw = defaultdict(list), defaultdict(list)
    validators: dict[int, jsonschema.Validator] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "msgpack":
                raw[channel.topic].append((message.log_time, msgpack.unpackb(message.data)))
                continue
            assert channel.message_encoding == "json", channel
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            if schema.id not in validators:
                official = json.loads(schema.data)
                assert official["title"] == schema.name
                if schema.name.startswith("foxglove."):
                    assert schema.name in FOXGLOVE
                    assert schema.data == (VENDORED / f"{schema.name}.json").read_bytes()
                validators[schema.id] = jsonschema.Draft202012Validator(official)
            decoded = json.loads(message.data)
            validators[schema.id].validate(decoded)
            viewer[channel.topic].append((message.log_time, schema.name, decoded))
    return viewer, raw


def fig5_with_obstacles(tmp_path: Path) -> Path:
    path = tmp_path / "fig5_obstacles.toml"
    path.write_text(FIG5.read_text() + EXTRA_OBSTACLES)
    return path


def yaw(q: dict) -> float:
    assert q["x"] == 0 and q["y"] == 0
    assert math.isclose(q["z"] ** 2 + q["w"] ** 2, 1.0, abs_tol=1e-8)
    return 2.0 * math.atan2(q["z"], q["w"])


def angle_gap(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2.0 * math.pi) - math.pi)


def check_transforms(viewer: dict, raw: dict) -> None:
    """One FrameTransforms per truth (tick), one transform per robot, equal to the truth,
    and one of the frame "fleet" at the barycentre."""
    truths = raw[f"zf/{FLEET}/world/truth"]
    tfs = viewer["/viz/tf"]
    assert len(tfs) == len(truths)
    for (t_truth, truth), (t_tf, _, msg) in zip(truths, tfs, strict=True):
        assert t_tf == t_truth
        by_child = {tf["child_frame_id"]: tf for tf in msg["transforms"]}
        assert len(by_child) == len(msg["transforms"]) == len(truth["ids"]) + 1
        centre = np.mean(np.array(truth["poses"])[:, :2], axis=0)
        fleet = by_child.pop("fleet")["translation"]
        assert (fleet["x"], fleet["y"]) == pytest.approx(tuple(centre), abs=1e-12)
        for rid, (x, y, theta) in zip(truth["ids"], truth["poses"], strict=True):
            tf = by_child[f"robot_{rid}"]
            assert tf["parent_frame_id"] == "world"
            assert (tf["translation"]["x"], tf["translation"]["y"]) == (x, y)
            assert angle_gap(yaw(tf["rotation"]), theta) < 1e-8
            stamp = tf["timestamp"]
            assert stamp["sec"] * 10**9 + stamp["nsec"] == t_tf


def scene_entities(viewer: dict, topic: str) -> dict[str, dict]:
    """The entities of the last SceneUpdate on `topic`, by id."""
    return {e["id"]: e for e in viewer[topic][-1][2]["entities"]}


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """A 12 s batch run of Fig. 5 with a circle, a segment and a polygon, its config."""
    tmp = tmp_path_factory.mktemp("viewer")
    config = load_config(fig5_with_obstacles(tmp), ["scenario.duration=12"])
    out = tmp / "batch.mcap"
    run_batch(config, out)
    return out, config


def test_batch_viewer_messages_validate_and_transforms_are_the_truth(batch):
    path, config = batch
    viewer, raw = read_log(path)
    assert set(viewer) == {"/viz/tf", "/viz/robots", "/viz/world", "/viz/scene", "/viz/log",
                           "/plot/inter_distances", "/plot/formation"}
    check_transforms(viewer, raw)
    assert len(viewer["/viz/tf"]) == config.ticks + 1
    # the scene at its lower rate (2 Hz of 20), trails decimated with it
    assert len(viewer["/viz/scene"]) == config.ticks // 10 + 1


def test_every_obstacle_robot_goal_and_event_is_drawn(batch):
    path, config = batch
    viewer, raw = read_log(path)
    world = scene_entities(viewer, "/viz/world")
    (obstacles,) = [m["obstacles"] for _, m in raw[f"zf/{FLEET}/world/obstacles"]]
    assert len(obstacles) == 3
    circle, segment, polygon = (world[f"obstacle_{k}"] for k in range(3))
    (cyl,) = circle["cylinders"]
    assert (cyl["pose"]["position"]["x"], cyl["pose"]["position"]["y"]) == tuple(
        obstacles[0]["center"])
    assert cyl["size"]["x"] == cyl["size"]["y"] == 2 * obstacles[0]["radius"]
    (seg,) = segment["lines"]
    assert [[p["x"], p["y"]] for p in seg["points"]] == [obstacles[1]["start"],
                                                        obstacles[1]["end"]]
    (loop,) = polygon["lines"]
    assert loop["type"] == 1 and [[p["x"], p["y"]] for p in loop["points"]] == \
        obstacles[2]["vertices"]
    goal = world["goal"]["spheres"][0]["pose"]["position"]
    assert (goal["x"], goal["y"]) == tuple(config.control.goal)

    robots = scene_entities(viewer, "/viz/robots")
    assert set(robots) == {f"robot_{i}" for i in IDS}
    for rid in IDS:
        body = robots[f"robot_{rid}"]
        assert body["frame_id"] == f"robot_{rid}" and body["frame_locked"]
        assert body["cylinders"][0]["size"]["x"] == 2 * config.world.robot_radius
        assert body["texts"][0]["text"] == str(rid)
        assert body["spheres"][0]["pose"]["position"]["x"] == config.control.offset
        assert len(body["arrows"]) == 1

    scene = scene_entities(viewer, "/viz/scene")
    (graph,) = scene["neighbour_graph"]["lines"]
    assert len(graph["points"]) == 2 * 6 == len(graph["colors"])  # 4 robots within c = 5 m
    assert len(scene["trails"]["lines"]) == 4
    assert all(len(t["points"]) == 21 for t in scene["trails"]["lines"])  # 10 s at 2 Hz

    logs = [m["message"] for _, _, m in viewer["/viz/log"]]
    kinds = [m["kind"] for _, m in raw[f"zf/{FLEET}/world/events"]]
    assert len(logs) == len(kinds) and all(k in m for k, m in zip(kinds, logs, strict=True))
    assert logs[-1].endswith('end {"ticks": 240}')


def test_plotted_inter_distances_are_analyzes(batch):
    path, config = batch
    viewer, _ = read_log(path)
    log = read_run_log(path)
    pairs = judged_pairs(config, log.poses[-1, :, :2])
    expected = pair_distances(log.poses[..., :2], pairs)  # what analyze computes
    plotted = viewer["/plot/inter_distances"]
    assert len(plotted) == len(log.ticks)
    names = [f"d_{log.ids[i]}_{log.ids[j]}" for i, j in pairs]
    got = np.array([[msg[n] for n in names] for _, _, msg in plotted])
    np.testing.assert_array_equal(got, expected)
    final = compute_metrics(log).final_distances
    assert {f"d_{k.replace('-', '_')}": v for k, v in final.items()} == {
        n: round(v, 6) for n, v in zip(names, got[-1], strict=True)}
    formation = [msg for _, _, msg in viewer["/plot/formation"]]
    centre = np.mean(log.poses[-1, :, :2], axis=0)
    assert formation[-1]["barycentre_error"] == pytest.approx(
        compute_metrics(log).barycenter_error, abs=1e-12)
    assert formation[-1]["barycentre"] == pytest.approx({"x": centre[0], "y": centre[1]})
    # without a template the distortion is measured from the shape at the settle time
    settled = [m for m in formation if m["t"] >= config.scenario.settle_time]
    assert all("shape_distortion" in m for m in settled)
    assert not any("shape_distortion" in m for m in formation[:len(formation) - len(settled)])


def test_template_distortion_equals_analyzes(tmp_path):
    config = load_config(CONFIGS / "square_fig5.toml", ["scenario.duration=15"])
    out = tmp_path / "square.mcap"
    run_batch(config, out)
    viewer, _ = read_log(out)
    metrics = compute_metrics(read_run_log(out))
    settled = [m["shape_distortion"] for _, _, m in viewer["/plot/formation"]
               if m["t"] >= config.scenario.settle_time]
    assert max(settled) == pytest.approx(metrics.shape_distortion, abs=1e-12)


def test_link_reports_become_plot_channels(tmp_path):
    config = load_config(FIG5, ["scenario.duration=3", "links.loss=0.2", "links.delay=0.05"])
    out = tmp_path / "links.mcap"
    run_batch(config, out)
    viewer, raw = read_log(out)
    for rid in IDS:
        reports = raw[f"zf/{FLEET}/robot/{rid}/links"]
        plotted = viewer[f"/plot/links/robot_{rid}"]
        assert len(plotted) == len(reports) >= 3
        (_, last), (_, _, shown) = reports[-1], plotted[-1]
        assert shown["id"] == rid
        for sender, stats in last["links"].items():
            entry = shown[f"from_{sender}"]
            assert entry["loss"] == stats["dropped"] / stats["received"]
            assert 0.05 < entry["loss"] < 0.4
            assert entry["age_max"] == stats["age_max"] >= 0.05


@pytest.mark.parametrize(("config_path", "overrides", "leaf"), [
    (FIG5, ["scenario.duration=3", "links.loss=0.2", "links.delay=0.05",
            'links.corrupt="10%"'], "/links"),
    (CONFIGS / "planner_fig5.toml", ["scenario.duration=3"], "/plan"),
], ids=["fig5-impaired", "planner_fig5"])
def test_the_viewer_channels_leave_the_raw_channels_as_they_are(tmp_path, config_path,
                                                                overrides, leaf):
    """viewer.enabled = false writes no viewer channel, and every raw message (topic, log
    time, bytes) is the one of the run with them: what the scenario tests read of their
    runs, which skip the viewer channels (conftest.NO_VIEWER), does not depend on them."""
    raw = {}
    for enabled in ("true", "false"):
        out = tmp_path / f"{enabled}.mcap"
        run_batch(load_config(config_path, [*overrides, f"viewer.enabled={enabled}"]), out)
        viewer, _ = read_log(out)
        assert bool(viewer) == (enabled == "true"), sorted(viewer)
        raw[enabled] = read_raw(out).messages
    assert any(topic.endswith(leaf) for topic in raw["true"]), sorted(raw["true"])
    assert raw["true"] == raw["false"]


@pytest.mark.slow
def test_large_fleet_log_grows_at_most_twofold(tmp_path):
    """256 robots on a grid for 6 s (trails full): the viewer channels at their default
    rates at most double the file."""
    raw = {"scenario": {"name": "big", "duration": 6.0},
           "fleet": {"count": 256, "spacing": 2.0},
           "obstacles": [{"type": "circle", "center": [40.0, -3.0], "radius": 0.5}]}
    sizes = []
    for enabled in (False, True):
        config = parse_config({**raw, "viewer": {"enabled": enabled}})
        run_batch(config, tmp_path / f"{enabled}.mcap")
        sizes.append((tmp_path / f"{enabled}.mcap").stat().st_size)
    assert 1.05 * sizes[0] < sizes[1] <= 2.0 * sizes[0], sizes


# -- the recorder's viewer channels, from a launched lockstep run ---------------------------


@pytest.mark.slow
def test_launched_run_viewer_messages_validate_and_equal_the_batch(processes, free_port,
                                                                    tmp_path):
    sets = ["--set", "scenario.duration=3", *net_set(free_port)]
    config_path = fig5_with_obstacles(tmp_path)
    out = tmp_path / "launched.mcap"
    ws_port = pick_free_port()
    launch = processes.start(zf("launch", config_path, "--out", out, "--view", ws_port,
                                *sets), "launch", cwd=tmp_path)
    assert launch.wait(120) == 0, launch.text()
    launch.wait_line(rf"\[view \d+\] serving fleet {FLEET} on ws://127.0.0.1:{ws_port}", 1)
    launch.wait_line(r"\[view \d+\] stopped; sent \d+ messages", 1)  # stopped with the fleet
    assert "in Foxglove" in launch.text("stdout")
    viewer, raw = read_log(out)
    check_transforms(viewer, raw)
    assert len(viewer["/viz/tf"]) == 61
    world = scene_entities(viewer, "/viz/world")
    assert {f"obstacle_{k}" for k in range(3)} <= set(world)
    assert set(scene_entities(viewer, "/viz/robots")) == {f"robot_{i}" for i in IDS}
    assert len(viewer["/viz/log"]) == len(raw[f"zf/{FLEET}/world/events"])
    assert {f"/plot/links/robot_{i}" for i in IDS} <= set(viewer)
    # lockstep is the batch run: the same plotted distances, tick by tick
    batch_out = tmp_path / "batch.mcap"
    run_batch(load_config(config_path, [s for s in sets if s != "--set"]), batch_out)
    batch_viewer, _ = read_log(batch_out)

    def distances(v):
        return [{k: x for k, x in m.items() if k.startswith("d_")}
                for _, _, m in v["/plot/inter_distances"]]

    for got, want in zip(distances(viewer), distances(batch_viewer), strict=True):
        assert got.keys() == want.keys()
        assert all(abs(got[k] - want[k]) < 1e-6 for k in got)


# -- `zformation view`, live, with a plain Foxglove WebSocket client ------------------------


class FoxgloveClient:
    """A minimal client of the Foxglove WebSocket protocol v1 (github.com/foxglove/ws-protocol
    docs/spec.md): reads advertisements, subscribes to every channel, decodes binary message
    data frames. The protocol's subprotocol name was foxglove.websocket.v1; the foxglove-sdk
    server accepts only its new name, foxglove.sdk.v1 (same messages): we offer both, as
    Foxglove's app does."""

    def __init__(self, ws):
        self.ws = ws
        assert ws.subprotocol == "foxglove.sdk.v1"
        self.channels: dict[int, dict] = {}
        self.subscriptions: dict[int, dict] = {}
        self.server_info: dict | None = None

    def receive(self, timeout: float) -> tuple[dict, int, bytes] | None:
        """The next message data frame as (channel, log time, payload), after handling
        text (control) frames; None on timeout."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = self.ws.recv(timeout=left)
            except TimeoutError:
                return None
            if isinstance(frame, str):
                self._control(json.loads(frame))
                continue
            assert frame[0] == 1, f"unexpected binary opcode {frame[0]}"  # message data
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            return self.subscriptions[sub_id], log_time, frame[13:]
        return None

    def _control(self, msg: dict) -> None:
        if msg["op"] == "serverInfo":
            self.server_info = msg
        elif msg["op"] == "advertise":
            new = []
            for channel in msg["channels"]:
                self.channels[channel["id"]] = channel
                sub_id = len(self.subscriptions) + 1
                self.subscriptions[sub_id] = channel
                new.append({"id": sub_id, "channelId": channel["id"]})
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))


@pytest.mark.slow
def test_view_serves_a_realtime_fleet_to_a_foxglove_client(processes, free_port, tmp_path):
    from websockets.sync.client import connect

    ws_port = pick_free_port()
    sets = ["--set", "scenario.duration=8", *net_set(free_port)]
    view = processes.start(zf("view", FIG5, "--port", ws_port, *sets), "view")
    # the fleet (its router, which launch starts) is not there yet: waited for, saying so
    view.wait_line(r"no router at tcp/127.0.0.1:\d+ yet: waiting", STARTUP)
    launch = processes.start(zf("launch", FIG5, "--clock", "realtime", "--out",
                                tmp_path / "rt.mcap", *sets), "launch", cwd=tmp_path)
    view.wait_line(rf"serving fleet {FLEET} on ws://127.0.0.1:{ws_port}", STARTUP)
    wait_listening(ws_port, STARTUP)
    validators: dict[str, jsonschema.Validator] = {}
    seen: dict[str, int] = defaultdict(int)
    tf_robots: set[str] = set()
    with connect(f"ws://127.0.0.1:{ws_port}", open_timeout=10, max_size=None,
                 subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"]) as ws:
        client = FoxgloveClient(ws)
        view.wait_line(r"the world is up", STARTUP)
        deadline = time.monotonic() + 40.0
        while time.monotonic() < deadline and not (
                seen["foxglove.SceneUpdate"] >= 3 and seen["foxglove.FrameTransforms"] >= 20):
            got = client.receive(1.0)
            if got is None:
                continue
            channel, _, payload = got
            assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
            name = channel["schemaName"]
            if name not in validators:
                if name.startswith("foxglove."):
                    assert channel["schema"].encode() == (VENDORED / f"{name}.json").read_bytes()
                validators[name] = jsonschema.Draft202012Validator(json.loads(channel["schema"]))
            msg = json.loads(payload)
            validators[name].validate(msg)
            seen[name] += 1
            if channel["topic"] == "/viz/tf":
                tf_robots |= {tf["child_frame_id"] for tf in msg["transforms"]}
    assert client.server_info is not None
    topics = {c["topic"] for c in client.channels.values()}
    assert {"/viz/tf", "/viz/scene", "/viz/robots", "/viz/world"} <= topics, topics
    assert seen["foxglove.SceneUpdate"] >= 3 and seen["foxglove.FrameTransforms"] >= 20, seen
    assert tf_robots == {f"robot_{i}" for i in IDS} | {"fleet"}
    assert launch.wait(120) == 0, launch.text()
    view.popen.send_signal(2)  # Ctrl-C
    assert view.wait(20) == 0, view.text()
    assert "Traceback" not in view.text()
    view.wait_line(r"stopped; sent \d+ messages", 5)


def test_foxglove_layout_names_what_the_log_has(batch):
    """docs/foxglove_layout.json: its 3D panel follows a frame of /viz/tf and shows topics
    of the log, its plots' paths and its log panel's topic are in the log."""
    layout = json.loads((Path(__file__).resolve().parent.parent / "docs"
                         / "foxglove_layout.json").read_text())
    viewer, _ = read_log(batch[0])
    panels = layout["configById"]
    three_d = panels["3D!fleet"]
    assert three_d["followTf"] in {tf["child_frame_id"]
                                   for tf in viewer["/viz/tf"][-1][2]["transforms"]}
    assert set(three_d["topics"]) <= set(viewer)
    for panel in ("Plot!distances", "Plot!formation"):
        for path in panels[panel]["paths"]:
            topic, field = path["value"].split(".")
            assert any(field in msg for _, _, msg in viewer[topic]), path
    assert panels["RosOut!events"]["topicToRender"] in viewer
    leaves = json.dumps(layout["layout"])
    assert all(f'"{name}"' in leaves for name in panels)

"""The MCAP run log (zformation.runlog) as written by a batch run, and `zformation analyze`.

The file is read with the mcap package's standard reader, so the contract of DESIGN §3
(one channel per key, msgpack payloads, the config as metadata) is checked independently
of zformation's own reader.
"""

import contextlib
import io
import json
import math
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from zformation.cli import main
from zformation.config import load_config
from zformation.runlog import read_run_log
from zformation.sim.batch import run_batch

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
FIG5 = CONFIGS / "paper_fig5.toml"
METRIC_KEYS = {"pairs", "final_distances", "convergence_time", "shape_distortion",
               "min_inter_robot_distance", "min_obstacle_clearance", "collisions",
               "barycenter_error"}
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def run_cli(*args: str) -> subprocess.CompletedProcess:
    """`zformation ARGS` in this process (cli.main): an exception fails the test itself."""
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse's errors
            code = exc.code
    return subprocess.CompletedProcess(args, code, stdout.getvalue(), stderr.getvalue())


def run_entry_point(*args: str) -> subprocess.CompletedProcess:
    """`python -m zformation ARGS`: what a user runs (once per command here)."""
    return subprocess.run([sys.executable, "-m", "zformation", *args], capture_output=True,
                          text=True, timeout=120)


def truncate_copy(src: Path, dst: Path, fraction: float = 0.6) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[:int(len(data) * fraction)])
    return dst


@pytest.fixture(scope="module")
def config():
    return load_config(FIG5, ["scenario.duration=5"])


@pytest.fixture(scope="module")
def run_file(config, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "fig5.mcap"
    result = run_batch(config, out)
    assert result.ticks == 100 and result.path == out
    return out


@pytest.fixture(scope="module")
def long_run_file(tmp_path_factory) -> Path:
    """A run long enough to span several MCAP chunks (so a cut leaves complete ones)."""
    out = tmp_path_factory.mktemp("runs") / "fig5-20s.mcap"
    run_batch(load_config(FIG5, ["scenario.duration=20"]), out, chunk_size=32 * 1024)
    return out


def read_all(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        messages = [(channel.topic, channel.message_encoding, message.log_time, message.data)
                    for _, channel, message in reader.iter_messages()]
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return messages, metadata


# --- the file, through the standard mcap reader ------------------------------------------


def test_topics_and_message_counts(run_file):
    messages, _ = read_all(run_file)
    counts = Counter(topic for topic, *_ in messages)
    assert counts["zf/paper/world/truth"] == 101  # 5 s at 20 Hz, both ends
    assert counts["zf/paper/world/obstacles"] == 1
    for rid in range(4):  # in the cell of its offset point each tick (fig5 stays in 4 cells)
        states = {t: n for t, n in counts.items() if t.startswith(f"zf/paper/robot/{rid}/state/")}
        assert sum(states.values()) == 100 and len(states) <= 4, states
    raw = [m for m in messages if m[0].startswith("zf/paper/")]
    assert {encoding for _, encoding, *_ in raw} == {"msgpack"}
    others = [m for m in messages if not m[0].startswith("zf/paper/")]  # tests/test_viewer.py
    assert others and all(topic.startswith(("/viz/", "/plot/")) and encoding == "json"
                          for topic, encoding, *_ in others)


def test_config_metadata_is_the_resolved_config(run_file, config):
    _, metadata = read_all(run_file)
    assert "zformation.config" in metadata
    assert metadata["zformation.config"]["json"] == config.to_json()
    assert json.loads(metadata["zformation.config"]["json"])["scenario"]["duration"] == 5.0


def test_truth_payloads(run_file, config):
    messages, _ = read_all(run_file)
    truth = [(log_time, msgpack.unpackb(data, raw=False))
             for topic, _, log_time, data in messages if topic == "zf/paper/world/truth"]
    assert [m["tick"] for _, m in truth] == list(range(101))
    for log_time, m in truth:
        assert set(m) == {"v", "t", "tick", "ids", "poses"}
        assert m["v"] == 1
        assert m["ids"] == [0, 1, 2, 3]
        assert np.array(m["poses"]).shape == (4, 3)
        assert m["t"] == pytest.approx(m["tick"] / 20.0)
        assert log_time == round(m["t"] * 1e9)
    np.testing.assert_array_equal(truth[0][1]["poses"], [r.pose for r in config.robots])
    assert not np.allclose(truth[-1][1]["poses"], truth[0][1]["poses"])  # the fleet moved


def test_obstacles_and_state_payloads(run_file, config):
    messages, _ = read_all(run_file)
    (obstacles,) = [msgpack.unpackb(d) for t, _, _, d in messages
                    if t == "zf/paper/world/obstacles"]
    assert obstacles["v"] == 1
    assert obstacles["obstacles"] == [o.to_dict() for o in config.obstacles]
    for rid in range(4):
        states = [(t, msgpack.unpackb(d)) for t, _, _, d in messages
                  if t.startswith(f"zf/paper/robot/{rid}/state/")]
        side, offset = config.control.interaction_range, config.control.offset
        for topic, s in states:  # the key names the cell of the state's offset point
            x, y, theta = s["pose"]
            cell = (math.floor((x + offset * math.cos(theta)) / side),
                    math.floor((y + offset * math.sin(theta)) / side))
            assert topic == f"zf/paper/robot/{rid}/state/{cell[0]}/{cell[1]}"
        states = [s for _, s in states]
        assert {s["id"] for s in states} == {rid}
        assert [s["tick"] for s in states] == list(range(100))


def test_same_config_gives_byte_identical_files(run_file, config, tmp_path):
    again = tmp_path / "again.mcap"
    run_batch(config, again)
    assert again.read_bytes() == run_file.read_bytes()


def test_a_different_gain_gives_a_different_trajectory(run_file, tmp_path):
    """The override reaches the controller: same start, different paths (not just a
    different stored config)."""
    other = tmp_path / "other.mcap"
    run_batch(load_config(FIG5, ["scenario.duration=5", "control.kp=0.3"]), other)
    base, changed = read_run_log(run_file), read_run_log(other)
    assert changed.config["control"]["kp"] == 0.3 and base.config["control"]["kp"] == 0.2
    assert changed.poses.shape == base.poses.shape
    np.testing.assert_array_equal(changed.poses[0], base.poses[0])
    gap = np.linalg.norm(changed.poses[-1, :, :2] - base.poses[-1, :, :2], axis=-1)
    assert gap.min() > 1e-3, gap


def test_own_reader_agrees(run_file, config):
    log = read_run_log(run_file)
    assert not log.truncated
    assert log.ids == (0, 1, 2, 3)
    assert log.poses.shape == (101, 4, 3)
    np.testing.assert_allclose(log.times, np.arange(101) / 20.0)
    assert log.obstacles == config.obstacles
    assert log.config == json.loads(config.to_json())


def test_mcap_indexes_point_at_the_messages(long_run_file):
    """The writer's own chunk and message indexes (no mcap Writer behind it): the mcap
    package's seeking reader finds every message through them, in log-time order."""
    from mcap.reader import SeekingReader

    streamed, _ = read_all(long_run_file)
    with open(long_run_file, "rb") as f:
        reader = SeekingReader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(streamed)
        assert summary.statistics.chunk_count == len(summary.chunk_indexes) > 1
        truth = [m.log_time for _, _, m in reader.iter_messages(topics=["zf/paper/world/truth"])]
    assert truth == [round(k / 20.0 * 1e9) for k in range(401)]


def test_lean_log_has_truth_and_events_and_the_same_metrics(run_file, config, tmp_path):
    """[log] lean: no states and no viewer channels; the same truth, so the same metrics."""
    lean = tmp_path / "lean.mcap"
    result = run_cli("sim", str(FIG5), "--set", "scenario.duration=5", "--lean", "--out",
                     str(lean))
    assert result.returncode == 0, result.stderr
    assert "lean log" in result.stdout
    messages, metadata = read_all(lean)
    topics = Counter(topic for topic, *_ in messages)
    assert topics["zf/paper/world/truth"] == 101 and topics["zf/paper/world/events"] >= 1
    assert not [t for t in topics if "/state/" in t or t.startswith(("/viz/", "/plot/"))]
    assert json.loads(metadata["zformation.config"]["json"])["log"] == {"lean": True}
    full = {t: [d for topic, _, _, d in read_all(run_file)[0] if topic == t]
            for t in ("zf/paper/world/truth", "zf/paper/world/events")}
    assert full == {t: [d for topic, _, _, d in messages if topic == t] for t in full}
    lean_out = json.loads(run_cli("analyze", "--json", str(lean)).stdout)
    full_out = json.loads(run_cli("analyze", "--json", str(run_file)).stdout)
    assert lean_out == full_out


def test_lean_log_of_the_per_robot_path(tmp_path):
    """Impaired links take the cores on the in-memory bus: lean there too."""
    lean = tmp_path / "lean.mcap"
    run_batch(load_config(FIG5, ["scenario.duration=2", "links.delay=0.05", "log.lean=true"]),
              lean)
    topics = Counter(topic for topic, *_ in read_all(lean)[0])
    assert topics["zf/paper/world/truth"] == 41
    assert not [t for t in topics if "/state/" in t or t.startswith(("/viz/", "/plot/"))]
    assert read_run_log(lean).poses.shape == (41, 4, 3)


def test_lean_key_is_checked(tmp_path):
    result = run_cli("sim", str(FIG5), "--set", "log.leen=true", "--out",
                     str(tmp_path / "x.mcap"))
    assert result.returncode == 2
    assert "log.leen" in result.stderr and "did you mean 'lean'" in result.stderr
    result = run_cli("sim", str(FIG5), "--set", "log.lean=1", "--out", str(tmp_path / "x.mcap"))
    assert result.returncode == 2 and "log.lean" in result.stderr


# --- zformation analyze --------------------------------------------------------------------


def test_analyze_json_has_the_metrics(run_file):
    result = run_cli("analyze", "--json", str(run_file))
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert set(out) >= METRIC_KEYS
    assert out["truncated"] is False
    assert out["pairs"] == ["0-1", "0-2", "0-3", "1-2", "1-3", "2-3"]
    assert set(out["final_distances"]) == set(out["pairs"])
    assert all(v > 0 for v in out["final_distances"].values())
    assert out["min_inter_robot_distance"] <= min(out["final_distances"].values()) + 1e-6
    assert isinstance(out["collisions"], int)
    assert out["min_obstacle_clearance"] is not None


def test_analyze_text(run_file):
    result = run_entry_point("analyze", str(run_file))
    assert result.returncode == 0, result.stderr
    assert "truncated" not in result.stdout
    assert "collisions" in result.stdout and result.stderr == ""


def test_analyze_truncated_multi_chunk_run(long_run_file, tmp_path):
    cut = truncate_copy(long_run_file, tmp_path / "cut.mcap")
    result = run_cli("analyze", str(cut))
    assert result.returncode == 0, result.stderr
    assert "truncated" in result.stdout
    assert "Traceback" not in result.stderr
    result = run_cli("analyze", "--json", str(cut))
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["truncated"] is True
    assert 0.0 < out["duration"] < 20.0
    assert set(out) >= METRIC_KEYS


def test_analyze_truncated_short_run_is_clean(run_file, tmp_path):
    """A 5 s run is a single MCAP chunk: cut at 60 %, no complete chunk (so no truth) is
    left. Whatever the outcome, it must be clean and say the file is truncated."""
    cut = truncate_copy(run_file, tmp_path / "cut.mcap")
    result = run_cli("analyze", str(cut))
    assert "Traceback" not in result.stderr + result.stdout
    if result.returncode == 0:
        assert "truncated" in result.stdout
    else:
        assert result.returncode == 2
        lines = result.stderr.splitlines()
        assert len(lines) == 1 and "truncated" in lines[0] and str(cut) in lines[0]


def _mcap_without_config(path: Path) -> Path:
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="someone-else")
        channel = writer.register_channel("camera/info", "json", 0)
        writer.add_message(channel, 0, b'{"width": 640}', 0)
        writer.add_metadata("other", {"k": "v"})
        writer.finish()
    return path


FOREIGN = {
    "random-bytes": lambda p: p.write_bytes(np.random.default_rng(7).bytes(4096)),
    "empty": lambda p: p.write_bytes(b""),
    "png-header": lambda p: p.write_bytes(PNG_SIGNATURE + b"\x00\x00\x00\rIHDR" + bytes(64)),
    "mcap-magic-then-garbage": lambda p: p.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256))),
    "mcap-without-zformation-metadata": _mcap_without_config,
}


@pytest.mark.parametrize("make", FOREIGN.values(), ids=FOREIGN.keys())
@pytest.mark.parametrize("as_json", [False, True], ids=["text", "json"])
def test_analyze_foreign_file(tmp_path, make, as_json):
    path = tmp_path / "foreign.mcap"
    make(path)
    result = run_cli("analyze", *(["--json"] if as_json else []), str(path))
    assert result.returncode == 2
    assert "Traceback" not in result.stderr + result.stdout
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert str(path) in lines[0]
    assert result.stdout == ""


def test_analyze_missing_file(tmp_path):
    result = run_cli("analyze", str(tmp_path / "absent.mcap"))
    assert result.returncode == 2
    assert len(result.stderr.splitlines()) == 1 and "Traceback" not in result.stderr


# --- zformation plot -----------------------------------------------------------------------


def test_plot_writes_a_png(run_file, tmp_path):
    figure = tmp_path / "fig.png"
    result = run_entry_point("plot", str(run_file), "-o", str(figure))
    assert result.returncode == 0, result.stderr
    data = figure.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert len(data) > 10_000
    assert os.path.getsize(figure) == len(data)


def test_plot_foreign_file_is_status_2(tmp_path):
    path = tmp_path / "foreign.mcap"
    path.write_bytes(b"not an mcap file at all")
    result = run_cli("plot", str(path), "-o", str(tmp_path / "fig.png"))
    assert result.returncode == 2
    assert len(result.stderr.splitlines()) == 1 and "Traceback" not in result.stderr
    assert not (tmp_path / "fig.png").exists()


def test_a_long_recording_keeps_nothing_per_chunk(tmp_path):
    """The writer keeps every chunk's index until the summary, in a temporary file, not in
    memory (a ChunkIndex object with its dict of offsets kept some 6 KB a chunk of 69
    channels, its record's bytes 883). 69 channels, as 16 robots in real time have, and 400
    chunks; mcap's reader then finds every message through those indexes."""
    import tracemalloc

    from zformation.runlog import RunLogWriter

    topics = [f"zf/t/robot/{k}/state" for k in range(69)]
    path = tmp_path / "long.mcap"
    retained = []
    with RunLogWriter(path, "{}", chunk_size=4096) as writer:
        tracemalloc.start()
        for chunk in range(400):
            for k, topic in enumerate(topics):
                writer.write(topic, (chunk * 69 + k) * 1000, bytes(60))
            if chunk in (99, 399):
                retained.append(tracemalloc.get_traced_memory()[0])
        tracemalloc.stop()
    per_chunk = (retained[1] - retained[0]) / 300
    assert per_chunk < 50, per_chunk
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and len(summary.chunk_indexes) >= 400
        assert sum(1 for _ in reader.iter_messages()) == 400 * 69


def test_writes_of_one_time_at_once_make_the_same_file(tmp_path):
    """RunLogWriter.write_many is write after write: the same file, byte for byte, with new
    channels among the topics and chunks closing in the middle of a batch."""
    from zformation.runlog import RunLogWriter

    batches = [(t, [f"zf/a/robot/{(t + k) % 7}/state" for k in range(5)],
                [bytes([t % 256, k]) * (20 + k) for k in range(5)]) for t in range(60)]
    for name, many in (("one.mcap", False), ("many.mcap", True)):
        with RunLogWriter(tmp_path / name, "{}", chunk_size=700) as log:
            for t, topics, payloads in batches:
                if many:
                    log.write_many(topics, t * 1000, payloads)
                else:
                    for topic, payload in zip(topics, payloads, strict=True):
                        log.write(topic, t * 1000, payload)
            assert log.written == 300
    assert (tmp_path / "one.mcap").read_bytes() == (tmp_path / "many.mcap").read_bytes()

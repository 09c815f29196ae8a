"""`analyze` and `plot` on a run log with no ground truth (robots with ROS 2 bodies and no
world process): the poses then come from the robots' shared states, aligned by tick.

The logs are real MCAP files: a batch run's log rewritten by RunLogWriter without its truth
channel (and without the viewer channels, derived from the truth).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from zformation.analysis.metrics import NO_TRUTH_LINE, compute_metrics
from zformation.config import load_config
from zformation.errors import RunLogError
from zformation.net.messages import State, Truth
from zformation.runlog import CONFIG_METADATA, RunLogWriter, read_raw, read_run_log
from zformation.sim.batch import run_batch

FIG5 = Path(__file__).resolve().parent.parent / "configs" / "paper_fig5.toml"
TRUTH_KEY = "zf/paper/world/truth"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def rewrite(src: Path, dst: Path, keep) -> Path:
    """`src`'s msgpack messages for which keep(topic, payload) holds, in log-time order,
    into a new run log with the same config."""
    raw = read_raw(src)
    messages = sorted(((t, topic, data) for topic, items in raw.messages.items()
                       for t, data in items if keep(topic, data)), key=lambda m: m[0])
    with RunLogWriter(dst, raw.metadata[CONFIG_METADATA]["json"]) as log:
        for t, topic, data in messages:
            log.write(topic, t, data)
    return dst


def without_truth(src: Path, dst: Path) -> Path:
    return rewrite(src, dst, lambda topic, _: topic != TRUTH_KEY)


def truth_before(src: Path, dst: Path, ticks: int) -> Path:
    """The log with its truth of ticks 0 .. ticks-1 only (the ticks robots share states of:
    none is sent for the last tick, after which the run ends)."""
    return rewrite(src, dst, lambda topic, data: topic != TRUTH_KEY
                   or Truth.decode(data).tick < ticks)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """(batch log, the same without its truth, the same with the truth of the state ticks
    only) of a 5 s paper_fig5 run without noise."""
    d = tmp_path_factory.mktemp("no_truth")
    full = d / "full.mcap"
    run_batch(load_config(FIG5, ["scenario.duration=5"]), full)
    return full, without_truth(full, d / "states.mcap"), truth_before(full, d / "cut.mcap", 100)


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    d = tmp_path_factory.mktemp("noisy")
    full = d / "full.mcap"
    run_batch(load_config(FIG5, ["scenario.duration=12", "world.pose_noise=0.02",
                                 "world.heading_noise=0.01"]), full)
    return full, without_truth(full, d / "states.mcap")


def test_a_log_without_truth_reads_its_poses_from_the_states(logs):
    full, states, _ = logs
    truth, shared = read_run_log(full), read_run_log(states)
    assert truth.source == "truth" and shared.source == "states"
    assert TRUTH_KEY not in read_raw(states).messages
    assert shared.ids == truth.ids == (0, 1, 2, 3)
    np.testing.assert_array_equal(shared.ticks, np.arange(100))  # no state after the last
    np.testing.assert_array_equal(shared.times, truth.times[:100])
    # without noise a robot's shared pose is the world's: equal, bit for bit
    np.testing.assert_array_equal(shared.poses, truth.poses[:100])
    assert (np.diff(shared.log_times) > 0).all()


def test_metrics_from_states_equal_the_truths_without_noise(logs):
    _, states, cut = logs
    shared, truth = compute_metrics(read_run_log(states)), compute_metrics(read_run_log(cut))
    assert shared.poses_from == "states" and truth.poses_from == "truth"
    a, b = shared.to_dict(), truth.to_dict()
    a.pop("poses_from"), b.pop("poses_from")
    assert a == b
    assert shared.collisions == 0 and shared.robots == 4 and shared.duration == 99 / 20


def test_metrics_from_noisy_states_are_within_the_sensing_error(noisy):
    """The states are the sensed poses: every distance metric is off by at most what the
    sensing moved the robots (e, the largest sensed-position error in the log), and off."""
    full, states = noisy
    truth_log, shared_log = read_run_log(full), read_run_log(states)
    n = len(shared_log.ticks)
    error = np.linalg.norm(shared_log.poses[..., :2] - truth_log.poses[:n, :, :2], axis=-1)
    e = float(error.max())
    assert 0.0 < e < 0.02 * 6  # pose_noise is 0.02 m per axis
    truth, shared = compute_metrics(truth_log), compute_metrics(shared_log)
    assert shared.final_distances != truth.final_distances  # the noise shows
    assert truth.shape_distortion > 0.0  # past the settle time (10 s)
    # the truth's last tick (100) has no state: the fleet moves < 0.3 m/s * 0.05 s in it
    step = 0.3 * 0.05 * 2
    for pair, d in truth.final_distances.items():
        assert abs(shared.final_distances[pair] - d) <= 2 * e + step, pair
    assert abs(shared.min_inter_robot_distance - truth.min_inter_robot_distance) <= 2 * e + step
    assert abs(shared.barycenter_error - truth.barycenter_error) <= e + step
    assert abs(shared.shape_distortion - truth.shape_distortion) <= 4 * e + 2 * step
    assert abs(shared.min_obstacle_clearance - truth.min_obstacle_clearance) <= e + step


def test_a_robot_that_skips_ticks_holds_its_last_shared_pose(logs, tmp_path):
    full, *_ = logs
    gap = range(40, 45)

    def keep(topic: str, data: bytes) -> bool:
        if topic == TRUTH_KEY:
            return False
        if topic.startswith("zf/paper/robot/2/state/"):
            return State.decode(data).tick not in gap
        return True

    log = read_run_log(rewrite(full, tmp_path / "gap.mcap", keep))
    truth = read_run_log(full)
    assert log.source == "states" and len(log.ticks) == 100
    col = log.ids.index(2)
    for k in gap:
        np.testing.assert_array_equal(log.poses[k, col], truth.poses[39, col])
    np.testing.assert_array_equal(log.poses[45:, col], truth.poses[45:100, col])


def test_forged_states_are_not_poses(logs, tmp_path):
    """A state on another robot's key, or with a NaN pose, is not taken as a pose."""
    full, *_ = logs
    raw = read_raw(full)
    config_json = raw.metadata[CONFIG_METADATA]["json"]
    out = tmp_path / "forged.mcap"
    with RunLogWriter(out, config_json) as log:
        log.write("zf/paper/robot/0/state/0/0", 0,
                  State(0, 0, 0.0, 1, (1.0, 2.0, 0.0), ()).encode())
        log.write("zf/paper/robot/1/state/0/0", 1,  # robot 3's state on robot 1's key
                  State(3, 0, 0.0, 1, (5.0, 5.0, 0.0), ()).encode())
        log.write("zf/paper/robot/2/state/0/0", 2,
                  State(2, 0, 0.0, 1, (math.nan, 0.0, 0.0), ()).encode())
    shared = read_run_log(out)
    assert shared.ids == (0,)
    np.testing.assert_array_equal(shared.poses, [[[1.0, 2.0, 0.0]]])


def test_no_truth_and_no_states_is_an_error(logs, tmp_path):
    full, *_ = logs
    bare = rewrite(full, tmp_path / "bare.mcap", lambda topic, _: "/world/" in topic
                   and topic != TRUTH_KEY)
    with pytest.raises(RunLogError, match="no ground truth and no robot states"):
        read_run_log(bare)


def test_analyze_says_where_the_poses_come_from(logs, zformation_main):
    full, states, _ = logs
    code, out, err = zformation_main("analyze", states)
    assert code == 0, err
    assert out.splitlines().count(NO_TRUTH_LINE) == 1
    assert "collisions: 0" in out
    code, out, err = zformation_main("analyze", full)
    assert code == 0 and NO_TRUTH_LINE not in out and "shared states" not in out


def test_analyze_json_and_plot_without_truth(logs, zformation_main, tmp_path):
    _, states, _ = logs
    code, out, err = zformation_main("analyze", "--json", states)
    assert code == 0, err
    assert json.loads(out)["poses_from"] == "states"
    figure = tmp_path / "fig.png"
    code, out, err = zformation_main("plot", states, "-o", figure)
    assert code == 0, err
    assert figure.read_bytes()[:8] == PNG_SIGNATURE

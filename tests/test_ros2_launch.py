"""Issue 18's scenario: `zformation launch configs/ros2_fig5.toml`, the world as the
Gazebo stand-in and four robot processes with ROS 2 bodies, in real time for the full
60 s: the fleet reaches the goal as the real-time run of paper_fig5 does (barycentre within
0.5 m of the goal, no collision), once with the map and once seeing the obstacle only
through each robot's LaserScan. The log holds the ROS 2 topics, typed."""

import pytest
from fleet import CONFIGS, net_set, zf
from mcap.reader import make_reader

from zformation.analysis.metrics import compute_metrics
from zformation.runlog import read_run_log

ROS2 = CONFIGS / "ros2_fig5.toml"


@pytest.mark.slow
@pytest.mark.parametrize("sets", [(), ("body.scan=scan",)], ids=["map", "scan"])
def test_ros2_fig5_reaches_the_goal_without_collision(processes, free_port, tmp_path, sets):
    out = tmp_path / "run.mcap"
    extra = [a for item in sets for a in ("--set", item)]
    launch = processes.start(zf("launch", ROS2, "--out", out, "--json",
                                *net_set(free_port), *extra), "launch")
    assert launch.wait(150) == 0
    summary = launch.wait_event("launch", "summary", 5)
    metrics = compute_metrics(read_run_log(out))
    assert summary["metrics"]["collisions"] == metrics.collisions == 0
    assert metrics.barycenter_error < 0.5, metrics
    assert metrics.duration == pytest.approx(60.0, abs=0.1)
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    channels = {c.topic: c for c in summary.channels.values()}
    schemas = summary.schemas
    for rid in range(4):
        for topic, type_name in ((f"/robot{rid}/odom", "nav_msgs/msg/Odometry"),
                                 (f"/robot{rid}/cmd_vel", "geometry_msgs/msg/TwistStamped")):
            assert channels[topic].message_encoding == "cdr"
            assert schemas[channels[topic].schema_id].name == type_name
    assert ("/robot0/scan" in channels) == bool(sets)
    assert schemas[channels["/tf"].schema_id].name == "tf2_msgs/msg/TFMessage"

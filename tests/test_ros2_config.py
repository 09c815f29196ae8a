"""`[body]` (issue 18): defaults, per-robot overrides, ROS 2 names, and the clock rules a
ROS 2 body brings to the command line (real time only; --no-world only for ROS 2 bodies).
Also the odometry frame (zformation.ros2.frames)."""

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from zformation.config import BodyConfig, config_from_json, load_config, parse_config
from zformation.errors import ConfigError
from zformation.ros2.frames import OdomFrame, compose, inverse

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
FIG5 = CONFIGS / "paper_fig5.toml"
ROS2 = CONFIGS / "ros2_fig5.toml"


def raw_fig5() -> dict:
    return tomllib.loads(FIG5.read_text())


def test_the_default_body_is_the_world_and_ros2_fig5_is_ros2_in_namespaces_of_its_ids():
    assert load_config(FIG5).body == BodyConfig()
    assert load_config(FIG5).ros2_ids == ()
    config = load_config(ROS2)
    assert config.ros2_ids == config.ids
    assert [config.body_of(i).namespace for i in config.ids] == ["/robot0", "/robot1",
                                                                 "/robot2", "/robot3"]
    assert config.body_of(2).base_frame == "robot2/base_link"


def test_a_robot_entry_overrides_the_body_and_the_override_survives_the_run_log():
    raw = raw_fig5()
    raw["body"] = {"kind": "ros2", "cmd_type": "Twist"}
    raw["robots"][1] |= {"namespace": "/a200_0421", "odom": "platform/odom/filtered",
                         "cmd_type": "TwistStamped"}
    config = parse_config(raw)
    husky, other = config.body_of(1), config.body_of(0)
    assert (husky.namespace, husky.odom, husky.cmd_type) == (
        "/a200_0421", "platform/odom/filtered", "TwistStamped")
    assert (other.namespace, other.cmd_type) == ("/robot0", "Twist")
    assert config_from_json(config.to_json()) == config


@pytest.mark.parametrize(("where", "key", "value", "message"), [
    ("body", "namespace", "robot{id}", "absolute ROS 2 name"),
    ("body", "namespace", "/robot//1", "absolute ROS 2 name"),
    ("body", "odom", "2odom", "ROS 2 topic name"),
    ("body", "cmd_vel", "cmd vel", "ROS 2 topic name"),
    ("body", "cmd_type", "Twist3", "one of TwistStamped, Twist"),
    ("body", "frame", "world", "one of odom, map"),
    ("body", "domain_id", 233, "0 to 232"),
    ("body", "kind", "gazebo", "one of world, ros2"),
    ("body", "odometry", "odom", "unknown key"),
    ("robots[1]", "namespace", "a200", "absolute ROS 2 name"),
])
def test_a_bad_body_names_its_key(where, key, value, message):
    raw = raw_fig5()
    if where == "body":
        raw["body"] = {"kind": "ros2", key: value} if key != "kind" else {key: value}
    else:
        raw["robots"][1][key] = value
    with pytest.raises(ConfigError) as err:
        parse_config(raw)
    assert err.value.key == f"{where}.{key}"
    assert message in err.value.message


def test_two_bodies_in_one_namespace_are_refused():
    raw = raw_fig5()
    raw["body"] = {"kind": "ros2", "namespace": "/husky"}
    with pytest.raises(ConfigError, match="needs its own namespace"):
        parse_config(raw)
    raw["robots"][0]["domain_id"] = 1  # another domain: other keys
    raw["robots"][2]["namespace"] = "/husky2"
    raw["robots"][3]["namespace"] = "/husky3"
    parse_config(raw)


def test_ros2_bodies_refuse_lockstep_and_the_world_needs_no_ros2_for_no_world(
        zformation_main, tmp_path):
    code, _, err = zformation_main("launch", ROS2, "--clock", "lockstep",
                                   "--out", tmp_path / "x.mcap")
    assert code == 2 and "real time only" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    code, _, err = zformation_main("launch", FIG5, "--no-world", "--out", tmp_path / "y.mcap")
    assert code == 2 and "--no-world" in err and "ROS 2 body" in err
    code, _, err = zformation_main("world", ROS2, "--clock", "lockstep")
    assert code == 2 and "real time only" in err


def test_a_fleet_mixing_bodies_cannot_share_one_world(zformation_main, tmp_path):
    path = tmp_path / "mixed.toml"
    path.write_text(FIG5.read_text() + '\n[body]\nkind = "ros2"\n')
    text = path.read_text().replace("id = 1\n", 'id = 1\nkind = "world"\n', 1)
    path.write_text(text)
    assert load_config(path).ros2_ids == (0, 2, 3)
    code, _, err = zformation_main("world", path)
    assert code == 2 and "mixing world and ros2 bodies" in err


poses = st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-math.pi, math.pi))


@given(poses, poses)
def test_compose_and_inverse_are_the_planar_pose_group(a, b):
    back = compose(compose(a, b), inverse(b))
    assert np.allclose(back[:2], a[:2], atol=1e-9)
    assert abs(math.remainder(back[2] - a[2], math.tau)) < 1e-9
    assert np.allclose(compose(a, inverse(a)), (0.0, 0.0, 0.0), atol=1e-9)


@given(poses, poses, poses)
def test_odometry_moves_the_start_pose_by_what_odometry_moved(start, first, later):
    """The first odometry pose is the start pose; a later one is the start moved by the
    odometry's displacement, seen from the first (wherever odometry began)."""
    frame = OdomFrame(start)
    at_start = frame.shared(first)
    assert np.allclose(at_start[:2], start[:2], atol=1e-7)
    assert abs(math.remainder(at_start[2] - start[2], math.tau)) < 1e-9
    moved = frame.shared(later)
    expected = compose(start, compose(inverse(first), later))
    assert np.allclose(moved[:2], expected[:2], atol=1e-7)
    assert abs(math.remainder(moved[2] - expected[2], math.tau)) < 1e-9

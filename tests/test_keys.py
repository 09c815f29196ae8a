"""The fleet's topic registry (zformation.net.keys.TOPICS): every key the builders make parses
back to its topic and decoder, and no other key does."""

import pytest

from zformation.net import keys
from zformation.net.messages import Event, State, Truth, decode_obstacles
from zformation.net.plan_message import PlanMessage

BUILT = [  # (key, its topic)
    (keys.robot_key("f", 3, "sense"), keys.Topic("f", "sense", 3)),
    (keys.robot_key("f", 3, "cmd"), keys.Topic("f", "cmd", 3)),
    (keys.robot_key("f", 3, "links"), keys.Topic("f", "links", 3)),
    (keys.state_key("f", 3, (-2, 7)), keys.Topic("f", "state", 3)),
    (keys.world_key("f", "truth"), keys.Topic("f", "truth", None)),
    (keys.world_key("f", "events"), keys.Topic("f", "events", None)),
    (keys.world_key("f", "obstacles"), keys.Topic("f", "obstacles", None)),
    (keys.world_key("f", "plan"), keys.Topic("f", "plan", None)),
    (keys.control_key("f", "impair"), keys.Topic("f", "impair", None)),
    (keys.run_key("f", "start"), keys.Topic("f", "start", None)),
]


@pytest.mark.parametrize(("key", "topic"), BUILT, ids=[k for k, _ in BUILT])
def test_every_built_key_is_a_topic(key, topic):
    assert keys.parse_key(key) == topic
    assert keys.decoder(key) is keys.TOPICS[topic.leaf][1]


def test_the_registry_has_every_topic_once():
    assert sorted(topic.leaf for _, topic in BUILT) == sorted(keys.TOPICS)
    assert keys.decoder(keys.world_key("f", "truth")) == Truth.decode
    assert keys.decoder(keys.world_key("f", "obstacles")) is decode_obstacles
    assert keys.decoder(keys.world_key("f", "plan")) == PlanMessage.decode
    assert keys.decoder(keys.state_key("f", 0, (0, 0))) == State.decode
    assert keys.decoder(keys.world_key("f", "events")) == Event.decode


@pytest.mark.parametrize("key", [
    "zf/f/robot/3/truth",  # a world topic under a robot
    "zf/f/world/sense",  # a robot topic under the world
    "zf/f/world/clock", "zf/f/control/stop", "zf/f/robot/x/sense", "zf/f/robot/3/cmd/0/0",
    keys.alive_key("f", "robot", 3), keys.sync_key("f"), "zf/f/world/truth/extra",
    "xf/f/world/truth", "truth",
])
def test_other_keys_are_no_topic(key):
    assert keys.parse_key(key) is None and keys.decoder(key) is None

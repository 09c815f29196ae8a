"""The rmw_zenoh wire format (ROS 2 Jazzy 0.2.4+, Kilted, Rolling): data keys, the sample
attachment and the graph's liveliness tokens. Pure: strings and bytes, no zenoh.
"""

from __future__ import annotations

from dataclasses import dataclass


def dds_type_name(type_name: str) -> str:
    """'geometry_msgs/msg/Twist' -> 'geometry_msgs::msg::dds_::Twist_'."""
    pkg, kind, name = type_name.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def ros_type_name(dds_name: str) -> str | None:
    """Inverse of ``dds_type_name``; None if `dds_name` is not one."""
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        return None
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def resolve(namespace: str, name: str) -> str:
    """A topic's fully qualified name: `name` as is if it starts with "/", else under
    `namespace` ("/robot1" and "odom" -> "/robot1/odom")."""
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}"


def topic_key(domain_id: int, topic: str, type_name: str, type_hash: str) -> str:
    """The data key of a topic: <domain>/<topic without its leading />/<dds type>/<hash>."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(type_name)}/{type_hash}"


@dataclass(frozen=True)
class TopicKey:
    domain_id: int
    topic: str  # fully qualified, with its leading "/"
    type_name: str  # "nav_msgs/msg/Odometry"
    type_hash: str  # "RIHS01_<64 hex>"


def parse_topic_key(key: str) -> TopicKey | None:
    """The parts of a data key written by ``topic_key``; None for any other key."""
    parts = key.split("/")
    if len(parts) < 4 or not parts[0].isdigit() or not parts[-1].startswith("RIHS01_"):
        return None
    type_name = ros_type_name(parts[-2])
    if type_name is None:
        return None
    return TopicKey(int(parts[0]), "/" + "/".join(parts[1:-2]), type_name, parts[-1])

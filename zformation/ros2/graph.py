"""A ROS 2 node on the Zenoh network, as rmw_zenoh shows one: its liveliness tokens (the
ROS 2 graph that ``ros2 node list`` and ``ros2 topic list`` read) and, per publisher, the
attachment every sample carries (sequence number, source timestamp, publisher GID).
Pure: it makes the strings and bytes; the shell declares and puts them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from zformation.ros2 import rmw


@dataclass
class Writer:
    """One publisher: its GID and the sequence numbers of its samples (from 1)."""

    gid: bytes
    seq: int = 0

    def attachment(self, timestamp_ns: int) -> bytes:
        self.seq += 1
        return rmw.encode_attachment(self.seq, timestamp_ns, self.gid)


@dataclass
class Node:
    """Node `name` in `namespace` of ROS 2 domain `domain_id`, on the session `zid`."""

    domain_id: int
    zid: str
    namespace: str
    name: str
    node_id: int = 0
    entities: list[str] = field(default_factory=list)  # entity tokens, in declaration order

    def _entity(self, kind: str, topic: str, type_name: str, type_hash: str,
                qos: rmw.QoS) -> str:
        token = rmw.entity_token(kind, self.domain_id, self.zid, self.node_id,
                                 len(self.entities) + 1, self.namespace, self.name, topic,
                                 type_name, type_hash, qos)
        self.entities.append(token)
        return token

    def publisher(self, topic: str, type_name: str, type_hash: str,
                  qos: rmw.QoS = rmw.DEFAULT_QOS) -> Writer:
        return Writer(rmw.make_gid(self._entity("MP", topic, type_name, type_hash, qos)))

    def subscription(self, topic: str, type_name: str, type_hash: str,
                     qos: rmw.QoS = rmw.DEFAULT_QOS) -> None:
        self._entity("MS", topic, type_name, type_hash, qos)

    def tokens(self) -> list[str]:
        """The node's token, then its entities' (declare them in this order)."""
        return [rmw.node_token(self.domain_id, self.zid, self.node_id, self.namespace,
                               self.name), *self.entities]

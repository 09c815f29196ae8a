"""ROS 2 nodes on the Zenoh network, as rmw_zenoh shows them: their liveliness tokens (the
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
class Graph:
    """One Zenoh session's share of a ROS 2 domain's graph: rmw_zenoh numbers its nodes
    and their entities with one counter per session, from 0."""

    domain_id: int
    zid: str
    tokens: list[str] = field(default_factory=list)  # in declaration order
    next_id: int = 0

    def allocate(self) -> int:
        self.next_id += 1
        return self.next_id - 1

    def node(self, namespace: str, name: str) -> Node:
        node = Node(self, self.allocate(), namespace, name)
        self.tokens.append(rmw.node_token(self.domain_id, self.zid, node.node_id, namespace,
                                          name))
        return node


@dataclass
class Node:
    """Node `name` in `namespace`, with the publishers and subscriptions it declares."""

    graph: Graph
    node_id: int
    namespace: str
    name: str

    def _entity(self, kind: rmw.EntityKind, topic: str, type_name: str, type_hash: str,
                qos: rmw.QoS) -> str:
        g = self.graph
        token = rmw.entity_token(kind, g.domain_id, g.zid, self.node_id, g.allocate(),
                                 self.namespace, self.name, topic, type_name, type_hash, qos)
        g.tokens.append(token)
        return token

    def publisher(self, topic: str, type_name: str, type_hash: str,
                  qos: rmw.QoS = rmw.QOS_DEFAULT) -> Writer:
        """A publisher's writer, its GID rmw_zenoh's: a hash of its token."""
        return Writer(rmw.make_gid(self._entity(rmw.EntityKind.PUBLISHER, topic, type_name,
                                                type_hash, qos)))

    def subscription(self, topic: str, type_name: str, type_hash: str,
                     qos: rmw.QoS = rmw.QOS_DEFAULT) -> None:
        self._entity(rmw.EntityKind.SUBSCRIPTION, topic, type_name, type_hash, qos)

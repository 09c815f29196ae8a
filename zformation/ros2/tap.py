"""The recorder's ROS 2 tap: the ROS 2 topics seen on rmw_zenoh data keys, into the run log.

`RecorderNode` subscribes ``Ros2Tap.key_exprs`` (``<domain>/**`` for each domain: those
of the fleet's ROS 2 bodies, and ``--ros2-domain``) beside ``zf/<fleet>/**`` and hands
every sample to ``take``. A key ``<domain>/<topic>/<pkg>::msg::dds_::<Name>_/
RIHS01_<hash>`` of a type that rosbags' Jazzy typestore knows, with that type's hash, is
written on the channel of its ROS 2 topic ("/robot1/odom"): message encoding ``cdr``, a
``ros2msg`` schema record named by the type ("nav_msgs/msg/Odometry") whose data is the
type's definition, so Foxglove decodes it. Any other key under the domain (a type rosbags
does not know, a hash that is not the type's, e.g. another distro's definition, or not a
data key at all) is written too, as it came, on an untyped channel named by the Zenoh key
itself (message encoding ``cdr``, no schema: the key shows the type and hash the
publisher used), and counted: the recorder writes everything it receives. A payload that
does not decode as its type is written and counted as malformed, as on the zf channels.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from zformation.net.messages import MessageError
from zformation.ros2 import msgs
from zformation.ros2.rmw import parse_topic_key
from zformation.runlog import CDR_ENCODING, ROS2_SCHEMA_ENCODING, ChannelSchema, RunLogWriter

UNKNOWN_KEY = "ros2_unknown_key"  # under the domain, but not an rmw_zenoh data key
UNKNOWN_TYPE = "ros2_unknown_type"  # a type the Jazzy typestore does not know
HASH_MISMATCH = "ros2_hash_mismatch"  # a known type with another RIHS01 hash
MALFORMED = "ros2_malformed"  # a typed key whose payload is not that type's CDR


@dataclass(frozen=True)
class _Route:
    channel: int
    topic: str  # the channel's: the ROS 2 topic, or the Zenoh key of an untyped one
    type_name: str | None  # None: untyped (see `reason`)
    reason: str | None  # why a key is untyped, counted for each of its samples


class Ros2Tap:
    """Decides and registers the channel of each key once, then writes its samples."""

    def __init__(self, domain_ids: Iterable[int]):
        self.domain_ids = tuple(sorted(set(domain_ids)))
        self.key_exprs = tuple(f"{d}/**" for d in self.domain_ids)
        self.taken = 0
        self._routes: dict[str, _Route] = {}

    def topics(self) -> dict[str, str]:
        """Each typed channel's ROS 2 topic -> its type (for the recorder's summary)."""
        return {route.topic: route.type_name for route in self._routes.values()
                if route.type_name is not None}

    def take(self, log: RunLogWriter, key: str, payload: bytes, log_time_ns: int
             ) -> str | None:
        """Write the sample as it came; returns why it is rejected (None: it is not)."""
        route = self._routes.get(key)
        if route is None:
            route = self._routes[key] = self._route(log, key)
        log.write_typed(route.channel, log_time_ns, payload)
        self.taken += 1
        if route.type_name is None:
            return route.reason
        try:
            msgs.decode(payload, route.type_name)
        except MessageError:
            return MALFORMED
        return None

    def _route(self, log: RunLogWriter, key: str) -> _Route:
        parsed = parse_topic_key(key)
        reason = None
        if parsed is None or parsed.domain_id not in self.domain_ids:
            reason = UNKNOWN_KEY
        elif parsed.type_name not in msgs.STORE.types:
            reason = UNKNOWN_TYPE
        elif msgs.type_hash(parsed.type_name) != parsed.type_hash:
            reason = HASH_MISMATCH
        if parsed is None or reason is not None:
            return _Route(log.typed_channel(key, CDR_ENCODING, None), key, None, reason)
        schema = ChannelSchema(parsed.type_name, ROS2_SCHEMA_ENCODING,
                               msgs.msgdef(parsed.type_name).encode())
        return _Route(log.typed_channel(parsed.topic, CDR_ENCODING, schema), parsed.topic,
                      parsed.type_name, None)

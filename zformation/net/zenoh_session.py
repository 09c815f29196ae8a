"""The only module that imports zenoh: sessions, publishers, subscribers, queries, liveliness.

Callbacks run on Zenoh's threads; nodes hand them a thread-safe sink (a queue's put) and
do their work on their own thread. Subscribers and queryables can instead keep what
comes inside Zenoh (a ring or a FIFO) for the node to drain when it wants, with no wake-up
per sample. Everything declared is undeclared on close (a session left with callback
subscribers can hang the interpreter at exit).
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable
from typing import Any

import zenoh

from zformation.config import NetworkConfig
from zformation.config.endpoints import NetOptions, check_endpoint
from zformation.errors import ConfigError
from zformation.net.members import Member, fleet_secret, member_zid

PEER_LISTEN = ("tcp/127.0.0.1:0",)
OPEN_RETRY = 0.25  # s between two attempts of a client to reach its router


def zenoh_config(network: NetworkConfig, options: NetOptions, role: str,
                 shedding: dict[str, Any] | None = None,
                 member: Member | None = None, secret: str | None = None) -> zenoh.Config:
    """A Zenoh config for `role` ("world", "router" or any other node); `shedding`: the
    interceptors of a router (``zformation.net.shedding``), over those of a config file;
    `member`: the fleet member this node is, whose Zenoh id it takes when the fleet has a
    secret (`secret`, by default $ZF_FLEET_SECRET; ``zformation.net.members``).

    Default on one machine: the world listens on network.world_listen, the others connect
    there as clients, and the world, unless told where to connect, is a router for them
    (`launch` starts a router of its own instead, and the world connects to it). In peer
    mode the others also listen on loopback so that robots exchange states directly.
    Multicast scouting and shared memory are off unless a given Zenoh config file turns
    them on.
    """
    for key, values in (("--connect", options.connect), ("--listen", options.listen)):
        for value in values:
            check_endpoint(value, key, listen=key == "--listen")
    path = options.zenoh_config or network.zenoh_config
    if path:
        try:
            config = zenoh.Config.from_file(path)
        except Exception as exc:  # zenoh reports file and syntax errors as ZError
            raise ConfigError("network.zenoh_config", f"cannot load {path}: {exc}") from None
    else:
        config = zenoh.Config()
        config.insert_json5("scouting/multicast/enabled", "false")
        # No shared memory: Zenoh 1.x gives each session a 16 MiB pool for payloads of 3 KiB
        # or more, which every receiver on the host maps; the recorder of 64 robots had 1.1
        # GiB of them resident, a robot 47 MiB, for messages of a few KiB.
        config.insert_json5("transport/shared_memory/enabled", "false")
    file_mode = json.loads(config.get_json("mode")) if path else None
    mode = "router" if role == "router" else (options.mode or file_mode or network.mode)
    if role == "world" and mode == "client" and not (options.connect or network.connect):
        mode = "router"  # the hub the clients connect to routes for them
    config.insert_json5("mode", json.dumps(mode))
    listen = options.listen or network.listen
    connect = options.connect or network.connect
    if role == "router" or (role == "world" and not (connect and mode == "client")):
        if not path:  # a Zenoh config file owns its listen endpoints
            listen = listen or network.world_listen
    else:
        connect = connect or network.world_listen
        if mode == "peer" and not listen and not path:
            listen = PEER_LISTEN
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    secret = secret or fleet_secret()
    if member is not None and secret is not None:
        config.insert_json5("id", json.dumps(member_zid(secret, *member)))
    for key, value in (shedding or {}).items():
        if key == "qos":
            config.insert_json5("qos/network", json.dumps(value["network"]))
        else:
            config.insert_json5(key, json.dumps(value))
    return config


def listen_endpoints(config: zenoh.Config) -> list[str]:
    """The endpoints a session of `config` will listen on."""
    return json.loads(config.get_json("listen/endpoints"))


_logging = False


def _log_from_env() -> None:
    """Zenoh's own log on stderr when RUST_LOG asks for it (e.g. RUST_LOG=warn: why a TLS
    link was refused); silent otherwise, as before."""
    global _logging
    if not _logging:
        _logging = True
        zenoh.try_init_log_from_env()


Sink = Callable[[str, bytes], None]
LivenessSink = Callable[[str, bool], None]


class Pending:
    """A subscriber whose samples wait inside Zenoh (a ring or a FIFO) until drained."""

    def __init__(self, subscriber: zenoh.Subscriber):
        self.subscriber = subscriber

    def drain(self) -> list[tuple[str, bytes]]:
        """(key, payload) of every sample that has come since the last drain, oldest first."""
        out = []
        sample = self.subscriber.try_recv()
        while sample is not None:
            out.append((str(sample.key_expr), sample.payload.to_bytes()))
            sample = self.subscriber.try_recv()
        return out


class Requests:
    """A queryable whose queries wait inside Zenoh until the node answers them."""

    def __init__(self, queryable: zenoh.Queryable):
        self.queryable = queryable

    def pending(self) -> list[zenoh.Query]:
        """The queries waiting now, to `answer` later (a fence: what came before them on
        their links came before them to this session)."""
        out = []
        query = self.queryable.try_recv()
        while query is not None:
            out.append(query)
            query = self.queryable.try_recv()
        return out

    @staticmethod
    def answer(queries: list[zenoh.Query], payload: bytes = b"") -> None:
        """Reply `payload` (empty: a mere acknowledgement) to each of `queries`."""
        for query in queries:
            with query:  # leaving it sends the final reply
                query.reply(query.key_expr, payload)

    def acknowledge(self, payload: bytes = b"") -> int:
        """Answer every query waiting with `payload`; returns how many there were."""
        queries = self.pending()
        self.answer(queries, payload)
        return len(queries)


class Bus:
    """One Zenoh session of a node; a context manager that undeclares everything on exit."""

    def __init__(self, config: zenoh.Config, wait: float = 0.0,
                 waiting: Callable[[], None] | None = None):
        """Open a session; a client with no router to reach yet tries again every
        OPEN_RETRY s for up to `wait` s (calling `waiting()` once), as a peer would wait."""
        _log_from_env()
        deadline = time.monotonic() + wait
        while True:
            try:
                self._session = zenoh.open(config)
                break
            except Exception as exc:  # zenoh reports an unreachable router as ZError
                if time.monotonic() + OPEN_RETRY > deadline:
                    held = json.loads(config.get_json("id")) is not None
                    raise ConnectionError(f"cannot open a Zenoh session: {exc}" + (
                        " (or its router has a session of this fleet member's Zenoh id "
                        "already: the same member started twice?)" if held else "")) from None
                if waiting is not None:
                    waiting()
                    waiting = None
                time.sleep(OPEN_RETRY)
        self._declared: list = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self.sent = 0  # messages published through this bus


    def publisher(self, key: str, express: bool = False) -> zenoh.Publisher:
        """The publisher of `key`, declared on first use. Nodes declare theirs at start:
        a declaration goes to every peer, and a fleet declaring at once on its first tick
        stalls that tick. Not express by default: Zenoh batches what is put on one link
        while its last write is under way (a lockstep world's senses leave in 0.1 ms
        instead of 1.9 ms, a phase group's states travel together), and sends at once
        otherwise; express: never batched."""
        pub = self._publishers.get(key)
        if pub is None:
            # block, never drop: the run log must lose nothing
            pub = self._session.declare_publisher(key,
                                                  congestion_control=zenoh.CongestionControl.BLOCK,
                                                  reliability=zenoh.Reliability.RELIABLE,
                                                  express=express)
            self._publishers[key] = pub
        return pub

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """Publish on `key` (with an attachment: ROS 2's, over rmw_zenoh)."""
        self.publisher(key).put(payload, attachment=attachment)
        self.sent += 1

    @property
    def zid(self) -> str:
        """This session's Zenoh id, as rmw_zenoh writes it in liveliness tokens."""
        return str(self._session.zid())

    def subscribe(self, key_expr: str, sink: Sink) -> object:
        """Call sink(key, payload) for every sample on `key_expr` (on a Zenoh thread).
        Returns a handle for `undeclare`."""
        def on_sample(sample: zenoh.Sample) -> None:
            sink(str(sample.key_expr), sample.payload.to_bytes())

        sub = self._session.declare_subscriber(key_expr, on_sample)
        self._declared.append(sub)
        return sub

    def subscribe_ring(self, key_expr: str, capacity: int) -> Pending:
        """Keep the last `capacity` samples on `key_expr` inside Zenoh, for `drain`: no
        thread of this process wakes per sample (the oldest go when it is full)."""
        return self._pending(key_expr, zenoh.handlers.RingChannel(capacity))

    def subscribe_fifo(self, key_expr: str, capacity: int) -> Pending:
        """Queue samples on `key_expr` inside Zenoh, for `drain`, losing none: when
        `capacity` are waiting, Zenoh holds the rest back (and its publishers block)."""
        return self._pending(key_expr, zenoh.handlers.FifoChannel(capacity))

    def _pending(self, key_expr: str, handler: Any) -> Pending:
        sub = self._session.declare_subscriber(key_expr, handler)
        self._declared.append(sub)
        return Pending(sub)

    def serve(self, key: str, capacity: int = 1024) -> Requests:
        """Declare a queryable on `key` whose queries the node answers from its own thread."""
        queryable = self._session.declare_queryable(key, zenoh.handlers.FifoChannel(capacity))
        self._declared.append(queryable)
        return Requests(queryable)

    def ask(self, key: str, timeout: float) -> bool:
        """Query `key`; True once a reply came, False if none within `timeout` s. A query
        travels each link behind what this session published before it."""
        replies = self._session.get(key, timeout=timeout)
        return any(reply.ok is not None for reply in replies)

    def fetch(self, key: str, timeout: float) -> list[bytes]:
        """Query `key`: the payloads of the replies that came within `timeout` s."""
        return [reply.ok.payload.to_bytes() for reply in self._session.get(key, timeout=timeout)
                if reply.ok is not None]

    def undeclare(self, handle: Pending | zenoh.Subscriber) -> None:
        """Undeclare a subscriber returned by `subscribe`, `subscribe_ring` or `subscribe_fifo`."""
        sub = handle.subscriber if isinstance(handle, Pending) else handle
        self._declared.remove(sub)
        sub.undeclare()

    def token(self, key: str) -> None:
        """Declare a liveliness token: others see `key` alive until this session ends."""
        self._declared.append(self._session.liveliness().declare_token(key))

    def watch_liveliness(self, key_expr: str, sink: LivenessSink) -> None:
        """Call sink(key, alive) for tokens already alive and for every later change."""
        def on_sample(sample: zenoh.Sample) -> None:
            sink(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._declared.append(
            self._session.liveliness().declare_subscriber(key_expr, on_sample, history=True))

    def close(self) -> None:
        for item in reversed(self._declared):
            with contextlib.suppress(Exception):  # already gone with a failed session
                item.undeclare()
        for pub in self._publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._declared.clear()
        self._publishers.clear()
        self._session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

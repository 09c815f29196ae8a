"""What every process shares: an inbox fed by Zenoh callbacks, stop signals, counters."""

from __future__ import annotations

import json
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from zformation.config import Config
from zformation.net import keys
from zformation.net.members import Member
from zformation.net.zenoh_session import Bus, NetOptions, zenoh_config


@dataclass(frozen=True)
class Item:
    """One thing that reached a node: a sample (key, payload) or a liveliness change, and
    the handler of the subscription it came on (nodes that dispatch by subscription)."""

    key: str
    payload: bytes = b""
    alive: bool | None = None  # set for liveliness changes
    handler: Callable[[Item], Any] | None = None


class Inbox:
    """A thread-safe queue that Zenoh callbacks fill and the node's own thread drains.

    Nodes never handle messages (nor publish) on Zenoh's callback threads: a put there can
    wait on the delivery to the node's own subscribers, whose thread would be waiting for
    the same node — a deadlock seen under a flood of messages."""

    def __init__(self) -> None:
        # Not queue.SimpleQueue: its get() with a timeout can block for good on CPython
        # 3.11 (seen: a world stuck 20 minutes in a get of 17 µs, in the C lock wait).
        self._queue: queue.Queue[Item] = queue.Queue()

    def sample(self, key: str, payload: bytes) -> None:
        self._queue.put(Item(key, payload))

    def liveliness(self, key: str, alive: bool) -> None:
        self._queue.put(Item(key, alive=alive))

    def sink(self, handler: Callable[[Item], object]) -> Callable[[str, bytes], None]:
        """A subscription's sink whose items carry `handler`, called by the node's thread."""
        return lambda key, payload: self._queue.put(Item(key, payload, handler=handler))

    def liveliness_sink(self, handler: Callable[[Item], object]) -> Callable[[str, bool], None]:
        return lambda key, alive: self._queue.put(Item(key, alive=alive, handler=handler))

    def get(self, timeout: float) -> Item | None:
        try:
            return self._queue.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None

    def handle_until(self, until: Deadline, done: Callable[[], bool] | None = None) -> None:
        """Call the handler of every item that comes until the deadline (what has come
        already, once it has passed), or until done() becomes true."""
        while done is None or not done():
            item = self.get(until.left()) if not until.passed() else self.get_nowait()
            if item is None:
                return
            if item.handler is not None:
                item.handler(item)

    def get_nowait(self) -> Item | None:
        try:
            return self._queue.get_nowait()
        except queue.Empty:
            return None


def stop_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so that a node can finish cleanly."""
    event = threading.Event()

    def handler(signum: int, frame: object) -> None:
        event.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return event


def say(role: str, message: str) -> None:
    """One status line on stderr, prefixed with the process's role and pid."""
    print(f"[{role} {os.getpid()}] {message}", file=sys.stderr, flush=True)


SYNC_TIMEOUT = 10.0  # s a leaving node waits for the recorder to confirm it has everything


def sync_with_recorder(bus: Bus, fleet: str, role: str) -> None:
    """Before leaving: wait until the recorder has all this node published (the query
    travels behind it, and the recorder answers from its own loop), so that closing the
    session drops nothing still queued for the recorder."""
    if not bus.ask(keys.sync_key(fleet), SYNC_TIMEOUT):
        say(role, f"the recorder did not confirm it has our messages within {SYNC_TIMEOUT:g} s")


def open_bus(config: Config, options: NetOptions, role: str,
             member: str | None = None, secret: str | None = None) -> Bus:
    """The node's session (as fleet `member`, if it is one, of the fleet of `secret`, by
    default $ZF_FLEET_SECRET); a client started before its router waits for it (saying so)
    up to runtime.join_timeout, as a peer would."""
    zconfig = zenoh_config(config.network, options, role, secret=secret,
                           member=None if member is None else Member(config.scenario.name, member))
    endpoints = ", ".join(json.loads(zconfig.get_json("connect/endpoints")))
    return Bus(zconfig, wait=config.runtime.join_timeout,
               waiting=lambda: say(role, f"no router at {endpoints} yet: waiting up to "
                                         f"{config.runtime.join_timeout:g} s"))


class Deadline:
    """Monotonic-clock helper: seconds left until a moment."""

    def __init__(self, seconds: float):
        self.at = time.monotonic() + seconds

    def left(self) -> float:
        return self.at - time.monotonic()

    def passed(self) -> bool:
        return self.left() <= 0.0

"""Zenoh key expressions of a fleet (the wire protocol in the README): builders, parsers, and
the one registry of the fleet's topics, ``TOPICS`` (leaf → where its key is, decoder), that
the recorder, the viewer and the run log go by."""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache
from typing import Any, NamedTuple

from zformation.net.cells import Cell
from zformation.net.messages import (
    Command,
    Event,
    Impair,
    LinkReport,
    RunStart,
    Sense,
    State,
    Truth,
    decode_obstacles,
)
from zformation.net.plan_message import PlanMessage

TOPICS: dict[str, tuple[str, Callable[[bytes], Any]]] = {
    "sense": ("robot", Sense.decode),  # zf/<fleet>/robot/<id>/sense
    "state": ("robot", State.decode),  # zf/<fleet>/robot/<id>/state/<cx>/<cy>
    "cmd": ("robot", Command.decode),
    "links": ("robot", LinkReport.decode),
    "truth": ("world", Truth.decode),  # zf/<fleet>/world/truth
    "events": ("world", Event.decode),
    "obstacles": ("world", decode_obstacles),
    "plan": ("world", PlanMessage.decode),
    "impair": ("control", Impair.decode),  # zf/<fleet>/control/impair
    "start": ("run", RunStart.decode),  # zf/<fleet>/run/start
}


class Topic(NamedTuple):
    """What a key of one of the fleet's topics says: its fleet, its leaf (a key of TOPICS)
    and, on a zf/<fleet>/robot/<id>/... key, the robot's id."""

    fleet: str
    leaf: str
    robot: int | None


def robot_key(fleet: str, robot_id: int | str, leaf: str) -> str:
    """zf/<fleet>/robot/<id>/<leaf>, leaf in sense, cmd, links (id "*": every robot's)."""
    return f"zf/{fleet}/robot/{robot_id}/{leaf}"


def state_key(fleet: str, robot_id: int, cell: Cell) -> str:
    """zf/<fleet>/robot/<id>/state/<cx>/<cy>: robot id's state, published in its cell."""
    return f"zf/{fleet}/robot/{robot_id}/state/{cell[0]}/{cell[1]}"


def cell_states(fleet: str, cell: Cell) -> str:
    """Every robot's states published in `cell` (a subscription of the robots near it)."""
    return f"zf/{fleet}/robot/*/state/{cell[0]}/{cell[1]}"


def all_states(fleet: str) -> str:
    """Every state of the fleet, whatever its cell (the recorder, a foreign subscriber)."""
    return f"zf/{fleet}/robot/*/state/*/*"


def commands(fleet: str) -> str:
    return f"zf/{fleet}/robot/*/cmd"


def world_key(fleet: str, leaf: str) -> str:
    """zf/<fleet>/world/<leaf>, leaf in truth, obstacles, events, plan."""
    return f"zf/{fleet}/world/{leaf}"


def alive_key(fleet: str, role: str, name: str | int = "") -> str:
    """Liveliness token key: zf/<fleet>/alive/<role>[/<name>]."""
    return f"zf/{fleet}/alive/{role}" + (f"/{name}" if name != "" else "")


def all_alive(fleet: str) -> str:
    return f"zf/{fleet}/alive/**"


def parse_alive(key: str) -> tuple[str, int | None] | None:
    """(role, robot id or None) of a zf/<fleet>/alive/<role>[/<id>] token, else None:
    ("robot", 3), ("world", None), ("recorder", None)."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != "zf" or parts[2] != "alive":
        return None
    if parts[3] == "robot":
        if len(parts) == 5 and parts[4].isdigit():
            return "robot", int(parts[4])
        return None
    return (parts[3], None) if len(parts) == 4 else None


def control_key(fleet: str, leaf: str) -> str:
    """zf/<fleet>/control/<leaf>: operator commands (impair, stop)."""
    return f"zf/{fleet}/control/{leaf}"


def sync_key(fleet: str) -> str:
    """zf/<fleet>/recorder/sync: the recorder's queryable, answered once what a node
    published before its query has reached the recorder."""
    return f"zf/{fleet}/recorder/sync"


def recorder_drops_key(fleet: str) -> str:
    """zf/<fleet>/recorder/drops: a channel of the run log only (nobody publishes on it),
    the recorder's "dropped" events, one per episode of a full backlog."""
    return f"zf/{fleet}/recorder/drops"


def run_key(fleet: str, leaf: str) -> str:
    """zf/<fleet>/run/<leaf>: the run's start ("start"), served to robots with a ROS 2
    body, which have no world to pace them."""
    return f"zf/{fleet}/run/{leaf}"


def fleet_prefix(fleet: str) -> str:
    return f"zf/{fleet}/**"


@lru_cache(maxsize=1 << 12)
def parse_robot_key(key: str) -> tuple[int, str] | None:
    """(id, leaf) of a zf/<fleet>/robot/<id>/<leaf>[/<cx>/<cy>] key, else None (cached: a
    fleet's keys come again and again)."""
    parts = key.split("/")
    if len(parts) in (5, 7) and parts[0] == "zf" and parts[2] == "robot" and parts[3].isdigit():
        if len(parts) == 7 and parts[4] != "state":
            return None
        return int(parts[3]), parts[4]
    return None


def parse_key(key: str) -> Topic | None:
    """The topic of a key of TOPICS (a state's with or without its cell), None for any
    other key: zf/f/robot/3/state/0/1 is Topic("f", "state", 3), zf/f/world/truth
    Topic("f", "truth", None)."""
    parts = key.split("/")
    robot = parse_robot_key(key)
    if robot is not None:
        where, leaf, robot_id = "robot", robot[1], robot[0]
    elif len(parts) == 4 and parts[0] == "zf":
        where, leaf, robot_id = parts[2], parts[3], None
    else:
        return None
    if leaf not in TOPICS or TOPICS[leaf][0] != where:
        return None
    return Topic(parts[1], leaf, robot_id)


def decoder(key: str) -> Callable[[bytes], Any] | None:
    """The decoder of what is published on `key`, None for a key that is no topic's."""
    topic = parse_key(key)
    return None if topic is None else TOPICS[topic.leaf][1]

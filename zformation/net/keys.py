"""Zenoh key expressions of a fleet (the wire protocol in the README)."""

from __future__ import annotations


def robot_key(fleet: str, robot_id: int, leaf: str) -> str:
    """zf/<fleet>/robot/<id>/<leaf>, leaf in sense, state, cmd, links."""
    return f"zf/{fleet}/robot/{robot_id}/{leaf}"


def world_key(fleet: str, leaf: str) -> str:
    """zf/<fleet>/world/<leaf>, leaf in truth, obstacles, events, clock."""
    return f"zf/{fleet}/world/{leaf}"


def alive_key(fleet: str, role: str, name: str | int = "") -> str:
    """Liveliness token key: zf/<fleet>/alive/<role>[/<name>]."""
    return f"zf/{fleet}/alive/{role}" + (f"/{name}" if name != "" else "")


def control_key(fleet: str, leaf: str) -> str:
    """zf/<fleet>/control/<leaf>: operator commands (impair, stop)."""
    return f"zf/{fleet}/control/{leaf}"


def sync_key(fleet: str) -> str:
    """zf/<fleet>/recorder/sync: the recorder's queryable, answered once what a node
    published before its query has reached the recorder."""
    return f"zf/{fleet}/recorder/sync"


def fleet_prefix(fleet: str) -> str:
    return f"zf/{fleet}/**"


def parse_robot_key(key: str) -> tuple[int, str] | None:
    """(id, leaf) of a zf/<fleet>/robot/<id>/<leaf> key, else None."""
    parts = key.split("/")
    if len(parts) == 5 and parts[0] == "zf" and parts[2] == "robot" and parts[3].isdigit():
        return int(parts[3]), parts[4]
    return None

"""What a fleet's router sheds: Zenoh's own interceptors, derived from a Config (issue 20).

A flood (a broken robot, a misconfigured laptop, an account that passes the ACL) should
cost the rest of the fleet nothing but CPU. The router gets two kinds of rule, on what
its clients send it (ingress):

* ``low_pass_filter``: no put on a fleet key larger than SIZE_MARGIN times the largest
  legitimate message of its topic (never under SIZE_FLOOR), the sizes computed from the
  config (its obstacles, its fleet size, its plan), and none on any other fleet key larger
  than the largest of those;
* ``qos/network``: every put on a fleet key and every sync query at Zenoh's ``data``
  priority, whatever its client set, so that a client cannot lift a flood above the
  fleet's traffic. One priority for all: with the logs below the control loop, a flood
  at the control loop's priority starved the world's truths of a lockstep run, and the
  recorder lost one (Zenoh keeps order only within a priority).

No rate cap: Zenoh's ``downsampling`` lets a put through only when 1/cap has passed since
the last one on its rule, timed as the router reads them, and a node's link delivers what
it queued meanwhile in one batch, microseconds apart. Tried at 10 kHz on the truth of a
lockstep run, it dropped ticks 300, 387 and 393 of 400 (the world's truths, at a low
priority then, waited behind its senses and left together): it sheds legitimate messages at their
legitimate rate, which a cap must never do.
"""

from __future__ import annotations

import json

from zformation.config import Config
from zformation.control.geometry import Circle
from zformation.net import keys
from zformation.net.members import SECRET_ENV, access_control
from zformation.net.messages import Sense, State, Truth, encode_obstacles
from zformation.net.plan_message import first_plan

SIZE_MARGIN = 2.0  # a put may be this many times the largest legitimate one of its topic ...
SIZE_FLOOR = 16 * 1024  # ... and never less than this, bytes
SCAN_OBSTACLES = 360  # what a robot's LaserScan (one obstacle a beam, at most) adds
OVERHEAD = 1024  # bytes on top of every estimate: keys of the map, a long fleet name

def largest_messages(config: Config) -> dict[str, int]:
    """The largest legitimate payload of each topic of TOPICS, in bytes (an estimate from
    above: every obstacle of the map in one state, every robot in one sense and truth)."""
    n, ids = len(config.ids), config.ids
    obstacles = config.obstacles
    if any(config.body_of(rid).scan for rid in ids):
        obstacles = obstacles + tuple(Circle((1e9, 1e9), 1e9) for _ in range(SCAN_OBSTACLES))
    pose = (-1e9, -1e9, -3.2)
    state = State(max(ids), 2**40, 1e9, 2**40, pose, obstacles, (-1e9, 1e9), 1e18)
    sense = Sense(max(ids), 2**40, 1e9, pose, obstacles, "realtime", tuple(ids))
    truth = Truth(2**40, 1e9, tuple(ids), (pose,) * n)
    plan = first_plan(config)
    small = OVERHEAD  # a command, an event, an impair, a run's start
    sizes = {leaf: small for leaf in keys.TOPICS}
    sizes.update(state=len(state.encode()), sense=len(sense.encode()),
                 truth=len(truth.encode()), links=small + 256 * n,
                 obstacles=len(encode_obstacles(config.obstacles)),
                 plan=len(plan.encode()) if plan is not None else small)
    return {leaf: size + OVERHEAD for leaf, size in sizes.items()}


def size_limits(config: Config) -> dict[str, int]:
    """leaf → the largest put the router lets through on its keys, bytes."""
    return {leaf: max(SIZE_FLOOR, int(SIZE_MARGIN * size))
            for leaf, size in largest_messages(config).items()}


def topic_key(fleet: str, leaf: str) -> str:
    """The key expression of a topic of TOPICS (every robot's, for a robot's topic)."""
    where = keys.TOPICS[leaf][0]
    if where == "robot":
        key = keys.robot_key(fleet, "*", leaf)
        return key + "/**" if leaf == "state" else key
    return f"zf/{fleet}/{where}/{leaf}"


def interceptors(config: Config, secret: str | None = None) -> dict[str, object]:
    """The router's shedding rules: Zenoh config keys (top level) → their values. With the
    fleet's `secret`, also the ACL by which only its members publish on its keys."""
    fleet = config.scenario.name
    by_limit: dict[int, list[str]] = {}
    for leaf, limit in sorted(size_limits(config).items()):
        by_limit.setdefault(limit, []).append(topic_key(fleet, leaf))
    by_limit.setdefault(max(by_limit), []).append(keys.fleet_prefix(fleet))  # any other key
    low_pass = [{"id": f"size-{limit}", "flows": ["ingress"], "messages": ["put"],
                 "key_exprs": key_exprs, "size_limit": limit}
                for limit, key_exprs in sorted(by_limit.items())]
    qos = [{"id": "priority-puts", "flows": ["ingress"], "messages": ["put"],
            "key_exprs": [keys.fleet_prefix(fleet)], "overwrite": {"priority": "data"}},
           {"id": "priority-sync", "flows": ["ingress"], "messages": ["query"],
            "key_exprs": [keys.sync_key(fleet)], "overwrite": {"priority": "data"}}]
    rules: dict[str, object] = {"low_pass_filter": low_pass, "qos": {"network": qos}}
    if secret is not None:
        rules["access_control"] = access_control(fleet, config.ids, secret)
    return rules


def router_config(config: Config, listen: tuple[str, ...], command: str,
                  secret: str | None = None) -> str:
    """The Zenoh config file (JSON5) of the fleet's router: `listen` (default the config's
    network.world_listen), no multicast scouting, and the shedding rules (with `secret`,
    the members' ACL: the file then names their Zenoh ids)."""
    body: dict[str, object] = {
        "mode": "router",
        "listen": {"endpoints": list(listen or config.network.world_listen)},
        "scouting": {"multicast": {"enabled": False}},
        **interceptors(config, secret),
    }
    return (f"// Zenoh router of fleet '{config.scenario.name}' ({len(config.ids)} robots): "
            f"it sheds floods (zformation/net/shedding.py).\n"
            f"// GENERATED by: {command}\n"
            f"// Do not edit by hand; zformation router CONFIG applies the same rules.\n"
            + ("" if secret is None else "// Members only: the Zenoh ids of the members of "
               f"{SECRET_ENV} (zformation/net/members.py); keep this file private.\n")
            + json.dumps(body, indent=2) + "\n")

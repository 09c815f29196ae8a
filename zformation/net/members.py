"""The fleet's members by Zenoh id: who may publish on the fleet's keys (issue 20).

A flood that reaches the receivers is refused by each of them, in Python; one that the
router's ACL refuses costs only the router's CPU, and one whose sender is told of no
subscriber never leaves it. Without TLS the router knows a client only by its Zenoh id,
which the client chooses. So every member of a run takes an id derived from a secret it
shares with the router (``ZF_FLEET_SECRET``, which `launch` draws at random for its own
router and hands to its children), and the router lets only those ids put, query, serve
or answer queries, or declare liveliness tokens on ``zf/<fleet>/**``, and tells no one
else who subscribes or serves there. Anyone else (a laptop with another fleet's config, a
second fleet of the same name, a broken tool) may still subscribe to the fleet, watch its
liveliness, and use every other key (ROS 2's among them).

This keeps out mistakes and strangers who do not hold the secret; it is not
authentication: Zenoh ids travel in clear on the wire, so whoever can read the traffic
can borrow a member's. Against that, mutual TLS with the certificate-based ACL of
``deploy/tls/``, where a robot may moreover put only on its own keys.
"""

from __future__ import annotations

import hashlib
import os
from typing import NamedTuple

from zformation.net import keys

SECRET_ENV = "ZF_FLEET_SECRET"
WORLD, RECORDER, LAUNCH, OPERATOR = "world", "recorder", "launch", "operator"


class Member(NamedTuple):
    """A process of a fleet that publishes on its keys: `name` (of ``members``) in `fleet`."""
    fleet: str
    name: str


def fleet_secret() -> str | None:
    """The secret the members of this process's fleet share, if any."""
    return os.environ.get(SECRET_ENV) or None


def robot_member(robot_id: int) -> str:
    return f"robot-{robot_id}"


def members(ids: tuple[int, ...]) -> tuple[str, ...]:
    """Every process that may publish on a fleet's keys: the world (or the ROS 2 stand-in),
    the recorder (it answers sync queries), `launch` (the run's authority with no world),
    the operator (`zformation impair`) and each robot."""
    return (WORLD, RECORDER, LAUNCH, OPERATOR, *map(robot_member, ids))


def member_zid(secret: str, fleet: str, member: str) -> str:
    """`member`'s Zenoh id in `fleet`: 16 bytes keyed by the secret, as 32 hex digits (the
    top bit set: Zenoh refuses an id with a leading zero). Two fleets sharing a secret
    share no id: neither can act as the other's member, nor collide on one router."""
    digest = hashlib.blake2b(f"{fleet}/{member}".encode(), key=secret.encode()[:64],
                             digest_size=16)
    return f"{int(digest.hexdigest(), 16) | 1 << 127:032x}"


def access_control(fleet: str, ids: tuple[int, ...], secret: str) -> dict[str, object]:
    """The router's ``access_control``: on the fleet's keys only members may put, query,
    serve queries (the recorder's sync, the run's start) and reply, or declare liveliness
    tokens, and only members are told who subscribes or serves there (so that a stranger's
    session drops its puts itself, and the router need not read them: measured in
    bench/bench_acl_flood.py); everything else is allowed to everyone. (Zenoh's ACL allows a
    message when any subject of its client allows it: a member is also "anyone", whose
    policy denies.)"""
    own = [keys.fleet_prefix(fleet)]
    guarded = ["put", "delete", "query", "declare_queryable", "reply", "liveliness_token"]
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": [
            {"id": "strangers", "permission": "deny", "flows": ["ingress"],
             "messages": guarded, "key_exprs": own},
            # nor learn who subscribes or serves there: a stranger's own session then sees
            # no match for a put on the fleet's keys and drops it before the wire
            {"id": "unseen", "permission": "deny", "flows": ["egress"],
             "messages": ["declare_subscriber", "declare_queryable"], "key_exprs": own},
            {"id": "members", "permission": "allow", "flows": ["ingress"],
             "messages": guarded, "key_exprs": own},
        ],
        "subjects": [{"id": "anyone"},
                     {"id": "members",
                      "zids": [member_zid(secret, fleet, m) for m in members(ids)]}],
        "policies": [{"id": "strangers", "rules": ["strangers", "unseen"],
                      "subjects": ["anyone"]},
                     {"id": "members", "rules": ["members"], "subjects": ["members"]}],
    }

"""Only the fleet's members publish on its keys (zformation/net/members.py): their Zenoh
ids, and a real `zformation router CONFIG` with a fleet secret on loopback refusing a
stranger's puts and tokens on the fleet's keys, not a member's, and nobody's elsewhere."""

from __future__ import annotations

import json
import os
import sys
import threading
import time

import pytest
import zenoh

from tests.fleet import FLEET, endpoint, wait_listening, zf
from tests.test_shedding import CONFIG, FIG5, STARTUP, client, sure
from zformation.config.endpoints import NetOptions
from zformation.net import keys
from zformation.net.members import (
    RECORDER,
    SECRET_ENV,
    WORLD,
    Member,
    access_control,
    member_zid,
    members,
    robot_member,
)
from zformation.net.shedding import interceptors
from zformation.net.zenoh_session import zenoh_config

SECRET = "test-members-secret"


def test_member_ids_are_valid_distinct_and_keyed_by_the_secret():
    names = members(CONFIG.ids)
    assert len(set(names)) == len(names) == 4 + len(CONFIG.ids)
    ids = {member_zid(SECRET, FLEET, m) for m in names}
    assert len(ids) == len(names)
    assert all(len(z) == 32 and z[0] != "0" for z in ids)
    world = member_zid(SECRET, FLEET, "world")
    assert member_zid(SECRET, FLEET, "world") == world
    assert member_zid("another secret", FLEET, "world") != world
    assert member_zid(SECRET, "another fleet", "world") != world
    for zid in ids:  # Zenoh takes each as a session id
        zenoh.Config().insert_json5("id", f'"{zid}"')


def test_a_node_takes_its_members_id_only_with_a_secret(monkeypatch):
    monkeypatch.delenv(SECRET_ENV, raising=False)
    robot2 = Member(FLEET, robot_member(2))
    plain = zenoh_config(CONFIG.network, NetOptions(), "robot", member=robot2)
    assert "id" not in json_keys(plain)
    keyed = zenoh_config(CONFIG.network, NetOptions(), "robot", member=robot2, secret=SECRET)
    assert keyed.get_json("id") == f'"{member_zid(SECRET, FLEET, "robot-2")}"'
    monkeypatch.setenv(SECRET_ENV, SECRET)
    assert zenoh_config(CONFIG.network, NetOptions(), "robot", member=robot2).get_json(
        "id") == keyed.get_json("id")
    assert "id" not in json_keys(zenoh_config(CONFIG.network, NetOptions(), "view"))


def json_keys(config: zenoh.Config) -> set[str]:
    return {k for k, v in json.loads(str(config)).items() if v is not None}


def test_no_acl_without_a_secret_and_every_member_in_it():
    assert "access_control" not in interceptors(CONFIG)
    acl = interceptors(CONFIG, SECRET)["access_control"]
    zids = next(s["zids"] for s in acl["subjects"] if s["id"] == "members")
    assert sorted(zids) == sorted(member_zid(SECRET, FLEET, m) for m in members(CONFIG.ids))


@pytest.fixture
def members_router(processes, free_port):
    proc = processes.start(zf("router", FIG5, "--listen", endpoint(free_port), "--json"),
                           "router", env={**os.environ, SECRET_ENV: SECRET})
    wait_listening(free_port, STARTUP)
    event = proc.wait_event("router", "listening", STARTUP)
    assert event["members_only"] is True
    return free_port


def as_member(port: int, member: str) -> zenoh.Config:
    config = client(port)
    config.insert_json5("id", f'"{member_zid(SECRET, FLEET, member)}"')
    return config


def test_the_router_refuses_a_strangers_puts_and_tokens_on_the_fleets_keys(members_router):
    got: list[tuple[str, bytes]] = []
    alive: list[str] = []
    cond = threading.Condition()

    def on(sample: zenoh.Sample, into: list) -> None:
        with cond:
            into.append((str(sample.key_expr), sample.payload.to_bytes()))
            cond.notify_all()

    with zenoh.open(client(members_router)) as listener, \
            zenoh.open(client(members_router)) as stranger, \
            zenoh.open(as_member(members_router, robot_member(1))) as member:
        listener.declare_subscriber(f"zf/{FLEET}/**", lambda s: on(s, got))
        listener.declare_subscriber("0/**", lambda s: on(s, got))
        listener.liveliness().declare_subscriber(keys.alive_key(FLEET, "robot", "*"),
                                                 lambda s: on(s, alive))
        state = f"zf/{FLEET}/robot/1/state/0/0"
        wait_matching(member.declare_publisher(state),  # the subscriptions reached the router
                      stranger.declare_publisher("0/robot1/cmd_vel"))
        sure(stranger, state, b"stranger")
        sure(stranger, "0/robot1/cmd_vel", b"stranger")  # ROS 2's keys stay open to all
        forged = stranger.liveliness().declare_token(keys.alive_key(FLEET, "robot", 3))
        sure(member, state, b"member")
        token = member.liveliness().declare_token(keys.alive_key(FLEET, "robot", 1))
        with cond:
            assert cond.wait_for(lambda: len(got) >= 2 and alive, 10), (got, alive)
        time.sleep(0.3)  # what else was coming has come (nothing should: no event to wait on)
        forged.undeclare()
        token.undeclare()
    assert sorted(got) == [("0/robot1/cmd_vel", b"stranger"), (state, b"member")]
    assert {key for key, _ in alive} == {keys.alive_key(FLEET, "robot", 1)}  # up, then gone


def test_only_a_member_serves_the_fleets_queries(members_router):
    """A stranger's queryable on the recorder's sync key never answers a member's query
    (a forged confirmation would let nodes leave before the recorder has their messages);
    the recorder's does."""
    sync = keys.sync_key(FLEET)
    with zenoh.open(client(members_router)) as stranger, \
            zenoh.open(as_member(members_router, RECORDER)) as recorder, \
            zenoh.open(as_member(members_router, WORLD)) as world:
        stranger.declare_queryable(sync, lambda query: query.reply(sync, b"forged"))
        time.sleep(0.5)  # the declaration reaches the router, or is refused (nothing to await)
        assert answers(world, sync) == []
        recorder.declare_queryable(sync, lambda query: query.reply(sync, b"recorder"))
        deadline = time.monotonic() + 10
        while not (got := answers(world, sync)) and time.monotonic() < deadline:
            time.sleep(0.05)  # until the recorder's declaration has reached the router
        assert got == [b"recorder"]


def wait_matching(*publishers: zenoh.Publisher) -> None:
    """Until every publisher's session knows of a subscriber to its key."""
    deadline = time.monotonic() + 10
    while not all(pub.matching_status.matching for pub in publishers):
        assert time.monotonic() < deadline, "no subscriber seen"
        time.sleep(0.05)


def answers(session: zenoh.Session, key: str) -> list[bytes]:
    return [reply.ok.payload.to_bytes() for reply in session.get(key, timeout=2.0)
            if reply.ok is not None]


def test_a_routers_own_acl_stays_with_a_secret(processes, free_port, tmp_path):
    """The ACL of a router's Zenoh config file (router-tls.json5's: robot k on its own
    keys) is not replaced by the members' one."""
    own = tmp_path / "router.json5"
    own.write_text(json.dumps({"access_control": {
        "enabled": True, "default_permission": "allow",
        "rules": [{"id": "all", "permission": "allow", "messages": ["put"],
                   "flows": ["ingress"], "key_exprs": ["**"]}],
        "subjects": [{"id": "anyone"}],
        "policies": [{"id": "all", "rules": ["all"], "subjects": ["anyone"]}]}}))
    proc = processes.start(zf("router", FIG5, "--listen", endpoint(free_port), "--json",
                              "--zenoh-config", own), "router",
                           env={**os.environ, SECRET_ENV: SECRET})
    event = proc.wait_event("router", "listening", STARTUP)
    assert event["members_only"] is False
    assert f"{own}'s access control stays" in proc.text()


def test_a_stranger_is_not_told_who_subscribes_so_its_puts_stay_home(members_router):
    """A client's session sends a put only where it knows of a subscriber: the router
    tells a stranger of none on the fleet's keys, so a stranger's flood never leaves it."""
    state = f"zf/{FLEET}/robot/1/state/0/0"
    with zenoh.open(as_member(members_router, robot_member(2))) as subscriber, \
            zenoh.open(client(members_router)) as stranger, \
            zenoh.open(as_member(members_router, robot_member(1))) as member:
        subscriber.declare_subscriber(state, lambda sample: None)
        ros2 = subscriber.declare_subscriber("0/robot1/cmd_vel", lambda sample: None)
        theirs = stranger.declare_publisher(state)
        ours = member.declare_publisher(state)
        cmd_vel = stranger.declare_publisher("0/robot1/cmd_vel")
        # the router tells the stranger of the subscriber's declarations in their order:
        # once it knows of the later one (ROS 2's key), it would know of the state's
        wait_matching(ours, cmd_vel)
        assert theirs.matching_status.matching is False
        ros2.undeclare()


def test_the_router_refuses_a_strangers_puts_even_where_it_knows_the_subscriber(
        processes, free_port, tmp_path):
    """The ingress rule alone: a router with the members' ACL but for the rule that hides
    subscribers from strangers tells the stranger of the member's subscription, so the
    stranger's session sends its puts, and the router drops them where they come in."""
    acl = access_control(FLEET, CONFIG.ids, SECRET)
    acl["rules"] = [rule for rule in acl["rules"] if rule["id"] != "unseen"]
    next(p for p in acl["policies"] if p["id"] == "strangers")["rules"] = ["strangers"]
    config = tmp_path / "router.json5"
    config.write_text(json.dumps({"mode": "router",
                                  "listen": {"endpoints": [endpoint(free_port)]},
                                  "scouting": {"multicast": {"enabled": False}},
                                  "access_control": acl}))
    processes.start([sys.executable, "-c", "import sys, time, zenoh; "
                     "s = zenoh.open(zenoh.Config.from_file(sys.argv[1])); time.sleep(600)",
                     str(config)], "router")
    wait_listening(free_port, STARTUP)
    state, cmd_vel = f"zf/{FLEET}/robot/1/state/0/0", "0/robot1/cmd_vel"  # ROS 2's: open
    got: list[tuple[str, bytes]] = []
    cond = threading.Condition()

    def on(sample: zenoh.Sample) -> None:
        with cond:
            got.append((str(sample.key_expr), sample.payload.to_bytes()))
            cond.notify_all()

    with zenoh.open(as_member(free_port, robot_member(2))) as subscriber, \
            zenoh.open(client(free_port)) as stranger, \
            zenoh.open(as_member(free_port, robot_member(1))) as member:
        subscriber.declare_subscriber(state, on)
        subscriber.declare_subscriber(cmd_vel, on)
        theirs = stranger.declare_publisher(
            state, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_matching(theirs, member.declare_publisher(state),  # the stranger was told
                      stranger.declare_publisher(cmd_vel))
        for _ in range(20):
            theirs.put(b"stranger")
        sure(stranger, cmd_vel, b"after")  # behind its puts on the one link: all came by then
        sure(member, state, b"member")
        with cond:
            assert cond.wait_for(lambda: len(got) >= 2, 10), got
    assert sorted(got) == [(cmd_vel, b"after"), (state, b"member")]


def test_a_member_started_twice_is_told_why_it_cannot_join(members_router):
    from zformation.net.zenoh_session import Bus

    with zenoh.open(as_member(members_router, "operator")), \
            pytest.raises(ConnectionError, match="the same member started twice"):
        Bus(as_member(members_router, "operator"))

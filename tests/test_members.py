"""Only the fleet's members publish on its keys (zformation/net/members.py): their Zenoh
ids, and a real `zformation router CONFIG` with a fleet secret on loopback refusing a
stranger's puts and tokens on the fleet's keys, not a member's, and nobody's elsewhere."""

from __future__ import annotations

import json
import os
import threading
import time

import pytest
import zenoh

from tests.fleet import FLEET, endpoint, wait_listening, zf
from tests.test_shedding import CONFIG, FIG5, STARTUP, client, sure
from zformation.config.endpoints import NetOptions
from zformation.net import keys
from zformation.net.members import SECRET_ENV, member_zid, members, robot_member
from zformation.net.shedding import interceptors
from zformation.net.zenoh_session import zenoh_config

SECRET = "test-members-secret"


def test_member_ids_are_valid_distinct_and_keyed_by_the_secret():
    names = members(CONFIG.ids)
    assert len(set(names)) == len(names) == 4 + len(CONFIG.ids)
    ids = {member_zid(SECRET, m) for m in names}
    assert len(ids) == len(names)
    assert all(len(z) == 32 and z[0] != "0" for z in ids)
    assert member_zid(SECRET, "world") == member_zid(SECRET, "world")
    assert member_zid("another secret", "world") != member_zid(SECRET, "world")
    for zid in ids:  # Zenoh takes each as a session id
        zenoh.Config().insert_json5("id", f'"{zid}"')


def test_a_node_takes_its_members_id_only_with_a_secret(monkeypatch):
    monkeypatch.delenv(SECRET_ENV, raising=False)
    plain = zenoh_config(CONFIG.network, NetOptions(), "robot", member=robot_member(2))
    assert "id" not in json_keys(plain)
    keyed = zenoh_config(CONFIG.network, NetOptions(), "robot", member=robot_member(2),
                         secret=SECRET)
    assert keyed.get_json("id") == f'"{member_zid(SECRET, "robot-2")}"'
    monkeypatch.setenv(SECRET_ENV, SECRET)
    assert zenoh_config(CONFIG.network, NetOptions(), "robot", member="robot-2").get_json(
        "id") == keyed.get_json("id")
    assert "id" not in json_keys(zenoh_config(CONFIG.network, NetOptions(), "view"))


def json_keys(config: zenoh.Config) -> set[str]:
    return {k for k, v in json.loads(str(config)).items() if v is not None}


def test_no_acl_without_a_secret_and_every_member_in_it():
    assert "access_control" not in interceptors(CONFIG)
    acl = interceptors(CONFIG, SECRET)["access_control"]
    zids = next(s["zids"] for s in acl["subjects"] if s["id"] == "members")
    assert sorted(zids) == sorted(member_zid(SECRET, m) for m in members(CONFIG.ids))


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
    config.insert_json5("id", f'"{member_zid(SECRET, member)}"')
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
        time.sleep(0.5)  # the subscriptions reach the router
        state = f"zf/{FLEET}/robot/1/state/0/0"
        sure(stranger, state, b"stranger")
        sure(stranger, "0/robot1/cmd_vel", b"stranger")  # ROS 2's keys stay open to all
        token = stranger.liveliness().declare_token(keys.alive_key(FLEET, "robot", 3))
        sure(member, state, b"member")
        with cond:
            assert cond.wait_for(lambda: len(got) >= 2, 10), got
        time.sleep(0.3)  # what else was coming has come
        token.undeclare()
    assert sorted(got) == [("0/robot1/cmd_vel", b"stranger"), (state, b"member")]
    assert alive == []

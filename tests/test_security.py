"""Mutual TLS and access control of deploy/ (issue 6 item 5), over tls/127.0.0.1 only.

A throwaway CA and certificates are made with deploy/tls/make_certs.sh; a Zenoh router
runs in a subprocess with the shipped deploy/zenoh/router-tls.json5 (paths and port
overridden); clients are zenoh sessions in this process built from the shipped
deploy/zenoh/client-tls.json5.  What is shown:

* a session without a certificate, or with one from another CA, cannot connect, while
  sessions with valid certificates exchange messages (positive control);
* robot-1's certificate can put ``robot/1/cmd`` but not ``robot/2/cmd``: the world's
  subscriber gets nothing for the forged key, while the allowed message put *after* it
  on the same session does arrive (same link, same router, same priority: in order);
* the rest of the role table of make_acl.py;
* (when zformation's CLI and configs exist) the real world, robots and router run over
  TLS with this access control and their traffic flows.

The ACL is enforced by the router on its clients' traffic: the client configurations
carry no access_control section at all.
"""

from __future__ import annotations

import importlib.util
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from conftest import pick_free_port

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
MAKE_CERTS = DEPLOY / "tls" / "make_certs.sh"
MAKE_ACL = DEPLOY / "tls" / "make_acl.py"
ROUTER_TLS = DEPLOY / "zenoh" / "router-tls.json5"
CLIENT_TLS = DEPLOY / "zenoh" / "client-tls.json5"
FLEET = "paper"
ROOT = f"zf/{FLEET}"
ROBOT_IDS = (0, 1, 2, 3)  # the robots of configs/paper_fig5.toml, router-tls.json5, compose.yaml
TIMEOUT = 10.0  # seconds to wait for a message that must arrive
QUIET = 0.5  # seconds to wait, *after* a later message arrived, for one that must not

needs_openssl = pytest.mark.skipif(
    shutil.which("openssl") is None or shutil.which("bash") is None,
    reason="openssl (and bash) needed to issue the throwaway certificates",
)

# The router: open a zenoh session in router mode from a config file, say READY, serve
# until stdin closes, then close the session (an unclosed session can hang at exit).
ROUTER_SCRIPT = r"""
import sys
import zenoh

zenoh.init_log_from_env_or("error")
session = zenoh.open(zenoh.Config.from_file(sys.argv[1]))
try:
    print("READY", session.zid(), flush=True)
    sys.stdin.read()
finally:
    session.close()
"""


def _json(value: object) -> str:
    return json.dumps(value)


@dataclass(frozen=True)
class Fleet:
    certs: Path
    endpoint: str


def client_config(
    fleet: Fleet,
    cert: str | None,
    *,
    ca: Path | None = None,
    cert_dir: Path | None = None,
) -> zenoh.Config:
    """The shipped client-tls.json5 for certificate ``cert`` (None: no client certificate)."""
    config = zenoh.Config.from_file(CLIENT_TLS)
    config.insert_json5("connect/endpoints", _json([fleet.endpoint]))
    # The router is already up: fail at once instead of retrying for 30 s.
    config.insert_json5("connect/timeout_ms", "0")
    config.insert_json5(
        "transport/link/tls/root_ca_certificate", _json(str(ca or fleet.certs / "ca.crt"))
    )
    if cert is None:
        config.insert_json5("transport/link/tls/enable_mtls", "false")
        config.insert_json5("transport/link/tls/connect_certificate", "null")
        config.insert_json5("transport/link/tls/connect_private_key", "null")
    else:
        where = cert_dir or fleet.certs
        config.insert_json5(
            "transport/link/tls/connect_certificate", _json(str(where / f"{cert}.crt"))
        )
        config.insert_json5(
            "transport/link/tls/connect_private_key", _json(str(where / f"{cert}.key"))
        )
    return config


@contextmanager
def session(config: zenoh.Config) -> Iterator[zenoh.Session]:
    s = zenoh.open(config)
    try:
        yield s
    finally:
        s.close()


class Inbox:
    """Thread-safe record of (key, payload) received by a subscriber callback."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.samples: list[tuple[str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))
            self._cond.notify_all()

    def wait_for(
        self, predicate: Callable[[list[tuple[str, bytes]]], bool], timeout: float
    ) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.samples), timeout)

    def keys(self) -> set[str]:
        with self._cond:
            return {key for key, _ in self.samples}

    def has(self, key: str, payload: bytes) -> bool:
        with self._cond:
            return (key, payload) in self.samples


@contextmanager
def subscribed(s: zenoh.Session, key_expr: str) -> Iterator[Inbox]:
    inbox = Inbox()
    sub = s.declare_subscriber(key_expr, inbox)
    try:
        yield inbox
    finally:
        sub.undeclare()


def sync(publisher: zenoh.Session, key: str, inbox: Inbox, tag: str) -> None:
    """Put probes on an allowed ``key`` until ``inbox`` got one: the route is then up."""
    deadline = time.monotonic() + TIMEOUT
    n = 0
    while time.monotonic() < deadline:
        payload = f"probe-{tag}-{n}".encode()
        publisher.put(key, payload)
        if inbox.wait_for(lambda samples, p=payload: (key, p) in samples, 0.1):
            return
        n += 1
    pytest.fail(f"no message on {key} reached the subscriber within {TIMEOUT} s")


def assert_denied_then_allowed(
    publisher: zenoh.Session,
    inbox: Inbox,
    denied_key: str,
    allowed_key: str,
    tag: str,
    quiet: bool = True,
) -> None:
    """``denied_key`` is dropped; ``allowed_key`` put after it, on the same session, arrives.
    quiet=False: the caller waits the QUIET time itself (once for many cases)."""
    forged = f"forged-{tag}".encode()
    after = f"after-{tag}".encode()
    publisher.put(denied_key, forged)
    publisher.put(allowed_key, after)
    assert inbox.wait_for(lambda s: (allowed_key, after) in s, TIMEOUT), (
        f"the allowed put on {allowed_key} did not arrive"
    )
    # Same session, same link, same router, same priority: the forged put, had it been
    # forwarded, would have arrived first. Nothing may show up later either.
    assert not inbox.has(denied_key, forged), f"{denied_key} was forwarded"
    if quiet:
        assert not inbox.wait_for(lambda s: (denied_key, forged) in s, QUIET), (
            f"{denied_key} was forwarded"
        )


# --------------------------------------------------------------------------- fixtures


def make_certs(out: Path, *robot_ids: int) -> Path:
    """The fleet's certificates, the ROS 2 drivers' (ros2-<id>) too."""
    subprocess.run(
        ["bash", str(MAKE_CERTS), str(out), "localhost", *map(str, robot_ids)],
        check=True,
        capture_output=True,
        timeout=60,
        env={**os.environ, "ROS2": "1"},
    )
    return out


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_certs(tmp_path_factory.mktemp("fleet-tls"), *ROBOT_IDS)


@pytest.fixture(scope="module")
def rogue_certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another CA, issuing certificates with the very same names (CN=world, CN=robot-1)."""
    return make_certs(tmp_path_factory.mktemp("rogue-tls"), 1)


@contextmanager
def running_router(config_file: Path, log: Path) -> Iterator[subprocess.Popen[str]]:
    with log.open("w") as stderr:
        proc = subprocess.Popen(
            [sys.executable, "-c", ROUTER_SCRIPT, str(config_file)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
        )
        try:
            lines: queue.Queue[str] = queue.Queue()
            reader = threading.Thread(target=lambda: lines.put(proc.stdout.readline()), daemon=True)
            reader.start()
            try:
                line = lines.get(timeout=TIMEOUT)
            except queue.Empty:
                line = ""
            if not line.startswith("READY"):
                proc.kill()
                proc.wait(timeout=5)
                pytest.fail(f"router did not start: {log.read_text()}")
            yield proc
        finally:
            if proc.poll() is None:
                proc.stdin.close()
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=5)


def router_config_file(certs: Path, endpoint: str, out: Path, *, acl: bool = True) -> Path:
    """The shipped router-tls.json5 with this test's certificates and port."""
    config = zenoh.Config.from_file(ROUTER_TLS)
    if not acl:
        config.insert_json5("access_control/enabled", "false")
    config.insert_json5("listen/endpoints", _json([endpoint]))
    config.insert_json5("transport/link/tls/root_ca_certificate", _json(str(certs / "ca.crt")))
    config.insert_json5("transport/link/tls/listen_certificate", _json(str(certs / "router.crt")))
    config.insert_json5("transport/link/tls/listen_private_key", _json(str(certs / "router.key")))
    out.write_text(str(config))
    return out


@pytest.fixture(scope="module")
def fleet(certs: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    work = tmp_path_factory.mktemp("router")
    endpoint = f"tls/127.0.0.1:{pick_free_port()}"
    config_file = router_config_file(certs, endpoint, work / "router.json")
    with running_router(config_file, work / "router.log"):
        yield Fleet(certs=certs, endpoint=endpoint)


# ------------------------------------------------------------------------------ tests


def test_shipped_router_config_is_make_acl_output() -> None:
    """router-tls.json5 is what make_acl.py writes for fleet 'paper' with robots 0..3 and
    their ROS 2 bodies in domain 0."""
    generated = subprocess.run(
        [sys.executable, str(MAKE_ACL), FLEET, str(len(ROBOT_IDS)), "--ros2-domain", "0"],
        check=True,
        capture_output=True,
        text=True,
        timeout=30,
    ).stdout
    assert ROUTER_TLS.read_text() == generated


def test_acl_table() -> None:
    """The generated access control says what the issue asks, and zenoh accepts it."""
    config = zenoh.Config.from_file(ROUTER_TLS)
    acl = json.loads(config.get_json("access_control"))
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"
    tls = json.loads(config.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True
    assert {"root_ca_certificate", "listen_certificate", "listen_private_key"} <= {
        k for k, v in tls.items() if v
    }
    assert json.loads(config.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    puts: dict[str, set[str]] = {}
    for policy in acl["policies"]:
        for subject in policy["subjects"]:
            names = subjects[subject].get("cert_common_names") or ["*"]
            for rule_id in policy["rules"]:
                rule = rules[rule_id]
                if "put" in rule["messages"] and "ingress" in rule["flows"]:
                    for name in names:
                        puts.setdefault(name, set()).update(rule["key_exprs"])
    expected = {
        "world": {f"{ROOT}/robot/*/sense", f"{ROOT}/world/*", f"{ROOT}/run/start", "0/**",
                  "@ros2_lv/0/**", "0/**/cmd_vel/**"},  # the last one denied
        "operator": {f"{ROOT}/control/*", f"{ROOT}/run/start"},
    }
    for k in ROBOT_IDS:
        own = {f"0/robot{k}/**", f"@ros2_lv/0/*/*/*/*/*/%robot{k}/**"}
        expected[f"robot-{k}"] = {f"{ROOT}/robot/{k}/{leaf}"
                                  for leaf in ("state/**", "cmd", "links")} | own | {"0/tf/**"}
        expected[f"ros2-{k}"] = own | {f"0/robot{k}/cmd_vel/**"}  # the last one denied
    assert puts == expected  # in particular: no "*" (anyone) and no "recorder" may put
    denied = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["permission"] == "deny"}
    assert denied == {"ros2-world-no-cmd": ["0/**/cmd_vel/**"]} | {
        f"ros2-{k}-no-cmd": [f"0/robot{k}/cmd_vel/**"] for k in ROBOT_IDS}


@needs_openssl
def test_certificates_names_and_usages(certs: Path) -> None:
    def text(name: str) -> str:
        return subprocess.run(
            ["openssl", "x509", "-in", str(certs / f"{name}.crt"), "-noout", "-text"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout

    for name in ("router", "world", "recorder", "operator", *(f"robot-{k}" for k in ROBOT_IDS)):
        subprocess.run(
            ["openssl", "verify", "-CAfile", str(certs / "ca.crt"), str(certs / f"{name}.crt")],
            check=True,
            capture_output=True,
        )
        body = text(name)
        assert f"CN = {name}" in body or f"CN={name}" in body
        assert "TLS Web Client Authentication" in body
    router = text("router")
    assert "DNS:localhost" in router and "IP Address:127.0.0.1" in router
    assert "TLS Web Server Authentication" in router
    assert (os.stat(certs / "robot-1.key").st_mode & 0o077) == 0  # private keys: owner only


@needs_openssl
def test_unauthenticated_sessions_cannot_connect(fleet: Fleet, rogue_certs: Path) -> None:
    intruders = {
        "no client certificate": client_config(fleet, None),
        "CN=world from another CA": client_config(fleet, "world", cert_dir=rogue_certs),
        "CN=robot-1 from another CA": client_config(fleet, "robot-1", cert_dir=rogue_certs),
    }
    opened: list[str] = []
    with (
        session(client_config(fleet, "recorder")) as recorder,
        subscribed(recorder, f"{ROOT}/**") as inbox,
    ):
        for what, config in intruders.items():
            try:
                intruder = zenoh.open(config)
            except zenoh.ZError:
                continue  # refused: the router demands a certificate of the fleet CA
            try:
                opened.append(what)
                intruder.put(f"{ROOT}/world/truth", f"intruder {what}".encode())
            finally:
                intruder.close()
        # Positive control: with valid certificates, messages do flow through this router.
        with session(client_config(fleet, "world")) as world:
            sync(world, f"{ROOT}/world/truth", inbox, "intruders")
        assert not inbox.wait_for(lambda s: any(p.startswith(b"intruder") for _, p in s), QUIET)
    assert opened == [], f"sessions opened without a valid certificate: {opened}"


@needs_openssl
def test_client_refuses_router_of_another_ca(fleet: Fleet, rogue_certs: Path) -> None:
    """Mutual: with a valid client certificate but trusting only another CA, a client
    does not accept the fleet's router."""
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config(fleet, "robot-1", ca=rogue_certs / "ca.crt")).close()


@needs_openssl
def test_robot_cannot_publish_another_robots_command(fleet: Fleet) -> None:
    with (
        session(client_config(fleet, "world")) as world,
        subscribed(world, f"{ROOT}/robot/*/cmd") as inbox,
        session(client_config(fleet, "robot-1")) as robot1,
    ):
        sync(robot1, f"{ROOT}/robot/1/cmd", inbox, "r1")  # robot-1 may put its own cmd
        assert_denied_then_allowed(
            robot1, inbox, f"{ROOT}/robot/2/cmd", f"{ROOT}/robot/1/cmd", "r1-cmd2"
        )


@needs_openssl
def test_the_router_acl_is_what_stops_the_forgery(certs: Path, tmp_path: Path) -> None:
    """Negative control: the same clients through the same router with access_control
    disabled do deliver the forged command. The clients carry no ACL of their own: in
    zenoh 1.10.2 the router's interceptors filter its clients' ingress puts."""
    endpoint = f"tls/127.0.0.1:{pick_free_port()}"
    config_file = router_config_file(certs, endpoint, tmp_path / "router.json", acl=False)
    with running_router(config_file, tmp_path / "router.log"):
        fleet = Fleet(certs=certs, endpoint=endpoint)
        world_config = client_config(fleet, "world")
        assert json.loads(world_config.get_json("access_control/enabled")) is False
        with (
            session(world_config) as world,
            subscribed(world, f"{ROOT}/robot/*/cmd") as inbox,
            session(client_config(fleet, "robot-1")) as robot1,
        ):
            sync(robot1, f"{ROOT}/robot/1/cmd", inbox, "noacl")
            robot1.put(f"{ROOT}/robot/2/cmd", b"forged-noacl")
            assert inbox.wait_for(lambda s: (f"{ROOT}/robot/2/cmd", b"forged-noacl") in s, TIMEOUT)


def leaf_key(key: str) -> str:
    """A state key without its cell: zf/<fleet>/robot/<k>/state."""
    return key.rsplit("/", 2)[0] if "/state/" in key else key


# (certificate, key it must not put, key it may put) — the rest of the role table.
ROLE_CASES = [
    ("robot-1", f"{ROOT}/robot/2/state/0/0", f"{ROOT}/robot/1/state/0/0"),
    ("robot-1", f"{ROOT}/robot/1/sense", f"{ROOT}/robot/1/links"),
    ("robot-1", f"{ROOT}/world/truth", f"{ROOT}/robot/1/state/-3/7"),
    ("robot-1", f"{ROOT}/world/events", f"{ROOT}/robot/1/state/0/-1"),
    ("robot-1", f"{ROOT}/control/impair", f"{ROOT}/robot/1/state/2/2"),
    ("robot-2", f"{ROOT}/robot/1/links", f"{ROOT}/robot/2/links"),
    ("world", f"{ROOT}/robot/1/cmd", f"{ROOT}/robot/3/sense"),
    ("world", f"{ROOT}/robot/2/state/0/0", f"{ROOT}/world/obstacles"),
    ("operator", f"{ROOT}/world/events", f"{ROOT}/control/impair"),
]


@needs_openssl
def test_role_table(fleet: Fleet) -> None:
    with (
        session(client_config(fleet, "recorder")) as recorder,
        subscribed(recorder, f"{ROOT}/**") as inbox,
        ExitStack() as stack,
    ):
        sessions = {
            cert: stack.enter_context(session(client_config(fleet, cert)))
            for cert in dict.fromkeys(cert for cert, _, _ in ROLE_CASES)
        }
        for i, (cert, denied, allowed) in enumerate(ROLE_CASES):
            sync(sessions[cert], allowed, inbox, f"role{i}")
            assert_denied_then_allowed(
                sessions[cert], inbox, denied, allowed, f"role{i}", quiet=False
            )
        # the sessions still open: one quiet time for every forged put
        forged = {(denied, f"forged-role{i}".encode())
                  for i, (_, denied, _) in enumerate(ROLE_CASES)}
        assert not inbox.wait_for(lambda s: bool(forged & set(s)), QUIET), (
            "a forgery was forwarded"
        )


# (certificate, key it must not put, key it may put): ROS 2 bodies in domain 0
TWIST = "geometry_msgs::msg::dds_::TwistStamped_/RIHS01_x"
ODOM = "nav_msgs::msg::dds_::Odometry_/RIHS01_y"
ROS2_CASES = [
    ("robot-1", f"0/robot2/cmd_vel/{TWIST}", f"0/robot1/cmd_vel/{TWIST}"),
    ("robot-1", f"0/robot2/odom/{ODOM}", "0/tf/tf2_msgs::msg::dds_::TFMessage_/RIHS01_z"),
    ("ros2-1", f"0/robot1/cmd_vel/{TWIST}", f"0/robot1/odom/{ODOM}"),
    ("ros2-1", f"0/robot3/odom/{ODOM}", f"0/robot1/scan/{ODOM}"),
    ("recorder", f"0/robot1/odom/{ODOM}", None),
    ("world", f"0/robot1/cmd_vel/{TWIST}", f"0/robot3/odom/{ODOM}"),
]


@needs_openssl
def test_ros2_role_table(fleet: Fleet) -> None:
    """A robot commands its own ROS 2 body only; its driver (ros2-k) publishes its
    odometry and scan but may not command it; the stand-in world drives every body."""
    with (
        session(client_config(fleet, "operator")) as watcher,
        subscribed(watcher, "0/**") as inbox,
        ExitStack() as stack,
    ):
        sessions = {cert: stack.enter_context(session(client_config(fleet, cert)))
                    for cert in dict.fromkeys(cert for cert, _, _ in ROS2_CASES)}
        for i, (cert, denied, allowed) in enumerate(ROS2_CASES):
            if allowed is None:
                sessions[cert].put(denied, f"forged-ros2-{i}".encode())
                continue
            sync(sessions[cert], allowed, inbox, f"ros2-{i}")
            assert_denied_then_allowed(sessions[cert], inbox, denied, allowed, f"ros2-{i}",
                                       quiet=False)
        forged = {(denied, f"forged-ros2-{i}".encode())
                  for i, (_, denied, _) in enumerate(ROS2_CASES)}
        assert not inbox.wait_for(lambda s: bool(forged & set(s)), QUIET), (
            "a forgery was forwarded"
        )


@needs_openssl
def test_recorder_may_only_subscribe(fleet: Fleet) -> None:
    with (
        session(client_config(fleet, "robot-3")) as robot3,
        subscribed(robot3, f"{ROOT}/**") as inbox,
        session(client_config(fleet, "recorder")) as recorder,
        session(client_config(fleet, "world")) as world,
    ):
        sync(world, f"{ROOT}/world/events", inbox, "rec")
        recorder.put(f"{ROOT}/world/events", b"from-recorder")
        recorder.put(f"{ROOT}/robot/3/cmd", b"from-recorder")
        # Two sessions: no ordering between them, so wait for a later world message and
        # then some quiet time.
        world.put(f"{ROOT}/world/events", b"marker")
        assert inbox.wait_for(lambda s: (f"{ROOT}/world/events", b"marker") in s, TIMEOUT)
        assert not inbox.wait_for(lambda s: any(p == b"from-recorder" for _, p in s), QUIET)


@needs_openssl
def test_liveliness_through_the_router(fleet: Fleet) -> None:
    """Everyone may declare liveliness tokens under alive/, and see the others'."""
    alive = threading.Event()
    seen: list[str] = []

    def on_token(sample: zenoh.Sample) -> None:
        seen.append(str(sample.key_expr))
        if sample.kind == zenoh.SampleKind.PUT:
            alive.set()

    with (
        session(client_config(fleet, "world")) as world,
        session(client_config(fleet, "robot-3")) as robot3,
    ):
        # history=True: also report tokens that reached the router before this subscriber
        # did (without it, declaring right before the token races).
        sub = world.liveliness().declare_subscriber(f"{ROOT}/alive/**", on_token, history=True)
        try:
            token = robot3.liveliness().declare_token(f"{ROOT}/alive/robot/3")
            try:
                assert alive.wait(TIMEOUT), "robot-3's liveliness token did not reach the world"
                # A get is answered from the router's token table, which a loaded machine may
                # fill after the subscriber's notice (CI saw one empty reply): ask until the
                # token is there or TIMEOUT has passed.
                keys: set[str] = set()
                deadline = time.monotonic() + TIMEOUT
                while f"{ROOT}/alive/robot/3" not in keys and time.monotonic() < deadline:
                    replies = world.liveliness().get(f"{ROOT}/alive/**", timeout=TIMEOUT / 4)
                    keys = {str(r.ok.key_expr) for r in replies if r.ok is not None}
                assert f"{ROOT}/alive/robot/3" in keys
            finally:
                token.undeclare()
        finally:
            sub.undeclare()
    assert seen[0] == f"{ROOT}/alive/robot/3"


# ------------------------------------------------------------- the system, end to end


def _system_available() -> bool:
    """zformation's CLI and its world/robot processes exist (zformation/nodes/)."""
    try:
        from zformation.cli import build_parser  # noqa: F401
    except ImportError:
        return False
    return all(
        importlib.util.find_spec(f"zformation.nodes.{name}") is not None
        for name in ("world", "robot")
    )


SYSTEM_CONFIG = REPO / "configs" / "paper_fig5.toml"


def _answering(requests, stop: threading.Event) -> threading.Thread:
    """Acknowledge `requests` every 20 ms until `stop`, as the recorder's loop does."""
    def loop() -> None:
        while not stop.wait(0.02):
            requests.acknowledge()

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    return thread


def test_leaving_nodes_sync_with_the_recorder_only(fleet: Fleet) -> None:
    """Any node may ask the recorder's `recorder/sync`; only the recorder may answer it."""
    from zformation.net.zenoh_session import Bus

    key = f"{ROOT}/recorder/sync"
    stop = threading.Event()
    with (
        Bus(client_config(fleet, "recorder")) as recorder,
        Bus(client_config(fleet, "robot-2")) as robot2,
        Bus(client_config(fleet, "world")) as world,
    ):
        thread = _answering(recorder.serve(key), stop)
        try:
            assert robot2.ask(key, TIMEOUT)
            assert world.ask(key, TIMEOUT)
        finally:
            stop.set()
            thread.join()
    stop.clear()
    with (
        Bus(client_config(fleet, "robot-1")) as impostor,
        Bus(client_config(fleet, "world")) as world,
    ):
        thread = _answering(impostor.serve(key), stop)  # a robot posing as the recorder
        try:
            assert not world.ask(key, 2.0)
        finally:
            stop.set()
            thread.join()


@needs_openssl
@pytest.mark.skipif(
    not (_system_available() and SYSTEM_CONFIG.exists()),
    reason="needs zformation.cli, zformation.nodes.{world,robot} and configs/paper_fig5.toml",
)
def test_system_runs_over_tls(certs: Path, tmp_path: Path) -> None:
    """zformation router, world and robots 0..3 over mutual TLS + ACL: their traffic flows.

    The processes use the shipped configs with only the certificate paths changed, as a
    deployment would; a recorder-certificate session watches.
    """
    endpoint = f"tls/127.0.0.1:{pick_free_port()}"
    fleet = Fleet(certs=certs, endpoint=endpoint)
    router_file = router_config_file(certs, endpoint, tmp_path / "router.json")

    def node_config(cert: str) -> Path:
        config = client_config(fleet, cert)
        config.insert_json5("connect/timeout_ms", "20000")  # processes start in any order
        path = tmp_path / f"{cert}.json"
        path.write_text(str(config))
        return path

    zf = [sys.executable, "-m", "zformation"]
    net = ["--mode", "client", "--connect", endpoint]
    commands = {
        "router": [*zf, "router", "--listen", endpoint, "--zenoh-config", str(router_file)],
        "world": [
            *zf,
            "world",
            str(SYSTEM_CONFIG),
            "--clock",
            "realtime",
            "--zenoh-config",
            str(node_config("world")),
            *net,
        ],
    }
    for k in ROBOT_IDS:
        commands[f"robot-{k}"] = [
            *zf, "robot", str(SYSTEM_CONFIG), "--id", str(k),
            "--zenoh-config", str(node_config(f"robot-{k}")), *net,
        ]  # fmt: skip
    wanted = {f"{ROOT}/robot/{k}/{leaf}" for k in ROBOT_IDS for leaf in ("sense", "state", "cmd")}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs = {name: (tmp_path / f"{name}.log").open("wb") for name in commands}
    try:
        for name, command in commands.items():
            procs[name] = subprocess.Popen(
                command, cwd=REPO, stdout=logs[name], stderr=subprocess.STDOUT
            )
        watcher_config = client_config(fleet, "recorder")
        watcher_config.insert_json5("connect/timeout_ms", "20000")
        with session(watcher_config) as watcher, subscribed(watcher, f"{ROOT}/**") as inbox:
            deadline = time.monotonic() + 20.0
            ok = exited = False
            while not (ok or exited) and time.monotonic() < deadline:
                ok = inbox.wait_for(lambda s: wanted <= {leaf_key(key) for key, _ in s}, 0.25)
                exited = any(p.poll() is not None for p in procs.values())
            got = {leaf_key(key) for key in inbox.keys()}  # noqa: SIM118 (a method of Inbox)
        if not ok:
            for log in logs.values():
                log.flush()
            early = {
                name: (proc.returncode, (tmp_path / f"{name}.log").read_text()[-600:])
                for name, proc in procs.items()
                if proc.poll() is not None
            }
            pytest.fail(f"missing keys {sorted(wanted - got)}; exited early: {early}")
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        killed = []
        for name, proc in procs.items():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
                killed.append(name)
        for log in logs.values():
            log.close()
    # every process ran until told to stop, then stopped cleanly on SIGTERM
    assert not killed, f"did not stop on SIGTERM: {killed}"
    codes = {name: proc.returncode for name, proc in procs.items()}
    assert set(codes.values()) == {0}, codes

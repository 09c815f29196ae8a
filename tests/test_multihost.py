"""Robots on separate hosts (issue 3): network namespaces joined by a bridge.

As root, the test builds a small private network that exists only for its own duration:

* a "switch" namespace holding a Linux bridge ``br0``;
* host namespaces ``zfh0`` (router, world and recorder), ``zfh1`` (robots 0 and 1) and
  ``zfh2`` (robots 2 and 3), each joined to the bridge by a veth pair whose host end is
  ``eth0`` with an address 10.200.<random>.<k+1>/24, loopback up;

then runs the real command line in them with ``ip netns exec``: a Zenoh router, the world
and the recorder as clients of the router, and the robots as peers that connect to the
router and listen on their host's bridge address, so that they exchange states peer to
peer across hosts. The lockstep run must complete and its recorded truth must match the
batch simulation at every tick.

Every namespace is named after this process's id and removed in teardown whatever
happens (the veth pairs and the bridge go with them); every child process is killed
before. The only addresses used are loopback and 10.200.x.y inside those namespaces.
It skips cleanly when not root, without ``ip``/``ss``, or when namespaces cannot be made.

Without ``--listen`` a robot peer listens on the default tcp/127.0.0.1:0 only, so peers on
other hosts cannot reach it and every state is relayed by the router: the run still
completes, but the direct-link assertion below fails.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from zformation.runlog import read_run_log

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "paper_fig5.toml"
DURATION = 10.0  # s simulated
TICKS = 201  # 10 s at 20 Hz: ticks 0..200 (the last truth is the end state)
TOLERANCE = 1e-6  # m, on x and y at every tick
RUN_DEADLINE = 120.0  # s for the whole distributed run
START_DEADLINE = 20.0  # s for a process to print its "up" line
STOP_DEADLINE = 5.0  # s for a process to exit after SIGTERM before SIGKILL
ROUTER_PORT = 7447
# Robot K listens on ROBOT_PORT + K of its host's address: check_endpoint rejects port 0,
# so `--listen tcp/ADDR:0` (any free port) is refused with exit status 2.
ROBOT_PORT = 7450
PLACEMENT = {1: (0, 1), 2: (2, 3)}  # host index -> robot ids
OVERRIDES = (f"scenario.duration={DURATION:g}", "network.world_listen=[]")

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]  # a deployment, like containers


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30,
                          check=check)


def _why_no_netns() -> str | None:
    """None if network namespaces can be made here, else the reason to skip."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "needs root to create network namespaces"
    if shutil.which("ip") is None or shutil.which("ss") is None:
        return "needs the `ip` and `ss` commands (iproute2)"
    probe = f"zfprobe{os.getpid()}"
    try:
        made = _ip("netns", "add", probe, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"`ip netns add` failed: {exc}"
    if made.returncode != 0:
        return f"cannot create a network namespace: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


@dataclass
class Net:
    """The namespaces of one test: hosts[k] has address addr[k] on the bridge."""

    switch: str
    hosts: list[str]
    addr: list[str]
    created: list[str] = field(default_factory=list)


def _teardown_net(net: Net) -> None:
    for ns in reversed(net.created):
        _ip("netns", "del", ns, check=False)
    left = set(net.created) & set(_ip("netns", "list", check=False).stdout.split())
    assert not left, f"network namespaces left behind: {sorted(left)}"


@pytest.fixture
def net() -> Iterator[Net]:
    reason = _why_no_netns()
    if reason:
        pytest.skip(reason)
    tag = f"{os.getpid()}-{random.randrange(16**4):04x}"
    subnet = f"10.200.{random.randrange(1, 255)}"
    n_hosts = 1 + len(PLACEMENT)
    net = Net(switch=f"zfsw-{tag}", hosts=[f"zfh{k}-{tag}" for k in range(n_hosts)],
              addr=[f"{subnet}.{k + 1}" for k in range(n_hosts)])
    try:
        try:
            for ns in (net.switch, *net.hosts):
                _ip("netns", "add", ns)
                net.created.append(ns)
            sw = net.switch
            _ip("-n", sw, "link", "set", "lo", "up")
            _ip("-n", sw, "link", "add", "br0", "type", "bridge")
            _ip("-n", sw, "link", "set", "br0", "up")
            for k, (host, addr) in enumerate(zip(net.hosts, net.addr, strict=True)):
                # both ends are born inside namespaces: nothing touches the root namespace
                _ip("-n", sw, "link", "add", f"vh{k}", "type", "veth",
                    "peer", "name", "eth0", "netns", host)
                _ip("-n", sw, "link", "set", f"vh{k}", "master", "br0", "up")
                _ip("-n", host, "link", "set", "lo", "up")
                _ip("-n", host, "addr", "add", f"{addr}/24", "dev", "eth0")
                _ip("-n", host, "link", "set", "eth0", "up")
        except subprocess.CalledProcessError as exc:
            pytest.skip(f"cannot build the bridged namespaces ({' '.join(exc.cmd)}): "
                        f"{exc.stderr.strip()}")
        yield net
    finally:
        _teardown_net(net)


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log: Path

    def output(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def event(self, name: str) -> dict | None:
        """Its first status event `name` (``--json`` lines in the output), if any yet."""
        for line in self.output().splitlines():
            if line.startswith("{") and line.endswith("}"):
                event = json.loads(line)
                if event["event"] == name:
                    return event
        return None


class Fleet:
    """Child processes inside namespaces; their output goes to one log file each."""

    def __init__(self, logdir: Path):
        self.logdir = logdir
        self.procs: list[Proc] = []

    def start(self, name: str, ns: str, *args: str) -> Proc:
        log = self.logdir / f"{re.sub(r'[^A-Za-z0-9_.-]', '_', name)}.log"
        cmd = ["ip", "netns", "exec", ns, sys.executable, "-m", "zformation", *args]
        with open(log, "wb") as out:
            popen = subprocess.Popen(cmd, cwd=REPO, stdin=subprocess.DEVNULL, stdout=out,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        proc = Proc(name, popen, log)
        self.procs.append(proc)
        return proc

    def wait_event(self, proc: Proc, name: str, deadline: float) -> dict:
        """Poll the process's output for its status event `name` until the deadline."""
        while time.monotonic() < deadline:
            event = proc.event(name)
            if event is not None:
                return event
            if proc.popen.poll() is not None:
                pytest.fail(f"{proc.name} exited ({proc.popen.returncode}) before "
                            f"its {name!r} event:\n{self.dump()}")
            time.sleep(0.05)
        pytest.fail(f"{proc.name} sent no {name!r} event in time:\n{self.dump()}")

    def wait_exit(self, proc: Proc, deadline: float) -> int:
        try:
            return proc.popen.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pytest.fail(f"{proc.name} did not exit in time:\n{self.dump()}")

    def dump(self) -> str:
        return "\n".join(f"--- {p.name} (status {p.popen.poll()}) ---\n{p.output()[-3000:]}"
                         for p in self.procs)

    def kill_all(self) -> None:
        for proc in self.procs:
            if proc.popen.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.popen.pid, signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.popen.wait(STOP_DEADLINE)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.popen.pid, signal.SIGKILL)
                proc.popen.wait()


@pytest.fixture
def fleet(net: Net, tmp_path: Path) -> Iterator[Fleet]:
    """Depends on `net`, so every child is gone before the namespaces are removed."""
    logs = tmp_path / "logs"
    logs.mkdir()
    fleet = Fleet(logs)
    try:
        yield fleet
    finally:
        fleet.kill_all()


def _established(ns: str) -> list[tuple[str, str]]:
    """(local, peer) address:port of the namespace's established TCP connections."""
    out = _ip("netns", "exec", ns, "ss", "-Htn", "state", "established", check=False).stdout
    pairs = []
    for line in out.splitlines():
        cols = line.split()
        if len(cols) >= 4:
            pairs.append((cols[-2], cols[-1]))
    return pairs


def _sets(*extra: str) -> list[str]:
    out = [str(CONFIG)]
    for item in (*OVERRIDES, *extra):
        out += ["--set", item]
    return out


def test_robots_on_separate_hosts_complete_the_scenario(net: Net, fleet: Fleet,
                                                        tmp_path: Path) -> None:
    started = time.monotonic()
    router_ep = f"tcp/{net.addr[0]}:{ROUTER_PORT}"
    client = ["--mode", "client", "--connect", router_ep]
    run_log = tmp_path / "run.mcap"

    router = fleet.start("router", net.hosts[0], "router", "--listen", router_ep, "--json")
    listening = fleet.wait_event(router, "listening", time.monotonic() + START_DEADLINE)
    assert listening["endpoints"] == [router_ep], listening

    world = fleet.start("world", net.hosts[0], "world", *_sets(), "--clock", "lockstep",
                        "--expect-recorder", "--json", *client)
    recorder = fleet.start("recorder", net.hosts[0], "record", *_sets(), "--out",
                           str(run_log), *client)
    robots = {}
    for host, ids in PLACEMENT.items():
        for rid in ids:
            robots[rid] = fleet.start(
                f"robot {rid}", net.hosts[host], "robot", *_sets(), "--id", str(rid),
                "--mode", "peer", "--connect", router_ep,
                "--listen", f"tcp/{net.addr[host]}:{ROBOT_PORT + rid}")

    # While the run goes on, look for a direct robot-to-robot TCP link between hosts 1
    # and 2 (robots' listeners are ROBOT_PORT + id; the router is on host 0).
    robot_ports = {str(ROBOT_PORT + rid) for rid in robots}
    cross_host_link: tuple[str, str] | None = None
    deadline = time.monotonic() + RUN_DEADLINE
    while world.popen.poll() is None and time.monotonic() < deadline:
        if cross_host_link is None:
            for local, peer in _established(net.hosts[1]):
                if (peer.rpartition(":")[0] == net.addr[2]
                        and (peer.rpartition(":")[2] in robot_ports
                             or local.rpartition(":")[2] in robot_ports)):
                    cross_host_link = (local, peer)
                    break
        with contextlib.suppress(subprocess.TimeoutExpired):
            world.popen.wait(0.2)

    assert fleet.wait_exit(world, deadline) == 0, fleet.dump()
    assert fleet.wait_exit(recorder, deadline) == 0, fleet.dump()
    for rid, proc in robots.items():
        assert fleet.wait_exit(proc, deadline) == 0, f"robot {rid}\n{fleet.dump()}"
    end = world.event("end")
    assert end is not None and end["completed"], fleet.dump()
    assert end["t"] == pytest.approx(DURATION) and end["rejected"] == {}, end
    assert cross_host_link is not None, (
        f"no direct TCP connection between the robots of {net.hosts[1]} and "
        f"{net.hosts[2]}: states went through the router only\n{fleet.dump()}")

    batch_log = tmp_path / "batch.mcap"
    subprocess.run([sys.executable, "-m", "zformation", "sim", str(CONFIG), "--out",
                    str(batch_log), "--set", f"scenario.duration={DURATION:g}"],
                   cwd=REPO, check=True, capture_output=True, timeout=120)

    run, batch = read_run_log(run_log), read_run_log(batch_log)
    assert not run.truncated
    assert run.ticks.tolist() == list(range(TICKS))
    assert batch.ticks.tolist() == list(range(TICKS))
    assert run.ids == batch.ids == (0, 1, 2, 3)
    assert np.isfinite(run.poses).all()
    error = np.abs(run.poses[:, :, :2] - batch.poses[:, :, :2])
    worst = np.unravel_index(np.argmax(error), error.shape)
    assert error.max() <= TOLERANCE, (
        f"distributed run departs from the batch run by {error.max():.3g} m at tick "
        f"{run.ticks[worst[0]]}, robot {run.ids[worst[1]]}")
    print(f"multi-host run: {time.monotonic() - started:.1f} s; cross-host robot link "
          f"{cross_host_link[0]} <-> {cross_host_link[1]}")

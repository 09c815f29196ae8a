"""`zformation launch`: the main job, as separate OS processes.

Starts a Zenoh router (the default routed star; with a peer mesh the world is the hub),
the world, waits for the listener, then the recorder (and with --view the live Foxglove
view, stopped first at the end) and one process per robot;
shows progress (simulated time, robots alive); stops everything cleanly at the end or
on Ctrl-C/SIGTERM (the recorder last, so that the file is finalised); then prints the
analysis summary and writes the figure.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from zformation.config import Config
from zformation.net import keys, members
from zformation.net.messages import Event, MessageError, Truth
from zformation.net.zenoh_session import Bus, NetOptions
from zformation.nodes import status
from zformation.nodes.common import Deadline, Inbox, open_bus, say
from zformation.nodes.run_authority import RunAuthority

STOP_TIMEOUT = 10.0  # s for a process to exit on its own before it is sent SIGTERM
RECORDER_TIMEOUT = 30.0  # s for the recorder, last, to write what is still queued for it


@dataclass
class Child:
    role: str
    process: subprocess.Popen

    @property
    def pid(self) -> int:
        return self.process.pid


def _endpoint_ready(endpoint: str, timeout: float) -> bool:
    """Wait until a tcp/tls endpoint accepts connections (other protocols: assume yes)."""
    proto, _, address = endpoint.partition("/")
    if proto not in ("tcp", "tls"):
        return True
    host, _, port = address.rpartition(":")
    deadline = Deadline(timeout)
    while not deadline.passed():
        with contextlib.suppress(OSError), socket.create_connection((host.strip("[]"),
                                                                     int(port)), 0.2):
            return True
        time.sleep(0.05)
    return False


class Launcher:
    def __init__(self, config: Config, config_args: list[str], options: NetOptions, out: Path,
                 clock: str, stop: threading.Event, view_port: int | None = None,
                 world: bool = True, ros2_domain: int | None = None):
        """`world` False (``--no-world``, ROS 2 bodies only): no world process; the
        launcher is the run's authority and ends the run after scenario.duration.
        `ros2_domain`: the recorder also records that ROS 2 domain (record --ros2-domain),
        beside those of the config's ROS 2 bodies, which it records anyway."""
        self.config, self.config_args, self.options = config, config_args, options
        self.out, self.clock, self.stop, self.view_port = out, clock, stop, view_port
        self.world = world
        self.ros2_domain = ros2_domain
        self.children: list[Child] = []
        self.inbox = Inbox()
        # the routed star's router admits only the fleet's members (zformation.net.members)
        self.secret = members.fleet_secret()
        if self.secret is None and self.routed():
            self.secret = secrets.token_hex(16)
        self.env = os.environ if self.secret is None else {**os.environ,
                                                           members.SECRET_ENV: self.secret}

    def _net_args(self) -> list[str]:
        args = []
        for e in self.options.connect:
            args += ["--connect", e]
        if self.options.mode:
            args += ["--mode", self.options.mode]
        if self.options.zenoh_config:
            args += ["--zenoh-config", self.options.zenoh_config]
        return args

    def spawn(self, role: str, args: list[str], config: bool = True) -> Child:
        cmd = [sys.executable, "-m", "zformation", *args,
               *((*self.config_args, *self._net_args()) if config else ())]
        if status.enabled() and role != "router":
            cmd.append("--json")  # the children's status lines join ours on stdout
        child = Child(role, subprocess.Popen(cmd, stdin=subprocess.DEVNULL, env=self.env,
                                             start_new_session=True))
        self.children.append(child)
        say("launch", f"started {role}: pid {child.pid}")
        status.emit("launch", "started", child=role, child_pid=child.pid)
        return child

    def routed(self) -> bool:
        """The one-machine default: a routed star, every process a client of a router of
        its own (cheaper than a peer mesh, and the fleet outlives its world); a peer mesh,
        a given Zenoh config file or given endpoints keep the world the hub."""
        network, options = self.config.network, self.options
        mode = options.mode or network.mode
        return (mode == "client" and not (options.connect or network.connect)
                and not (options.zenoh_config or network.zenoh_config))

    def run(self) -> int:
        """Start the fleet and follow it; every child is stopped at the end, also when
        starting or following fails (a failed launch leaves no process behind)."""
        try:
            return self._start_and_follow()
        except BaseException:
            self.stop.set()  # no run left to finish: stop every child at once
            raise
        finally:
            self.shutdown()

    def _start_and_follow(self) -> int:
        endpoint = (self.options.listen or self.config.network.world_listen)[0]
        world_args = ["world", "--clock", self.clock, "--expect-recorder"]
        if self.routed():
            self.spawn("router", ["router", *self.config_args, "--listen", endpoint],
                       config=False)
            if not _endpoint_ready(endpoint, 15.0):
                say("launch", f"the router does not listen on {endpoint}")
                return 1
            if members.fleet_secret() is None:
                say("launch", f"only this launch's processes may publish on "
                              f"{keys.fleet_prefix(self.config.scenario.name)}; to change its "
                              f"links from another shell (zformation impair), export "
                              f"{members.SECRET_ENV} in both before launching")
            world_args += ["--connect", endpoint]
        else:
            for e in self.options.listen:
                world_args += ["--listen", e]
        world = self.spawn("world", world_args) if self.world else None
        if world is not None and not _endpoint_ready(endpoint, 15.0):
            say("launch", f"the world does not listen on {endpoint}")
            return 1
        self.spawn("recorder", ["record", "--out", str(self.out),
                                *(() if self.ros2_domain is None
                                  else ("--ros2-domain", str(self.ros2_domain)))])
        if self.view_port is not None:
            self.spawn("view", ["view", "--port", str(self.view_port)])
        for rid in self.config.ids:
            self.spawn(f"robot {rid}", ["robot", "--id", str(rid), "--expect-recorder"])
        # a router busy with a large fleet's joins may take long to answer: wait as they do
        with open_bus(self.config, self.options, "launch", members.LAUNCH,
                      self.secret) as bus:
            fleet = self.config.scenario.name
            bus.subscribe(keys.world_key(fleet, "truth"), self.inbox.sample)
            bus.watch_liveliness(keys.alive_key(fleet, "robot", "*"), self.inbox.liveliness)
            if world is None:
                return self.conduct(bus)
            return self.supervise(world)

    def conduct(self, bus: Bus) -> int:
        """No world: be the run's authority. Once the robots and the recorder are up (or
        join_timeout has passed), fix the run's start and serve it, follow the run by the
        wall clock, then publish the "end" event the robots and the recorder end on."""
        fleet, config = self.config.scenario.name, self.config
        authority = RunAuthority(config, bus)
        bus.watch_liveliness(keys.alive_key(fleet, "recorder"), self.inbox.liveliness)
        bus.publisher(keys.world_key(fleet, "events"))
        alive: set[str] = set()
        joined = Deadline(config.runtime.join_timeout)
        want = {keys.alive_key(fleet, "robot", rid) for rid in config.ids}
        want.add(keys.alive_key(fleet, "recorder"))
        while not self.stop.is_set() and not joined.passed() and not want <= alive:
            item = self.inbox.get(0.1)
            if item is not None and item.alive is not None:
                (alive.add if item.alive else alive.discard)(item.key)
        if self.stop.is_set():
            return 130
        run = authority.begin()
        robots = sorted(rid for rid in config.ids if keys.alive_key(fleet, "robot", rid) in alive)
        say("launch", f"no world: the run of {config.scenario.duration:g} s starts with robots "
                      f"{robots}")
        events = keys.world_key(fleet, "events")
        bus.put(events, Event(0.0, "start", None, {"clock": "realtime", "robots": robots,
                                                   "t0": run.t0, "body": "ros2"}).encode())
        end = run.t0 + run.duration
        report = Deadline(0.0)
        while not self.stop.is_set() and time.time() < end:
            authority.answer()
            self.inbox.get(0.1)
            if report.passed():
                say("launch", f"t = {max(0.0, time.time() - run.t0):6.2f} / "
                              f"{run.duration:g} s")
                report = Deadline(5.0)
        t = max(0.0, min(time.time() - run.t0, run.duration))
        bus.put(events, Event(t, "end", None, {"completed": not self.stop.is_set()}).encode())
        return 130 if self.stop.is_set() else 0

    def supervise(self, world: Child) -> int:
        """Follow the run (a progress bar on a terminal, else a line every 5 s) until the
        world exits."""
        duration = self.config.scenario.duration
        with tqdm(total=duration, bar_format="{l_bar}{bar}| t = {n:.1f}/{total:g} s",
                  file=sys.stderr, disable=not sys.stderr.isatty()) as bar:
            return self._follow(world, bar)

    def _follow(self, world: Child, bar: tqdm) -> int:
        alive: set[str] = set()
        t_sim = 0.0
        report = Deadline(0.0)
        duration = self.config.scenario.duration
        n = len(self.config.ids)
        while world.process.poll() is None:
            if self.stop.is_set():
                bar.close()
                say("launch", "interrupted: stopping every process")
                return 130
            item = self.inbox.get(0.2)
            while item is not None:
                if item.alive is not None:
                    (alive.add if item.alive else alive.discard)(item.key)
                else:
                    with contextlib.suppress(MessageError):
                        t_sim = max(t_sim, Truth.decode(item.payload).t)
                item = self.inbox.get_nowait()
            if not bar.disable:
                bar.update(min(t_sim, duration) - bar.n)
                bar.set_description_str(f"robots alive {len(alive)}/{n}", refresh=False)
            elif report.passed():
                say("launch", f"t = {t_sim:6.2f} / {duration:g} s   robots alive "
                              f"{len(alive)}/{n}")
                report = Deadline(5.0)
        bar.close()
        if world.process.returncode != 0:
            say("launch", f"the world exited with status {world.process.returncode}")
            return 1
        return 0

    def shutdown(self) -> None:
        """Let robots and the recorder finish; then SIGTERM stragglers, the recorder last
        but for the router, which carries its messages."""
        for c in self.children:
            if c.role == "view" and c.process.poll() is None:
                _signal(c, signal.SIGTERM)  # it would serve on: nothing to wait for
        recorder = [c for c in self.children if c.role == "recorder"]
        router = [c for c in self.children if c.role == "router"]
        others = [c for c in self.children if c.role not in ("recorder", "router")]
        for group, patience in ((others, STOP_TIMEOUT), (recorder, RECORDER_TIMEOUT),
                                (router, 0.0)):
            if not self.stop.is_set():
                _wait_all(group, patience)
            for c in group:
                if c.process.poll() is None:
                    _signal(c, signal.SIGTERM)
            for c in _wait_all(group, STOP_TIMEOUT):
                say("launch", f"{c.role} (pid {c.pid}) does not stop: killing it")
                _signal(c, signal.SIGKILL)
                c.process.wait()


def _wait_all(children: list[Child], timeout: float) -> list[Child]:
    """Wait up to `timeout` for all of them together; return those still running."""
    deadline = Deadline(timeout)
    for c in children:
        with contextlib.suppress(subprocess.TimeoutExpired):
            c.process.wait(max(0.0, deadline.left()))
    return [c for c in children if c.process.poll() is None]


def _signal(child: Child, signum: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(child.pid, signum)

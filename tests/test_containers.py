"""deploy/ for real (issue 14): the image, the compose fleet and its TLS overlay in podman.

The image is built once from deploy/Dockerfile (tag ``zformation:latest``, the one
compose.yaml runs); each test brings up the shipped compose files under a project name of
its own, with only a generated overlay that shortens the run (``--set
scenario.duration=...`` on every command) and, over TLS, points the certificate mounts at
certificates that deploy/tls/make_certs.sh issued into a temporary directory. What is
shown:

* the compose fleet (router, recorder, world, robots 0-3: seven containers on a bridge
  network) runs to the end in real time, as shipped: the MCAP taken out of the `runs`
  volume has every robot and every tick, no collision, and nothing lost (recorder
  received = written = what the world and the robots say they sent);
* the same fleet in lockstep (the world's ``--clock`` changed by the overlay) computes the
  batch run of the same config at every tick (1e-6 m), so its final formation and goal are
  those of a ``zformation launch`` run (a lockstep launch is the batch run:
  tests/test_runtime.py); a real-time run's final poses depend on the machine's load
  (on a loaded machine, several tenths of a metre from another real-time run), so they
  are not compared;
* the same over mutual TLS with access control (compose.tls.yaml, in lockstep: a message
  the ACL wrongly denied would stall it or change the trajectory); then, against that
  fleet's router, a container whose certificate is of another CA, and one with none,
  cannot join, and robot 1's container cannot put robot 2's command: each refusal is read
  in the logs (the TLS alert, the router's ACL verdict), not inferred from a timeout;
* a robot container started alone with ``podman run``, as deploy/README.md tells a user
  on a second machine, joins a running fleet through the router's published port
  (compose.remote.yaml) and is counted by the world.

Everything a test creates (containers, pod, network, volume) is removed at teardown
whatever happens. Marked ``containers``: not in the quick suite (pyproject's addopts
deselect it); run with ``pytest -m containers`` after ../shared/containers/setup.sh (CI
does). Skipped where podman or podman-compose is missing or cannot run containers.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from fleet import FLEET, IDS, batch_log, events_of

from zformation.analysis.metrics import compute_metrics
from zformation.runlog import RunLog, read_run_log

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
COMPOSE = DEPLOY / "compose.yaml"
COMPOSE_TLS = DEPLOY / "compose.tls.yaml"
COMPOSE_REMOTE = DEPLOY / "compose.remote.yaml"
MAKE_CERTS = DEPLOY / "tls" / "make_certs.sh"
CLIENT_TLS = DEPLOY / "zenoh" / "client-tls.json5"
IMAGE = "zformation:latest"  # compose.yaml's image
BUILD_ENV = Path(os.environ.get("ZF_CONTAINERS_ENV", "/var/cache/zf-containers/env"))
CONTAINER_USER = "10001"  # the image's zformation user, who must read the keys

DURATION = 15.0  # s of real time per fleet run (the shipped config runs 60 s)
TICKS = int(DURATION * 20) + 1  # control.rate 20 Hz: ticks 0..300
TOLERANCE = 0.1  # m: the bound on final formation and goal
LOCKSTEP_TOLERANCE = 1e-6  # m at every tick: a lockstep run is the batch run
RUN_TIMEOUT = 120.0  # s for a fleet to finish its run
LOG_TIMEOUT = 30.0  # s for a container to print an expected line
# Zenoh's log in the router: warnings (refused TLS links) and each ACL verdict.
ROUTER_LOG = "warn,zenoh::net::routing::interceptor::access_control=trace"

pytestmark = [pytest.mark.containers, pytest.mark.timeout(300)]


# ------------------------------------------------------------------------------ podman


def _why_no_podman() -> str | None:
    if shutil.which("podman") is None:
        return "podman is not installed (../shared/containers/setup.sh installs it)"
    try:
        import podman_compose  # noqa: F401
    except ImportError:
        return "podman-compose is not installed: pip install -e '.[containers]'"
    try:
        info = subprocess.run(["podman", "info"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"podman cannot run: {exc}"
    if info.returncode != 0:
        lines = info.stderr.strip().splitlines() or ["(no message)"]
        return f"podman cannot run here: {lines[-1]}"
    return None


def podman(*args: str, timeout: float = 60.0, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run(["podman", *args], capture_output=True, text=True, timeout=timeout)
    if check and done.returncode != 0:
        raise AssertionError(f"podman {shlex.join(args)} exited {done.returncode}:\n"
                             f"{done.stdout[-2000:]}{done.stderr[-3000:]}")
    return done


def build_args() -> list[str]:
    """The extra `podman build` arguments setup.sh wrote (how pip in the build reaches the
    package registry); none on a machine without that file."""
    if not BUILD_ENV.is_file():
        return []
    script = f'source {shlex.quote(str(BUILD_ENV))}; printf "%s\\0" "${{ZF_BUILD_ARGS[@]}}"'
    out = subprocess.run(["bash", "-c", script], capture_output=True, text=True, check=True)
    return [a for a in out.stdout.split("\0") if a]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def chown_for_containers(directory: Path) -> None:
    """Certificates readable by the containers' user (keys stay mode 600), as README says."""
    for path in (directory, *directory.iterdir()):
        os.chown(path, int(CONTAINER_USER), -1)


def make_certs(out: Path, *robot_ids: int) -> Path:
    subprocess.run(["bash", str(MAKE_CERTS), str(out), "router", *map(str, robot_ids)],
                   check=True, capture_output=True, timeout=60)
    chown_for_containers(out)
    return out


@pytest.fixture(scope="module")
def image() -> str:
    """deploy/Dockerfile built once for the module (layers cached between runs)."""
    reason = _why_no_podman()
    if reason:
        pytest.skip(reason)
    before = podman("image", "inspect", "--format", "{{.Id}}", IMAGE, check=False).stdout.strip()
    done = podman("build", "--network", "host", *build_args(), "-f", str(DEPLOY / "Dockerfile"),
                  "-t", IMAGE, str(REPO), timeout=600, check=False)
    assert done.returncode == 0, (
        "podman build failed (no python:3.11-slim and no registry? run "
        f"../shared/containers/setup.sh):\n{done.stdout[-3000:]}{done.stderr[-3000:]}")
    after = podman("image", "inspect", "--format", "{{.Id}}", IMAGE).stdout.strip()
    if before and before != after:  # the image this build replaced: no run after run pile-up
        podman("rmi", before, check=False)
    return IMAGE


# ----------------------------------------------------------------------- compose fleet


def load_yaml(path: Path) -> dict:
    with path.open() as f:
        return yaml.safe_load(f)


def short_run(*files: Path, clock: str | None = None) -> dict[str, dict]:
    """Overlay: every service's command (as the files merge) plus --set scenario.duration,
    and the world's clock changed if asked."""
    commands: dict[str, list[str]] = {}
    for path in files:
        for name, service in load_yaml(path)["services"].items():
            if "command" in service:
                commands[name] = list(service["command"])
    if clock is not None:
        world = commands["world"]
        world[world.index("--clock") + 1] = clock
    return {name: {"command": [*cmd, "--set", f"scenario.duration={DURATION:g}"]}
            for name, cmd in commands.items() if cmd[0] != "router"}


def tls_mounts(certs: Path) -> dict[str, dict]:
    """Overlay: compose.tls.yaml's certificate mounts, from `certs` instead of
    deploy/tls/fleet (compose merges mounts by their container path)."""
    out = {}
    for name, service in load_yaml(COMPOSE_TLS)["services"].items():
        volumes = []
        for volume in service.get("volumes", []):
            source, target, *mode = volume.split(":")
            if source.startswith("./tls/fleet/"):
                volumes.append(":".join([str(certs / Path(source).name), target, *mode]))
        out[name] = {"volumes": volumes}
    return out


def merge(*overlays: dict[str, dict]) -> dict:
    services: dict[str, dict] = {}
    for overlay in overlays:
        for name, part in overlay.items():
            services.setdefault(name, {}).update(part)
    return {"services": services}


class Fleet:
    """One compose project (unique name) of the shipped files plus a generated overlay."""

    def __init__(self, workdir: Path, files: list[Path], overlay: dict,
                 env: dict[str, str] | None = None):
        self.project = f"zft{os.getpid()}{uuid.uuid4().hex[:6]}"
        self.workdir = workdir
        override = workdir / "override.yaml"
        override.write_text(yaml.safe_dump(overlay))
        self.files = [*files, override]
        self.env = {**os.environ, **(env or {})}
        self.network = f"{self.project}_zf"
        self.started: list[str] = []  # containers this test ran by hand

    def compose(self, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
        argv = [sys.executable, "-m", "podman_compose", "-p", self.project]
        for f in self.files:
            argv += ["-f", str(f)]
        done = subprocess.run([*argv, *args], capture_output=True, text=True, timeout=timeout,
                              env=self.env, cwd=self.workdir)
        assert done.returncode == 0, (f"podman-compose {shlex.join(args)} exited "
                                      f"{done.returncode}:\n{done.stderr[-3000:]}")
        return done

    def up(self, *services: str) -> None:
        self.compose("up", "-d", "--no-build", *(("--no-deps", *services) if services else ()))

    def container(self, service: str) -> str:
        names = podman("ps", "-a", "--format", "{{.Names}}",
                       "--filter", f"label=io.podman.compose.project={self.project}",
                       "--filter", f"label=com.docker.compose.service={service}").stdout.split()
        assert len(names) == 1, f"service {service}: containers {names}"
        return names[0]

    def run(self, name: str, *args: str, detach: bool = False,
            timeout: float = 120.0) -> subprocess.CompletedProcess:
        """`podman run` a container of this project (labelled so that teardown finds it)."""
        full = f"{self.project}_{name}"
        self.started.append(full)
        return podman("run", *(["-d"] if detach else []), "--name", full,
                      "--label", f"io.podman.compose.project={self.project}", *args,
                      timeout=timeout, check=detach)

    def logs(self, container: str) -> str:
        done = podman("logs", container, check=False)
        return done.stdout + done.stderr

    def wait_line(self, container: str, pattern: str, timeout: float = LOG_TIMEOUT) -> str:
        """The container's log once a line matches `pattern` (fails on exit or timeout)."""
        regex = re.compile(pattern, re.M)
        deadline = time.monotonic() + timeout
        while True:
            text = self.logs(container)
            if regex.search(text):
                return text
            running = podman("inspect", "-f", "{{.State.Running}}", container).stdout.strip()
            if running != "true" or time.monotonic() > deadline:
                raise AssertionError(f"{container}: no line matching {pattern!r} "
                                     f"({'exited' if running != 'true' else 'timed out'}):\n"
                                     + text[-3000:])
            time.sleep(0.25)

    def wait_exit(self, container: str, timeout: float = RUN_TIMEOUT) -> int:
        try:
            done = podman("wait", container, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{container} still runs after {timeout:g} s:\n"
                                 + self.logs(container)[-3000:]) from None
        return int(done.stdout.strip().splitlines()[-1])

    def exit_code(self, container: str) -> int:
        return int(podman("inspect", "-f", "{{.State.ExitCode}}", container).stdout.strip())

    def take(self, service: str, path: str, dest: Path) -> Path:
        podman("cp", f"{self.container(service)}:{path}", str(dest))
        return dest

    def down(self) -> None:
        """Everything of the project goes, whatever state it is in; then check."""
        label = f"label=io.podman.compose.project={self.project}"
        with contextlib.suppress(AssertionError, subprocess.TimeoutExpired):
            self.compose("down", "-v", "-t", "5", timeout=120)
        ids = podman("ps", "-aq", "--filter", label, check=False).stdout.split()
        if ids:
            podman("rm", "-f", "-t", "0", *ids, check=False)
        podman("pod", "rm", "-f", f"pod_{self.project}", check=False)
        podman("network", "rm", "-f", self.network, check=False)
        podman("volume", "rm", "-f", f"{self.project}_runs", check=False)
        left = {
            "containers": podman("ps", "-aq", "--filter", label, check=False).stdout.split(),
            "pods": podman("pod", "ps", "-q", "--filter", f"name=pod_{self.project}",
                           check=False).stdout.split(),
            "networks": [n for n in podman("network", "ls", "--format", "{{.Name}}",
                                           check=False).stdout.split()
                         if n.startswith(self.project)],
            "volumes": [v for v in podman("volume", "ls", "--format", "{{.Name}}",
                                          check=False).stdout.split()
                        if v.startswith(self.project)],
        }
        assert not any(left.values()), f"left behind by {self.project}: {left}"


@contextlib.contextmanager
def fleet_of(workdir: Path, files: list[Path], overlay: dict,
             env: dict[str, str] | None = None) -> Iterator[Fleet]:
    fleet = Fleet(workdir, files, overlay, env)
    try:
        yield fleet
    finally:
        fleet.down()


def finish(fleet: Fleet, out: Path) -> tuple[RunLog, str]:
    """Wait for the recorder (the last to leave), take the MCAP out of the `runs` volume;
    (the run log, every role's log)."""
    recorder = fleet.container("recorder")
    assert fleet.wait_exit(recorder) == 0, fleet.logs(recorder)[-3000:]
    services = ["world", "recorder", *(f"robot{i}" for i in IDS)]
    text = "\n".join(fleet.logs(fleet.container(s)) for s in services)
    for service in services:
        container = fleet.container(service)
        assert fleet.wait_exit(container, 30) == 0, fleet.logs(container)[-3000:]
    return read_run_log(fleet.take("recorder", "/data/paper_fig5.mcap", out)), text


def sent_counts(text: str) -> list[int]:
    return [int(n) for n in re.findall(r"\[(?:world|robot \d+) \d+\].*? sent (\d+) messages",
                                       text)]


def assert_complete_run(log: RunLog, text: str) -> None:
    """Every robot and tick there, the run completed, no collision, nothing lost."""
    assert not log.truncated
    assert log.ids == IDS
    np.testing.assert_array_equal(log.ticks, np.arange(TICKS))
    assert not np.isnan(log.poses).any(), "a tick lacks the truth of some robot"
    for rid in IDS:
        for leaf in ("sense", "cmd", "links"):
            assert log.raw.messages.get(f"zf/{FLEET}/robot/{rid}/{leaf}"), (rid, leaf)
        # states are published in the cell of the robot's offset point (README: Wire protocol)
        assert any(messages for topic, messages in log.raw.messages.items()
                   if topic.startswith(f"zf/{FLEET}/robot/{rid}/state/")), (rid, "state")
    ends = [e for e in events_of(log) if e.kind == "end"]
    assert len(ends) == 1 and ends[0].detail["completed"] is True, ends
    assert ends[0].detail["ticks"] == TICKS - 1
    assert not [e for e in events_of(log) if e.kind in ("collision", "left")]
    metrics = compute_metrics(log)
    assert metrics.collisions == 0
    assert metrics.robots == len(IDS)
    counts = log.raw.metadata["zformation.recorder"]
    sent = sent_counts(text)
    assert len(sent) == 1 + len(IDS), text[-3000:]  # the world and every robot said it
    assert int(counts["received"]) == int(counts["written"]) == sum(sent), (counts, sent)
    assert json.loads(counts["rejected"]) == {}


def assert_batch_run(log: RunLog, batch: RunLog) -> None:
    """The trajectory of the batch run at every tick, hence its final formation and goal.
    A lockstep run computes the batch run whatever the load (tests/test_runtime.py shows
    it of `zformation launch --clock lockstep`): the reference of the issue's 'launch run
    of the same config', exactly, where a real-time run depends on the machine's load."""
    np.testing.assert_array_equal(log.ticks, batch.ticks)
    gap = np.abs(log.poses[..., :2] - batch.poses[..., :2])
    worst = np.unravel_index(np.argmax(gap), gap.shape)
    assert gap.max() <= LOCKSTEP_TOLERANCE, (
        f"differs from batch by {gap.max():.3g} m at tick {log.ticks[worst[0]]}, "
        f"robot {log.ids[worst[1]]}")
    run, ref = compute_metrics(log), compute_metrics(batch)
    for pair, d in ref.final_distances.items():
        assert abs(run.final_distances[pair] - d) <= TOLERANCE, (pair, run.final_distances, d)
    assert abs(run.barycenter_error - ref.barycenter_error) <= TOLERANCE


@pytest.fixture(scope="module")
def batch_run(tmp_path_factory: pytest.TempPathFactory) -> RunLog:
    """`zformation sim` of the same config and duration."""
    return batch_log(tmp_path_factory.mktemp("batch"),
                     ["--set", f"scenario.duration={DURATION:g}"])


# ------------------------------------------------------------------------------- tests


def test_compose_fleet_runs_in_real_time_and_loses_nothing(image: str, tmp_path: Path) -> None:
    """compose.yaml as shipped (real-time clock), only shorter."""
    with fleet_of(tmp_path, [COMPOSE], merge(short_run(COMPOSE))) as fleet:
        fleet.up()
        names = podman("ps", "--format", "{{.Names}}", "--filter",
                       f"network={fleet.network}").stdout.split()
        assert len(names) == 7, names  # router, recorder, world, 4 robots on one network
        log, text = finish(fleet, tmp_path / "compose.mcap")
        router = fleet.container("router")
        assert podman("inspect", "-f", "{{.State.Running}}", router).stdout.strip() == "true"
    assert_complete_run(log, text)
    assert "realtime run of 15 s" in text


def test_compose_fleet_in_lockstep_computes_the_batch_run(image: str, batch_run: RunLog,
                                                          tmp_path: Path) -> None:
    overlay = merge(short_run(COMPOSE, clock="lockstep"))
    with fleet_of(tmp_path, [COMPOSE], overlay) as fleet:
        fleet.up()
        log, text = finish(fleet, tmp_path / "lockstep.mcap")
    assert "lockstep run of 15 s" in text
    assert_complete_run(log, text)
    assert_batch_run(log, batch_run)


@pytest.fixture(scope="module")
def tls_fleet(image: str, tmp_path_factory: pytest.TempPathFactory):
    """The fleet over mutual TLS + ACL (compose.tls.yaml), run to its end; its router,
    still up, serves the negative checks. Yields (fleet, run log, logs, certificates)."""
    work = tmp_path_factory.mktemp("tls")
    certs = make_certs(work / "fleet", *IDS)
    overlay = merge(short_run(COMPOSE, COMPOSE_TLS, clock="lockstep"), tls_mounts(certs),
                    {"router": {"environment": {"RUST_LOG": ROUTER_LOG}}})
    with fleet_of(work, [COMPOSE, COMPOSE_TLS], overlay) as fleet:
        fleet.up()
        log, text = finish(fleet, work / "tls.mcap")
        yield fleet, log, text, certs


def test_tls_compose_fleet_computes_the_batch_run(tls_fleet, batch_run: RunLog) -> None:
    """Over mutual TLS with the ACL, in lockstep: a message the ACL wrongly denied would
    stall the run or change the trajectory."""
    fleet, log, text, _ = tls_fleet
    assert_complete_run(log, text)
    assert_batch_run(log, batch_run)
    router_log = fleet.logs(fleet.container("router"))
    assert "listening on tls/0.0.0.0:7447" in router_log
    # The ACL saw each role's certificate put its own keys.
    for cn, key in [("world", "world/truth"), *((f"robot-{i}", f"robot/{i}/cmd") for i in IDS)]:
        assert re.search(rf"CertCommonName\({cn}\)\S* is authorized to Put \(ingress\) on "
                         rf"zf/{FLEET}/{key}\b", router_log), cn


def fast_client_config(directory: Path, with_certificate: bool) -> Path:
    """client-tls.json5 as shipped, but giving up at the first refusal instead of retrying
    for 30 s (connect.timeout_ms 0); without a certificate of its own if asked."""
    config = zenoh.Config.from_file(CLIENT_TLS)
    config.insert_json5("connect/timeout_ms", "0")
    if not with_certificate:
        config.insert_json5("transport/link/tls/enable_mtls", "false")
        config.insert_json5("transport/link/tls/connect_certificate", "null")
        config.insert_json5("transport/link/tls/connect_private_key", "null")
    path = directory / "client.json"
    path.write_text(str(config))
    os.chown(path, int(CONTAINER_USER), -1)
    return path


def wait_for_more(fleet: Fleet, container: str, text: str, before: int) -> str:
    """The container's log once `text` occurs in it more than `before` times."""
    deadline = time.monotonic() + LOG_TIMEOUT
    while True:
        log = fleet.logs(container)
        if log.count(text) > before or time.monotonic() > deadline:
            return log
        time.sleep(0.25)


# (client certificate, what the client's log says, what the router's log says)
REFUSALS = {
    "other CA": ("robot-1", "received fatal alert: DecryptError",
                 "invalid peer certificate: BadSignature"),
    "no certificate": (None, "received fatal alert: CertificateRequired",
                       "peer sent no certificates"),
}


@pytest.mark.parametrize("case", list(REFUSALS))
def test_tls_container_without_a_valid_certificate_cannot_join(tls_fleet, tmp_path: Path,
                                                               case: str) -> None:
    """A robot container with CN=robot-1 from another CA, or with no certificate, against
    the fleet's router: refused at the TLS handshake, and both ends say why."""
    fleet, _, _, certs = tls_fleet
    cert, client_says, router_says = REFUSALS[case]
    mounts = ["-v", f"{certs / 'ca.crt'}:/etc/zformation/tls/ca.crt:ro",
              "-v", f"{fast_client_config(tmp_path, cert is not None)}:/etc/zformation/c.json:ro"]
    if cert is not None:
        rogue = make_certs(tmp_path / "rogue", 1)  # another CA, the very same names
        mounts += ["-v", f"{rogue / f'{cert}.crt'}:/etc/zformation/tls/node.crt:ro",
                   "-v", f"{rogue / f'{cert}.key'}:/etc/zformation/tls/node.key:ro"]
    router = fleet.container("router")
    before = fleet.logs(router).count(router_says)
    done = fleet.run(f"intruder-{case.replace(' ', '-')}", "--network", fleet.network,
                     "-e", "RUST_LOG=warn", *mounts, IMAGE,
                     "robot", "/configs/paper_fig5.toml", "--id", "1",
                     "--set", "runtime.join_timeout=1",  # a client retries this long
                     "--zenoh-config", "/etc/zformation/c.json",
                     "--mode", "client", "--connect", "tls/router:7447")
    out = done.stdout + done.stderr
    assert done.returncode == 1, out
    assert "zformation robot: error: cannot open a Zenoh session" in out, out
    assert "up, waiting for the world" not in out
    assert client_says in out, out
    router_log = wait_for_more(fleet, router, router_says, before)
    assert router_log.count(router_says) > before, router_log[-3000:]


WATCHER = """
import sys, time, zenoh
config = zenoh.Config.from_file("/etc/zformation/zenoh/client-tls.json5")
config.insert_json5("connect/endpoints", '["tls/router:7447"]')
with zenoh.open(config) as session:
    sub = session.declare_subscriber(sys.argv[1], lambda s: print("GOT", s.key_expr,
                                     s.payload.to_bytes().decode(), flush=True))
    print("SUBSCRIBED", flush=True)
    time.sleep(float(sys.argv[2]))
    sub.undeclare()
"""

FORGER = """
import time, zenoh
config = zenoh.Config.from_file("/etc/zformation/zenoh/client-tls.json5")
config.insert_json5("connect/endpoints", '["tls/router:7447"]')
with zenoh.open(config) as session:
    for n in range(20):
        session.put("zf/paper/robot/2/cmd", f"forged {n}")  # robot 2's command: denied
        session.put("zf/paper/robot/1/cmd", f"own {n}")     # its own, on the same link
        time.sleep(0.1)
print("PUT", flush=True)
"""


def test_tls_robot_container_cannot_publish_another_robots_command(tls_fleet,
                                                                   image: str) -> None:
    """Robot 1's container (its certificate, the shipped client config) puts robot 2's
    command then its own, twenty times; a container with the world's certificate,
    subscribed to every command, gets the own ones only, and the router's log says it
    refused the others for CN=robot-1."""
    fleet, _, _, certs = tls_fleet

    def mounts(cn: str) -> list[str]:
        return ["-v", f"{certs / 'ca.crt'}:/etc/zformation/tls/ca.crt:ro",
                "-v", f"{certs / f'{cn}.crt'}:/etc/zformation/tls/node.crt:ro",
                "-v", f"{certs / f'{cn}.key'}:/etc/zformation/tls/node.key:ro"]

    python = ["--network", fleet.network, "--entrypoint", "python"]
    watcher = f"{fleet.project}_watcher"
    fleet.run("watcher", *python, *mounts("world"), image, "-c", WATCHER,
              f"zf/{FLEET}/robot/*/cmd", "6", detach=True)
    fleet.wait_line(watcher, r"^SUBSCRIBED$")
    done = fleet.run("forger", *python, *mounts("robot-1"), image, "-c", FORGER)
    assert done.returncode == 0 and "PUT" in done.stdout, done.stdout + done.stderr
    assert fleet.wait_exit(watcher, 30) == 0, fleet.logs(watcher)
    got = re.findall(r"^GOT (\S+) (.+)$", fleet.logs(watcher), re.M)
    own = [p for k, p in got if k == f"zf/{FLEET}/robot/1/cmd"]
    assert own == [f"own {n}" for n in range(20)], got  # the link and the route work ...
    assert not [p for k, p in got if k != f"zf/{FLEET}/robot/1/cmd"], got  # ... and nothing else
    router_log = fleet.logs(fleet.container("router"))
    assert re.search(rf"CertCommonName\(robot-1\)\S* is unauthorized to Put \(ingress\) "
                     rf"on zf/{FLEET}/robot/2/cmd\b", router_log), router_log[-3000:]


def test_robot_container_on_another_host_joins_a_running_fleet(image: str,
                                                              tmp_path: Path) -> None:
    """The fleet without robot 3, its router's port published (compose.remote.yaml); the
    world starts with robots 0-2; then robot 3 is started alone with `podman run` against
    the published port, as deploy/README.md says for a second machine (here host
    networking and 127.0.0.1 stand in for that machine and world.lan)."""
    port = free_port()
    files = [COMPOSE, COMPOSE_REMOTE]
    overlay = short_run(COMPOSE)
    overlay["world"]["command"] += ["--set", "runtime.join_timeout=3"]
    with fleet_of(tmp_path, files, merge(overlay),
                  env={"ZF_ROUTER_PORT": f"127.0.0.1:{port}"}) as fleet:
        fleet.up("router", "recorder", "robot0", "robot1", "robot2", "world")
        world = fleet.container("world")
        fleet.wait_line(world, r"realtime run of .* with robots \[0, 1, 2\]$")
        robot3 = f"{fleet.project}_robot3-remote"
        fleet.run("robot3-remote", "--network", "host", IMAGE, "robot",
                  "/configs/paper_fig5.toml", "--id", "3",
                  "--zenoh-config", "/etc/zformation/zenoh/robot.json5",
                  "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
                  "--set", f"scenario.duration={DURATION:g}", detach=True)
        fleet.wait_line(world, r"robot 3 joined$")
        assert fleet.wait_exit(robot3) == 0, fleet.logs(robot3)
        assert "world ended the run" in fleet.logs(robot3)
        recorder = fleet.container("recorder")
        assert fleet.wait_exit(recorder) == 0, fleet.logs(recorder)
        log = read_run_log(fleet.take("recorder", "/data/paper_fig5.mcap",
                                      tmp_path / "join.mcap"))
    joined = {e.id: e.t for e in events_of(log) if e.kind == "joined"}
    assert set(joined) == set(IDS), joined
    assert joined[3] > 0.0, "robot 3 joined before the run"  # the others at t = 0
    (start,) = [e for e in events_of(log) if e.kind == "start"]
    assert start.detail["robots"] == [0, 1, 2]
    assert log.raw.messages.get(f"zf/{FLEET}/robot/3/cmd"), "no command of robot 3 recorded"
    column = log.ids.index(3)
    at_join = int(np.searchsorted(log.times, joined[3]))
    moved = np.linalg.norm(log.poses[-1, column, :2] - log.poses[at_join, column, :2])
    assert moved > 0.5, f"robot 3 moved {moved:.2f} m after it joined"
    assert np.allclose(log.poses[:at_join, column], log.poses[0, column]), "moved before"
    counts = log.raw.metadata["zformation.recorder"]
    assert counts["received"] == counts["written"], counts

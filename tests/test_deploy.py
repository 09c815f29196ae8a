"""deploy/ (issue 3 item 4): compose file, Dockerfile, Zenoh configs and systemd unit agree
with the CLI and with the repository.

Nothing is built or started: every command is checked with the real argparse parser
(``zformation.cli.build_parser``), every file a command or a mount names is looked up in
the repository, and every Zenoh json5 file is loaded by zenoh itself.  Needs PyYAML (a
test dependency).
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path, PurePosixPath

import pytest
import yaml
import zenoh

from zformation.config import load_config

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
COMPOSE = DEPLOY / "compose.yaml"
COMPOSE_TLS = DEPLOY / "compose.tls.yaml"
COMPOSE_REMOTE = DEPLOY / "compose.remote.yaml"
DOCKERFILE = DEPLOY / "Dockerfile"
UNIT = DEPLOY / "systemd" / "zformation-robot@.service"
ZENOH_DIR = DEPLOY / "zenoh"
ROBOT_IDS = (0, 1, 2, 3)  # the robots of configs/paper_fig5.toml
ROUTER_ENDPOINT = "tcp/router:7447"
# Certificates are issued per deployment (deploy/tls/make_certs.sh), never shipped.
ISSUED = DEPLOY / "tls" / "fleet"
CERT_FILE = r"(ca|router|world|recorder|robot-\d+)\.(crt|key)"  # what make_certs.sh writes

NETWORKED = {"world", "robot", "record", "launch"}
ROLE_OF_SERVICE = {
    "router": "router",
    "world": "world",
    "recorder": "record",
    **{f"robot{k}": "robot" for k in ROBOT_IDS},
}


def load_yaml(path: Path) -> dict:
    with path.open() as f:
        return yaml.safe_load(f)


@pytest.fixture(scope="module")
def compose() -> dict:
    return load_yaml(COMPOSE)


@pytest.fixture(scope="module")
def compose_tls() -> dict:
    return load_yaml(COMPOSE_TLS)


def parse(args: list[str]):
    """Parse ``args`` with the project's CLI parser; a usage error fails the test."""
    from zformation.cli import build_parser

    try:
        return build_parser().parse_args(args)
    except SystemExit as exc:
        pytest.fail(f"not a valid zformation command line (exit {exc.code}): {args}")


def option_values(args: list[str], option: str) -> list[str]:
    return [args[i + 1] for i, a in enumerate(args[:-1]) if a == option]


def bind_mounts(service: dict, base: Path) -> dict[PurePosixPath, Path]:
    """Container path -> host path of the service's bind mounts (short syntax)."""
    mounts: dict[PurePosixPath, Path] = {}
    for volume in service.get("volumes", []):
        source, target, *_ = volume.split(":")
        if source.startswith((".", "/")):
            mounts[PurePosixPath(target)] = (base / source).resolve()
    return mounts


def named_volumes(service: dict) -> dict[PurePosixPath, str]:
    out: dict[PurePosixPath, str] = {}
    for volume in service.get("volumes", []):
        source, target, *_ = volume.split(":")
        if not source.startswith((".", "/")):
            out[PurePosixPath(target)] = source
    return out


def host_path(container_path: str, mounts: dict[PurePosixPath, Path]) -> Path | None:
    """Where a container path lives in the repository, through the bind mounts."""
    path = PurePosixPath(container_path)
    for target, source in mounts.items():
        if path == target or target in path.parents:
            return source / path.relative_to(target)
    return None


def container_paths(args: list[str]) -> list[str]:
    return [a for a in args if a.startswith("/")]


# -------------------------------------------------------------------------- compose


def test_compose_services_and_network(compose: dict) -> None:
    services = compose["services"]
    assert set(services) == set(ROLE_OF_SERVICE)
    networks = set(compose.get("networks", {}))
    assert len(networks) == 1, "all services on one network"
    for name, service in services.items():
        assert set(service.get("networks", [])) == networks, f"{name} is not on {networks}"
        assert service.get("image") == "zformation:latest", name
        build = service.get("build", {})
        assert (DEPLOY / build["context"]).resolve() == REPO, f"{name}: context is not the repo"
        assert (DEPLOY / build["context"] / build["dockerfile"]).resolve() == DOCKERFILE
        if name != "router":
            assert "router" in service.get("depends_on", []), f"{name} must start after router"


def test_compose_commands_are_valid_zformation_commands(compose: dict) -> None:
    for name, service in compose["services"].items():
        args = service["command"]
        assert isinstance(args, list) and all(isinstance(a, str) for a in args), name
        ns = parse(args)
        assert ns.command == ROLE_OF_SERVICE[name], f"{name} runs {ns.command}"


def test_compose_clients_use_the_router(compose: dict) -> None:
    for name, service in compose["services"].items():
        args = service["command"]
        if args[0] in NETWORKED:
            assert option_values(args, "--connect") == [ROUTER_ENDPOINT], name
            # Clients of the router (which is where access control binds, over TLS).
            assert option_values(args, "--mode") == ["client"], name
        if args[0] == "robot":
            assert option_values(args, "--id") == [name.removeprefix("robot")], name
    world = compose["services"]["world"]["command"]
    assert world[0] == "world"
    assert "--expect-recorder" in world, "the log must have the run from its first tick"


def test_compose_robots_are_the_config_robots(compose: dict) -> None:
    """Every config a service runs has exactly the robots compose starts ([[robots]] or a
    generated [fleet], as the nodes read it)."""
    checked = 0
    for service in compose["services"].values():
        if service["command"][0] == "router":
            continue
        config = service["command"][1]
        ids = set(load_config(host_path(config, bind_mounts(service, DEPLOY))).ids)
        assert ids == set(ROBOT_IDS), f"{config}: robots {ids}, compose runs {ROBOT_IDS}"
        checked += 1
    assert checked == len(compose["services"]) - 1


@pytest.mark.parametrize("path", [COMPOSE, COMPOSE_TLS], ids=lambda p: p.name)
def test_compose_referenced_files_exist(path: Path, compose: dict) -> None:
    doc = load_yaml(path)
    for name, service in doc["services"].items():
        # An overlay replaces the command and merges the mounts (by container path).
        base = compose["services"][name]
        command = service.get("command", base["command"])
        mounts = bind_mounts(base, DEPLOY) | bind_mounts(service, DEPLOY)
        volumes = named_volumes(base) | named_volumes(service)
        for source in mounts.values():
            if ISSUED in source.parents:
                assert re.fullmatch(CERT_FILE, source.name), f"{name}: {source.name}"
                continue
            assert source.exists(), f"{path.name}: {name} mounts missing {source}"
        for arg in container_paths(command):
            source = host_path(arg, mounts)
            if source is not None:
                assert source.exists(), f"{path.name}: {name}: {arg} -> {source} missing"
            else:
                assert any(PurePosixPath(arg).is_relative_to(t) for t in volumes), (
                    f"{path.name}: {name}: {arg} is neither in the repository nor in a volume"
                )
        for arg in option_values(command, "--zenoh-config"):
            assert host_path(arg, mounts) is not None, f"{name}: {arg} not mounted"


def test_compose_recorder_writes_to_a_named_volume(compose: dict) -> None:
    recorder = compose["services"]["recorder"]
    assert recorder["command"][0] == "record"
    (out,) = option_values(recorder["command"], "--out")
    assert out.endswith(".mcap")
    volumes = named_volumes(recorder)
    hits = [v for t, v in volumes.items() if PurePosixPath(out).is_relative_to(t)]
    assert hits, f"--out {out} is not in a named volume"
    assert hits[0] in (compose.get("volumes") or {}), f"volume {hits[0]} is not declared"


def test_compose_tls_overlay(compose: dict, compose_tls: dict) -> None:
    assert set(compose_tls["services"]) <= set(compose["services"])
    for name, service in compose_tls["services"].items():
        args = service["command"]
        ns = parse(args)
        assert ns.command == ROLE_OF_SERVICE[name]
        (zenoh_config,) = option_values(args, "--zenoh-config")
        if name == "router":
            assert zenoh_config.endswith("/router-tls.json5")
            continue
        assert zenoh_config.endswith("/client-tls.json5")
        assert option_values(args, "--connect") == ["tls/router:7447"], name
        assert option_values(args, "--mode") == ["client"], name
        certs = {
            PurePosixPath(v.split(":")[1]).name: Path(v.split(":")[0]).name
            for v in service["volumes"]
        }
        who = {"recorder": "recorder", "world": "world"}.get(name, f"robot-{name[5:]}")
        assert certs == {"ca.crt": "ca.crt", "node.crt": f"{who}.crt", "node.key": f"{who}.key"}


def test_compose_remote_overlay_publishes_the_router_port(compose: dict) -> None:
    remote = load_yaml(COMPOSE_REMOTE)
    assert set(remote["services"]) == {"router"}
    (published,) = remote["services"]["router"]["ports"]
    assert published.rsplit(":", 1)[1] == "7447"  # the port router.json5 listens on
    assert "7447" in compose["services"]["router"]["command"][-1]


# ------------------------------------------------------------------------ Dockerfile


def dockerfile_instructions() -> list[tuple[str, str]]:
    text = DOCKERFILE.read_text().replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def test_dockerfile() -> None:
    instructions = dockerfile_instructions()
    assert instructions[0] == ("FROM", "python:3.11-slim")
    assert ("COPY", ". /src") in instructions
    runs = " ".join(rest for word, rest in instructions if word == "RUN")
    assert re.search(r"pip install (--no-deps )?/src", runs)
    entrypoints = [rest for word, rest in instructions if word == "ENTRYPOINT"]
    assert len(entrypoints) == 1 and json.loads(entrypoints[0]) == ["zformation"]
    assert (REPO / "pyproject.toml").exists(), "pip install /src needs the project at the root"


# ---------------------------------------------------------------------- Zenoh configs


ZENOH_FILES = sorted(ZENOH_DIR.glob("*.json5"))


def test_zenoh_config_files_are_shipped() -> None:
    names = {p.name for p in ZENOH_FILES}
    assert {
        "router.json5",
        "world.json5",
        "robot.json5",
        "recorder.json5",
        "router-tls.json5",
        "client-tls.json5",
    } <= names


@pytest.mark.parametrize("path", ZENOH_FILES, ids=lambda p: p.name)
def test_zenoh_config_loads(path: Path) -> None:
    config = zenoh.Config.from_file(path)  # raises on syntax errors and unknown keys
    mode = json.loads(config.get_json("mode"))
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    connect = json.loads(config.get_json("connect/endpoints"))
    if path.name.startswith("router"):
        assert mode == "router"
        assert json.loads(config.get_json("listen/endpoints"))
    else:
        assert mode == "client"
        proto = "tls" if "tls" in path.name else "tcp"
        assert connect == [f"{proto}/ROUTER_HOST:7447"]


# -------------------------------------------------------------------------- systemd


def unit_directives(path: Path) -> dict[str, list[str]]:
    """``Key -> [values]`` of a systemd unit (keys may repeat; sections flattened)."""
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, _, value = line.partition("=")
        out.setdefault(key.strip(), []).append(value.strip())
    return out


def test_systemd_unit_runs_zformation_robot() -> None:
    directives = unit_directives(UNIT)
    (exec_start,) = directives["ExecStart"]
    argv = shlex.split(exec_start)
    assert PurePosixPath(argv[0]).name == "zformation"
    assert argv[1] == "robot"
    assert option_values(argv, "--id") == ["%i"]
    assert directives.get("WantedBy") == ["multi-user.target"]
    assert directives.get("Restart") == ["on-failure"]
    env = dict(v.partition("=")[::2] for v in directives.get("Environment", []))

    # Expand as systemd does: ${X} is one word, $X splits into zero or more words.
    words: list[str] = []
    for word in argv[1:]:
        if m := re.fullmatch(r"\$([A-Z_]+)", word):
            words += env[m.group(1)].split()
            continue
        words.append(re.sub(r"\$\{([A-Z_]+)\}", lambda m: env[m.group(1)], word))
    args = [w.replace("%i", "2") for w in words]
    ns = parse(args)
    assert ns.command == "robot" and ns.id == 2
    assert option_values(args, "--mode") == ["client"]
    # The default files are the repository's, installed under /etc/zformation.
    (config,) = [a for a in args if a.endswith(".toml")]
    assert (REPO / "configs" / PurePosixPath(config).name).exists()
    (zenoh_config,) = option_values(args, "--zenoh-config")
    assert (ZENOH_DIR / PurePosixPath(zenoh_config).name).exists()

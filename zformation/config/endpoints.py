"""Zenoh endpoints (locators) and the command line's network options, without zenoh.

`check_endpoint` is the rule for ``proto/address[:port]`` that both the config's
``[network]`` lists (``endpoint_list``) and the command line's ``--listen`` / ``--connect``
follow.
"""

from dataclasses import dataclass
from typing import Any

from zformation.config.schema import Parser, show
from zformation.errors import ConfigError

PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
_WITH_PORT = ("tcp", "udp", "tls", "quic", "ws")


@dataclass(frozen=True)
class NetOptions:
    """Command-line network options; they override the config's [network] section."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str | None = None
    zenoh_config: str | None = None


def check_endpoint(value: str, key: str, listen: bool = False) -> str:
    """A Zenoh locator `proto/address[:port]`, e.g. `tcp/127.0.0.1:7447`; errors name `key`.

    Port 0 (any free port) is allowed only where the endpoint is listened on.
    """
    proto, _, address = value.partition("/")
    if proto not in PROTOCOLS or not address:
        raise ConfigError(key, f"not a Zenoh endpoint (like tcp/127.0.0.1:7447): {value!r}")
    if proto in _WITH_PORT:
        host, sep, port = address.rpartition(":")
        low = 0 if listen else 1
        if not sep or not host or not port.isdigit() or not low <= int(port) < 65536:
            raise ConfigError(key, f"endpoint needs host:port with a port in {low}..65535: "
                                   f"{value!r}")
    return value


def endpoint_list(listen: bool) -> Parser:
    """A Zenoh endpoint or a list of them; port 0 only where `listen`ed on."""

    def parse(value: Any, key: str) -> tuple[str, ...]:
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
            raise ConfigError(key, f"must be a list of strings, got {show(value)}")
        return tuple(check_endpoint(v, key, listen=listen) for v in value)

    return parse

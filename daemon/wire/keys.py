"""Where the API lives on Zenoh: the key prefix, the request attachment, and a
loopback-friendly session config (shared by the daemon, its clients and the tests)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import zenoh

ENDPOINT_ENV = "LABVOLT_ENDPOINT"
ROBOT_ENV = "LABVOLT_ROBOT"
DEFAULT_ROBOT = "arm1"


def default_robot() -> str:
    """The robot a command means unless told: `$LABVOLT_ROBOT`, else arm1 (the daemon's
    `robot` setting reads the same variable)."""
    return os.environ.get(ROBOT_ENV) or DEFAULT_ROBOT


def default_endpoint() -> str:
    """Where the daemon listens and clients connect unless told: `$LABVOLT_ENDPOINT`, else
    tcp/127.0.0.1:7447 (loopback: nothing on the lab's network finds it by surprise)."""
    return os.environ.get(ENDPOINT_ENV) or "tcp/127.0.0.1:7447"


# the keys under labvolt/<robot>/ are in daemon/wire/api_table.py


def every_robot(key: str) -> str:
    """`key` of every robot on the network (`state` -> `labvolt/*/state`): one subscription
    for a whole lab, cheaper than one a robot."""
    return f"labvolt/*/{key}"


ALIVE_PATTERN = every_robot("alive")
"""Every daemon's liveliness token: one per robot id."""


def prefix(robot: str) -> str:
    return f"labvolt/{robot}/"


def robot_of(key_expr: str, key: str) -> str | None:
    """`labvolt/<robot>/<key>` -> robot; None for any other key expression."""
    head, sep, rest = key_expr.partition("/")
    robot, sep2, tail = rest.partition("/")
    if head == "labvolt" and sep and sep2 and robot and tail == key:
        return robot
    return None


def robot_of_alive_key(key: str) -> str | None:
    """`labvolt/<robot>/alive` -> robot; None for any other key."""
    return robot_of(key, "alive")


def request_attachment(timeout_s: float) -> bytes:
    """What a client attaches to a request: its deadline, relative (clocks differ). Nothing
    that names the client: the daemon takes who asked from Zenoh (docs/security.md)."""
    return json.dumps({"timeout_s": timeout_s}).encode()


def make_zenoh_config(
    mode: str = "peer",
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: Path | None = None,
    multicast: bool = False,
) -> zenoh.Config:
    """A config file wins over everything; else loopback-friendly peer defaults.

    A peer given nothing to listen on listens nowhere: Zenoh's own default for a peer is
    every interface on a random port, where anyone could connect to an operator's client
    unauthenticated (and answer its requests in the daemon's name)."""
    if config_file is not None:
        return zenoh.Config.from_file(str(config_file))
    conf: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": multicast}, "gossip": {"enabled": False}},
        "listen": {"endpoints": list(listen or [])},
    }
    if connect:
        conf["connect"] = {"endpoints": list(connect)}
    return zenoh.Config.from_json5(json.dumps(conf))

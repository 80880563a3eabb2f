"""Where the API lives on Zenoh: the key expressions, the request attachment, and a
loopback-friendly session config (shared by the daemon, its clients and the tests)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import zenoh

ENDPOINT_ENV = "LABVOLT_ENDPOINT"


def default_endpoint() -> str:
    """Where the daemon listens and clients connect unless told: `$LABVOLT_ENDPOINT`, else
    tcp/127.0.0.1:7447 (loopback: nothing on the lab's network finds it by surprise)."""
    return os.environ.get(ENDPOINT_ENV) or "tcp/127.0.0.1:7447"


COMMAND_KEYS = (
    "cmd/move",
    "cmd/plan",
    "cmd/home",
    "cmd/stop",
    "cmd/estop",
    "cmd/reset",
    "cmd/gripper",
    "cmd/jog",
    "cmd/scene",
)
QUERY_KEYS = (*COMMAND_KEYS, "scene")


def prefix(robot: str) -> str:
    return f"labvolt/{robot}/"


def request_attachment(timeout_s: float, zid: str | None = None) -> bytes:
    """What a client attaches to a request: its deadline, relative (clocks differ)."""
    meta: dict[str, Any] = {"timeout_s": timeout_s}
    if zid is not None:
        meta["zid"] = zid
    return json.dumps(meta).encode()


def make_zenoh_config(
    mode: str = "peer",
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: Path | None = None,
    multicast: bool = False,
) -> zenoh.Config:
    """A config file wins over everything; else loopback-friendly peer defaults."""
    if config_file is not None:
        return zenoh.Config.from_file(str(config_file))
    conf: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": multicast}, "gossip": {"enabled": False}},
    }
    if listen:
        conf["listen"] = {"endpoints": list(listen)}
    if connect:
        conf["connect"] = {"endpoints": list(connect)}
    return zenoh.Config.from_json5(json.dumps(conf))

"""A small Zenoh client of the daemon, for the client subcommands, the TUI and tests.

It waits for the daemon's `alive` token before the first request (a peer that has just
connected may not have learnt the daemon's queryables yet), attaches its timeout (the
daemon drops work it could not answer in time) and its Zenoh id (journalled as the
requester) to each request, and turns silence into an error.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from daemon.api import make_zenoh_config, prefix

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class NoDaemon(RuntimeError):
    """No daemon answered (not running, wrong endpoint or robot id)."""


class Client:
    def __init__(
        self,
        robot: str = "arm1",
        connect: list[str] | None = None,
        listen: list[str] | None = None,
        config_file: Path | None = None,
        mode: str = "peer",
    ) -> None:
        endpoints = connect if connect or listen or config_file else [DEFAULT_ENDPOINT]
        conf = make_zenoh_config(mode, listen=listen, connect=endpoints, config_file=config_file)
        self.session = zenoh.open(conf)
        self.prefix = prefix(robot)
        self.zid = str(self.session.zid())
        self._subs: list[Any] = []

    def wait_alive(self, timeout: float = 5.0) -> bool:
        """True once the daemon's liveliness token is visible."""
        end = time.monotonic() + timeout
        while True:
            replies = self.session.liveliness().get(self.prefix + "alive", timeout=0.5)
            if any(r.ok is not None for r in replies):
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.05)

    def request(self, key: str, body: Any = None, timeout: float = 10.0) -> dict[str, Any]:
        """Send one request (a dict, or raw bytes/str to send as is) and return the reply."""
        if isinstance(body, bytes | str):
            payload: bytes | str = body
        else:
            payload = json.dumps(body if body is not None else {})
        replies = self.session.get(
            self.prefix + key,
            payload=payload,
            attachment=json.dumps({"timeout_s": timeout, "zid": self.zid}).encode(),
            timeout=timeout,
        )
        for r in replies:
            if r.ok is not None:
                data: dict[str, Any] = json.loads(r.ok.payload.to_bytes())
                return data
            if r.err is not None:
                raise NoDaemon(f"{key}: error reply {r.err.payload.to_string()}")
        raise NoDaemon(f"no reply from the daemon on {self.prefix}{key}")

    def subscribe(self, key: str, callback: Callable[[dict[str, Any]], None]) -> None:
        """Call `callback` (on a Zenoh thread) with every `state` or `events` message."""

        def on_sample(sample: zenoh.Sample) -> None:
            callback(json.loads(sample.payload.to_bytes()))

        self._subs.append(self.session.declare_subscriber(self.prefix + key, on_sample))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()
        if not self.session.is_closed():
            self.session.close()  # type: ignore[no-untyped-call]

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

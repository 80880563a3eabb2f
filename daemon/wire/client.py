"""A small typed client of the daemon, for the command line, the TUI and any Python program.

Requests and replies are the wire schema's models (daemon/wire/schema.py): `move()` takes a
MoveRequest and returns a Reply, `on_state()` delivers State. `request_json()` and
`subscribe_json()` speak raw JSON, for tools (and tests) that must send what a model would
refuse.

It waits for the daemon's `alive` token before the first request (a peer that has just
connected may not have learnt the daemon's queryables yet), attaches its timeout (the
daemon drops work it could not answer in time), stamps each request with Zenoh's source
info (its session's id: what the daemon journals as the requester), and turns silence into
NoDaemon.

Credentials, TLS and the router to go through are the Zenoh config file's business
(`config_file`, the CLI's --zenoh-config; deploy/ has examples): behind an access-control
router a client runs in `client` mode.
"""

from __future__ import annotations

import copy
import itertools
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from pydantic import BaseModel

from daemon.wire.keys import (
    ALIVE_PATTERN,
    default_endpoint,
    make_zenoh_config,
    prefix,
    request_attachment,
    robot_of_alive_key,
)
from daemon.wire.schema import (
    Event,
    GripperRequest,
    JogRequest,
    MoveRequest,
    Reply,
    SceneMessage,
    State,
)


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
        endpoints = connect if connect or listen or config_file else [default_endpoint()]
        conf = make_zenoh_config(mode, listen=listen, connect=endpoints, config_file=config_file)
        self.session = zenoh.open(conf)
        self.robot = robot
        self.prefix = prefix(robot)
        self.zid = str(self.session.zid())
        self._subs: list[zenoh.Subscriber[Any]] = []
        self._sn = itertools.count(1)
        self._owns_session = True

    def for_robot(self, robot: str) -> Client:
        """Another robot's keys over this client's session (one operator, several arms behind
        one router). Closing it undeclares its own subscriptions only; the session closes
        with this client."""
        other = copy.copy(self)
        other.robot, other.prefix = robot, prefix(robot)
        other._subs, other._owns_session = [], False
        return other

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

    # ---- requests, typed ----------------------------------------------------------

    def request(self, key: str, body: BaseModel | None = None, timeout: float = 10.0) -> Reply:
        """One request; the daemon's Reply (ok, or a refusal with its code)."""
        payload = body.model_dump_json(exclude_none=True) if body is not None else "{}"
        return Reply.model_validate_json(self._get(key, payload, timeout))

    def move(self, request: MoveRequest, timeout: float = 10.0) -> Reply:
        return self.request("cmd/move", request, timeout)

    def plan(self, request: MoveRequest, timeout: float = 10.0) -> Reply:
        return self.request("cmd/plan", request, timeout)

    def home(self, timeout: float = 10.0) -> Reply:
        return self.request("cmd/home", None, timeout)

    def stop(self, timeout: float = 10.0) -> Reply:
        return self.request("cmd/stop", None, timeout)

    def estop(self, timeout: float = 10.0) -> Reply:
        return self.request("cmd/estop", None, timeout)

    def reset(self, timeout: float = 10.0) -> Reply:
        return self.request("cmd/reset", None, timeout)

    def gripper(self, request: GripperRequest, timeout: float = 10.0) -> Reply:
        return self.request("cmd/gripper", request, timeout)

    def jog(self, request: JogRequest, timeout: float = 10.0) -> Reply:
        return self.request("cmd/jog", request, timeout)

    def scene(self, timeout: float = 10.0) -> Reply:
        return self.request("scene", None, timeout)

    def set_scene(self, scene: SceneMessage, timeout: float = 10.0) -> Reply:
        return self.request("cmd/scene", scene, timeout)

    # ---- publications, typed ------------------------------------------------------

    def on_state(self, callback: Callable[[State], None]) -> None:
        """Call `callback` (on a Zenoh thread) with every `state`."""
        self._subscribe("state", lambda data: callback(State.model_validate_json(data)))

    def on_events(self, callback: Callable[[Event], None]) -> None:
        """Call `callback` (on a Zenoh thread) with every event."""
        self._subscribe("events", lambda data: callback(Event.model_validate_json(data)))

    # ---- which daemons are there -------------------------------------------------

    def robots(self, timeout: float = 1.0) -> list[str]:
        """The robot ids whose daemon's `alive` token is visible now, sorted."""
        found = {
            robot_of_alive_key(str(r.ok.key_expr))
            for r in self.session.liveliness().get(ALIVE_PATTERN, timeout=timeout)
            if r.ok is not None
        }
        return sorted(r for r in found if r is not None)

    def on_alive(self, callback: Callable[[str, bool], None]) -> None:
        """Call `callback(robot, alive)` (on a Zenoh thread) for every daemon's `alive` token
        that appears or vanishes on the network, and at once for those already there: how a
        client that starts first, or outlives a daemon, learns when one (re)appears."""

        def on_sample(sample: zenoh.Sample) -> None:
            robot = robot_of_alive_key(str(sample.key_expr))
            if robot is not None:
                callback(robot, sample.kind == zenoh.SampleKind.PUT)

        self._subs.append(
            self.session.liveliness().declare_subscriber(ALIVE_PATTERN, on_sample, history=True)
        )

    # ---- raw JSON -----------------------------------------------------------------

    def request_json(self, key: str, body: Any = None, timeout: float = 10.0) -> dict[str, Any]:
        """Send a dict (as JSON) or bytes/str as they are; the reply as a dict."""
        if isinstance(body, bytes | str):
            payload: bytes | str = body
        else:
            payload = json.dumps(body if body is not None else {})
        data: dict[str, Any] = json.loads(self._get(key, payload, timeout))
        return data

    def subscribe_json(self, key: str, callback: Callable[[dict[str, Any]], None]) -> None:
        """Call `callback` with every `state` or `events` message as a dict."""
        self._subscribe(key, lambda data: callback(json.loads(data)))

    # ---- plumbing -----------------------------------------------------------------

    def _get(self, key: str, payload: bytes | str, timeout: float) -> bytes:
        replies = self.session.get(
            self.prefix + key,
            payload=payload,
            attachment=request_attachment(timeout),
            timeout=timeout,
            source_info=zenoh.SourceInfo(self.session.id, next(self._sn)),
        )
        for r in replies:
            if r.ok is not None:
                data: bytes = r.ok.payload.to_bytes()
                return data
            if r.err is not None:
                raise NoDaemon(f"{key}: error reply {r.err.payload.to_string()}")
        raise NoDaemon(f"no reply from the daemon on {self.prefix}{key}")

    def _subscribe(self, key: str, deliver: Callable[[bytes], None]) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            deliver(sample.payload.to_bytes())

        self._subs.append(self.session.declare_subscriber(self.prefix + key, on_sample))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()  # type: ignore[no-untyped-call]
        self._subs.clear()
        if self._owns_session and not self.session.is_closed():
            self.session.close()  # type: ignore[no-untyped-call]

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

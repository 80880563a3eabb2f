"""The daemon's Zenoh face: every key of DESIGN.md's table under `labvolt/<robot>/`.

Zenoh has no asyncio API and calls back on its own threads, so each query is handed to
the daemon's event loop with `call_soon_threadsafe` and answered from there; the loop
never blocks on Zenoh. Every query gets exactly one reply, whatever happens in the
handler: an unexpected exception becomes a `fault` refusal rather than silence.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import structlog
import zenoh

from daemon.schema import Event, Reply, State

QUERY_KEYS = (
    "cmd/move",
    "cmd/plan",
    "cmd/home",
    "cmd/stop",
    "cmd/estop",
    "cmd/reset",
    "cmd/gripper",
    "cmd/jog",
    "cmd/scene",
    "scene",
)

Handler = Callable[[bytes | None, str | None], Awaitable[Reply]]
"""(payload, requester zenoh id or None) -> reply."""

log = structlog.get_logger("daemon.api")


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


def prefix(robot: str) -> str:
    return f"labvolt/{robot}/"


class DaemonApi:
    """Declares the queryables, publishers and liveliness token; `close()` undeclares them."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        handlers: dict[str, Handler],
        loop: asyncio.AbstractEventLoop,
    ) -> None:
        missing = set(QUERY_KEYS) - set(handlers)
        if missing:
            raise ValueError(f"no handler for {sorted(missing)}")
        self.session = session
        self.prefix = prefix(robot)
        self._loop = loop
        self._handlers = handlers
        self._tasks: set[asyncio.Task[None]] = set()
        self._state_pub = session.declare_publisher(self.prefix + "state")
        self._event_pub = session.declare_publisher(self.prefix + "events")
        self._queryables = [
            session.declare_queryable(self.prefix + key, self._callback(key)) for key in QUERY_KEYS
        ]
        self._token = session.liveliness().declare_token(self.prefix + "alive")

    def publish_state(self, state: State) -> None:
        """Thread-safe: Zenoh's put does not block on a slow subscriber here."""
        self._state_pub.put(state.model_dump_json().encode())

    def publish_event(self, event: Event) -> None:
        self._event_pub.put(event.model_dump_json().encode())

    def close(self) -> None:
        # zenoh's stubs leave undeclare()/drop() untyped
        self._token.undeclare()  # type: ignore[no-untyped-call]
        for q in self._queryables:
            q.undeclare()  # type: ignore[no-untyped-call]
        self._state_pub.undeclare()  # type: ignore[no-untyped-call]
        self._event_pub.undeclare()  # type: ignore[no-untyped-call]

    def _callback(self, key: str) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            try:
                self._loop.call_soon_threadsafe(self._start, key, query)
            except RuntimeError:  # loop closed during shutdown: still answer
                _reply(query, key, self.prefix, Reply.refuse("fault", "the daemon is stopping"))

        return on_query

    def _start(self, key: str, query: zenoh.Query) -> None:
        task = self._loop.create_task(self._serve(key, query))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _serve(self, key: str, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else None
        requester = _requester(query)
        try:
            reply = await self._handlers[key](payload, requester)
        except Exception as exc:  # a bug must still be answered, never silence
            log.exception("handler_failed", key=key)
            reply = Reply.refuse("fault", f"internal error while serving {key}: {exc}")
        _reply(query, key, self.prefix, reply)


def _reply(query: zenoh.Query, key: str, pfx: str, reply: Reply) -> None:
    try:
        query.reply(pfx + key, reply.to_json())
    finally:
        query.drop()  # type: ignore[no-untyped-call]


def _requester(query: zenoh.Query) -> str | None:
    """The querier's Zenoh id: from source info when present, else the client's attachment."""
    info = query.source_info
    if info is not None:
        return str(info.source_id.zid)
    if query.attachment is not None:
        try:
            return query.attachment.to_string()[:64]
        except ValueError:
            return None
    return None

"""The daemon's Zenoh face: every key of the API (docs/api.md) under `labvolt/<robot>/`.

Zenoh has no asyncio API and calls back on its own threads. What can be decided there
without the daemon's state is decided there, at once and at no cost to the event loop:

- a command answers only its exact key: a query whose key expression is a wildcard or names
  several keys (`labvolt/arm1/cmd/*`, `labvolt/*/cmd/estop`) is refused with an error reply
  by every command it reaches, so one query can never run several commands or reach several
  robots; the read-only `scene` answers any key expression that reaches it;
- a payload larger than `api.max_payload_bytes` is refused before it is decoded or parsed
  (but for `cmd/estop`, whose payload is never parsed: an e-stop is never refused);
- `scene` gets are answered from the cached reply of the current scene version;
- `cmd/estop` latches the e-stop in the executor on this very thread (it needs no queue),
  then goes to the loop to be recorded and answered;
- at most `api.max_in_flight` requests are served at once; beyond that `busy`, at once.

Each refusal decided here is journalled too (`record_refusal`: the journal writer's bounded
queue, never blocking this thread), with who asked.

Everything else goes to the daemon's event loop (`call_soon_threadsafe`) with a
RequestContext: who asked (what Zenoh says of the querying session, never a name the client
wrote: see Requester), and the deadline after which its answer no longer matters (the
client's `timeout_s` from its attachment, else `api.default_timeout_s`). Every query gets
exactly one reply, whatever happens in the handler: an exception becomes a `fault` refusal.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import Any

import structlog
import zenoh

from daemon.config import ApiSection
from daemon.wire.api_table import ALIVE, COMMANDS, ESTOP, EVENTS, QUERIES, SCENE, STATE, Query
from daemon.wire.events import Event
from daemon.wire.keys import prefix
from daemon.wire.schema import ErrorCode, Reply, State


@dataclass(frozen=True)
class Requester:
    """Who sent a request, as far as Zenoh can tell the daemon (docs/security.md).

    `zid`: the querying session's Zenoh id, from the query's Zenoh source info (None: the
    query carried none). `user`: the name Zenoh authenticated for that session, where it
    gives one to the daemon: the common name of the certificate on the session's own
    mutual-TLS link to this daemon. Behind a router the router authenticates (and its ACL
    decides); the daemon then knows the zid only. A name a client writes into its payload
    or attachment is never taken.
    """

    zid: str | None
    user: str | None = None

    def record(self) -> dict[str, str | None]:
        """As the journal writes it."""
        return {"user": self.user, "zid": self.zid}


@dataclass(frozen=True)
class RequestContext:
    key: str
    requester: Requester
    received: float  # time.monotonic()
    deadline: float  # time.monotonic() after which the requester no longer waits

    def left_s(self) -> float:
        return self.deadline - time.monotonic()


Handler = Callable[[bytes | None, RequestContext], Awaitable[Reply]]
# a refusal decided on Zenoh's thread, for the journal: key, requester, code, message (it
# must not block: the journal writer's bounded `routine` queue)
RefusalRecord = Callable[[str, Requester, str, str], None]

log = structlog.get_logger("daemon.api")


class DaemonApi:
    """Declares the queryables, publishers and liveliness token; `close()` undeclares them."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        handlers: Mapping[Query[Any], Handler],
        loop: asyncio.AbstractEventLoop,
        settings: ApiSection,
        *,
        estop_now: Callable[[], None],
        scene_reply: Callable[[], bytes],
        record_refusal: RefusalRecord | None = None,
    ) -> None:
        missing = [q.key for q in COMMANDS if q not in handlers]
        if missing:
            raise ValueError(f"no handler for {missing}")
        self.session = session
        self.prefix = prefix(robot)
        self.settings = settings
        self._loop = loop
        self._handlers = dict(handlers)
        self._estop_now = estop_now
        self._scene_reply = scene_reply
        self._record_refusal = record_refusal
        self._tasks: set[asyncio.Task[None]] = set()
        self._lock = threading.Lock()
        self.in_flight = 0
        self.refused_busy = 0  # answered `busy` for load, without reaching the loop
        # state: ahead of the replies in every link's queue; never blocking its publisher
        # (congestion control DROP: a peer that cannot keep up misses messages, seen as gaps
        # in `seq`); not express, which drops silently under DROP (docs/api.md)
        self._state_pub = session.declare_publisher(
            self.prefix + STATE.key, priority=zenoh.Priority.INTERACTIVE_HIGH
        )
        self._event_pub = session.declare_publisher(
            self.prefix + EVENTS.key, priority=zenoh.Priority.DATA_HIGH
        )
        self._queryables = [
            session.declare_queryable(self.prefix + q.key, self._callback(q)) for q in QUERIES
        ]
        self._token = session.liveliness().declare_token(self.prefix + ALIVE.key)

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

    # ------------------------------------------------------------ on Zenoh's threads

    def _callback(self, q: Query[Any]) -> Callable[[zenoh.Query], None]:
        key, full = q.key, self.prefix + q.key

        def on_query(query: zenoh.Query) -> None:
            try:
                self._on_query(q, full, query)
            except Exception as exc:  # never silence, whatever happened
                log.exception("query_failed", key=key)
                refusal = Reply.refuse("fault", f"internal error on {key}: {exc}")
                self._refused_here(key, query, refusal)
                _answer(query, full, refusal)

        return on_query

    def _on_query(self, q: Query[Any], full: str, query: zenoh.Query) -> None:
        key, asked = q.key, str(query.key_expr)
        if q is SCENE:
            _answer(query, full, self._scene_reply())
            return
        if asked != full:
            refusal = Reply.refuse(
                "invalid_request",
                f"{key} answers only a query for exactly {full}, not {asked}: one query runs "
                "at most one command on one robot",
            )
            self._refused_here(key, query, refusal)
            query.reply_err(refusal.to_json())
            query.drop()  # type: ignore[no-untyped-call]
            return
        size = len(query.payload) if query.payload is not None else 0
        limit = self.settings.max_payload_bytes
        if size > limit and q is not ESTOP:  # an e-stop is never refused: it stops first
            self._refuse_here(
                key,
                query,
                "invalid_request",
                f"the payload is {_size(size)}; {key} takes at most {_size(limit)} "
                "(api.max_payload_bytes)",
            )
            return
        if q is ESTOP:
            self._estop_now()  # before anything else, on this thread
        else:
            with self._lock:
                full_up = self.in_flight >= self.settings.max_in_flight
                if not full_up:
                    self.in_flight += 1
                else:
                    self.refused_busy += 1
            if full_up:
                self._refuse_here(
                    key,
                    query,
                    "busy",
                    f"the daemon is serving {self.settings.max_in_flight} requests "
                    "(api.max_in_flight); try again",
                )
                return
        ctx = self._context(key, query)
        payload = query.payload.to_bytes() if query.payload is not None else None
        try:
            self._loop.call_soon_threadsafe(self._start, q, query, payload, ctx)
        except RuntimeError:  # loop closed during shutdown: still answer
            self._done(q)
            _answer(query, full, Reply.refuse("fault", "the daemon is stopping"))

    def _context(self, key: str, query: zenoh.Query) -> RequestContext:
        now = time.monotonic()
        s = self.settings
        timeout = s.default_timeout_s
        if query.attachment is not None:  # the deadline only: nothing in it names anyone
            try:
                meta = json.loads(query.attachment.to_bytes())
                value = meta.get("timeout_s") if isinstance(meta, dict) else None
                if isinstance(value, int | float) and value > 0:
                    timeout = float(value)
            except (ValueError, UnicodeDecodeError):
                pass
        requester = self._requester(query)
        return RequestContext(key, requester, now, now + min(timeout, s.max_timeout_s))

    def _requester(self, query: zenoh.Query) -> Requester:
        """Who asked, from what Zenoh says (docs/security.md), never from the payload or the
        attachment: the querying session's Zenoh id from the query's source info, and the
        name Zenoh authenticated on that session's own link to this daemon (a TLS
        certificate's common name), when it is linked here directly."""
        info = query.source_info
        if info is None:
            return Requester(None)
        zid = str(info.source_id.zid)
        user = None
        try:
            for link in self.session.info.links():
                if str(link.zid) == zid and link.auth_identifier:
                    user = link.auth_identifier
                    break
        except zenoh.ZError:  # the session is closing: the zid alone
            pass
        return Requester(zid, user)

    def _refuse_here(self, key: str, query: zenoh.Query, code: ErrorCode, message: str) -> None:
        """Refuse on this thread: journalled, then answered."""
        refusal = Reply.refuse(code, message)
        self._refused_here(key, query, refusal)
        _answer(query, self.prefix + key, refusal)

    def _refused_here(self, key: str, query: zenoh.Query, refusal: Reply) -> None:
        """Journal a refusal decided on this thread, with who asked (never blocking: a full
        journal queue counts it as dropped instead)."""
        if self._record_refusal is not None and refusal.error is not None:
            error = refusal.error
            self._record_refusal(key, self._requester(query), error.code, error.message)

    def _done(self, q: Query[Any]) -> None:
        if q is not ESTOP:
            with self._lock:
                self.in_flight -= 1

    # ------------------------------------------------------------ on the event loop

    def _start(
        self, q: Query[Any], query: zenoh.Query, payload: bytes | None, ctx: RequestContext
    ) -> None:
        task = self._loop.create_task(self._serve(q, query, payload, ctx))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _serve(
        self, q: Query[Any], query: zenoh.Query, payload: bytes | None, ctx: RequestContext
    ) -> None:
        key = q.key
        try:
            reply = await self._handlers[q](payload, ctx)
        except Exception as exc:  # a bug must still be answered, never silence
            log.exception("handler_failed", key=key)
            reply = Reply.refuse("fault", f"internal error while serving {key}: {exc}")
            if self._record_refusal is not None and reply.error is not None:
                self._record_refusal(key, ctx.requester, "fault", reply.error.message)
        finally:
            self._done(q)
        _answer(query, self.prefix + key, reply)


def _answer(query: zenoh.Query, key: str, reply: Reply | bytes) -> None:
    try:
        query.reply(key, reply if isinstance(reply, bytes) else reply.to_json())
    finally:
        query.drop()  # type: ignore[no-untyped-call]


def _size(n: int) -> str:
    for unit, scale in (("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} bytes"

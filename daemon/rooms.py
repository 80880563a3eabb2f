"""What the daemon's rooms that serve requests (daemon/handlers.py, daemon/motions.py) share:
the configuration, the supervisor, the journal, the event sink, the control loop, and the one
way to refuse a request. Every refusal is journalled with who asked before it is sent,
wherever it was decided (a room on the daemon's loop, or the api on Zenoh's thread)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from daemon.api import RequestContext, Requester
from daemon.config import DaemonConfig
from daemon.event_sink import EventSink
from daemon.executor import Executor
from daemon.journal import JournalWriter
from daemon.supervisor import Refused, Supervisor
from daemon.wire.schema import ErrorCode, Reply


def record_refusal(
    journal: JournalWriter, key: str, requester: Requester, code: str, message: str
) -> None:
    """Journal a refusal (the writer's bounded `routine` queue: it never blocks the caller)."""
    journal.routine("refused", key=key, requester=requester.record(), code=code, message=message)


@dataclass(eq=False)
class Room:
    """A part of the daemon that serves requests on its asyncio loop."""

    cfg: DaemonConfig
    sup: Supervisor  # touched only on the daemon's loop
    journal: JournalWriter
    sink: EventSink
    loop_ready: Callable[[], Executor | str]  # the control loop, or why there is none

    def refused(self, ctx: RequestContext, code: ErrorCode, message: str) -> Reply:
        """The refusal of the request `ctx`, journalled: the reply to send back."""
        record_refusal(self.journal, ctx.key, ctx.requester, code, message)
        return Reply.refuse(code, message)

    def loop_for(self, ctx: RequestContext, refusal: Refused | None = None) -> Executor | Reply:
        """The control loop to serve `ctx` with, or the reply refusing it: the supervisor's
        `refusal` first, then the loop not running."""
        if refusal is not None:
            return self.refused(ctx, refusal.code, refusal.message)
        ex = self.loop_ready()
        return self.refused(ctx, "fault", ex) if isinstance(ex, str) else ex

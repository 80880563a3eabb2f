"""A refused request, on record: every refusal is journalled with who asked before it is sent,
wherever it was decided (a handler on the daemon's loop, or the api on Zenoh's thread)."""

from __future__ import annotations

from daemon.api import RequestContext, Requester
from daemon.journal import JournalWriter
from daemon.wire.schema import ErrorCode, Reply


def record_refusal(
    journal: JournalWriter, key: str, requester: Requester, code: str, message: str
) -> None:
    """Journal a refusal (the writer's bounded `routine` queue: it never blocks the caller)."""
    journal.routine("refused", key=key, requester=requester.record(), code=code, message=message)


def refused(journal: JournalWriter, ctx: RequestContext, code: ErrorCode, message: str) -> Reply:
    """The refusal of the request `ctx`, journalled: the reply to send back."""
    record_refusal(journal, ctx.key, ctx.requester, code, message)
    return Reply.refuse(code, message)

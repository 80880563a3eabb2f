"""Where the daemon says what happened: the journal's safety records, the `events` key and
the log, one call each, so that no decision is told in one place and not the other."""

from __future__ import annotations

import time
from collections.abc import Callable

import structlog

from daemon.api import DaemonApi
from daemon.journal import JournalWriter
from daemon.supervisor import Transition
from daemon.wire.events import EventDetails, FaultDetails, event_of
from daemon.wire.schema import FaultKind

log = structlog.get_logger("daemon")


class EventSink:
    def __init__(self, journal: JournalWriter, api: Callable[[], DaemonApi | None]) -> None:
        self.journal = journal
        self._api = api  # None until the daemon's API is up, and again once it closes
        self.events_sent = 0  # also each event's `seq`

    def event(self, details: EventDetails) -> None:
        """An `events` message (and its log line)."""
        self.events_sent += 1
        ev = event_of(self.events_sent, time.time(), details)
        api = self._api()
        if api is not None:
            api.publish_event(ev)
        log.info("event", event_kind=ev.kind, **details.model_dump(mode="json"))

    def mode(self, t: Transition | None) -> None:
        """A change of the supervisor's mode, on record."""
        if t is not None:
            self.journal.safety("mode", old=t.old, new=t.new, reason=t.reason)
            log.info("mode", old=t.old, new=t.new, reason=t.reason)

    def fault(self, kind: FaultKind, message: str) -> None:
        """Every fault, whatever found it: a safety record and a typed `fault` event."""
        self.journal.safety("fault", fault=kind, message=message)
        self.event(FaultDetails(code=kind, message=message))

"""A lab of arms, one daemon each, on one Zenoh network: a controlled stop of all of them.

`stop_all(client)` sends `cmd/stop` to every arm at once, each with its own deadline, and says
per arm what happened. Behind an access-control router a denied query gets no reply at all
(docs/security.md), so `no_reply` is also what an arm this login may not command looks like:
stop all stops every arm the login may command, and leaves the others alone.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

from daemon.wire.client import Client, NoDaemon
from daemon.wire.schema import ErrorCode

STOP_DEADLINE_S = 2.0
"""How long each arm's daemon has to answer a stop of all."""

StopKind = Literal["stopped", "refused", "no_reply"]


@dataclass(frozen=True)
class StopResult:
    """One arm's answer to a stop of all: `stopped` (its daemon's ok: nothing accepted before
    it moves after it), `refused` (its `code` and `message`, e.g. link_down), or `no_reply`
    within the deadline (no daemon, or a router that does not let this login command it;
    `message` says which key went unanswered)."""

    robot: str
    kind: StopKind
    code: ErrorCode | None = None
    message: str = ""
    elapsed_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.kind == "stopped"


def stop_one(client: Client, robot: str, timeout_s: float = STOP_DEADLINE_S) -> StopResult:
    """`cmd/stop` to `robot` over `client`'s session, within `timeout_s`."""
    t0 = time.monotonic()
    with client.for_robot(robot) as arm:
        try:
            reply = arm.stop(timeout_s)
        except NoDaemon as exc:
            return StopResult(robot, "no_reply", None, str(exc), time.monotonic() - t0)
    elapsed = time.monotonic() - t0
    if reply.ok:
        return StopResult(robot, "stopped", None, "", elapsed)
    err = reply.error
    code, message = (err.code, err.message) if err is not None else (None, "refused")
    return StopResult(robot, "refused", code, message, elapsed)


def stop_all(
    client: Client, robots: Iterable[str] | None = None, timeout_s: float = STOP_DEADLINE_S
) -> tuple[StopResult, ...]:
    """A controlled stop of every arm in `robots` (None: every daemon whose `alive` token is
    on the network now), all in parallel: it takes about the slowest arm's time, at most
    `timeout_s` (plus the listing). One result per robot, in sorted order."""
    names = sorted(set(robots)) if robots is not None else client.robots()
    if not names:
        return ()
    with ThreadPoolExecutor(len(names), thread_name_prefix="labvolt-stop-all") as pool:
        return tuple(pool.map(lambda r: stop_one(client, r, timeout_s), names))

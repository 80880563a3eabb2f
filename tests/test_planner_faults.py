"""The planner's worker process killed under the real daemon (processes, a real pty at 9600
baud, real Zenoh sessions): killed at idle and again while it is being started, the daemon
answers every `cmd/plan` and `cmd/move` within its deadline, plans and moves again once a
worker is back, and stops cleanly on SIGTERM. A planner that cannot be kept running is a
`fault` event and a journal record, and plans are refused `fault` at once until it is back.
"""

from __future__ import annotations

import signal
import time
from typing import Any

import pytest

from bench.harness import Killer, kill, planner_workers
from daemon.wire.client import Client, NoDaemon
from tests.conftest import Rig, Watch, home, wait_for

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

PLAN = {"target": {"xyz_cm": [35.0, 20.0, 35.0]}}
NEAR_HOME = {"target": {"xyz_cm": [30.0, 5.0, 65.0]}}  # a move of ~2.5 s from home
TIMEOUT_S = 4.0  # every request's deadline here


def timed(client: Client, key: str, body: Any) -> tuple[dict[str, Any] | None, float]:
    """The reply (None: none within the deadline) and how long it took."""
    t0 = time.monotonic()
    try:
        reply: dict[str, Any] | None = client.request_json(key, body, TIMEOUT_S)
    except NoDaemon:
        reply = None
    return reply, time.monotonic() - t0


def one_worker(rig: Rig) -> int:
    assert rig.daemon is not None
    pids: set[int] = wait_for(lambda: planner_workers(rig.daemon.pid), 15, "the planner worker")
    assert len(pids) == 1, pids
    return next(iter(pids))


def sigterm_exits_0(rig: Rig) -> None:
    assert rig.daemon is not None
    rig.daemon.send_signal(signal.SIGTERM)
    assert rig.daemon.wait(15) == 0


# alive_s: the daemon comes up after its own imports and its first planner worker's; on a
# loaded machine (other suites on the same two cores) that has taken over 15 s
@pytest.mark.rig_args(alive_s=45)
def test_a_worker_killed_at_idle_and_again_as_it_starts_leaves_the_daemon_answering(
    rig_client: tuple[Rig, Client],
) -> None:
    """The finding: SIGKILL the worker, send `cmd/plan`, SIGKILL the new worker as it starts.
    Before the fix the planner's dispatch ended for good there: every later plan and move went
    unanswered and SIGTERM exited 1 with a traceback."""
    rig, client = rig_client
    watch = Watch(client)
    home(client, watch)
    assert rig.daemon is not None
    first = one_worker(rig)
    killer = Killer(rig.daemon.pid, {first}, limit=1)
    kill(first)
    try:
        reply, took = timed(client, "cmd/plan", PLAN)
        assert reply is not None and took < TIMEOUT_S, "the first plan went unanswered"
        # planned by a new worker, or refused: it died (fault), or none started in time
        assert reply["ok"] or reply["error"]["code"] in ("fault", "busy"), reply
        wait_for(lambda: killer.killed, 15, "the respawned worker, to kill it as it starts")
    finally:
        killer.stop()
    # every request from here on is answered within its deadline, and the planner comes back
    answers: list[tuple[dict[str, Any] | None, float]] = []

    def planned() -> bool:
        answers.append(timed(client, "cmd/plan", PLAN))
        reply, took = answers[-1]
        assert reply is not None and took < TIMEOUT_S, f"unanswered after {took:.1f} s"
        return bool(reply["ok"])

    wait_for(planned, 20, "a plan from the restarted worker", step=0.2)
    reply, took = timed(client, "cmd/move", NEAR_HOME)
    assert reply is not None and took < TIMEOUT_S, "the move went unanswered"
    watch.wait_done(reply, 20)
    for key, body in (("cmd/plan", PLAN), ("cmd/move", NEAR_HOME)):  # a move there: at once
        reply, took = timed(client, key, body)
        assert reply is not None and took < TIMEOUT_S, f"{key} unanswered"
    assert planner_workers(rig.daemon.pid) - {first, *killer.killed}, "no live worker"
    sigterm_exits_0(rig)


@pytest.mark.rig_args(
    alive_s=45,
    env={
        "LABVOLT_PLANNER__MAX_RESTARTS": "2",
        "LABVOLT_PLANNER__RESTART_WINDOW_S": "60",
        "LABVOLT_PLANNER__RESTART_BACKOFF_S": "0.05",
        "LABVOLT_PLANNER__RESTART_BACKOFF_MAX_S": "0.5",
    },
)
def test_a_planner_that_cannot_be_kept_running_is_a_fault_then_comes_back(
    rig_client: tuple[Rig, Client],
) -> None:
    """Every worker killed as it starts: past `planner.max_restarts` the planner is down, a
    `fault` event (code `planner`) and a journal record; plans and moves are refused `fault`
    at once, naming why; once a worker starts again the journal and the log say so, and
    plans are answered again."""
    rig, client = rig_client
    watch = Watch(client)
    home(client, watch)
    assert rig.daemon is not None
    first = one_worker(rig)
    killer = Killer(rig.daemon.pid, {first})
    try:
        kill(first)
        fault = watch.wait_event("fault", 20, code="planner")
        assert "planner" in fault["details"]["message"]
        for key, body in (("cmd/plan", PLAN), ("cmd/move", NEAR_HOME)):
            reply, took = timed(client, key, body)
            assert reply is not None and not reply["ok"], reply
            assert reply["error"]["code"] == "fault" and "planner" in reply["error"]["message"]
            assert took < 1.0, f"{key} refused after {took:.2f} s, not at once"
    finally:
        killer.stop()

    def up() -> bool:
        return any(r.get("kind") == "planner_up" for r in rig.journal_records())

    wait_for(up, 20, "the journal's planner_up record")
    log = (rig.tmp / "daemon.log").read_text()
    assert "planner_up" in log
    records = rig.journal_records()
    assert any(r.get("kind") == "fault" and r.get("fault") == "planner" for r in records)
    reply, took = timed(client, "cmd/plan", PLAN)
    assert reply is not None and reply["ok"], reply
    assert watch.mode() == "idle"  # the arm was never in fault: it can still be stopped, homed
    sigterm_exits_0(rig)

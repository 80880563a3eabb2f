"""The arm never moves from a pose it did not plan from: ten findings of a hostile
client, each replayed against the real daemon and the fake robot (processes, a real pty at
9600 baud, real Zenoh sessions). Every test judges the wire itself, from the fake robot's
record: no RUN may ask an axis to move further than one tick of the planned speed from where
the arm really is.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from daemon.config import load_config
from daemon.wire.client import Client, NoDaemon
from drivers.labvolt5250.model import TOOL_JOINTS
from tests.conftest import STARTUP_S, Rig, Watch, home, runs, wait_for
from tests.fixtures_races import ARM, CASE1_GOAL, MAX_STEP_DEG, code, jumps, move

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

CFG = load_config()
A = [30.0, -25.0, 35.0]
B = [35.0, 20.0, 35.0]
NEAR_HOME = [30.0, 5.0, 65.0]  # ~2.5 s from home


def sent_since(rig: Rig, t0_wall: float, prefix: str) -> list[dict[str, Any]]:
    """Lines the controller received after wall time `t0_wall` that start with `prefix`."""
    recs = rig.records()
    start = _record_wall_start(rig)
    return [
        r for r in recs if r.get("rx", "").upper().startswith(prefix) and start + r["t"] >= t0_wall
    ]


def _record_wall_start(rig: Rig) -> float:
    """Wall time of the fake robot's t = 0 (its record's first line)."""
    return float(rig.records()[0]["started_unix_s"])


def concurrently(calls: list[Callable[[], Any]], workers: int = 16) -> list[Any]:
    with ThreadPoolExecutor(workers) as pool:
        futures = [pool.submit(_safe, c) for c in calls]
        return [f.result() for f in futures]


def _safe(call: Callable[[], Any]) -> Any:
    try:
        return call()
    except NoDaemon as exc:
        return {"ok": False, "error": {"code": "silence", "message": str(exc)}}


# ---------------------------------------------------------------- 1. stale start pose


@pytest.mark.rig_args(env={"LABVOLT_PLANNER__PAPER_TIME_BUDGET_S": "1.0"})
def test_1_a_move_queued_behind_slow_plans_starts_from_where_the_arm_is(
    homed: tuple[Rig, Client, Watch],
) -> None:
    rig, client, watch = homed
    slow = move(CASE1_GOAL, preset="paper")  # the swarm holds the planner for its budget
    replies: dict[str, Any] = {}
    lock = threading.Lock()

    def fire(name: str, key: str, body: Any) -> Callable[[], None]:
        def call() -> None:
            r = _safe(lambda: client.request_json(key, body, timeout=20))
            with lock:
                replies[name] = r

        return call

    # a short move A, then enough slow plans that B is planned only after A has ended: B
    # must not start from the pose before A (its request's) but be refused or plan from A
    calls = [fire(f"p{i}", "cmd/plan", slow) for i in range(6)]
    calls += [fire("A", "cmd/move", move(NEAR_HOME))]
    calls += [fire(f"q{i}", "cmd/plan", slow) for i in range(18)]
    calls += [fire("B", "cmd/move", move(B))]
    threads = [threading.Thread(target=c) for c in calls]
    for th in threads:
        th.start()
        time.sleep(0.02)  # in this order
    for th in threads:
        th.join(30)
    assert code(replies["A"]) == "ok", replies["A"]
    # B came while A was planned or ran: refused busy at once, never planned from before A
    assert code(replies["B"]) in ("ok", "busy"), replies["B"]
    for name in ("A", "B"):
        if replies[name]["ok"]:
            watch.wait_done(replies[name])
    assert jumps(rig) == []
    assert "fault" not in watch.kinds()
    assert {code(r) for k, r in replies.items() if k[0] in "pq"} <= {"ok", "busy", "no_path"}
    assert sum(code(r) == "busy" for k, r in replies.items() if k[0] in "pq") >= 18  # bounded


# ---------------------------------------------------------------- 2. a stalled loop


def test_2_a_stalled_control_loop_stops_and_never_skips_ahead(
    homed: tuple[Rig, Client, Watch],
) -> None:
    rig, client, watch = homed
    assert client.request_json("cmd/move", move(CASE1_GOAL))["ok"]
    wait_for(lambda: len(runs(rig)) >= 10, 10, "streaming")
    assert rig.daemon is not None
    os.kill(rig.daemon.pid, signal.SIGSTOP)  # the whole daemon stalls for 1.5 s
    time.sleep(1.5)
    os.kill(rig.daemon.pid, signal.SIGCONT)
    st = watch.wait_mode("fault", 5)
    assert st["fault"]["code"] == "overrun", st["fault"]
    time.sleep(0.5)
    sent = [c for _, c in runs(rig)]
    steps = [
        max(abs(getattr(ARM.from_counts(b), n) - getattr(ARM.from_counts(a), n))
            for n in TOOL_JOINTS)
        for a, b in itertools.pairwise(sent)
    ]  # fmt: skip
    assert max(steps) <= MAX_STEP_DEG, f"a RUN skipped ahead by {max(steps):.1f} deg"
    assert jumps(rig) == []
    assert "following_error" not in json.dumps(watch.events)


# ---------------------------------------------------------------- 3. scene during planning


def test_3_the_scene_cannot_change_under_a_move_being_planned(
    homed: tuple[Rig, Client, Watch],
) -> None:
    rig, client, watch = homed
    blocker = {"obstacles": [{"center_cm": CASE1_GOAL, "diameter_cm": 12.0}]}
    out: dict[str, Any] = {}
    t = threading.Thread(
        target=lambda: out.update(m=client.request_json("cmd/move", move(CASE1_GOAL)))
    )
    t.start()
    time.sleep(0.008)
    scene = client.request_json("cmd/scene", blocker)
    t.join(60)
    assert "m" in out, "the move was not answered"
    assert not (out["m"]["ok"] and scene["ok"]), (out["m"], scene)
    if not scene["ok"]:
        assert scene["error"]["code"] == "busy" and "idle" in scene["error"]["message"]
    if out["m"]["ok"]:
        watch.wait_done(out["m"])
    assert not [r for r in rig.records() if "collision" in r]


# ---------------------------------------------------------------- 4. wildcard queries


def test_4_a_wildcard_query_runs_no_command(rig_client: tuple[Rig, Client]) -> None:
    rig, client = rig_client
    watch = Watch(client)
    home(client, watch)
    t0 = time.time()
    for key in ("labvolt/arm1/cmd/*", "labvolt/*/cmd/estop", "labvolt/**"):
        oks = errs = 0
        for r in client.session.get(key, payload="{}", timeout=5):
            if r.ok is not None:
                oks += json.loads(r.ok.payload.to_bytes()).get("ok") is True
            else:
                errs += 1
                assert r.err is not None
                assert "answers only a query for exactly" in r.err.payload.to_string()
        assert errs >= 1 and oks <= (1 if key == "labvolt/**" else 0), (key, oks, errs)
    time.sleep(0.3)
    assert watch.mode() == "idle"
    for cmd in ("STOP", "SET ESTOP", "HARDHOME"):
        assert sent_since(rig, t0, cmd) == [], cmd
    assert not [r for r in rig.journal_records() if r["kind"] == "estop"]
    refused = [
        r for r in rig.journal_records()
        if r["kind"] == "refused" and r.get("code") == "invalid_request"
    ]  # fmt: skip
    assert refused, "the wildcard refusals are not journalled"
    # a raw query without Zenoh source info: the daemon cannot tell whose (docs/security.md)
    assert all(r["requester"] == {"user": None, "zid": None} for r in refused), refused


# ---------------------------------------------------------------- 5. bounded work


@pytest.mark.rig_args(env={"LABVOLT_PLANNER__PAPER_TIME_BUDGET_S": "1.0"})
def test_5_a_flood_of_plans_is_answered_at_once_and_an_operator_still_moves(
    homed: tuple[Rig, Client, Watch],
) -> None:
    rig, client, watch = homed
    t_sent: list[float] = []

    def plan(i: int) -> Callable[[], tuple[float, dict[str, Any]]]:
        def call() -> tuple[float, dict[str, Any]]:
            t = time.monotonic()
            r = _safe(
                lambda: client.request_json("cmd/plan", move(CASE1_GOAL, preset="paper"), 3.0)
            )
            return time.monotonic() - t, r

        return call

    operator: dict[str, Any] = {}

    def operator_move() -> None:
        time.sleep(0.5)
        operator["r"] = client.request_json("cmd/move", move(A), timeout=10)

    th = threading.Thread(target=operator_move)
    th.start()
    results = concurrently([plan(i) for i in range(120)], workers=24)
    th.join(15)
    assert code(operator["r"]) == "ok", operator["r"]
    codes = [code(r) for _, r in results]
    assert set(codes) <= {"ok", "busy", "no_path"}, set(codes)  # every one answered
    assert codes.count("busy") >= 100
    assert max(dt for dt, _ in results) < 3.0
    watch.wait_done(operator["r"])
    # the journal keeps up: an e-stop is on disk within a second
    t_sent.append(time.time())
    assert client.request_json("cmd/estop")["ok"]
    rec = wait_for(
        lambda: [r for r in rig.journal_records() if r["kind"] == "estop"], 1.0, "estop record"
    )
    assert rec[0]["t"] - t_sent[0] < 1.0
    # requests whose client gave up are dropped, not planned late
    assert client.request_json("cmd/reset")["ok"]
    watch.wait_mode("idle", 10)
    slow = threading.Thread(target=lambda: client.request_json("cmd/plan", move(A, preset="paper")))
    slow.start()  # holds the planner for its 1 s budget
    time.sleep(0.1)
    late = concurrently(
        [lambda: _safe(lambda: client.request_json("cmd/plan", move(B, preset="paper"), 0.3))] * 3
    )
    slow.join(10)
    assert all(code(r) in ("silence", "busy") for r in late), late
    time.sleep(3.5)
    dropped = [
        r
        for r in rig.journal_records()
        if r["kind"] == "refused" and "deadline passed" in r.get("message", "")
    ]
    assert dropped, "a request whose client had gone was planned anyway"
    assert jumps(rig) == []


# ---------------------------------------------------------------- 6. the tick schedule


def test_6_commands_never_add_ticks(rig_client: tuple[Rig, Client]) -> None:
    rig, client = rig_client
    watch = Watch(client)
    home(client, watch)
    moving = client.request_json("cmd/move", move(CASE1_GOAL))
    assert moving["ok"]
    t0 = time.time()
    refused = set()
    for _ in range(60):  # ~50 resets a second while moving
        refused.add(code(client.request_json("cmd/reset")))
        time.sleep(0.02)
    t1 = time.time()
    assert refused == {"busy"}
    assert sent_since(rig, t0, "SET ESTOP") == []
    polls = sent_since(rig, t0 + 0.2, "GET POS")
    polls = [r for r in polls if _record_wall_start(rig) + r["t"] <= t1]
    assert len(polls) <= (t1 - t0 - 0.2) * CFG.control.rate_hz + 2, len(polls)
    watch.wait_done(moving)
    # zero-length moves while idle: answered, still 10 ticks a second
    here = watch.states[-1]["tcp_cm"]
    t0 = time.time()
    for _ in range(40):
        client.request_json("cmd/move", move(here))
        time.sleep(0.025)
    t1 = time.time()
    polls = [
        r for r in sent_since(rig, t0 + 0.2, "GET POS") if _record_wall_start(rig) + r["t"] <= t1
    ]
    assert len(polls) <= (t1 - t0 - 0.2) * CFG.control.rate_hz + 2, len(polls)
    # floods of stops and e-stops: the first goes out at once, repeats do not fill the link
    t0 = time.time()
    for _ in range(25):
        client.request_json("cmd/stop")
        time.sleep(0.02)
    for _ in range(50):
        assert client.request_json("cmd/estop")["ok"]
        time.sleep(0.02)
    time.sleep(0.3)
    stops = sent_since(rig, t0, "STOP")
    assert 2 <= len(stops) <= 2 + (time.time() - t0) * 5, len(stops)
    assert client.request_json("cmd/reset")["ok"]


# ---------------------------------------------------------------- 7. a power cycle


def test_7_a_controller_power_cycle_forces_unhomed(
    rig_client: tuple[Rig, Client], tmp_path: Path
) -> None:
    rig, client = rig_client
    watch = Watch(client)
    home(client, watch)
    assert client.request_json("cmd/move", move(CASE1_GOAL))["ok"]
    wait_for(lambda: len(runs(rig)) >= 5, 10, "streaming")
    before = watch.kinds().count("connected")
    rig.kill_fake()
    st = watch.wait_mode("fault", 5)
    assert st["fault"]["code"] == "link_down"
    rig.start_fake(record=tmp_path / "record2.jsonl")
    wait_for(lambda: watch.kinds().count("connected") > before, 20, "the reconnection")
    assert client.request_json("cmd/reset")["ok"]  # the link_down fault stays until reset
    watch.wait_mode("unhomed", 5)
    reply = client.request_json("cmd/move", move(A))
    assert code(reply) == "not_homed", reply
    assert runs(rig) == []  # nothing was sent to the power-cycled controller
    connected = [e for e in watch.events if e["kind"] == "connected"]
    assert connected[-1]["details"]["homing_kept"] is False


def test_7b_an_unplugged_cable_keeps_the_homing_the_counts_prove(
    homed: tuple[Rig, Client, Watch],
) -> None:
    rig, client, watch = homed
    rig.inject("drop:1s")
    watch.wait_mode("fault", 5)
    watch.wait_event("connected", 20, homing_kept=True)
    assert code(client.request_json("cmd/move", move(A))) == "fault"  # until reset
    assert client.request_json("cmd/reset")["ok"]
    watch.wait_mode("idle", 5)
    assert wait_for(lambda: code(client.request_json("cmd/move", move(A))) == "ok", 5, "a move")


# ---------------------------------------------------------------- 8. a second home


def test_8_moves_after_a_second_home_run(rig_client: tuple[Rig, Client]) -> None:
    rig, client = rig_client
    watch = Watch(client)
    home(client, watch)
    watch.wait_done(client.request_json("cmd/move", move(A)))
    again = client.request_json("cmd/home")  # homed already: home again
    assert again["ok"], again
    watch.wait_mode("homing", 5)
    watch.wait_mode("idle", 15)
    watch.wait_done(client.request_json("cmd/move", move(B)))
    assert "fault" not in watch.kinds(), [e for e in watch.events if e["kind"] == "fault"]
    assert watch.kinds().count("motion_done") == 2
    assert jumps(rig) == []


# ---------------------------------------------------------------- 9. stopping a homing


@pytest.mark.rig_args(fake_settings={"hardhome_duration_s": 6})
def test_9_stop_and_estop_interrupt_homing_at_once(rig_client: tuple[Rig, Client]) -> None:
    rig, client = rig_client
    watch = Watch(client)
    watch.wait_mode("unhomed", STARTUP_S)
    assert client.request_json("cmd/home")["ok"]
    watch.wait_mode("homing", 5)
    time.sleep(1.0)
    t0 = time.time()
    assert client.request_json("cmd/stop")["ok"]
    # "at once" (the old daemon took up to a minute); the bounds leave room for a loaded CI
    wait_for(lambda: sent_since(rig, t0, "STOP"), 1.5, "STOP on the wire")
    watch.wait_mode("unhomed", 3.0)
    assert "homing_stopped" in watch.kinds()
    # homed once, then an e-stop during the next homing
    home_events = [e for e in watch.events if e["kind"] == "homing_progress"]
    assert home_events and home_events[0]["details"]["total"] == 6
    assert client.request_json("cmd/home")["ok"]
    watch.wait_mode("homing", 5)
    time.sleep(1.0)
    assert client.request_json("cmd/estop")["ok"]
    watch.wait_mode("estop", 3.0)
    t0 = time.monotonic()
    reply = client.request_json("cmd/reset")
    assert reply["ok"], reply
    assert time.monotonic() - t0 < 3.0
    watch.wait_mode("unhomed", 3.0)
    assert code(client.request_json("cmd/move", move(A))) == "not_homed"


# ---------------------------------------------------------------- 10. bad input


def test_10_bad_input_is_answered_at_once_with_the_right_code(
    homed: tuple[Rig, Client, Watch],
) -> None:
    rig, client, _ = homed
    deep = '{"target": ' + "[" * 3000 + "]" * 3000 + "}"

    def timed(key: str, body: Any) -> tuple[str, str, float]:
        t = time.monotonic()
        r = client.request_json(key, body, timeout=5)
        return code(r), r.get("error", {}).get("message", ""), time.monotonic() - t

    for key in ("cmd/move", "cmd/plan", "cmd/home", "cmd/stop", "cmd/reset", "cmd/gripper",
                "cmd/jog", "cmd/scene"):  # fmt: skip
        for body in (deep, "[" * 100_000):
            c, msg, dt = timed(key, body)
            assert c == "invalid_request" and dt < 1.0, (key, c, msg)
    c, msg, _ = timed("cmd/scene", "x" * 2_000_000)
    assert c == "invalid_request" and "MiB" in msg and "api.max_payload_bytes" in msg
    far = [{"center_cm": [500.0 + i, 0.0, 0.0], "diameter_cm": 1.0} for i in range(10_000)]
    c, msg, _ = timed("cmd/scene", {"obstacles": far})
    assert c == "invalid_request", msg
    many = [{"center_cm": [500.0 + i, 0.0, 0.0], "diameter_cm": 1.0} for i in range(200)]
    c, msg, _ = timed("cmd/scene", {"obstacles": many})
    assert c == "invalid_request" and "at most 100" in msg, msg
    c, msg, dt = timed("cmd/move", move(A, speed_scale=1e-6))
    assert c == "invalid_request" and "speed_scale" in msg and dt < 1.0
    c, msg, dt = timed("cmd/move", {"target": {"xyz_cm": A, "pitch_deg": -450}})
    assert c == "invalid_request" and "pitch_deg" in msg and dt < 1.0
    c, msg, dt = timed("cmd/move", move([30.0, 0.0, -5.0]))
    assert c == "collision" and "below the table plane z = 0 cm" in msg and dt < 1.0, msg
    c, msg, dt = timed("cmd/move", move([200.0, 0.0, 0.0]))  # far and low: its reach first
    assert c == "unreachable" and dt < 1.0, msg
    c, msg, dt = timed("cmd/move", {"target": {"xyz_cm": [200, 0, 30], "pitch_deg": -90}})
    assert c == "unreachable" and dt < 1.0, msg
    assert jumps(rig) == [] and runs(rig) == []
    # the paper preset plans in the daemon (its own, larger budget)
    r = client.request_json("cmd/plan", move(CASE1_GOAL, preset="paper"), timeout=40)
    assert r["ok"], r
    assert r["plan"]["arm_clearance_cm"] >= CFG.planner.margin_cm - 1e-6
    assert np.isfinite(r["plan"]["length_cm"])

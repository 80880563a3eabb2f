"""Race trials against the real daemon and fake robot: the arm does only what the daemon says.

Each trial plays one hostile sequence on a homed rig (tests/conftest.py: the fake robot at
9600 baud as its own process, the daemon on its pty, plain Zenoh clients) and judges it from
the fake robot's record, the daemon's journal and what it published. The tests run a few of
each; bench/races.py runs fifty and prints the table.
"""

from __future__ import annotations

import bisect
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from daemon.config import load_config
from daemon.wire.client import Client, NoDaemon
from drivers.labvolt5250.model import TOOL_JOINTS, ArmModel
from tests.conftest import Rig, Watch, runs, wait_for

ARM = ArmModel()
# one tick of the planner's joint speed, twice (the arm lags its setpoint by up to a tick),
# plus a degree: a RUN asking more than this of any axis is a jump
_CFG = load_config()
MAX_STEP_DEG = 2 * _CFG.planner.joint_speed_deg_s * _CFG.period_s + 1.0
CASE1_GOAL = [54.521, 20.685, 15.028]
REPLACEMENT = [40.0, 10.0, 30.0]
BACK = [30.0, 5.0, 65.0]  # near home: where each trial starts its first move from


def move(xyz: list[float], **options: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"target": {"xyz_cm": xyz}}
    if options:
        body["options"] = options
    return body


def counts_series(rig: Rig) -> tuple[list[float], list[list[int]]]:
    ts, cs = [], []
    for r in rig.records():
        if "counts" in r:
            ts.append(r["t"])
            cs.append(r["counts"])
    return ts, cs


def jumps(rig: Rig) -> list[str]:
    """Every RUN asking an axis for more than MAX_STEP_DEG from where the arm was then."""
    ts, cs = counts_series(rig)
    out = []
    for t, target in runs(rig):
        i = bisect.bisect_right(ts, t) - 1
        if i < 0:
            continue
        here, want = ARM.from_counts(cs[i]), ARM.from_counts(target)
        for name in TOOL_JOINTS:
            d = abs(getattr(want, name) - getattr(here, name))
            if d > MAX_STEP_DEG:
                out.append(f"t={t:.2f} s: RUN asks {name} for {d:.1f} deg")
    return out


def ask(client: Client, key: str, body: Any = None, timeout: float = 20) -> dict[str, Any]:
    try:
        reply: dict[str, Any] = client.request_json(key, body, timeout=timeout)
    except NoDaemon as exc:
        return {"ok": False, "error": {"code": "silence", "message": str(exc)}}
    return reply


def code(reply: dict[str, Any]) -> str:
    return "ok" if reply.get("ok") else str(reply["error"]["code"])


@dataclass
class Trial:
    """What one trial showed."""

    replies: dict[str, str] = field(default_factory=dict)  # name -> code
    error_then_runs: int = 0  # RUNs after a reply that said the motion would not run
    runs_after_stop: int = 0  # RUNs after the STOP of an acknowledged stop
    modes_while_running: set[str] = field(default_factory=set)  # published around each RUN
    unjournalled: list[str] = field(default_factory=list)  # outcomes without motion_started
    slot_free_after: bool = True  # a jog at rest afterwards is accepted
    slot_refusal: str = ""  # ... or why not

    @property
    def clean(self) -> bool:
        return (
            self.error_then_runs == 0 and self.runs_after_stop == 0
            and self.modes_while_running <= {"moving", "stopping"}
            and not self.unjournalled and self.slot_free_after
        )  # fmt: skip


def wall_records(rig: Rig) -> list[dict[str, Any]]:
    """The fake robot's record, each line with `wall`: the wall time it arrived."""
    recs = rig.records()
    start = float(recs[0]["started_unix_s"])
    return [{**r, "wall": start + r["t"]} for r in recs if "t" in r]


def rx_lines(rig: Rig, since_wall: float = 0.0) -> list[tuple[float, str]]:
    return [
        (r["wall"], r["rx"].upper())
        for r in wall_records(rig)
        if "rx" in r and r["wall"] >= since_wall
    ]


def modes_around_runs(rig: Rig, watch: Watch, since_wall: float) -> set[str]:
    """The modes published by the ticks that sent the RUNs since `since_wall` (a RUN arrives
    within a tick of the state its tick published)."""
    with watch.lock:
        states = [(s["stamp"], s["mode"]) for s in watch.states]
    out: set[str] = set()
    for t, line in rx_lines(rig, since_wall):
        if not line.startswith("RUN"):
            continue
        near = [m for stamp, m in states if t - 0.2 <= stamp <= t + 0.02]
        out |= set(near[-1:]) if near else {"(none published)"}
    return out


def unjournalled(rig: Rig) -> list[str]:
    """Motions with an outcome in the journal but no `motion_started` record."""
    started, ended = set(), []
    for r in rig.journal_records():
        if r.get("kind") == "motion_started":
            started.add(r["motion_id"])
        elif r.get("kind") in ("motion_done", "motion_aborted"):
            ended.append(r["motion_id"])
    return [m for m in ended if m not in started]


def settle(client: Client, watch: Watch, timeout: float = 30, *replies: dict[str, Any]) -> None:
    """Wait until the motions these replies started have ended, then for `idle` (a state
    received before a reply can be older than the motion it started)."""
    for r in replies:
        if r.get("ok") and r.get("motion_id"):
            mid = r["motion_id"]
            wait_for(lambda mid=mid: watch.motion_ended(mid), timeout, f"the end of motion {mid}")
    watch.wait_mode("idle", timeout)
    time.sleep(0.3)


def slot_is_free(client: Client, watch: Watch) -> str | None:
    """At rest, a small jog is accepted (the slot did not leak) and ends: None, or the jog's
    refusal."""
    r = ask(client, "cmd/jog", {"joint": "base", "delta_deg": 1.0})
    if not r.get("ok"):
        return f"{code(r)}: {r['error']['message']}"
    settle(client, watch, 20, r)
    return None


def replace_while_moving(rig: Rig, client: Client, watch: Watch, after_s: float = 1.0) -> Trial:
    """A move, and `after_s` later its replacement (`replace: true`)."""
    trial = Trial()
    settle(client, watch, 30, ask(client, "cmd/move", move(BACK)))
    t0 = time.time()
    r1 = ask(client, "cmd/move", move(CASE1_GOAL))
    trial.replies["move"] = code(r1)
    time.sleep(after_s)
    r2 = ask(client, "cmd/move", move(REPLACEMENT, replace=True))
    t_reply = time.time()
    trial.replies["replace"] = code(r2)
    settle(client, watch, 30, r1, r2)
    if not r2.get("ok"):
        # the old motion was stopped when the replacement took the slot, before this reply
        trial.error_then_runs = sum(
            line.startswith("RUN") for _, line in rx_lines(rig, t_reply + 0.15)
        )
    trial.modes_while_running = modes_around_runs(rig, watch, t0)
    trial.unjournalled = unjournalled(rig)
    trial.slot_refusal = slot_is_free(client, watch) or ""
    trial.slot_free_after = not trial.slot_refusal
    return trial


def stop_during_replacement_plan(
    rig: Rig, client: Client, other: Client, watch: Watch, stop_after_s: float = 0.2
) -> Trial:
    """A move; its replacement from one session; `stop_after_s` later a stop from another."""
    trial = Trial()
    settle(client, watch, 30, ask(client, "cmd/move", move(BACK)))
    t0 = time.time()
    r1 = ask(client, "cmd/move", move(CASE1_GOAL))
    trial.replies["move"] = code(r1)
    time.sleep(1.0)
    out: dict[str, dict[str, Any]] = {}
    th = threading.Thread(
        target=lambda: out.update(r=ask(client, "cmd/move", move(REPLACEMENT, replace=True)))
    )
    th.start()
    time.sleep(stop_after_s)
    stop = ask(other, "cmd/stop", None, timeout=5)
    t_stop = time.time()
    trial.replies["stop"] = code(stop)
    th.join(30)
    r2 = out.get("r", {"ok": False, "error": {"code": "silence"}})
    trial.replies["replace"] = code(r2)
    settle(client, watch, 30, r1, r2)
    lines = rx_lines(rig, t0)
    # the stop's STOP is on the wire before its reply: the last STOP that arrived by then
    stops = [i for i, (t, line) in enumerate(lines) if line == "STOP" and t <= t_stop + 0.15]
    if stop.get("ok") and stops:
        trial.runs_after_stop = sum(line.startswith("RUN") for _, line in lines[stops[-1] :])
    trial.modes_while_running = modes_around_runs(rig, watch, t0)
    trial.unjournalled = unjournalled(rig)
    trial.slot_refusal = slot_is_free(client, watch) or ""
    trial.slot_free_after = not trial.slot_refusal
    return trial

"""The fault campaign's machinery: one daemon and one fake robot (processes, a real pty at 9600
baud, real Zenoh on loopback: tests/conftest.py's rig), every scenario injected into them in
turn, and the checks every scenario must pass, judged from the fake robot's record (what
really reached the controller) and from what the daemon published.

One rig serves the whole campaign (a scenario starts from `idle`, homed): faults pile up on
one daemon as they would in a lab, each scenario also proves that the previous ones left
nothing behind (threads, child processes, a stale setpoint), and the campaign fits its time
budget. A scenario that leaves the daemon unusable gets a fresh rig for the next one.
"""

from __future__ import annotations

import contextlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from daemon.config import load_config
from daemon.wire.client import Client, NoDaemon
from tests.conftest import STARTUP_S, Rig, Watch, home, make_rig, wait_for
from tests.fixtures_races import jumps

CFG = load_config()
PERIOD_S = CFG.period_s
# a RUN written in the tick before the one that detects a fault may still be on the 9600-baud
# wire (67 bytes: 70 ms) and in the fake robot's pacing: one period and a margin for a loaded
# machine; a daemon that kept streaming shows a RUN every period for the rest of the window
RUN_ALLOWANCE_S = PERIOD_S + 0.2
HARDHOME_TIMEOUT_S = 3.0  # the daemon's, for the campaign (the fake robot homes in 0.5 s)
# above paper case 1's obstacles, the base 81 degrees apart: ~3 s, every joint moving
LONG_TARGETS = ([35.0, 30.0, 50.0], [35.0, -30.0, 50.0])
POWER_CYCLE = "power-cycle"  # not a fault spec: the fake robot is killed and started again

Expect = Literal["link_down", "protocol", "following_error", "limit", "home_failed", "estop"]


@dataclass(frozen=True)
class Scenario:
    """One row of the table: what is done to the controller and what the daemon must say."""

    id: str
    title: str
    inject: str  # a fake robot fault spec (fake_robot/faults.py), or POWER_CYCLE
    expect: Expect | None  # state.fault.code / the fault event's code; None: no fault at all
    during: Literal["move", "jog", "home"] = "move"  # a long move, a short one, or a homing
    link_lost: bool = False  # the daemon loses the controller and must reconnect
    home_after: bool = False  # the position may be lost: `home` is needed after `reset`


SCENARIOS = (
    Scenario("link-drop", "link dropped mid-move (pty closed, back at the path after 0.3 s)",
             "drop:0.3s", "link_down", link_lost=True),
    Scenario("garbage", "64 garbage bytes mid-move", "garbage:64", "protocol"),
    Scenario("silence", "controller silent 2 s mid-move", "silence:2s", "link_down",
             link_lost=True),
    Scenario("delay", "replies delayed 1.5 s (past the 0.3 s tick budget) for 2 s",
             "delay:1.5s:2s", "link_down", link_lost=True),
    Scenario("end-run", "a streamed RUN's >END dropped mid-move", "dropreply:1:>END", None,
             during="jog"),
    Scenario("end-home", "HARDHOME's >END dropped", "dropreply:1:>END", "home_failed",
             during="home", home_after=True),
    Scenario("stuck", "base axis stuck mid-move (2 s)", "stuck:base:2s", "following_error",
             home_after=True),
    Scenario("estop", "e-stop button pressed mid-move", "estop", "estop"),
    Scenario("limit", "shoulder limit switch tripped mid-move", "limit:shoulder", "limit",
             home_after=True),
    Scenario("unplug", "USB adapter unplugged mid-move, back after 1 s as another device",
             "unplug:1s", "link_down", link_lost=True),
    Scenario("power-cycle", "controller killed mid-move and restarted (power cycle)",
             POWER_CYCLE, "link_down", link_lost=True, home_after=True),
)  # fmt: skip


@dataclass
class Row:
    """What one scenario showed, for the table (filled as the checks pass)."""

    scenario: Scenario
    detected: str = "-"
    latency_ms: float | None = None
    runs_after: int | None = None
    link: str = "-"
    recovery: str = "-"
    seconds: float = 0.0
    result: str = "not run"
    notes: list[str] = field(default_factory=list)


def python_threads(pid: int) -> int:
    """The process's threads that run Python (Zenoh's own threads have names of their own)."""
    main = Path(f"/proc/{pid}/comm").read_text().strip()
    tasks = Path(f"/proc/{pid}/task")
    return sum((t / "comm").read_text().strip() == main for t in tasks.iterdir())


def children(pid: int) -> int:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return len(path.read_text().split()) if path.exists() else 0


def _records(path: Path) -> list[dict[str, Any]]:
    out = []
    for line in path.read_text().splitlines() if path.exists() else []:
        with contextlib.suppress(ValueError):
            out.append(json.loads(line))
    return out


class Campaign:
    """The rig, its client and watch, and the baseline every scenario is held to."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self._stack = contextlib.ExitStack()
        self.generation = 0
        self.rig: Rig
        self.client: Client
        self.watch: Watch
        self.records: list[Path] = []  # every record the fake robot wrote (one per power-up)
        self.baseline_threads = 0
        self.baseline_children = 0
        self._log_offset = 0
        self._jog_sign = 1.0
        self.start()

    # ------------------------------------------------------------ life cycle

    def start(self) -> None:
        self.generation += 1
        tmp = self.tmp / f"rig{self.generation}"
        tmp.mkdir()
        env = {"LABVOLT_SERIAL__HARDHOME_TIMEOUT_S": str(HARDHOME_TIMEOUT_S)}
        self.rig = self._stack.enter_context(make_rig(tmp, env=env))
        self.client = self._stack.enter_context(Client(connect=[self.rig.endpoint]))
        assert self.client.wait_alive(STARTUP_S), "the daemon's liveliness token never appeared"
        self.watch = Watch(self.client)
        self.records = [self.rig.record]
        home(self.client, self.watch)
        # warm up every thread and process the daemon keeps (planner, publisher, journal):
        # the baseline is what a daemon that has moved has
        self.watch.wait_done(self.client.request_json("cmd/jog", self.jog()), 30)
        self.baseline_threads = python_threads(self.daemon_pid)
        self.baseline_children = children(self.daemon_pid)
        self._log_offset = self.log_path.stat().st_size if self.log_path.exists() else 0

    def close(self) -> None:
        self._stack.close()

    def restart(self) -> None:
        """A fresh rig after a scenario left this one unusable (said in the table)."""
        with contextlib.suppress(Exception):
            self._stack.close()
        self._stack = contextlib.ExitStack()
        self.start()

    @property
    def daemon_pid(self) -> int:
        assert self.rig.daemon is not None
        return self.rig.daemon.pid

    @property
    def log_path(self) -> Path:
        return self.rig.tmp / "daemon.log"

    # ------------------------------------------------------------ helpers

    def healthy(self) -> bool:
        d, f = self.rig.daemon, self.rig.fake
        return d is not None and d.poll() is None and f is not None and f.poll() is None

    def ready(self) -> bool:
        """Idle and homed, whatever the previous scenario left; False: a fresh rig was needed."""
        try:
            if not self.healthy():
                raise AssertionError("a process of the rig has ended")
            if self.watch.mode() in ("fault", "estop"):
                self.request("cmd/reset")
            if self.watch.mode() in ("unhomed", "fault"):
                self.request("cmd/home")
            self.watch.wait_mode("idle", 10)
        except (AssertionError, NoDaemon):
            self.restart()
            return False
        return True

    def request(self, key: str, body: Any = None, timeout: float = 10.0) -> dict[str, Any]:
        return self.client.request_json(key, body, timeout)

    def long_move(self) -> dict[str, Any]:
        """A move of several seconds from wherever the arm is: to the farther target."""
        here = self.watch.states[-1]["tcp_cm"] if self.watch.states else [0.0, 0.0, 0.0]

        def dist(t: list[float]) -> float:
            return float(sum((a - b) ** 2 for a, b in zip(t, here, strict=True)))

        return {"target": {"xyz_cm": max(LONG_TARGETS, key=dist)}}

    def jog(self) -> dict[str, Any]:
        """A short motion, back and forth, to prove the arm moves again."""
        self._jog_sign = -self._jog_sign
        return {"joint": "base", "delta_deg": 5.0 * self._jog_sign}

    def inject(self, sc: Scenario) -> None:
        if sc.inject == POWER_CYCLE:
            self.rig.kill_fake()
            time.sleep(0.3)  # the controller stays off a moment
            record = self.rig.tmp / f"record-{len(self.records)}.jsonl"
            self.rig.start_fake(record=record)
            self.records.append(record)
        else:
            reply = self.rig.inject(sc.inject)
            assert reply["ok"], reply

    def runs_between(self, t0: float, t1: float) -> list[float]:
        """Wall times of every RUN the controller received in (t0, t1), over every power-up."""
        out = []
        for path in self.records:
            recs = _records(path)
            if not recs:
                continue
            start = float(recs[0]["started_unix_s"])
            for r in recs:
                if r.get("rx", "").upper().startswith("RUN") and t0 < start + r["t"] < t1:
                    out.append(start + r["t"])
        return out

    def dropped_lines(self, t0: float) -> list[str]:
        """Reply lines the fake robot kept from the daemon (dropreply) after wall time t0."""
        recs = _records(self.records[-1])
        start = float(recs[0]["started_unix_s"]) if recs else 0.0
        return [
            str(r["fault"]["line"])
            for r in recs
            if "line" in r.get("fault", {}) and start + r["t"] >= t0
        ]

    def events_since(self, n: int) -> list[dict[str, Any]]:
        with self.watch.lock:
            return list(self.watch.events[n:])

    def wait_event_since(
        self, n: int, kinds: tuple[str, ...], timeout: float, what: str
    ) -> dict[str, Any]:
        def found() -> dict[str, Any] | None:
            return next((e for e in self.events_since(n) if e["kind"] in kinds), None)

        event: dict[str, Any] = wait_for(found, timeout, what)
        return event

    def log_problems(self) -> list[str]:
        """Errors and exceptions the daemon logged since the last look (a crash shows here)."""
        if not self.log_path.exists():
            return []
        with self.log_path.open("rb") as f:
            f.seek(self._log_offset)
            data = f.read()
        self._log_offset += len(data)
        out = []
        for line in data.decode("utf-8", "replace").splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if rec.get("level") in ("error", "critical") or "exception" in rec:
                out.append(f"{rec.get('event')}: {rec.get('exception', '')}"[:300])
        return out

    # ------------------------------------------------------------ one scenario

    def run(self, sc: Scenario, row: Row) -> None:
        """Inject `sc` and check everything the issue asks of it (AssertionError if not)."""
        t_start = time.monotonic()
        if not self.ready():
            row.notes.append("on a fresh rig: the previous scenario left this one unusable")
        watch, rig = self.watch, self.rig
        n0 = len(watch.events)
        runs0 = len(self.runs_between(0, 1e12))
        reply: dict[str, Any] = {}
        if sc.during in ("move", "jog"):
            jog = sc.during == "jog"
            reply = self.request(
                *(("cmd/jog", self.jog()) if jog else ("cmd/move", self.long_move()))
            )
            assert reply["ok"], reply
            n = 1 if jog else 5
            wait_for(lambda: len(self.runs_between(0, 1e12)) >= runs0 + n, 10, "streaming")
            t_inject = time.time()
            self.inject(sc)
        else:
            self.inject(sc)
            t_inject = time.time()
            assert self.request("cmd/home")["ok"]

        if sc.inject.startswith("dropreply"):  # the line really was kept from the daemon
            wait_for(lambda: self.dropped_lines(t_inject), 10, "the dropped line in the record")
        if sc.expect is None:
            self._no_fault(sc, row, reply, n0)
        else:
            self._fault_and_recovery(sc, row, n0, t_inject)

        # the arm moves again, from where it is (no RUN asks for a jump), and nothing is left
        # behind: the daemon's threads and child processes are those it started with
        watch.wait_done(self.request("cmd/jog", self.jog()), 20)
        problems = jumps(rig)
        assert problems == [], problems
        assert self.healthy(), "a process of the rig ended"
        logged = self.log_problems()
        assert logged == [], logged
        threads = python_threads(self.daemon_pid)
        assert threads == self.baseline_threads, (
            f"{threads} Python threads in the daemon, {self.baseline_threads} before"
        )
        assert children(self.daemon_pid) == self.baseline_children
        row.seconds = time.monotonic() - t_start

    def _no_fault(self, sc: Scenario, row: Row, reply: dict[str, Any], n0: int) -> None:
        self.watch.wait_done(reply, 30)
        kinds = [e["kind"] for e in self.events_since(n0)]
        assert "fault" not in kinds and "disconnected" not in kinds, kinds
        row.detected, row.link, row.recovery = "nothing to detect: motion_done", "kept", "none"

    def _fault_and_recovery(self, sc: Scenario, row: Row, n0: int, t_inject: float) -> None:
        watch = self.watch
        kind = "estop" if sc.expect == "estop" else "fault"
        timeout = HARDHOME_TIMEOUT_S + 5 if sc.during == "home" else 8.0
        event = self.wait_event_since(n0, (kind,), timeout, f"the {kind} event")
        t_detect = float(event["stamp"])
        row.latency_ms = (t_detect - t_inject) * 1e3
        if kind == "fault":
            assert event["details"]["code"] == sc.expect, event
        else:
            assert event["details"]["source"] == "controller", event
        row.detected = f"{kind} event: {event['details'].get('code', 'controller')}"

        # the mode and the typed fault in `state`
        mode = "estop" if sc.expect == "estop" else "fault"
        st = watch.wait_mode(mode, 5)
        if mode == "fault":
            assert st["fault"] is not None and st["fault"]["code"] == sc.expect, st["fault"]

        # the link: lost and back (with the homing only where the counts prove it), or kept
        if sc.link_lost:
            conn = self.wait_event_since(n0, ("connected",), 20, "the reconnection")
            assert conn["details"]["homing_kept"] is (not sc.home_after), conn
            row.link = f"reconnected after {float(conn['stamp']) - t_detect:.1f} s"
        else:
            kinds = [e["kind"] for e in self.events_since(n0)]
            assert "disconnected" not in kinds, kinds
            row.link = "kept"
        time.sleep(3 * PERIOD_S)  # the daemon has had ticks to misbehave in

        # no motion until reset: refused, and nothing on the wire
        code = "estop_active" if mode == "estop" else "fault"
        refused = self.request("cmd/move", self.long_move())
        assert not refused["ok"] and refused["error"]["code"] == code, refused
        assert watch.mode() == mode
        assert self.request("cmd/reset")["ok"]
        recovery = ["reset"]
        if sc.home_after:
            watch.wait_mode("unhomed", 5)
            refused = self.request("cmd/move", self.long_move())
            assert not refused["ok"] and refused["error"]["code"] == "not_homed", refused
            assert self.request("cmd/home")["ok"]
            recovery.append("home")
        row.recovery = " + ".join(recovery)

        # the setpoint re-synced to the measured counts before anything moves
        def synced() -> bool:
            s = watch.states[-1]
            return bool(s["mode"] == "idle" and s["setpoint_deg"] == s["joints_deg"])

        wait_for(synced, 10, "idle with the setpoint at the measured position")
        late = self.runs_between(t_detect + RUN_ALLOWANCE_S, time.time())
        row.runs_after = len(late)
        assert late == [], f"{len(late)} RUN lines after the fault was detected"

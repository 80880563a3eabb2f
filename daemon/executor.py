"""The fixed-rate loop: one thread that streams setpoints through the controller session.

The Driver (drivers/labvolt5250/driver.py) owns the wire: reply matching, limit checks on
every setpoint and the following-error check. This loop only decides *what* to send and
*when*. Each tick, on absolute deadlines (no drift): collect the position readings that
have arrived, apply driver events and daemon commands, then `driver.stream()` the next
setpoint of the timed trajectory (RUN at the speed that completes the step within the
tick, plus GET POS, in one write that never blocks) and publish a snapshot. At 9600 baud a
`P` reply arrives during the next tick, so the loop never waits for it.

Blocking session commands (REMOTE, HARDHOME, STOP, SET ESTOP 0) run on a small worker
thread; their outcomes come back through the inbox, so all of this object's state changes
on the loop thread alone. While HARDHOME runs nothing is streamed.

The thread reports to the daemon through `on_event(kind, details)`; the daemon bridges it
into its event loop. `on_tick(snapshot)` is called every tick from this thread.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from daemon.config import DaemonConfig
from daemon.streaming import LoopReport, LoopStats, MotionStream, next_deadline
from drivers.labvolt5250.driver import (
    BadLine,
    Busy,
    Driver,
    DriverError,
    DriverEvent,
    EstopActive,
    EstopPressed,
    FollowingError,
    LimitHit,
    LimitTripped,
    LinkDown,
    NotHomed,
    PositionReading,
    Refused,
    Request,
    SetpointRejected,
    Timeout,
)
from drivers.labvolt5250.link import LinkLost, LinkUp
from drivers.labvolt5250.model import JointPosition

EventSink = Callable[[str, dict[str, Any]], None]
JOINT_NAMES = ("base", "shoulder", "elbow", "wrist_pitch", "wrist_roll")


@dataclass
class Snapshot:
    """What one tick knows, for `state`."""

    stamp: float
    counts: tuple[int, ...] | None
    position: JointPosition | None
    setpoint: JointPosition | None
    motion_id: str | None
    progress: float | None
    report: LoopReport
    link_up: bool


@dataclass
class _Motion:
    stream: MotionStream
    t0: float  # monotonic time of the first setpoint's tick
    last_sent: JointPosition | None = None
    finished_streaming: bool = False
    settle_deadline: float = 0.0


class _Worker:
    """One thread running blocking driver calls in order; each outcome goes to `done`."""

    def __init__(self, done: Callable[[str, DriverError | None], None]) -> None:
        self._jobs: queue.Queue[tuple[str, Callable[[], None]] | None] = queue.Queue()
        self._done = done
        self.busy: str | None = None
        self._thread = threading.Thread(target=self._run, name="labvolt-session", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, what: str, job: Callable[[], None]) -> None:
        self._jobs.put((what, job))

    def idle(self) -> bool:
        return self.busy is None and self._jobs.empty()

    def close(self) -> None:
        self._jobs.put(None)
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while (item := self._jobs.get()) is not None:
            what, job = item
            self.busy = what
            error: DriverError | None = None
            try:
                job()
            except DriverError as exc:
                error = exc
            finally:
                self.busy = None
            self._done(what, error)


class Executor:
    def __init__(
        self,
        cfg: DaemonConfig,
        port: str,
        on_event: EventSink,
        on_tick: Callable[[Snapshot], None],
    ) -> None:
        self.cfg = cfg
        self.arm = cfg.arm
        self.period = cfg.period_s
        self._on_event = on_event
        self._on_tick = on_tick
        self._inbox: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._driver_events: queue.Queue[DriverEvent] = queue.Queue()
        self.driver = Driver(cfg.serial.link(port), cfg.arm, cfg.driver_settings(), self._heard)
        self._worker = _Worker(lambda what, err: self._inbox.put(("done", (what, err))))
        self.stats = LoopStats(self.period, cfg.serial.baud)
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._estop = threading.Event()  # cmd/estop: no RUN may leave while set
        self._wake = threading.Event()  # a caller's command waits in the inbox
        self._ticks: list[Request[PositionReading]] = []
        self._missed = 0
        # a tick's reply may be late by this much before it counts as missed
        self._reply_budget = self.period * (cfg.control.max_missed_replies + 1)
        self._motion: _Motion | None = None
        self._stop_acked_at: float | None = None  # readings sent after this are at rest
        self._stopping = False
        self.counts: tuple[int, ...] | None = None
        self.position: JointPosition | None = None
        self.setpoint: JointPosition | None = None
        self._sync_wanted = False
        self._after_sync: list[str] = []
        self._connected = False
        self._next_remote = 0.0
        self.first_run_at: float | None = None  # monotonic time of the latest motion's 1st RUN

    # ------------------------------------------------------------ control from other threads

    def start(self) -> None:
        self._running.set()
        self._worker.start()
        self.driver.start()
        self._thread = threading.Thread(target=self._loop, name="labvolt-executor", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.driver.close()
        self._worker.close()

    def home(self) -> None:
        self._command("home", None)

    def run_motion(self, stream: MotionStream) -> None:
        self._command("motion", stream)

    def stop(self) -> None:
        self._command("stop", None)

    def estop(self) -> None:
        """Block RUNs now and send STOP at once, even while a session command is running."""
        self._estop.set()
        threading.Thread(target=self._quiet_stop, name="labvolt-estop", daemon=True).start()
        self._command("estop", None)

    def reset(self) -> None:
        self._command("reset", None)

    def _command(self, what: str, arg: Any) -> None:
        """Queue a caller's command and wake the loop: it acts now, not at the next tick.

        Waking re-phases the tick schedule (the deadlines stay absolute from then on), so a
        new motion's first RUN leaves within a millisecond or two of its acceptance instead of
        up to a whole period later.
        """
        self._inbox.put((what, arg))
        self._wake.set()

    # ------------------------------------------------------------ other threads' side

    def _heard(self, event: DriverEvent, _t: float) -> None:
        """Driver events arrive on the serial reader thread; the loop applies them."""
        self._driver_events.put(event)

    def _quiet_stop(self) -> None:
        try:
            self.driver.stop()
        except DriverError as exc:
            self._emit("stop_failed", message=str(exc))

    # ------------------------------------------------------------ the loop

    def _loop(self) -> None:
        deadline = time.monotonic()
        while self._running.is_set():
            woken = self._sleep_until(deadline)
            woke = time.monotonic()
            if woken:
                deadline = woke  # re-phase on a command: its tick is now
            sent = 0
            try:
                sent = self._tick(woke)
            except Exception as exc:  # a bug must stop motion, not kill the thread silently
                self._fault("protocol", f"executor error: {exc!r}")
            deadline, overran = next_deadline(deadline, time.monotonic(), self.period)
            self.stats.tick(deadline - self.period, woke, sent, overran)

    def _sleep_until(self, deadline: float) -> bool:
        """Sleep to the deadline (spinning its last millisecond); True if a command woke us."""
        coarse = deadline - time.monotonic() - 0.001
        if coarse > 0 and self._wake.wait(coarse):
            return True
        while time.monotonic() < deadline:
            if self._wake.is_set():
                return True  # the last millisecond: spin, for sub-ms jitter
        return False

    def _tick(self, now: float) -> int:
        self._wake.clear()  # what woke us is in the inbox, drained below
        self._collect_readings(now)
        self._drain_driver_events()
        self._drain_inbox(now)
        if self.driver.connected and not self._connected:
            self._try_remote(now)
        sent = 0
        if self.driver.connected and self._connected and self._worker.busy != "home":
            sent = self._stream(now)
        self._on_tick(self._snapshot(now))
        return sent

    # ------------------------------------------------------------ streaming

    def _stream(self, now: float) -> int:
        target, speed = self._next_setpoint(now)
        try:
            req = self.driver.stream(target, speed, timeout=self._reply_budget)
        except SetpointRejected as exc:  # the driver's limit check: nothing was sent
            self._fault("joint_limit", str(exc))
            return 0
        except (EstopActive, NotHomed) as exc:
            self._fault("protocol", f"setpoint not sent: {exc}")
            return 0
        except (Busy, LinkDown):  # resynchronising, or the link event is on its way
            return 0
        self._ticks.append(req)
        m = self._motion
        if target is not None and m is not None:
            m.last_sent = self.setpoint = target
            if self.first_run_at is None:
                self.first_run_at = time.monotonic()
            if now - m.t0 + self.period >= m.stream.duration_s:
                m.finished_streaming = True
                m.settle_deadline = now + self.cfg.control.settle_timeout_s
        return req.sent_bytes

    def _next_setpoint(self, now: float) -> tuple[JointPosition | None, int]:
        """The setpoint for the end of this tick, or None (GET POS only)."""
        m = self._motion
        if m is None or self._estop.is_set():
            return None, 0
        if m.finished_streaming:
            if now > m.settle_deadline:
                self._fault("following_error", "the arm did not settle at the goal")
            return None, 0
        target = m.stream.setpoint_at(now - m.t0 + self.period)
        start = m.last_sent or self.setpoint or self.position
        if start is None:
            return None, 0
        ctl = self.cfg.controller
        speed = self.driver.speed_law.speed_for(
            start, target, self.period, ctl.min_speed_pct, ctl.max_speed_pct
        )
        return target, speed

    def _collect_readings(self, now: float) -> None:
        pending: list[Request[PositionReading]] = []
        for req in self._ticks:
            if not req.done() and now < req.deadline:
                pending.append(req)
                continue
            try:
                reading = req.result(0)  # done, or overdue: abandoned as a Timeout
            except FollowingError as exc:
                self._missed = 0
                self._on_reading(exc.reading, req.sent_at)
                if self._motion is not None:
                    self._fault("following_error", str(exc))
                continue
            except Timeout:
                self._silent()
                continue
            except (EstopActive, LimitTripped, DriverError):
                continue  # the driver's event says why; the tick only lost its reading
            self._missed = 0
            self._on_reading(reading, req.sent_at)
        self._ticks = pending

    def _silent(self) -> None:
        self._missed += 1
        if self._missed > self.cfg.control.max_missed_replies:
            self._missed = 0
            self._connected = False  # REMOTE again once the line answers
            self._next_remote = time.monotonic() + self.cfg.serial.reply_timeout_s
            self._abort_motion("fault", "the controller stopped answering GET POS")
            self._emit("link_down", message="the controller stopped answering GET POS")

    def _on_reading(self, reading: PositionReading, sent_at: float) -> None:
        self.counts = tuple(reading.counts)
        self.position = reading.joints
        counts = list(reading.counts)
        if self._sync_wanted:
            self._sync_wanted = False
            self.setpoint = self.position  # re-sync: never a jump to a stale setpoint
            for kind in self._after_sync:  # homed / reset_done count only once re-synced
                self._emit(kind)
            self._after_sync.clear()
            self._emit("synced", counts=counts)
        m = self._motion
        if m is not None and m.finished_streaming and self._arrived(m.stream.goal):
            self._motion = None
            self._emit("motion_done", motion_id=m.stream.motion_id, counts=counts)
        acked = self._stop_acked_at
        if self._stopping and acked is not None and sent_at > acked:
            self._stopping, self._stop_acked_at = False, None
            self.setpoint = self.position
            self._emit("stopped", counts=counts)

    def _arrived(self, goal: JointPosition) -> bool:
        pos = self.position
        if pos is None:
            return False
        tol = self.cfg.control.position_tolerance_deg
        return all(abs(getattr(pos, n) - getattr(goal, n)) <= tol for n in JOINT_NAMES) and abs(
            pos.gripper_mm - goal.gripper_mm
        ) <= max(tol, 0.01)

    # ------------------------------------------------------------ driver events

    def _drain_driver_events(self) -> None:
        while True:
            try:
                event = self._driver_events.get_nowait()
            except queue.Empty:
                return
            if isinstance(event, LinkUp):
                self._connected = False
                self._next_remote = 0.0
            elif isinstance(event, LinkLost):
                self._link_lost(event.reason)
            elif isinstance(event, EstopPressed):
                self._abort_motion("estop", "emergency stop on the controller")
                self._emit("estop", source="controller")
            elif isinstance(event, LimitHit):
                self._fault("limit", f"a limit switch tripped (>LIMIT {event.text})".strip())
            elif isinstance(event, Refused):
                self._fault("controller", f"the controller refused a command (>ERR {event.text})")
            elif isinstance(event, BadLine):
                self.stats.error()
                if self._motion is not None:
                    self._fault("protocol", f"protocol error: {event.error.reason}")
            # MoveDone, HomingStep and Stray need nothing: arrival is judged from positions

    def _link_lost(self, reason: str) -> None:
        self._connected = False
        self._ticks.clear()
        self._abort_motion("fault", f"link lost: {reason}")
        self._emit("link_down", message=reason)

    def _try_remote(self, now: float) -> None:
        if now < self._next_remote or not self._worker.idle():
            return
        self._next_remote = now + max(self.cfg.serial.reply_timeout_s, 1.0)
        self._worker.submit("remote", self.driver.remote)

    # ------------------------------------------------------------ commands

    def _drain_inbox(self, now: float) -> None:
        while True:
            try:
                what, arg = self._inbox.get_nowait()
            except queue.Empty:
                return
            if what == "done":
                self._session_done(*arg)
            elif what == "home":
                self._worker.submit("home", self._home)
            elif what == "motion":
                if self._motion is not None:  # replace: the new plan starts from here
                    mid = self._motion.stream.motion_id
                    self._emit("motion_aborted", motion_id=mid, reason="replaced")
                self._motion = _Motion(arg, t0=now)
                self.first_run_at = None
                self._stopping = False
            elif what == "stop":
                if self._motion is not None:
                    self._abort_motion("stopped", "stop requested")
                self._stopping, self._stop_acked_at = True, None
                self._worker.submit("stop", self.driver.stop)
            elif what == "estop":
                self._abort_motion("estop", "emergency stop requested")
            elif what == "reset":
                self._worker.submit("reset", self.driver.clear_estop)

    def _home(self) -> None:
        if self.driver.moving:
            self.driver.stop()  # HARDHOME is refused while a RUN is still moving
        self.driver.hardhome(lambda text: self._emit("home_progress", step=text))

    def _session_done(self, what: str, error: DriverError | None) -> None:
        if what == "remote":
            if error is None:
                self._connected = True
                self._sync_wanted = True
                self._emit("connected")
        elif what == "home":
            if error is None:
                self._sync_wanted = True
                self._after_sync.append("homed")
            else:
                self._emit("fault", kind="home_failed", message=f"homing failed: {error}")
        elif what == "reset":
            if error is None:
                self._estop.clear()
                self._sync_wanted = True
                self._after_sync.append("reset_done")
            else:
                self._emit("reset_failed", message=str(error))
        elif what == "stop":
            if error is None:
                self._stop_acked_at = time.monotonic()
            elif self._stopping:
                self._stopping = False
                self._emit("fault", kind="controller", message=f"STOP failed: {error}")

    # ------------------------------------------------------------ faults and motion

    def _fault(self, kind: str, message: str) -> None:
        """Stop at once: no RUN from this tick on, STOP on the wire, a typed fault reported."""
        self._abort_motion("fault", message)
        self._worker.submit("fault_stop", self._quiet_stop)
        self._emit("fault", kind=kind, message=message)

    def _abort_motion(self, outcome: str, reason: str) -> None:
        m = self._motion
        if m is None:
            return
        self._motion = None
        self._emit("motion_aborted", motion_id=m.stream.motion_id, reason=reason, outcome=outcome)

    # ------------------------------------------------------------ output

    def _snapshot(self, now: float) -> Snapshot:
        m = self._motion
        return Snapshot(
            stamp=time.time(),
            counts=self.counts,
            position=self.position,
            setpoint=self.setpoint,
            motion_id=m.stream.motion_id if m else None,
            progress=m.stream.progress(now - m.t0) if m else None,
            report=self.stats.report(),
            link_up=self.driver.connected,
        )

    def _emit(self, event: str, /, **details: Any) -> None:
        self._on_event(event, details)

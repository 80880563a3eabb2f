"""The fixed-rate loop: one thread that alone talks to the controller.

Each tick, on absolute deadlines (no drift): apply what the serial reader delivered
(positions, >OK, >END, >ESTOP, >LIMIT, link up/down), check the following error, send
`RUN` with the next setpoint of the timed trajectory (at the speed that completes the step
within the tick) followed by `GET POS`, and publish a snapshot. At 9600 baud a `P` reply
arrives during the next tick, so the loop never waits for it: it uses the newest position.

Session commands (REMOTE, HARDHOME, STOP, SET ESTOP 0) are sent from this thread too; their
`>OK` replies are matched in order, and `>END` lines of streamed RUNs are ignored.
Every RUN passes the arm's joint limits and count ranges first: nothing outside them ever
reaches the wire, whatever the caller asked.

The thread reports to the daemon through `on_event(kind, details)`; the daemon bridges it
into its event loop. `on_tick(snapshot)` is called every tick from this thread.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from daemon.config import DaemonConfig, tick_tx_bytes
from daemon.streaming import (
    LoopReport,
    LoopStats,
    MotionStream,
    choose_speed,
    following_error,
    next_deadline,
)
from drivers.labvolt5250.link import LinkDownError, LinkLost, LinkUp, SerialLink
from drivers.labvolt5250.model import JointLimitViolation, JointPosition
from drivers.labvolt5250.protocol import (
    ClearEstop,
    End,
    Err,
    EstopReply,
    GetPos,
    HardHome,
    LimitReply,
    Ok,
    Position,
    ProtocolError,
    Remote,
    Run,
    Step,
    Stop,
)

EventSink = Callable[[str, dict[str, Any]], None]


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
class _Pending:
    what: str  # remote, home, stop, reset
    deadline: float
    expects_end: bool = False
    got_ok: bool = False


@dataclass
class _Motion:
    stream: MotionStream
    t0: float  # monotonic time of the first setpoint's tick
    recent: deque[JointPosition] = field(default_factory=lambda: deque(maxlen=3))
    last_sent: JointPosition | None = None
    finished_streaming: bool = False
    settle_deadline: float = 0.0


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
        self._replies: queue.Queue[tuple[Any, float]] = queue.Queue()
        self.link = SerialLink(cfg.serial.link(port), self._from_link)
        self.stats = LoopStats(self.period, cfg.serial.baud)
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._estop = threading.Event()  # no RUN may leave while set
        self._pending: deque[_Pending] = deque()
        self._motion: _Motion | None = None
        self._stopping_since: float | None = None
        self.counts: tuple[int, ...] | None = None
        self.position: JointPosition | None = None
        self.setpoint: JointPosition | None = None
        self._sync_wanted = False
        self._after_sync: list[str] = []
        self._connected = False
        self._missed = 0
        self._awaiting_pos = 0
        self._max_counts = [hi for _, hi in self.arm.count_ranges()]
        self._min_counts = [lo for lo, _ in self.arm.count_ranges()]
        self.first_run_at: float | None = None  # monotonic time of the latest motion's 1st RUN
        self.tx_budget_bytes = tick_tx_bytes(cfg)

    # ------------------------------------------------------------ control from other threads

    def start(self) -> None:
        self._running.set()
        self.link.start()
        self._thread = threading.Thread(target=self._loop, name="labvolt-executor", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.link.close()

    def home(self) -> None:
        self._inbox.put(("home", None))

    def run_motion(self, stream: MotionStream) -> None:
        self._inbox.put(("motion", stream))

    def stop(self) -> None:
        self._inbox.put(("stop", None))

    def estop(self) -> None:
        """Stop streaming now: STOP goes out from the caller's thread, RUNs are blocked."""
        self._estop.set()
        with contextlib.suppress(LinkDownError):
            self.link.send([Stop()])
        self._inbox.put(("estop", None))

    def reset(self) -> None:
        self._inbox.put(("reset", None))

    # ------------------------------------------------------------ the reader thread's side

    def _from_link(self, event: Any, stamp: float) -> None:
        if isinstance(event, EstopReply):
            self._estop.set()  # block RUNs at once, before the loop even wakes
        self._replies.put((event, stamp))

    # ------------------------------------------------------------ the loop

    def _loop(self) -> None:
        deadline = time.monotonic()
        while self._running.is_set():
            now = time.monotonic()
            if deadline > now:
                time.sleep(max(deadline - now - 0.001, 0))
                while time.monotonic() < deadline:
                    pass  # the last millisecond: spin, for sub-ms jitter
            woke = time.monotonic()
            sent = 0
            try:
                sent = self._tick(woke)
            except Exception as exc:  # a bug must stop motion, not kill the thread silently
                self._abort_motion("fault", f"executor error: {exc}")
                self._emit("fault", kind="protocol", message=f"executor error: {exc}")
            deadline, overran = next_deadline(deadline, time.monotonic(), self.period)
            self.stats.tick(deadline - self.period, woke, sent, overran)

    def _tick(self, now: float) -> int:
        self._drain_replies(now)
        self._drain_inbox(now)
        self._expire_pending(now)
        sent = 0
        if self.link.is_up and self._connected:
            if self._awaiting_pos:
                self._missed += 1
                if self._missed > self.cfg.control.max_missed_replies + 1:
                    self._missed = 0
                    self._awaiting_pos = 0
                    self._abort_motion("fault", "the controller stopped answering GET POS")
                    self._emit("fault", kind="link_down", message="controller silent")
            cmds: list[Any] = []
            run = self._next_run(now)
            if run is not None:
                cmds.append(run)
            homing = any(p.what == "home" for p in self._pending)
            if not homing:
                cmds.append(GetPos())
                self._awaiting_pos += 1
            if cmds:
                try:
                    sent = self.link.send(cmds)
                    if run is not None and self.first_run_at is None:
                        self.first_run_at = time.monotonic()
                except LinkDownError as exc:
                    self._link_lost(str(exc))
        self._on_tick(self._snapshot(now))
        return sent

    # ------------------------------------------------------------ replies

    def _drain_replies(self, now: float) -> None:
        while True:
            try:
                event, _stamp = self._replies.get_nowait()
            except queue.Empty:
                return
            self._handle_reply(event, now)

    def _handle_reply(self, event: Any, now: float) -> None:
        if isinstance(event, Position):
            self._awaiting_pos = max(self._awaiting_pos - 1, 0)
            self._missed = 0
            self._on_position(event.counts, now)
        elif isinstance(event, Ok):
            for p in self._pending:
                if not p.got_ok:
                    p.got_ok = True
                    if not p.expects_end:
                        self._pending.remove(p)
                        self._completed(p.what)
                    break
        elif isinstance(event, End):
            for p in self._pending:
                if p.expects_end:
                    self._pending.remove(p)
                    self._completed(p.what)
                    break
        elif isinstance(event, Step):
            self._emit("home_progress", step=event.text)
        elif isinstance(event, EstopReply):
            self._estop.set()
            self._pending.clear()
            self._abort_motion("estop", "emergency stop on the controller")
            self._emit("estop", source="controller")
        elif isinstance(event, LimitReply):
            self._pending = deque(p for p in self._pending if p.what == "reset")
            self._abort_motion("fault", "a limit switch tripped")
            self._send_quiet([Stop()])
            self._emit("fault", kind="limit", message="a limit switch tripped (>LIMIT)")
        elif isinstance(event, Err):
            failed = self._pending.popleft() if self._pending else None
            what = failed.what if failed else "a command"
            self._abort_motion("fault", f"controller refused {what} (>ERR)")
            self._emit("fault", kind="controller", message=f"controller refused {what} (>ERR)")
        elif isinstance(event, ProtocolError):
            self.stats.error()
            if self._motion is not None:
                self._abort_motion("fault", f"protocol error: {event.reason}")
                self._emit("fault", kind="protocol", message=f"protocol error: {event.reason}")
        elif isinstance(event, LinkUp):
            self._pending.clear()
            self._connected = False
            self._awaiting_pos = 0
            self._send_pending("remote", [Remote()])
        elif isinstance(event, LinkLost):
            self._link_lost(event.reason)

    def _link_lost(self, reason: str) -> None:
        was = self._connected
        self._connected = False
        self._pending.clear()
        self._awaiting_pos = 0
        self._abort_motion("fault", f"link lost: {reason}")
        if was or not self.link.is_up:
            self._emit("link_down", message=reason)

    def _completed(self, what: str) -> None:
        if what == "remote":
            self._connected = True
            self._sync_wanted = True
            self._emit("connected")
        elif what == "home":
            self._sync_wanted = True
            self._after_sync.append("homed")
        elif what == "reset":
            self._estop.clear()
            self._sync_wanted = True
            self._after_sync.append("reset_done")

    def _on_position(self, counts: tuple[int, ...], now: float) -> None:
        self.counts = tuple(counts)
        self.position = self.arm.from_counts(counts)
        if self._sync_wanted:
            self._sync_wanted = False
            self.setpoint = self.position  # re-sync: never a jump to a stale setpoint
            for kind in self._after_sync:  # homed / reset_done count only once re-synced
                self._emit(kind)
            self._after_sync.clear()
            self._emit("synced", counts=list(counts))
        m = self._motion
        if m is not None:
            msg = following_error(
                self.position,
                list(m.recent),
                self.cfg.control.following_error_deg,
                self.cfg.control.following_error_mm,
            )
            if msg is not None:
                self._abort_motion("fault", f"following error: {msg}")
                self._send_quiet([Stop()])
                self._emit("fault", kind="following_error", message=msg)
                return
            if m.finished_streaming and self._arrived(m.stream.goal):
                self._motion = None
                self._emit("motion_done", motion_id=m.stream.motion_id, counts=list(counts))
        if self._stopping_since is not None and self.setpoint is not None:
            self._stopping_since = None
            self.setpoint = self.position
            self._emit("stopped", counts=list(counts))

    def _arrived(self, goal: JointPosition) -> bool:
        pos = self.position
        if pos is None:
            return False
        tol = self.cfg.control.position_tolerance_deg
        return all(
            abs(getattr(pos, n) - getattr(goal, n)) <= tol
            for n in ("base", "shoulder", "elbow", "wrist_pitch", "wrist_roll")
        ) and abs(pos.gripper_mm - goal.gripper_mm) <= max(tol, 0.01)

    # ------------------------------------------------------------ commands

    def _drain_inbox(self, now: float) -> None:
        while True:
            try:
                what, arg = self._inbox.get_nowait()
            except queue.Empty:
                return
            if what == "home":
                self._send_pending("home", [HardHome()], expects_end=True)
            elif what == "motion":
                if self._motion is not None:  # replace: the new plan starts from here
                    self._emit(
                        "motion_aborted", motion_id=self._motion.stream.motion_id,
                        reason="replaced",
                    )  # fmt: skip
                self._motion = _Motion(arg, t0=now)
                self.first_run_at = None
                self._stopping_since = None
            elif what == "stop":
                if self._motion is not None:
                    self._abort_motion("stopped", "stop requested")
                self._send_quiet([Stop()])
                self._stopping_since = now
                self._sync_wanted = True
            elif what == "estop":
                self._pending.clear()
                self._abort_motion("estop", "emergency stop requested")
            elif what == "reset":
                self._send_pending("reset", [ClearEstop()])

    def _send_pending(self, what: str, cmds: list[Any], expects_end: bool = False) -> None:
        timeout = (
            self.cfg.serial.hardhome_timeout_s
            if what == "home"
            else self.cfg.serial.reply_timeout_s
        )
        self._pending.append(_Pending(what, time.monotonic() + timeout, expects_end))
        if not self._send_quiet(cmds):
            self._pending.pop()

    def _send_quiet(self, cmds: list[Any]) -> bool:
        try:
            self.link.send(cmds)
            return True
        except LinkDownError as exc:
            self._link_lost(str(exc))
            return False

    def _expire_pending(self, now: float) -> None:
        for p in list(self._pending):
            if now > p.deadline:
                self._pending.remove(p)
                kind = "home_failed" if p.what == "home" else "timeout"
                self._emit("fault", kind=kind, message=f"no reply to {p.what} in time")

    # ------------------------------------------------------------ streaming

    def _next_run(self, now: float) -> Run | None:
        m = self._motion
        if m is None or self._estop.is_set() or m.finished_streaming:
            if m is not None and m.finished_streaming and now > m.settle_deadline:
                self._abort_motion("fault", "the arm did not settle at the goal")
                self._emit("fault", kind="following_error", message="did not settle at the goal")
            return None
        t = now - m.t0 + self.period  # where the arm should be at the end of this tick
        target = m.stream.setpoint_at(t)
        start = m.last_sent or self.setpoint or self.position
        if start is None:
            return None
        try:
            counts = self._checked_counts(target)
        except JointLimitViolation as exc:
            self._abort_motion("fault", f"setpoint refused: {exc}")
            self._emit("fault", kind="joint_limit", message=f"setpoint refused: {exc}")
            return None
        speed = choose_speed(start, target, self.period, self.cfg.controller)
        m.last_sent = target
        m.recent.append(target)
        self.setpoint = target
        if t >= m.stream.duration_s:
            m.finished_streaming = True
            m.settle_deadline = now + self.cfg.control.settle_timeout_s
        reserved = self.cfg.controller.run_fixed_fields
        return Run(speed=speed, counts=counts, reserved=reserved)

    def _checked_counts(self, target: JointPosition) -> tuple[int, int, int, int, int, int]:
        self.arm.check_limits(target)
        counts = self.arm.to_counts(target)
        for axis, c in enumerate(counts):
            if not self._min_counts[axis] <= c <= self._max_counts[axis]:
                raise JointLimitViolation(
                    f"axis {axis} counts", c, self._min_counts[axis], self._max_counts[axis]
                )
        return counts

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
            link_up=self.link.is_up,
        )

    def _emit(self, kind: str, **details: Any) -> None:
        self._on_event(kind, details)

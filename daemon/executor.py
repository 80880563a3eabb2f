"""The fixed-rate loop: one thread that streams setpoints through the controller session.

The Driver (drivers/labvolt5250/driver.py) owns the wire: reply matching, limit checks on
every setpoint and the following-error check. This loop only decides *what* to send and
*when*. Each tick, on absolute deadlines that nothing re-phases (a command waits for the
next tick, so no caller can add ticks to the link's budget): collect the position readings
that have arrived, apply driver events and the daemon's commands, then `driver.stream()` the
next setpoint (RUN at the speed that completes the step within the tick, plus GET POS, in one
write that never blocks) and publish a snapshot. At 9600 baud a `P` reply arrives during the
next tick, so the loop never waits for it.

Safety rules kept here:
- A motion starts only at a tick where the measured pose is still the one it was planned
  from, its scene is still the daemon's, and its acceptance is recent (StartMotion).
- The trajectory clock advances one period per tick, never by the wall clock: a late tick
  continues where the last setpoint left off, and a tick later than
  `control.max_late_periods` stops the motion with an `overrun` fault. The arm never skips
  ahead along (or off) its path.
- Every STOP, and an e-stop from any thread, goes out at once (driver.send_stop /
  latch_estop), never queued behind a blocking command; a STOP also ends a HARDHOME.

Blocking session commands (the reconnection probe and REMOTE, HARDHOME, SET ESTOP 0) run on
one worker thread; their outcomes come back through the inbox, so this object's state
changes on the loop thread alone. While HARDHOME runs nothing is streamed.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from daemon.config import DaemonConfig
from daemon.loop_events import (
    AbortOutcome,
    Connected,
    EstopSeen,
    Fault,
    Home,
    Homed,
    HomingEnded,
    HomingProgress,
    LinkDown,
    LoopCommand,
    LoopEvent,
    MotionAborted,
    MotionDone,
    MotionRefused,
    MotionStarted,
    Reset,
    ResetDone,
    ResetFailed,
    StartMotion,
    StopMotion,
    Stopped,
    Synced,
)
from daemon.realtime import promote_current_thread
from daemon.streaming import LoopReport, LoopStats, MotionStream, next_deadline
from daemon.wire.schema import FaultKind
from drivers.labvolt5250.driver import (
    BadLine,
    Busy,
    ControllerError,
    Driver,
    DriverError,
    DriverEvent,
    EstopActive,
    EstopPressed,
    FollowingError,
    HomingAborted,
    LimitHit,
    LimitTripped,
    NotHomed,
    PositionReading,
    Refused,
    Request,
    SetpointRejected,
    Timeout,
)
from drivers.labvolt5250.driver import LinkDown as DriverLinkDown
from drivers.labvolt5250.link import LinkLost, LinkUp
from drivers.labvolt5250.model import JOINTS, JointPosition
from drivers.labvolt5250.protocol import Counts

INBOX_SIZE = 64


class InboxFull(RuntimeError):
    """The loop has not taken its last INBOX_SIZE commands: it is stalled."""


@dataclass(frozen=True)
class Measured:
    """The latest position reading, as one value (read by other threads without a lock)."""

    counts: Counts
    position: JointPosition
    t: float  # monotonic time the P line arrived


@dataclass(frozen=True)
class Snapshot:
    """What one tick knows, for `state`."""

    tick: int  # the tick's number: `state.seq`
    stamp: float
    counts: Counts | None
    position: JointPosition | None
    setpoint: JointPosition | None
    motion_id: str | None
    progress: float | None
    report: LoopReport
    link_up: bool


@dataclass
class _Motion:
    stream: MotionStream
    t_s: float = 0.0  # trajectory time of the last setpoint sent (one period per tick)
    finished_streaming: bool = False
    settle_deadline: float = 0.0


@dataclass(frozen=True)
class _EstopNow:
    """cmd/estop, already latched in the driver: the loop drops its motion."""


@dataclass(frozen=True)
class _JobDone:
    what: str
    value: object
    error: DriverError | None


@dataclass(frozen=True)
class _Probe:
    """What the reconnection job learnt: did the controller keep its REMOTE session (None:
    not asked), and the first position after REMOTE."""

    session_kept: bool | None
    reading: PositionReading


_Inbox = LoopCommand | _EstopNow | _JobDone


class _Worker:
    """One thread running blocking driver calls in order; each outcome goes to `done`."""

    def __init__(self, done: Callable[[_JobDone], None]) -> None:
        self._jobs: queue.Queue[tuple[str, Callable[[], object]] | None] = queue.Queue(8)
        self._done = done
        self.busy: str | None = None
        self.queued: set[str] = set()
        self._thread = threading.Thread(target=self._run, name="labvolt-session", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, what: str, job: Callable[[], object]) -> bool:
        """Queue `job` unless one of its kind is already waiting or running (False)."""
        if what in self.queued or self.busy == what:
            return False
        self.queued.add(what)
        self._jobs.put((what, job))
        return True

    def idle(self) -> bool:
        return self.busy is None and not self.queued

    def close(self) -> None:
        self._jobs.put(None)
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while (item := self._jobs.get()) is not None:
            what, job = item
            self.busy = what
            self.queued.discard(what)
            value: object = None
            error: DriverError | None = None
            try:
                value = job()
            except DriverError as exc:
                error = exc
            finally:
                self.busy = None
            self._done(_JobDone(what, value, error))


class Executor:
    def __init__(
        self,
        cfg: DaemonConfig,
        port: str,
        on_event: Callable[[LoopEvent], None],
        on_tick: Callable[[Snapshot], None],
        scene_version: Callable[[], int] = lambda: 0,
    ) -> None:
        self.cfg = cfg
        self.arm = cfg.arm
        self.period = cfg.period_s
        self._on_event = on_event
        self._on_tick = on_tick
        self._scene_version = scene_version
        self._inbox: queue.Queue[_Inbox] = queue.Queue(INBOX_SIZE)
        self._driver_events: queue.Queue[DriverEvent] = queue.Queue()
        self.driver = Driver(
            cfg.serial.link(port), cfg.arm, cfg.driver_settings(), self._heard,
            thread_setup=self._promote,
        )  # fmt: skip
        self._worker = _Worker(self._job_done)
        self.stats = LoopStats(self.period, cfg.serial.baud)
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._estop = threading.Event()  # cmd/estop: no motion may start while set
        self._ticks: list[Request[PositionReading]] = []
        self._missed = 0
        # a tick's reply may be late by this much before it counts as missed
        self._reply_budget = self.period * (cfg.control.max_missed_replies + 1)
        self._max_late_s = self.period * cfg.control.max_late_periods
        self._motion: _Motion | None = None
        self._pending: StartMotion | None = None  # starts at this tick's RUN, if still valid
        self._stop_req: Request[None] | None = None  # the STOP whose >OK we wait for
        self._stop_acked_at: float | None = None  # readings sent after this are at rest
        self._stopping = False
        self._last_stop_at = -1e9
        self.measured: Measured | None = None
        self.setpoint: JointPosition | None = None
        self._outage_ref: tuple[Counts, Counts] | None = None
        self._sync_wanted = False
        self._after_sync: list[LoopEvent] = []
        self._connected = False
        self._next_remote = 0.0
        self._home_steps = 0
        self.realtime: dict[str, str | None] = {}  # thread -> why not real-time (None: it is)

    def _promote(self) -> None:
        """On the thread that calls it: SCHED_FIFO if allowed (daemon/realtime.py)."""
        why = promote_current_thread(self.cfg.control.realtime_priority)
        self.realtime[threading.current_thread().name] = why

    @property
    def position(self) -> JointPosition | None:
        m = self.measured
        return None if m is None else m.position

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

    def submit(self, command: LoopCommand) -> None:
        """Hand a command to the loop; it acts at its next tick. InboxFull if it is stalled."""
        self._put(command)

    def estop(self) -> None:
        """Latch now, from any thread: no RUN, MOVE or HARDHOME leaves after this returns,
        STOP is on its way, and the loop drops its motion at its next tick."""
        self._estop.set()
        self.driver.latch_estop()
        with contextlib.suppress(InboxFull):  # the latch above already holds the arm
            self._put(_EstopNow())

    def _put(self, item: _Inbox) -> None:
        try:
            self._inbox.put_nowait(item)
        except queue.Full:
            raise InboxFull("the control loop is not taking commands") from None

    # ------------------------------------------------------------ other threads' side

    def _heard(self, event: DriverEvent, _t: float) -> None:
        """Driver events arrive on the serial reader thread; the loop applies them."""
        self._driver_events.put(event)

    def _job_done(self, done: _JobDone) -> None:
        self._inbox.put(done)  # blocking put: a job's outcome is never dropped

    # ------------------------------------------------------------ the loop

    def _loop(self) -> None:
        self._promote()
        spin = self.realtime.get(threading.current_thread().name) is not None
        deadline = previous = time.monotonic()
        while self._running.is_set():
            _sleep_until(deadline, spin)
            woke = time.monotonic()
            # late = the gap since the previous tick beyond a period, whether this one woke
            # late or the previous one ran long: the arm has waited that long for a setpoint
            late, previous = woke - previous - self.period, woke
            sent = 0
            try:
                sent = self._tick(woke, late)
            except Exception as exc:  # a bug must stop motion, not kill the thread silently
                self._fault("protocol", f"executor error: {exc!r}")
            deadline, overran = next_deadline(deadline, time.monotonic(), self.period)
            self.stats.tick(deadline - self.period, woke, sent, overran)

    def _tick(self, now: float, late_s: float) -> int:
        self._collect_readings(now)
        self._drain_driver_events()
        self._drain_inbox(now)
        self._check_stop(now)
        if self.driver.connected and not self._connected:
            self._try_reconnect(now)
        sent = 0
        if self.driver.connected and self._connected and self._worker.busy != "home":
            if late_s > self._max_late_s and self._motion is not None:
                self._fault(
                    "overrun",
                    f"the control loop ran {late_s * 1e3:.0f} ms late (limit "
                    f"{self._max_late_s * 1e3:.0f} ms, control.max_late_periods): stopped",
                )
            sent = self._stream(now)
        self._on_tick(self._snapshot())
        return sent

    # ------------------------------------------------------------ streaming

    def _stream(self, now: float) -> int:
        first = self._begin_pending(now)
        target, speed, t_next = self._next_setpoint(now)
        try:
            req = self.driver.stream(target, speed, timeout=self._reply_budget)
        except SetpointRejected as exc:  # the driver's limit check: nothing was sent
            self._fault("joint_limit", str(exc))
            return 0
        except (EstopActive, NotHomed) as exc:
            self._fault("protocol", f"setpoint not sent: {exc}")
            return 0
        except (Busy, DriverLinkDown):  # resynchronising, or the link event is on its way
            if first is not None:
                self._motion = None
                self._emit(MotionRefused(first, "the serial line is resynchronising; try again"))
            return 0
        self._ticks.append(req)
        m = self._motion
        if target is not None and m is not None:
            m.t_s = t_next  # only a setpoint that left moves the trajectory clock on
            self.setpoint = target
            if first is not None:
                self._emit(MotionStarted(first))
            if m.t_s >= m.stream.duration_s:
                m.finished_streaming = True
                m.settle_deadline = now + self.cfg.control.settle_timeout_s
        return req.sent_bytes

    def _begin_pending(self, now: float) -> str | None:
        """Start the pending motion if it still holds (its id), else refuse it (None)."""
        cmd, self._pending = self._pending, None
        if cmd is None:
            return None
        why = self._start_problem(cmd, now)
        if why is not None:
            self._emit(MotionRefused(cmd.stream.motion_id, why))
            return None
        self._motion = _Motion(cmd.stream)
        return cmd.stream.motion_id

    def _start_problem(self, cmd: StartMotion, now: float) -> str | None:
        """Why `cmd` may not start at this tick (None: it may)."""
        if self._estop.is_set():
            return "the emergency stop is latched"
        if now > cmd.not_after:
            late = (now - cmd.not_after) * 1e3
            return f"the control loop reached it {late:.0f} ms after its start deadline"
        if cmd.scene_version != self._scene_version():
            return "the scene changed after the motion was planned"
        if self._motion is not None or self._stopping or self._sync_wanted:
            return "the arm is not at rest with a re-synced setpoint"
        m = self.measured
        if m is None or now - m.t > 3 * self.period + self._reply_budget:
            return "no fresh position reading of the arm"
        name, off = _largest_offset(m.position, cmd.stream.start)
        if off > cmd.start_tolerance_deg:
            unit = "mm" if name == "gripper_mm" else "deg"
            return (
                f"the arm is {off:.2f} {unit} ({name}) from the pose the motion was planned "
                f"from (tolerance {cmd.start_tolerance_deg:g}); plan again"
            )
        return None

    def _next_setpoint(self, now: float) -> tuple[JointPosition | None, int, float]:
        """The setpoint for the end of this tick (None: GET POS only), its RUN speed, and
        the trajectory time it belongs to: one period after the last one sent."""
        m = self._motion
        if m is None or self._estop.is_set():
            return None, 0, 0.0
        if m.finished_streaming:
            if now > m.settle_deadline:
                self._fault("following_error", "the arm did not settle at the goal")
            return None, 0, m.t_s
        start = self.setpoint if m.t_s > 0 else m.stream.start
        t_next = min(m.t_s + self.period, m.stream.duration_s)
        target = m.stream.setpoint_at(t_next)
        ctl = self.cfg.controller
        speed = self.driver.speed_law.speed_for(
            start or target, target, self.period, ctl.min_speed_pct, ctl.max_speed_pct
        )
        return target, speed, t_next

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
            self._next_remote = time.monotonic() + self.cfg.serial.reply_timeout_s
            self._lost("the controller stopped answering GET POS")

    def _on_reading(self, reading: PositionReading, sent_at: float) -> None:
        counts = reading.counts
        self.measured = Measured(counts, reading.joints, reading.t)
        if self._sync_wanted:
            self._sync_wanted = False
            self.setpoint = reading.joints  # re-sync: never a jump to a stale setpoint
            for event in self._after_sync:  # homed / reset count only once re-synced
                self._emit(event)
            self._after_sync.clear()
            self._emit(Synced(counts))
        m = self._motion
        if m is not None and m.finished_streaming and self._arrived(m.stream.goal):
            self._motion = None
            self._emit(MotionDone(m.stream.motion_id, counts))
        acked = self._stop_acked_at
        if self._stopping and acked is not None and sent_at > acked:
            self._stopping, self._stop_acked_at = False, None
            self.setpoint = reading.joints
            self._emit(Stopped(counts))

    def _arrived(self, goal: JointPosition) -> bool:
        pos = self.position
        if pos is None:
            return False
        tol = self.cfg.control.position_tolerance_deg
        return all(abs(getattr(pos, n) - getattr(goal, n)) <= tol for n in JOINTS) and abs(
            pos.gripper_mm - goal.gripper_mm
        ) <= max(tol, 0.01)

    # ------------------------------------------------------------ driver events

    def _drain_driver_events(self) -> None:
        while True:
            try:
                event = self._driver_events.get_nowait()
            except queue.Empty:
                return
            match event:
                case LinkUp():
                    self._connected = False
                    self._next_remote = 0.0
                case LinkLost(reason=reason):
                    self._lost(f"link lost: {reason}")
                case EstopPressed():
                    self._estop.set()
                    self._drop_motion("estop", "emergency stop on the controller")
                    self._emit(EstopSeen("controller"))
                case LimitHit(text=text):
                    self._fault("limit", f"a limit switch tripped (>LIMIT {text})".strip())
                case Refused(text=text):
                    self._fault("controller", f"the controller refused a command (>ERR {text})")
                case BadLine(error=error):
                    self.stats.error()
                    if self._motion is not None:
                        self._fault("protocol", f"protocol error: {error.reason}")
                case _:
                    pass  # MoveDone, HomingStep, Stray: arrival is judged from positions

    def _lost(self, message: str) -> None:
        """The controller is unreachable: stop streaming, remember where the arm was."""
        if self._connected and self.measured is not None:
            here = self.measured.counts
            sent = self.setpoint
            self._outage_ref = (here, self.arm.to_counts(sent) if sent else here)
        self._connected = False
        self._ticks.clear()
        self.driver.forget_motion()  # what was sent since it fell silent may never have arrived
        self._drop_motion("fault", message)
        self._emit(LinkDown(message))

    def _try_reconnect(self, now: float) -> None:
        if now < self._next_remote or not self._worker.idle():
            return
        self._next_remote = now + max(self.cfg.serial.reply_timeout_s, 1.0)
        self._worker.submit("connect", self._reconnect)

    def _reconnect(self) -> _Probe:
        """Worker job: did the controller keep its session, then REMOTE and read the counts.

        A controller that lost power answers commands before REMOTE with `>ERR` (assumed:
        controller.err_before_remote), so a GET POS before REMOTE tells a power cycle from
        an unplugged cable; the counts after REMOTE tell whether the axes moved meanwhile.
        """
        kept: bool | None = None
        if self.cfg.controller.err_before_remote:
            try:
                self.driver.read_position()
                kept = True
            except ControllerError:
                kept = False
        self.driver.remote()
        return _Probe(kept, self.driver.read_position())

    def _homing_kept(self, probe: _Probe) -> tuple[bool, str]:
        """Whether the homing survived the outage: only if the counts prove it."""
        ctl = self.cfg.controller
        ref = self._outage_ref
        if ref is None:
            return False, "no homing to keep"
        if ctl.homing_after_link_loss == "lost":
            return False, "controller.homing_after_link_loss = 'lost'"
        if probe.session_kept is False:
            return False, "the controller lost its session (power cycle or reset): home again"
        tol = ctl.homing_counts_tolerance
        for axis, c, a, b in zip(
            ("gripper", "wrist_roll", "wrist_pitch", "elbow", "shoulder", "base"),
            probe.reading.counts,
            *ref,
            strict=True,
        ):
            if not min(a, b) - tol <= c <= max(a, b) + tol:
                return False, (
                    f"the {axis} counts jumped to {c} (were {a}, last sent {b}): the controller "
                    "lost its position; home again"
                )
        return True, "the counts match the last position: homing kept"

    # ------------------------------------------------------------ commands

    def _drain_inbox(self, now: float) -> None:
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                return
            match item:
                case _JobDone():
                    self._session_done(item)
                case StartMotion():
                    if self._pending is not None:
                        self._emit(MotionRefused(item.stream.motion_id, "another motion waits"))
                    else:
                        self._pending = item
                case StopMotion():
                    self._stop()
                case Home():
                    self._home_steps = 0
                    self._worker.submit("home", self._home)
                case Reset():
                    self._worker.submit("reset", self.driver.clear_estop)
                case _EstopNow():
                    self._drop_motion("estop", "emergency stop requested")

    def _stop(self) -> None:
        """Controlled stop: drop the motion, STOP now (a HARDHOME in progress ends with it).

        With nothing known to move, one STOP a second is enough: a flood of stop requests
        must not fill the link (the ticks' bytes come first)."""
        moving = self._motion is not None or self._pending is not None or self.driver.moving
        self._drop_motion("stopped", "stop requested")
        if self._worker.busy == "home":
            with contextlib.suppress(DriverError):
                self.driver.send_stop()  # the HARDHOME job ends with HomingAborted
            return
        now = time.monotonic()
        if not moving and now - self._last_stop_at < 1.0:
            return
        self._last_stop_at = now
        self._stopping, self._stop_acked_at = True, None
        try:
            self._stop_req = self.driver.send_stop()
        except DriverLinkDown:
            self._stopping, self._stop_req = False, None
            return
        if self._stop_req is None:  # sent raw while resynchronising: at rest from now on
            self._stop_acked_at = time.monotonic()

    def _check_stop(self, now: float) -> None:
        req = self._stop_req
        if req is None or not (req.done() or now >= req.deadline):
            return
        self._stop_req = None
        try:
            req.result(0)
        except DriverError as exc:
            if self._stopping:
                self._stopping = False
                self._fault("controller", f"STOP was not acknowledged: {exc}")
            return
        self._stop_acked_at = req.sent_at

    def _home(self) -> None:
        if self.driver.moving:
            self.driver.stop()  # HARDHOME is refused while a RUN is still moving
        self.driver.hardhome(self._home_step)

    def _home_step(self, text: str) -> None:
        """On the serial reader thread: one `>STEP` line."""
        self._home_steps += 1
        self._emit(HomingProgress(text, self._home_steps, self.cfg.controller.hardhome_steps))

    def _session_done(self, done: _JobDone) -> None:
        error = done.error
        match done.what:
            case "connect":
                if error is None and isinstance(done.value, _Probe):
                    kept, why = self._homing_kept(done.value)
                    self.driver.homed = kept
                    self._outage_ref = None
                    self._connected = True
                    self._sync_wanted = True
                    self._emit(Connected(kept, why))
            case "home":
                if error is None:
                    self.setpoint = None
                    self._sync_wanted = True
                    self._after_sync.append(Homed())
                else:
                    stopped = isinstance(error, HomingAborted | EstopActive)
                    self._emit(HomingEnded(f"homing ended unhomed: {error}", stopped))
            case "reset":
                if error is None:
                    self._estop.clear()
                    self._sync_wanted = True
                    self._after_sync.append(ResetDone())
                elif isinstance(error, ControllerError):
                    self._emit(
                        ResetFailed(
                            "the controller refused SET ESTOP 0 (>ERR): is its emergency-stop "
                            "button still pressed? Release it, then reset again",
                            refused=True,
                        )
                    )
                else:
                    self._emit(ResetFailed(f"SET ESTOP 0 failed: {error}", refused=False))

    # ------------------------------------------------------------ faults and motion

    def _fault(self, kind: FaultKind, message: str) -> None:
        """Stop at once: no RUN from this tick on, STOP on the wire, a typed fault reported."""
        self._drop_motion("fault", message)
        with contextlib.suppress(DriverError):
            self.driver.send_stop()
        self._emit(Fault(kind, message))

    def _drop_motion(self, outcome: AbortOutcome, reason: str) -> None:
        """End the motion (or the one about to start) without another setpoint."""
        pending, self._pending = self._pending, None
        if pending is not None:
            self._emit(MotionRefused(pending.stream.motion_id, f"{outcome}: {reason}"))
        m, self._motion = self._motion, None
        if m is not None:
            self._emit(MotionAborted(m.stream.motion_id, reason, outcome))

    # ------------------------------------------------------------ output

    def _snapshot(self) -> Snapshot:
        m = self._motion
        meas = self.measured
        return Snapshot(
            tick=self.stats.ticks + 1,
            stamp=time.time(),
            counts=meas.counts if meas else None,
            position=meas.position if meas else None,
            setpoint=self.setpoint,
            motion_id=m.stream.motion_id if m else None,
            progress=m.stream.progress(m.t_s) if m else None,
            report=self.stats.report(),
            link_up=self.driver.connected,
        )

    def _emit(self, event: LoopEvent) -> None:
        self._on_event(event)


def _largest_offset(a: JointPosition, b: JointPosition) -> tuple[str, float]:
    """The joint (or gripper) where two poses differ most, and by how much (deg / mm)."""
    worst = ("", 0.0)
    for name in (*JOINTS, "gripper_mm"):
        off = abs(float(getattr(a, name)) - float(getattr(b, name)))
        if off > worst[1]:
            worst = (name, off)
    return worst


def _sleep_until(deadline: float, spin: bool) -> None:
    """Sleep to the deadline; at normal priority spin its last millisecond for sub-ms
    jitter (a real-time thread wakes on time, and must not hold a CPU spinning)."""
    coarse = deadline - time.monotonic() - (0.001 if spin else 0.0)
    if coarse > 0:
        time.sleep(coarse)
    while spin and time.monotonic() < deadline:
        pass

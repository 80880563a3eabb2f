"""The controller session over a SerialLink: a thin threaded shell around session.Session.

Every rule of the session (reply matching, resync, `>END` bookkeeping, limit and e-stop
checks, following error) is in session.py, pure and tested in simulated time. This module
only adds the I/O: the link, one lock, futures (`Request.result()`), the event callback and
queue, and the clock.

One lock holds the session and the wire's order together: a request is checked, registered
and written in one breath, so requests are registered in the order their bytes go out, and
an e-stop latched by another thread a moment ago always wins against a RUN on its way.
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from typing import Generic, TypeVar, cast

from drivers.labvolt5250.errors import (
    Busy,
    ControllerError,
    DriverError,
    EstopActive,
    FollowingError,
    HomingAborted,
    LimitTripped,
    LinkDown,
    NotHomed,
    ProtocolViolation,
    Rejected,
    Resyncing,
    SetpointRejected,
    Timeout,
)
from drivers.labvolt5250.events import (
    BadLine,
    DriverEvent,
    EstopPressed,
    GripResult,
    HomingStep,
    LimitHit,
    LinkEvent,
    LinkLost,
    LinkUp,
    MoveDone,
    PositionReading,
    Stray,
    UnmatchedErr,
)
from drivers.labvolt5250.link import LinkDownError, LinkSettings, SerialLink
from drivers.labvolt5250.model import ArmModel, JointPosition
from drivers.labvolt5250.protocol import (
    ClearEstop,
    Counts,
    Free,
    GetPos,
    Remote,
    Shutdown,
    Status,
    StatusReport,
    Torque,
)
from drivers.labvolt5250.session import (
    GRIPPER_AXIS,
    MOTION_COMMANDS,
    Completed,
    DriverSettings,
    Failed,
    PlainCommand,
    Progress,
    ReplyTimeouts,
    RequestId,
    Session,
    Write,
)

__all__ = [
    "GRIPPER_AXIS",
    "MOTION_COMMANDS",
    "BadLine",
    "Busy",
    "ControllerError",
    "Driver",
    "DriverError",
    "DriverEvent",
    "DriverSettings",
    "EstopActive",
    "EstopPressed",
    "EventCallback",
    "FollowingError",
    "GripResult",
    "HomingAborted",
    "HomingStep",
    "LimitHit",
    "LimitTripped",
    "LinkDown",
    "LinkLost",
    "LinkUp",
    "MoveDone",
    "NotHomed",
    "PositionReading",
    "ProtocolViolation",
    "Rejected",
    "ReplyTimeouts",
    "Request",
    "Resyncing",
    "SetpointRejected",
    "Stray",
    "Timeout",
    "UnmatchedErr",
]

EventCallback = Callable[[DriverEvent, float], None]

T = TypeVar("T")


class Request(Generic[T]):
    """One outstanding command; `result()` waits for it (a future, thread-safe)."""

    def __init__(self, write: Write, sent_at: float, driver: Driver) -> None:
        self.label = write.label
        self.deadline = write.deadline
        self.sent_at = sent_at
        self.sent_bytes = 0
        self._id = write.request
        self._driver = driver
        self._done = threading.Event()
        self._value: object = None
        self._error: DriverError | None = None

    def done(self) -> bool:
        return self._done.is_set()

    def result(self, timeout: float | None = None) -> T:
        """Wait until done, the request's deadline or `timeout`; then return or raise.

        Giving up (either limit) abandons the request with Timeout, so a tick never waits
        longer than the budget its caller passes. While waiting, the session's deadlines
        are fired from here: when nothing arrives, nothing else would (a stuck axis says
        nothing, yet its waited RUN must be judged at its deadline)."""
        limit = math.inf if timeout is None else time.monotonic() + timeout
        while not self._done.is_set():
            wake = min(limit, self._driver._next_deadline())
            if wake == math.inf:  # the session knows nothing of it: nothing can finish it
                self._driver._abandon(self, time.monotonic())
                break
            if self._done.wait(max(0.0, wake - time.monotonic())):
                break
            now = time.monotonic()
            if now >= limit:
                self._driver._abandon(self, now)
            else:
                self._driver._expire(now)
        if self._error is not None:
            raise self._error
        return cast(T, self._value)

    def _finish(self, value: object = None, error: DriverError | None = None) -> None:
        if not self._done.is_set():
            self._value, self._error = value, error
            self._done.set()


_Later = list[tuple[Callable[[str], None], str] | DriverEvent]
"""What runs after the lock is released: progress callbacks with their text, events."""


class Driver:
    """A session with one Lab-Volt 5250 controller over a serial link.

    Blocking methods (`remote`, `hardhome`, `read_position`, `run`, ...) each wait at most
    their timeout and raise a DriverError subclass. `stream` is the non-blocking form for a
    fixed-rate loop. Events (`>ESTOP`, `>LIMIT`, `>END` of streamed RUNs, link up/down,
    stray lines) go to `on_event` (called from the reader thread) and to the `events` queue.
    """

    def __init__(
        self,
        link: LinkSettings,
        arm: ArmModel | None = None,
        settings: DriverSettings | None = None,
        on_event: EventCallback | None = None,
        thread_setup: Callable[[], object] | None = None,
    ) -> None:
        self._session = Session(arm, settings)
        self.arm = self._session.arm
        self.settings = self._session.settings
        self.speed_law = self._session.speed_law
        self._on_event = on_event
        self.events: queue.Queue[tuple[DriverEvent, float]] = queue.Queue(
            self.settings.event_queue_size
        )
        self.link = SerialLink(link, self._on_link_event, thread_setup=thread_setup)
        self._lock = threading.Lock()
        self._requests: dict[RequestId, Request[object]] = {}
        self._progress: dict[RequestId, Callable[[str], None]] = {}

    # ---- lifecycle -----------------------------------------------------------------

    def start(self, wait_s: float | None = None) -> Driver:
        """Start the link; with `wait_s`, wait that long for the port (LinkDown if not)."""
        self.link.start()
        if wait_s is not None and not self.link.wait_up(wait_s):
            raise LinkDown(f"serial port {self.link.settings.port} did not open in {wait_s} s")
        return self

    def close(self) -> None:
        self.link.close()
        with self._lock:
            self._session.fail_all(LinkDown("driver closed"))
            later = self._settle()
        self._run_later(later, time.monotonic())

    def __enter__(self) -> Driver:
        return self if self.link.started else self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_connected(self, timeout: float) -> bool:
        return self.link.wait_up(timeout)

    # ---- state (the session's) -----------------------------------------------------

    @property
    def connected(self) -> bool:
        return self.link.is_up

    @property
    def last_reading(self) -> PositionReading | None:
        return self._session.last_reading

    @property
    def homed(self) -> bool:
        return self._session.homed

    @homed.setter
    def homed(self, value: bool) -> None:
        """The daemon's verdict after a reconnection (did the homing survive the outage)."""
        with self._lock:
            self._session.homed = value

    @property
    def estop_latched(self) -> bool:
        return self._session.estop_latched

    @property
    def remote_ok(self) -> bool:
        return self._session.remote_ok

    @property
    def moving(self) -> bool:
        """A RUN has been sent whose >END has not arrived."""
        return self._session.moving

    def forget_motion(self) -> None:
        """See Session.forget_motion: the controller was given up for lost (it fell silent)."""
        with self._lock:
            self._session.forget_motion()

    # ---- session commands ----------------------------------------------------------

    def remote(self) -> None:
        """REMOTE: take serial control of the controller (again after a reconnect)."""
        self._ack(Remote())

    def clear_estop(self) -> None:
        """SET ESTOP 0: clear the latch once the button is released."""
        self._ack(ClearEstop())

    def free(self) -> None:
        """Servos off: the arm can be moved by hand (and will fall if unsupported)."""
        self._ack(Free())

    def torque(self) -> None:
        self._ack(Torque())

    def shutdown(self) -> None:
        self._ack(Shutdown())

    def stop(self) -> None:
        """STOP, and wait for its `>OK` (see send_stop)."""
        req = self.send_stop()
        if req is not None:
            req.result()

    def send_stop(self) -> Request[None] | None:
        """STOP now, from any thread, without waiting: its pending `>OK` (None while the line
        resynchronises: then STOP goes out raw, since no reply can be matched).

        A HARDHOME in progress ends here, unhomed: its caller gets HomingAborted now rather
        than waiting out the homing timeout (up to a minute) for an `>END` that never comes.
        """
        req: Request[None] = self._open(self._session.stop, blocking=False)
        return None if req._id is None else req

    def latch_estop(self) -> Request[None] | None:
        """An e-stop from software: no RUN, MOVE or HARDHOME leaves from now on, whoever sends
        it, until clear_estop(); then STOP (send_stop). Non-blocking, from any thread.

        Repeated while latched, the STOP is sent again at most every `stop_repeat_s` (a
        flood of e-stops must not fill the line)."""
        with self._lock:
            stop_now = self._session.latch_estop(time.monotonic())
        if not stop_now:
            return None
        with contextlib.suppress(LinkDown):
            return self.send_stop()
        return None

    def hardhome(
        self, progress: Callable[[str], None] | None = None, timeout: float | None = None
    ) -> None:
        """HARDHOME; `progress` gets each >STEP text (from the reader thread)."""
        req: Request[None] = self._open(
            lambda now: self._session.hardhome(now, timeout_s=timeout), progress=progress
        )
        req.result()

    def read_position(self) -> PositionReading:
        """GET POS: counts and joint units (via the arm's calibration)."""
        req: Request[PositionReading] = self._plain(GetPos())
        return req.result()

    def read_status(self) -> StatusReport:
        """`?`: limit-switch mask and counts (the other tokens undecoded)."""
        req: Request[StatusReport] = self._plain(Status())
        return req.result()

    def jog(self, axis: int, direction: int, speed: int) -> None:
        """MOVE: jog one axis until a switch or stop(); returns at its >OK (>LIMIT: event)."""
        req: Request[None] = self._open(lambda now: self._session.jog(axis, direction, speed, now))
        req.result()

    def gripper_close(self, speed: int | None = None, timeout: float | None = None) -> GripResult:
        """MOVE s 0 -1: close until the fingers meet (>GRIP_CLOSED)."""
        req: Request[GripResult] = self._open(
            lambda now: self._session.gripper_close(speed, now, timeout_s=timeout)
        )
        return req.result()

    def gripper_open(self, mm: float | None = None, speed: int | None = None) -> None:
        """Open to `mm` with a RUN that holds every other axis where it is."""
        width = mm if mm is not None else self.settings.gripper_open_mm
        if width is None:
            width = self.arm.limits.gripper_mm.high
        here = self.read_position().joints
        target = JointPosition(
            here.base, here.shoulder, here.elbow, here.wrist_pitch, here.wrist_roll, width
        )
        self.run(target, self.settings.gripper_speed if speed is None else speed)

    # ---- motion --------------------------------------------------------------------

    def check_setpoint(self, setpoint: JointPosition) -> Counts:
        """The setpoint's counts, or SetpointRejected naming the limit it breaks."""
        return self._session.check_setpoint(setpoint)

    def check_counts(self, counts: Sequence[int]) -> Counts:
        """Raw counts (controller order) checked like a setpoint, relative limits included."""
        return self._session.check_counts(counts)

    def run(
        self,
        setpoint: JointPosition,
        speed: int,
        *,
        wait: bool = True,
        timeout: float | None = None,
    ) -> None:
        """RUN to a checked setpoint; with `wait`, until its >END.

        A waited RUN that does not end in time raises FollowingError naming the
        axis that did not follow (a stuck or blocked joint), or Timeout.
        """
        self._run(self.check_setpoint(setpoint), setpoint, speed, wait, timeout)

    def run_counts(
        self, counts: Sequence[int], speed: int, *, wait: bool = True, timeout: float | None = None
    ) -> None:
        checked = self.check_counts(counts)
        self._run(checked, self.arm.from_counts(checked), speed, wait, timeout)

    def stream(
        self, setpoint: JointPosition | None, speed: int, timeout: float | None = None
    ) -> Request[PositionReading]:
        """One tick of a fixed-rate loop: RUN (if a setpoint) + GET POS in one write.

        Never blocks on the controller: returns the pending position at once (or
        raises if the link is down, the setpoint is refused, or the line is still
        resynchronising). Collect it with `result(budget)`. The RUN expects no
        reply; its `>END` shows up as a MoveDone event. The reading is checked
        against the previous tick's setpoint (FollowingError) and fails with
        EstopActive / LimitTripped if such a line arrived before it.
        """
        return self._open(
            lambda now: self._session.stream(setpoint, speed, now, timeout_s=timeout),
            blocking=False,
        )

    # ---- internals -----------------------------------------------------------------

    def _run(
        self, counts: Counts, target: JointPosition, speed: int, wait: bool, timeout: float | None
    ) -> None:
        if wait and timeout is None and self._session.last_reading is None:
            self._session.check_run(speed)  # refused before the GET POS that times the RUN
            self.read_position()
        req: Request[None] = self._open(
            lambda now: self._session.run(counts, target, speed, now, wait=wait, timeout_s=timeout)
        )
        req.result()

    def _plain(self, cmd: PlainCommand) -> Request[T]:
        return self._open(lambda now: self._session.request(cmd, now))

    def _ack(self, cmd: PlainCommand) -> None:
        req: Request[None] = self._plain(cmd)
        req.result()

    def _open(
        self,
        build: Callable[[float], Write],
        *,
        blocking: bool = True,
        progress: Callable[[str], None] | None = None,
    ) -> Request[T]:
        """Ask the session for a request (`build(now)`) and write it, under the lock.

        A blocking caller waits (up to `resync_max_wait_s`) for the line to resynchronise;
        a non-blocking one gets Resyncing (a Busy) at once."""
        give_up = time.monotonic() + self.settings.resync_max_wait_s
        unsent: LinkDown | None = None
        while True:
            with self._lock:
                now = time.monotonic()
                self._session.heard(self.link.last_rx_monotonic)
                try:
                    write = build(now)
                except Resyncing:
                    if not blocking:
                        raise
                    if now >= give_up:
                        raise ProtocolViolation(
                            "the serial line never went quiet to resynchronise"
                        ) from None
                else:
                    req: Request[T] = Request(write, now, self)
                    try:
                        req.sent_bytes = self._write(write)
                    except LinkDown as exc:
                        unsent = exc
                    else:
                        if write.request is not None:
                            self._requests[write.request] = cast(Request[object], req)
                            if progress is not None:
                                self._progress[write.request] = progress
                    later = self._settle()  # what the request decided (a STOP: the homing)
                    break
            time.sleep(min(0.01, self.settings.resync_quiet_s))
        self._run_later(later, now)
        if unsent is not None:
            raise unsent
        if write.request is None:
            req._finish()
        return req

    def _write(self, write: Write) -> int:
        """Put a Write on the wire (under the lock); LinkDown if it could not go."""
        try:
            return self.link.send(write.commands)
        except LinkDownError as exc:
            self._session.write_failed(write)
            raise LinkDown(str(exc)) from exc

    def _settle(self) -> _Later:
        """Under the lock: write what the session sends on its own, finish the requests it
        decided; return what must run outside the lock (callbacks, events)."""
        later: _Later = []
        for out in self._session.take_outputs():
            match out:
                case Write():
                    # a dead link: LinkLost follows, failing what this write would have judged
                    with contextlib.suppress(LinkDown):
                        self._write(out)
                case Completed(request=rid, value=value):
                    if (req := self._finished(rid)) is not None:
                        req._finish(value)
                case Failed(request=rid, error=error):
                    if (req := self._finished(rid)) is not None:
                        req._finish(error=error)
                case Progress(request=rid, text=text):
                    callback = self._progress.get(rid)
                    if callback is not None:
                        later.append((callback, text))
                case _:
                    later.append(out)
        return later

    def _finished(self, rid: RequestId) -> Request[object] | None:
        """The request the session decided (None: nobody waits for it)."""
        self._progress.pop(rid, None)
        return self._requests.pop(rid, None)

    def _run_later(self, later: _Later, t: float) -> None:
        for item in later:
            if isinstance(item, tuple):
                callback, text = item
                callback(text)
            else:
                self._publish(item, t)

    def _next_deadline(self) -> float:
        with self._lock:
            return self._session.next_deadline()

    def _expire(self, now: float) -> None:
        with self._lock:
            self._session.expire(now)
            later = self._settle()
        self._run_later(later, now)

    def _abandon(self, req: Request[T], now: float) -> None:
        with self._lock:
            if req._id is not None:
                self._session.abandon(req._id, now)
            later = self._settle()
            if req._id is not None:
                self._requests.pop(req._id, None)  # if the session had already let it go
        if not req.done():
            req._finish(error=Timeout(f"{req.label}: no reply within its timeout"))
        self._run_later(later, now)

    def _on_link_event(self, event: LinkEvent, t: float) -> None:
        with self._lock:
            self._session.receive(event, t)
            later = self._settle()
        self._run_later(later, t)

    def _publish(self, event: DriverEvent, t: float) -> None:
        if self._on_event is not None:
            self._on_event(event, t)
        while True:
            try:
                self.events.put_nowait((event, t))
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self.events.get_nowait()  # keep the newest: drop the oldest

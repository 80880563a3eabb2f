"""The controller session: typed commands with timeouts, errors and events over a SerialLink.

The protocol has no sequence numbers, so replies are matched to requests by
order and kind: the controller answers strictly in order, so each reply goes to
the oldest outstanding request that expects that kind of reply. Three rules keep
that sound when things go wrong:

* A request whose prompt reply (`>OK`, `P`, `?`) does not come in time, or a
  line of garbage, leaves the driver *desynchronised*: every other outstanding
  prompt request fails too, late replies are discarded, and nothing new is sent
  until the line has been quiet for `resync_quiet_s`. A late reply can therefore
  never be taken as the answer to a later command (a silently stale position).
* `>END` is only a completion: it ends HARDHOME (only after at least one
  `>STEP`, so the `>END` of a streamed RUN is never mistaken for it), a waited
  RUN, or else is reported as `MoveDone`. Streamed RUNs expect no reply at all.
* `>ESTOP` and `>LIMIT` fail pending motion at once and are always published as
  events, whether they answer a command or arrive on their own.

No setpoint outside the calibrated limits reaches the wire: every RUN passes
`ArmModel.check_limits` (absolute and relative limits) and the per-axis count
ranges, whoever calls.
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Generic, TypeVar, cast

from pydantic import BaseModel, ConfigDict, Field

from drivers.labvolt5250.link import (
    LinkDownError,
    LinkEvent,
    LinkLost,
    LinkSettings,
    LinkUp,
    SerialLink,
)
from drivers.labvolt5250.model import AXES, ArmModel, JointLimitViolation, JointPosition
from drivers.labvolt5250.protocol import (
    RUN_RESERVED_DEFAULT,
    SPEED_MAX,
    SPEED_MIN,
    ClearEstop,
    Command,
    Counts,
    End,
    Err,
    EstopReply,
    Free,
    GetPos,
    GripClosed,
    GripObject,
    HardHome,
    LimitReply,
    Move,
    Ok,
    Position,
    ProtocolError,
    Remote,
    Reply,
    Run,
    Shutdown,
    Status,
    StatusReport,
    Step,
    Stop,
    Torque,
)
from drivers.labvolt5250.speed import SpeedLaw

GRIPPER_AXIS = AXES.index("gripper")
MOTION_COMMANDS = (Run, Move, HardHome)
"""What an e-stop latch holds back (STOP, GET POS and SET ESTOP 0 still go out)."""

# --------------------------------------------------------------------------- errors


class DriverError(Exception):
    """Base of every error the driver raises to its callers."""


class Timeout(DriverError):
    """The controller did not answer (or finish) in time."""


class ControllerError(DriverError):
    """The controller answered `>ERR` (command refused or malformed)."""


class EstopActive(DriverError):
    """The emergency stop is latched (`>ESTOP`); motion is refused until clear_estop()."""


class LimitTripped(DriverError):
    """A limit switch tripped (`>LIMIT`); the motion stopped."""


class LinkDown(DriverError):
    """The serial link is not up (unplugged adapter, closed device)."""


class ProtocolViolation(DriverError):
    """The controller sent bytes that are not a valid line (noise, a mangled reply)."""


class FollowingError(DriverError):
    """An axis is further from its commanded position than the tolerance (stuck, blocked)."""

    def __init__(self, message: str, axis: str, error: float, reading: PositionReading) -> None:
        super().__init__(message)
        self.axis, self.error, self.reading = axis, error, reading


class Rejected(DriverError, ValueError):
    """Refused by the driver itself before anything reached the wire."""


class SetpointRejected(Rejected):
    """The setpoint breaks a calibrated joint limit or count range."""


class NotHomed(Rejected):
    """Absolute moves are refused before HARDHOME: the limits hold only after homing."""


class Busy(DriverError):
    """The request conflicts with something in progress (a RUN still moving, resynchronising)."""


class HomingAborted(DriverError):
    """STOP (a stop or an e-stop) ended HARDHOME before its `>END`: the arm is not homed."""


# --------------------------------------------------------------------------- events


@dataclass(frozen=True)
class EstopPressed:
    """`>ESTOP` arrived (a refusal or the button): motion is latched off."""


@dataclass(frozen=True)
class LimitHit:
    """`>LIMIT` arrived: a switch tripped, motion stopped."""

    text: str


@dataclass(frozen=True)
class MoveDone:
    """The `>END` of the latest RUN: the arm reached its last target."""


@dataclass(frozen=True)
class HomingStep:
    """A `>STEP` line during HARDHOME."""

    text: str


@dataclass(frozen=True)
class Refused:
    """An `>ERR` that answered no pending request (e.g. a refused streamed RUN)."""

    text: str


@dataclass(frozen=True)
class BadLine:
    """Bytes that were not a valid reply."""

    error: ProtocolError


@dataclass(frozen=True)
class Stray:
    """A valid reply that matched no outstanding request (late, or discarded while resyncing)."""

    reply: Reply


DriverEvent = (
    LinkUp | LinkLost | EstopPressed | LimitHit | MoveDone | HomingStep | Refused | BadLine | Stray
)
EventCallback = Callable[[DriverEvent, float], None]


# --------------------------------------------------------------------------- settings


class ReplyTimeouts(BaseModel):
    """How long each kind of command may take to answer, in seconds."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    ack_s: float = Field(1.0, gt=0)  # REMOTE, SET ESTOP 0, STOP, FREE, TORQUE, MOVE, SHUTDOWN
    position_s: float = Field(0.5, gt=0)  # GET POS and ?
    # assumed: HARDHOME "takes up to ~30 s"; nobody measured the slowest arm
    hardhome_s: float = Field(60.0, gt=0)
    gripper_close_s: float = Field(15.0, gt=0)
    # a waited RUN may take its expected duration x slack + margin before it is late
    run_slack: float = Field(2.0, ge=1.0)
    run_margin_s: float = Field(1.0, gt=0)


class DriverSettings(BaseModel):
    """Session behaviour; the assumed controller behaviours are named as such."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    timeouts: ReplyTimeouts = ReplyTimeouts()
    # the line must be quiet this long after a lost/mangled reply before anything new is sent
    resync_quiet_s: float = Field(0.15, gt=0)
    resync_max_wait_s: float = Field(2.0, gt=0)
    # absolute moves only after HARDHOME in this session (the limits hold only after homing)
    require_home: bool = True
    # assumed: a USB unplug does not lose the encoder counts, so homing survives a link loss
    keep_home_after_link_loss: bool = True
    # assumed (LABVOLT5250.md): a RUN during a move replaces the target and only the last one
    # ends with >END; False: every RUN sends its own >END
    run_replaces_target: bool = True
    # sure: HARDHOME sends >STEP lines before its >END; this tells its >END from a RUN's
    hardhome_end_needs_step: bool = True
    # assumed: speed % maps linearly to joint speed, this fast at 99 % (to time a waited RUN)
    max_joint_speed_deg_s: float = Field(60.0, gt=0)
    max_gripper_speed_mm_s: float = Field(20.0, gt=0)
    # an axis further than this from its commanded position is a following error
    # (streaming: from the previous tick's setpoint; None disables the check)
    following_error_deg: float | None = Field(4.0, gt=0)
    following_error_mm: float | None = Field(5.0, gt=0)
    # gripper_open() drives here with RUN (MOVE +1 has no switch: the worm drive can jam)
    gripper_open_mm: float | None = None  # None: the arm's gripper limit
    gripper_speed: int = Field(50, ge=SPEED_MIN, le=SPEED_MAX)
    # assumed (LABVOLT5250.md): RUN's fields 2, 9 and 10 have unknown meaning; sent as these
    run_reserved: tuple[int, int, int] = RUN_RESERVED_DEFAULT
    event_queue_size: int = Field(1024, ge=1)
    # a software e-stop repeated while latched sends STOP again at most this often
    stop_repeat_s: float = Field(0.2, ge=0)


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class PositionReading:
    """One `P` line: counts (controller order), the two undecoded integers, joint units."""

    counts: Counts
    extra: tuple[int, int]
    joints: JointPosition
    t: float  # time.monotonic() when the line arrived


@dataclass(frozen=True)
class GripResult:
    """The gripper closed; `on_object` if `>GRIP_OBJECT` came first (reported unreliable)."""

    on_object: bool


class _Kind(Enum):
    ACK = "ack"  # answered >OK
    POSITION = "position"  # answered P
    STATUS = "status"  # answered ?
    HOME = "home"  # >STEP... >END
    RUN_END = "run_end"  # >END of the latest RUN
    GRIP = "grip"  # >OK then >GRIP_CLOSED


PROMPT_KINDS = (_Kind.ACK, _Kind.POSITION, _Kind.STATUS)
"""Kinds answered at once: losing one of their replies desynchronises the line."""

T = TypeVar("T")


@dataclass(eq=False)
class Request(Generic[T]):
    """One outstanding command; `result()` waits for it (a future, thread-safe)."""

    label: str
    kind: _Kind
    deadline: float
    driver: Driver
    motion: bool = False  # fails at once on >ESTOP / >LIMIT
    streamed: bool = False  # a tick: RUN + GET POS; >ESTOP / >LIMIT fail it after its P
    expect: JointPosition | None = None  # streamed: the setpoint the arm should be at
    progress: Callable[[str], None] | None = None
    acked: bool = False
    on_object: bool = False
    sent_bytes: int = 0
    sent_at: float = 0.0
    async_error: DriverError | None = None
    _done: threading.Event = field(default_factory=threading.Event)
    _value: object = None
    _error: DriverError | None = None

    def done(self) -> bool:
        return self._done.is_set()

    def result(self, timeout: float | None = None) -> T:
        """Wait until done, the request's deadline or `timeout`; then return or raise.

        Giving up (either limit) abandons the request with Timeout, so a tick
        never waits longer than the budget its caller passes.
        """
        now = time.monotonic()
        until = self.deadline if timeout is None else min(self.deadline, now + timeout)
        if not self._done.wait(max(0.0, until - now)):
            self.driver._abandon(self, time.monotonic())
        if self._error is not None:
            raise self._error
        return cast(T, self._value)

    def _finish(self, value: object = None, error: DriverError | None = None) -> None:
        if not self._done.is_set():
            self._value, self._error = value, error
            self._done.set()


# --------------------------------------------------------------------------- the driver


class Driver:
    """A session with one Lab-Volt 5250 controller over a serial link.

    Blocking methods (`remote`, `hardhome`, `read_position`, `run`, ...) each
    wait at most their timeout and raise a DriverError subclass. `stream` is
    the non-blocking form for a fixed-rate loop. Events (`>ESTOP`, `>LIMIT`,
    `>END` of streamed RUNs, link up/down, stray lines) go to `on_event` (called
    from the reader thread) and to the `events` queue.
    """

    def __init__(
        self,
        link: LinkSettings,
        arm: ArmModel | None = None,
        settings: DriverSettings | None = None,
        on_event: EventCallback | None = None,
        thread_setup: Callable[[], object] | None = None,
    ) -> None:
        self.arm = arm or ArmModel()
        self.settings = settings or DriverSettings()
        self._on_event = on_event
        self.events: queue.Queue[tuple[DriverEvent, float]] = queue.Queue(
            self.settings.event_queue_size
        )
        self.link = SerialLink(link, self._on_link_event, thread_setup=thread_setup)
        self._lock = threading.RLock()
        self._send_lock = threading.Lock()
        self._outstanding: list[Request[object]] = []
        self._desync_since: float | None = None
        self._runs_pending = 0
        self._prev_setpoint: JointPosition | None = None
        self._last_reading: PositionReading | None = None
        self._ranges = self.arm.count_ranges()
        self.speed_law = SpeedLaw(
            self.settings.max_joint_speed_deg_s, self.settings.max_gripper_speed_mm_s
        )
        self.homed = False
        self.estop_latched = False
        self._estop_stop_at = -1e9
        self.remote_ok = False

    # ---- lifecycle -----------------------------------------------------------------

    def start(self, wait_s: float | None = None) -> Driver:
        """Start the link; with `wait_s`, wait that long for the port (LinkDown if not)."""
        self.link.start()
        if wait_s is not None and not self.link.wait_up(wait_s):
            raise LinkDown(f"serial port {self.link.settings.port} did not open in {wait_s} s")
        return self

    def close(self) -> None:
        self.link.close()
        self._fail_all(LinkDown("driver closed"), kinds=None)

    def __enter__(self) -> Driver:
        return self if self.link.started else self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_connected(self, timeout: float) -> bool:
        return self.link.wait_up(timeout)

    @property
    def connected(self) -> bool:
        return self.link.is_up

    @property
    def last_reading(self) -> PositionReading | None:
        return self._last_reading

    # ---- session commands ----------------------------------------------------------

    def remote(self) -> None:
        """REMOTE: take serial control of the controller (again after a reconnect)."""
        self._ack(Remote(), "REMOTE")
        self.remote_ok = True

    def clear_estop(self) -> None:
        """SET ESTOP 0: clear the latch once the button is released."""
        self._ack(ClearEstop(), "SET ESTOP 0")
        self.estop_latched = False

    def free(self) -> None:
        """Servos off: the arm can be moved by hand (and will fall if unsupported)."""
        self._ack(Free(), "FREE")

    def torque(self) -> None:
        self._ack(Torque(), "TORQUE")

    def shutdown(self) -> None:
        self._ack(Shutdown(), "SHUTDOWN")
        self.remote_ok = False

    def stop(self) -> None:
        """STOP, and wait for its `>OK` (see send_stop)."""
        req = self.send_stop()
        if req is not None:
            req.result()
        self._forget_motion()

    def send_stop(self) -> Request[None] | None:
        """STOP now, from any thread, without waiting: its pending `>OK` (None while the line
        resynchronises: then STOP goes out raw, since no reply can be matched).

        A HARDHOME in progress ends here, unhomed: its caller gets HomingAborted now rather
        than waiting out the homing timeout (up to a minute) for an `>END` that never comes.
        """
        self._fail_all(HomingAborted("HARDHOME stopped before it ended: not homed"), [_Kind.HOME])
        self._forget_motion()
        try:
            return self._request(
                [Stop()], "STOP", _Kind.ACK, self.settings.timeouts.ack_s, blocking=False
            )
        except Busy:
            with contextlib.suppress(LinkDownError), self._send_lock:
                self.link.send([Stop()])
            return None

    def latch_estop(self) -> Request[None] | None:
        """An e-stop from software: no RUN, MOVE or HARDHOME leaves from now on, whoever sends
        it, until clear_estop(); then STOP (send_stop). Non-blocking, from any thread.

        Repeated while latched, the STOP is sent again at most every `stop_repeat_s` (a
        flood of e-stops must not fill the line)."""
        with self._send_lock:
            again = self.estop_latched
            self.estop_latched = True
        now = time.monotonic()
        if again and now - self._estop_stop_at < self.settings.stop_repeat_s:
            return None
        self._estop_stop_at = now
        with contextlib.suppress(LinkDown):
            return self.send_stop()
        return None

    def hardhome(
        self, progress: Callable[[str], None] | None = None, timeout: float | None = None
    ) -> None:
        """HARDHOME; `progress` gets each >STEP text (from the reader thread)."""
        self._refuse_if_estop()
        if self._runs_pending:
            raise Busy("a RUN is still moving; stop() before HARDHOME")
        # the old homing ends here, whatever happens next: the controller re-zeroes the axes, so
        # nothing measured or commanded before (the following-error reference) still holds
        self.homed = False
        self._forget_motion()
        req: Request[None] = self._request(
            [HardHome()],
            "HARDHOME",
            _Kind.HOME,
            timeout or self.settings.timeouts.hardhome_s,
            motion=True,
            progress=progress,
        )
        req.result()

    def read_position(self) -> PositionReading:
        """GET POS: counts and joint units (via the arm's calibration)."""
        req: Request[PositionReading] = self._request(
            [GetPos()], "GET POS", _Kind.POSITION, self.settings.timeouts.position_s
        )
        return req.result()

    def read_status(self) -> StatusReport:
        """`?`: limit-switch mask and counts (the other tokens undecoded)."""
        req: Request[StatusReport] = self._request(
            [Status()], "?", _Kind.STATUS, self.settings.timeouts.position_s
        )
        return req.result()

    def jog(self, axis: int, direction: int, speed: int) -> None:
        """MOVE: jog one axis until a switch or stop(); returns at its >OK (>LIMIT: event)."""
        cmd = self._move(speed, axis, direction)
        if axis == GRIPPER_AXIS and direction > 0:
            raise Rejected(
                "opening the gripper by jogging can jam its worm drive; use gripper_open"
            )
        self._refuse_if_estop()
        self._ack(cmd, "MOVE", motion=True)

    def gripper_close(self, speed: int | None = None, timeout: float | None = None) -> GripResult:
        """MOVE s 0 -1: close until the fingers meet (>GRIP_CLOSED)."""
        cmd = self._move(self.settings.gripper_speed if speed is None else speed, GRIPPER_AXIS, -1)
        self._refuse_if_estop()
        req: Request[GripResult] = self._request(
            [cmd],
            "gripper close",
            _Kind.GRIP,
            timeout or self.settings.timeouts.gripper_close_s,
            motion=True,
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
        try:
            self.arm.check_limits(setpoint)
        except JointLimitViolation as exc:
            raise SetpointRejected(f"setpoint refused: {exc}") from exc
        counts = self.arm.to_counts(setpoint)
        self._check_ranges(counts)
        return counts

    def check_counts(self, counts: Sequence[int]) -> Counts:
        """Raw counts (controller order) checked like a setpoint, relative limits included."""
        if len(counts) != len(AXES) or not all(
            isinstance(c, int) and not isinstance(c, bool) for c in counts
        ):
            raise SetpointRejected(f"expected {len(AXES)} integer counts, got {counts!r}")
        g, wr, wp, el, sh, ba = counts
        checked = (g, wr, wp, el, sh, ba)
        self._check_ranges(checked)
        try:
            self.arm.check_limits(self.arm.from_counts(checked))
        except JointLimitViolation as exc:
            raise SetpointRejected(f"counts refused: {exc}") from exc
        return checked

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
        commands: list[Command] = []
        if setpoint is not None:
            counts = self.check_setpoint(setpoint)
            self._refuse_motion()
            commands.append(Run(self._speed(speed), counts, self.settings.run_reserved))
        req: Request[PositionReading] = self._request(
            [*commands, GetPos()],
            "RUN + GET POS" if commands else "GET POS",
            _Kind.POSITION,
            timeout or self.settings.timeouts.position_s,
            streamed=True,
            expect=self._prev_setpoint,
            blocking=False,
            runs=bool(commands),
        )
        if setpoint is not None:
            self._prev_setpoint = setpoint
        return req

    @property
    def moving(self) -> bool:
        """A RUN has been sent whose >END has not arrived."""
        return self._runs_pending > 0

    # ---- internals: sending --------------------------------------------------------

    def _speed(self, speed: int) -> int:
        if isinstance(speed, bool) or not isinstance(speed, int):
            raise Rejected(f"speed must be an integer percent, got {speed!r}")
        if not SPEED_MIN <= speed <= SPEED_MAX:
            raise Rejected(f"speed must be in {SPEED_MIN}..{SPEED_MAX} %, got {speed}")
        return speed

    def _move(self, speed: int, axis: int, direction: int) -> Move:
        try:
            return Move(self._speed(speed), axis, direction)
        except ValueError as exc:
            raise Rejected(str(exc)) from exc

    def _check_ranges(self, counts: Counts) -> None:
        for name, c, (lo, hi) in zip(AXES, counts, self._ranges, strict=True):
            if not lo <= c <= hi:
                raise SetpointRejected(
                    f"setpoint refused: {name} at {c} counts is outside [{lo}, {hi}]"
                )

    def _refuse_if_estop(self) -> None:
        if self.estop_latched:
            raise EstopActive("the emergency stop is latched; clear_estop() first")

    def _refuse_motion(self) -> None:
        self._refuse_if_estop()
        if self.settings.require_home and not self.homed:
            raise NotHomed("absolute moves need HARDHOME first (the limits hold only after it)")

    def _run(
        self,
        counts: Counts,
        target: JointPosition,
        speed: int,
        wait: bool,
        timeout: float | None,
    ) -> None:
        cmd = Run(self._speed(speed), counts, self.settings.run_reserved)
        self._refuse_motion()
        self._prev_setpoint = None
        if not wait:
            self._request([cmd], "RUN", None, 0.0, runs=True)
            return
        if timeout is None:
            if self._last_reading is None:
                self.read_position()
            t = self.settings.timeouts
            timeout = self._expected_run_s(counts, speed) * t.run_slack + t.run_margin_s
        req: Request[None] = self._request(
            [cmd], "RUN", _Kind.RUN_END, timeout, motion=True, runs=True
        )
        try:
            req.result()
        except Timeout:
            reading = self.read_position()
            self._raise_following(reading, target, "RUN did not end in time")
            raise

    def _expected_run_s(self, counts: Counts, speed: int) -> float:
        if self._last_reading is None:
            return self.settings.timeouts.hardhome_s
        target = self.arm.from_counts(counts)
        return self.speed_law.run_time_s(self._last_reading.joints, target, speed)

    def _ack(self, cmd: Command, label: str, *, motion: bool = False) -> None:
        req: Request[None] = self._request(
            [cmd], label, _Kind.ACK, self.settings.timeouts.ack_s, motion=motion
        )
        req.result()

    def _request(
        self,
        commands: list[Command],
        label: str,
        kind: _Kind | None,
        timeout: float,
        *,
        motion: bool = False,
        streamed: bool = False,
        expect: JointPosition | None = None,
        progress: Callable[[str], None] | None = None,
        blocking: bool = True,
        runs: bool = False,
    ) -> Request[T]:
        """Register (so no reply can beat it) and write; `kind=None` expects no reply."""
        self._sync(blocking)
        with self._send_lock:
            if not self.link.is_up:
                raise LinkDown(f"serial link {self.link.settings.port} is down")
            # checked under the send lock, so an e-stop latched by another thread a moment ago
            # always wins against a motion command already on its way here
            if self.estop_latched and any(isinstance(c, MOTION_COMMANDS) for c in commands):
                raise EstopActive("the emergency stop is latched; clear_estop() first")
            now = time.monotonic()
            req: Request[T] = Request(
                label,
                kind or _Kind.ACK,
                now + timeout,
                self,
                motion=motion,
                streamed=streamed,
                expect=expect,
                progress=progress,
                sent_at=now,
            )
            with self._lock:
                if kind is not None:
                    self._outstanding.append(cast(Request[object], req))
                if runs:
                    self._runs_pending = (
                        1 if self.settings.run_replaces_target else (self._runs_pending + 1)
                    )
            try:
                req.sent_bytes = self.link.send(commands)
            except LinkDownError as exc:
                with self._lock:
                    self._remove(req)
                raise LinkDown(str(exc)) from exc
        if kind is None:
            req._finish()
        return req

    def _sync(self, blocking: bool) -> None:
        """Wait (or, for a tick, refuse) until the line has been quiet after a desync."""
        deadline = time.monotonic() + self.settings.resync_max_wait_s
        while True:
            with self._lock:
                since = self._desync_since
                if since is None:
                    return
                quiet_from = max(since, self.link.last_rx_monotonic)
                now = time.monotonic()
                if now - quiet_from >= self.settings.resync_quiet_s:
                    self._desync_since = None
                    return
            if not blocking:
                raise Busy("resynchronising the serial line after a lost or mangled reply")
            if now >= deadline:
                raise ProtocolViolation("the serial line never went quiet to resynchronise")
            time.sleep(min(0.01, self.settings.resync_quiet_s))

    # ---- internals: matching replies -----------------------------------------------

    def _remove(self, req: Request[T]) -> None:
        with contextlib.suppress(ValueError):
            self._outstanding.remove(cast(Request[object], req))

    def _fail(self, req: Request[object], error: DriverError) -> None:
        self._remove(req)
        req._finish(error=error)

    def _fail_all(self, error: DriverError, kinds: Sequence[_Kind] | None) -> None:
        with self._lock:
            for req in list(self._outstanding):
                if kinds is None or req.kind in kinds:
                    self._fail(req, error)

    def _desync(self, t: float, error: DriverError) -> None:
        """Fail every prompt request; discard replies until the line is quiet."""
        self._desync_since = t
        for req in list(self._outstanding):
            if req.kind in PROMPT_KINDS:
                self._fail(req, error)

    def _abandon(self, req: Request[T], now: float) -> None:
        with self._lock:
            if req.done():
                return
            error = Timeout(f"{req.label}: no reply within its timeout")
            self._fail(cast(Request[object], req), error)
            if req.kind in PROMPT_KINDS:
                self._desync(now, Timeout(f"{req.label}: abandoned, resynchronising"))

    def _forget_motion(self) -> None:
        with self._lock:
            self._runs_pending = 0
            self._prev_setpoint = None

    def _oldest(self, kinds: Sequence[_Kind], *, unacked: bool = True) -> Request[object] | None:
        for req in self._outstanding:
            if req.kind in kinds and not (unacked and req.acked):
                return req
        return None

    def _on_link_event(self, event: LinkEvent, t: float) -> None:
        progress: list[tuple[Callable[[str], None], str]] = []
        with self._lock:
            for req in list(self._outstanding):
                if req.deadline <= t:
                    self._abandon(req, t)
            out = self._dispatch(event, t, progress)
        for callback, text in progress:
            callback(text)
        for e in out:
            self._publish(e, t)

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

    def _dispatch(
        self, event: LinkEvent, t: float, progress: list[tuple[Callable[[str], None], str]]
    ) -> list[DriverEvent]:
        if isinstance(event, LinkUp):
            self._desync_since = None
            return [event]
        if isinstance(event, LinkLost):
            self._fail_all(LinkDown(f"link lost: {event.reason}"), kinds=None)
            self._runs_pending, self._prev_setpoint = 0, None
            self._desync_since = None
            self.remote_ok = False
            if not self.settings.keep_home_after_link_loss:
                self.homed = False
            return [event]
        if isinstance(event, ProtocolError):
            self._desync(t, ProtocolViolation(f"bad line from the controller: {event.reason}"))
            return [BadLine(event)]
        if isinstance(event, EstopReply):
            self.estop_latched = True
            self._async_fault(EstopActive("emergency stop (>ESTOP)"))
            return [EstopPressed()]
        if isinstance(event, LimitReply):
            self._async_fault(LimitTripped(f"limit switch tripped (>LIMIT {event.text})".strip()))
            return [LimitHit(event.text)]
        if isinstance(event, Err):
            req = self._oldest([*PROMPT_KINDS, _Kind.HOME, _Kind.GRIP])
            run = self._oldest([_Kind.RUN_END])
            if run is not None and t - run.sent_at < self.settings.timeouts.ack_s:
                req = run if req is None or run.sent_at < req.sent_at else req
            if req is None:
                return [Refused(event.text)]
            self._fail(req, ControllerError(f"{req.label} refused by the controller (>ERR)"))
            if req.streamed:  # the >ERR may have been the RUN's: the P may still come
                self._desync(t, ControllerError(f"{req.label}: >ERR, resynchronising"))
            return []
        if self._desync_since is not None and isinstance(event, Ok | Position | StatusReport):
            return [Stray(event)]
        if isinstance(event, Ok):
            req = self._oldest([_Kind.ACK, _Kind.GRIP])
            if req is None:
                return [Stray(event)]
            if req.kind is _Kind.GRIP:
                req.acked = True
            else:
                self._complete(req, None)
            return []
        if isinstance(event, Position):
            reading = PositionReading(
                event.counts, event.extra, self.arm.from_counts(event.counts), t
            )
            self._last_reading = reading
            req = self._oldest([_Kind.POSITION])
            if req is None:
                return [Stray(event)]
            self._complete_position(req, reading)
            return []
        if isinstance(event, StatusReport):
            req = self._oldest([_Kind.STATUS])
            if req is None:
                return [Stray(event)]
            self._complete(req, event)
            return []
        if isinstance(event, Step):
            req = self._oldest([_Kind.HOME], unacked=False)
            if req is not None:
                req.acked = True
                if req.progress is not None:
                    progress.append((req.progress, event.text))
            return [HomingStep(event.text)]
        if isinstance(event, End):
            return self._end(event)
        if isinstance(event, GripObject):
            req = self._oldest([_Kind.GRIP], unacked=False)
            if req is not None:
                req.on_object = True
            return []
        if isinstance(event, GripClosed):
            req = self._oldest([_Kind.GRIP], unacked=False)
            if req is None:
                return [Stray(event)]
            self._complete(req, GripResult(req.on_object))
            return []
        return [Stray(event)]

    def _end(self, event: End) -> list[DriverEvent]:
        home = self._oldest([_Kind.HOME], unacked=False)
        if home is not None and (home.acked or not self.settings.hardhome_end_needs_step):
            self._complete(home, None)
            self.homed = True
            return []
        if self._runs_pending == 0:
            return [Stray(event)]
        self._runs_pending -= 1
        if self._runs_pending:
            return []
        for req in list(self._outstanding):
            if req.kind is _Kind.RUN_END:
                self._complete(req, None)
        return [MoveDone()]

    def _async_fault(self, error: DriverError) -> None:
        """>ESTOP / >LIMIT: motion fails now; a tick fails once its P has arrived."""
        self._runs_pending, self._prev_setpoint = 0, None
        for req in list(self._outstanding):
            if req.motion:
                self._fail(req, error)
            elif req.streamed:
                req.async_error = error

    def _complete(self, req: Request[object], value: object) -> None:
        self._remove(req)
        req._finish(value)

    def _complete_position(self, req: Request[object], reading: PositionReading) -> None:
        self._remove(req)
        if req.async_error is not None:
            req._finish(error=req.async_error)
            return
        if req.expect is not None:
            try:
                self._raise_following(reading, req.expect, "following error")
            except FollowingError as exc:
                req._finish(error=exc)
                return
        req._finish(reading)

    def _raise_following(self, reading: PositionReading, target: JointPosition, why: str) -> None:
        """FollowingError naming the worst axis beyond its tolerance, if any."""
        s = self.settings
        worst: tuple[float, str, float] | None = None
        for name in ("base", "shoulder", "elbow", "wrist_pitch", "wrist_roll", "gripper_mm"):
            tol = s.following_error_mm if name == "gripper_mm" else s.following_error_deg
            if tol is None:
                continue
            err = abs(float(getattr(reading.joints, name)) - float(getattr(target, name)))
            if err > tol and (worst is None or err / tol > worst[0]):
                worst = (err / tol, name, err)
        if worst is not None and math.isfinite(worst[2]):
            _, name, err = worst
            unit = "mm" if name == "gripper_mm" else "deg"
            raise FollowingError(f"{why}: {name} is {err:.2f} {unit} off", name, err, reading)

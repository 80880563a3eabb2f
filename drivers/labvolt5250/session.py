"""The controller session as pure code: requests and a time in, commands out; the link's
events and a time in, outcomes and events out.

Modelled on h11: no clock, thread, lock, queue or port here (the driver, driver.py, is the
threaded shell around it), so every rule below runs the same under a test's simulated time
as on the wire. A request method (`request`, `hardhome`, `run`, `stream`, ...) checks, then
registers what it expects and returns the `Write` to put on the wire now, or raises a
DriverError and changes nothing. `receive` (a link event) and `expire` (time passed) decide
requests; what they decide is collected by `take_outputs`: `Completed`, `Failed`,
`Progress`, the `DriverEvent`s to publish, and `Write`s the session sends on its own.

The protocol has no sequence numbers, so replies are matched to requests by order and kind:
the controller answers strictly in order, so each reply goes to the oldest outstanding request
that expects that kind of reply. Three rules keep that sound when things go wrong:

* A request whose prompt reply (`>OK`, `P`, `?`) does not come in time, or a line of garbage,
  leaves the session *desynchronised*: every other outstanding prompt request fails too, late
  replies are discarded, and nothing new is sent until the line has been quiet for
  `resync_quiet_s`. A late reply can therefore never be taken as the answer to a later
  command (a silently stale position), provided the controller, once late, does not pause
  `resync_quiet_s` in the middle of what it still owes: without sequence numbers a reply
  later than that cannot be told from a fresh one.
* `>END` is only a completion: it ends HARDHOME (only after at least one `>STEP`, so the
  `>END` of a streamed RUN is never mistaken for it), a waited RUN, or else is reported as
  `MoveDone`. Streamed RUNs expect no reply at all.
* `>ESTOP` and `>LIMIT` fail pending motion at once and are always published as events,
  whether they answer a command or arrive on their own.

No setpoint outside the calibrated limits reaches the wire: every RUN passes
`ArmModel.check_limits` (absolute and relative limits), as a pose and as the counts it
becomes (rounded toward the inside of a limit: `ArmModel.to_counts`), and the per-axis
count ranges; and no RUN, MOVE or HARDHOME leaves while the e-stop is latched, whoever calls.

A reply is late from its request's deadline on: one arriving at the deadline itself counts
as lost.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import NewType, assert_never

from pydantic import BaseModel, ConfigDict, Field

from drivers.labvolt5250 import errors, events
from drivers.labvolt5250 import protocol as p
from drivers.labvolt5250.assumptions import ControllerAssumptions
from drivers.labvolt5250.model import AXES, JOINTS, ArmModel, JointLimitViolation, JointPosition
from drivers.labvolt5250.speed import SpeedLaw

GRIPPER_AXIS = AXES.index("gripper")
MOTION_COMMANDS = (p.Run, p.Move, p.HardHome)
"""What an e-stop latch holds back (STOP, GET POS and SET ESTOP 0 still go out)."""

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
    """Session behaviour; what it assumes of the controller is `controller`."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    controller: ControllerAssumptions = ControllerAssumptions()
    timeouts: ReplyTimeouts = ReplyTimeouts()
    # the line must be quiet this long after a lost/mangled reply before anything new is sent
    resync_quiet_s: float = Field(0.15, gt=0)
    resync_max_wait_s: float = Field(2.0, gt=0)
    # absolute moves only after HARDHOME in this session (the limits hold only after homing)
    require_home: bool = True
    # sure: HARDHOME sends >STEP lines before its >END; this tells its >END from a RUN's
    hardhome_end_needs_step: bool = True
    # an axis further than this from its commanded position is a following error
    # (streaming: from the previous tick's setpoint; None disables the check)
    following_error_deg: float | None = Field(4.0, gt=0)
    following_error_mm: float | None = Field(5.0, gt=0)
    # gripper_open() drives here with RUN (MOVE +1 has no switch: the worm drive can jam)
    gripper_open_mm: float | None = None  # None: the arm's gripper limit
    gripper_speed: int = Field(50, ge=p.SPEED_MIN, le=p.SPEED_MAX)
    event_queue_size: int = Field(1024, ge=1)
    # a software e-stop repeated while latched sends STOP again at most this often
    stop_repeat_s: float = Field(0.2, ge=0)


# --------------------------------------------------------------------------- outputs

RequestId = NewType("RequestId", int)
"""Names one request from its Write to its outcome."""

Result = events.PositionReading | p.StatusReport | events.GripResult | None
"""What a request completes with: a reading, a status, a grip, or nothing (an `>OK`, an `>END`)."""

PlainCommand = p.Remote | p.ClearEstop | p.Free | p.Torque | p.Shutdown | p.GetPos | p.Status
"""Commands answered at once by one line, with no motion and nothing to check first."""


@dataclass(frozen=True)
class Write:
    """Commands to put on the wire now, in one write, in this order.

    `request` is the request they open (None: no reply is awaited); `deadline` is when that
    request is late (infinite without one)."""

    commands: tuple[p.Command, ...]
    request: RequestId | None
    label: str
    deadline: float


@dataclass(frozen=True)
class Completed:
    """The `request` succeeded with `value`."""

    request: RequestId
    value: Result


@dataclass(frozen=True)
class Failed:
    """The `request` failed: `error` is what its caller gets raised."""

    request: RequestId
    error: errors.DriverError


@dataclass(frozen=True)
class Progress:
    """A `>STEP` of the HARDHOME `request`."""

    request: RequestId
    text: str


Output = Write | Completed | Failed | Progress | events.DriverEvent
"""What `take_outputs` hands the shell: write, decide a request, report progress, publish."""


class _Kind(Enum):
    ACK = "ack"  # answered >OK
    POSITION = "position"  # answered P
    STATUS = "status"  # answered ?
    HOME = "home"  # >STEP... >END
    RUN_END = "run_end"  # >END of the latest RUN
    GRIP = "grip"  # >OK then >GRIP_CLOSED


_LATE = "no reply within its timeout"
_LATCHED = "the emergency stop is latched; clear_estop() first"

PROMPT_KINDS = (_Kind.ACK, _Kind.POSITION, _Kind.STATUS)
"""Kinds answered at once: losing one of their replies desynchronises the line."""
_FIRST_LINE_KINDS = (*PROMPT_KINDS, _Kind.HOME, _Kind.GRIP)
"""Kinds whose first line may be an `>ERR` (until a `>STEP` / `>OK` has come)."""


@dataclass(eq=False)
class _Pending:
    """One outstanding request, as the session tracks it."""

    id: RequestId
    label: str
    kind: _Kind
    command: p.Command  # the command whose reply this awaits (GET POS for a tick)
    deadline: float
    sent_at: float
    motion: bool = False  # fails at once on >ESTOP / >LIMIT
    streamed: bool = False  # a tick: RUN + GET POS; >ESTOP / >LIMIT fail it after its P
    expect: JointPosition | None = None  # where the arm should be (tick: previous setpoint)
    overdue_run: bool = False  # the GET POS that judges a waited RUN past its deadline
    acked: bool = False
    on_object: bool = False
    clears_latch: bool = True  # SET ESTOP 0: False once a software e-stop came after it
    async_error: errors.DriverError | None = None


# --------------------------------------------------------------------------- the session


class Session:
    """One session with a Lab-Volt 5250 controller, without I/O. Not thread-safe: the
    driver calls it under one lock."""

    def __init__(self, arm: ArmModel | None = None, settings: DriverSettings | None = None):
        self.arm = arm or ArmModel()
        self.settings = settings or DriverSettings()
        assumed = self.settings.controller
        self.speed_law = SpeedLaw(assumed.max_joint_speed_deg_s, assumed.max_gripper_speed_mm_s)
        self.homed = False
        self.estop_latched = False
        self.remote_ok = False
        self.last_reading: events.PositionReading | None = None
        self._ranges = self.arm.count_ranges()
        self._outstanding: list[_Pending] = []
        self._outputs: list[Output] = []
        self._next_id = 1
        self._desync_since: float | None = None
        self._last_rx = -math.inf
        self._runs_pending = 0
        self._prev_setpoint: JointPosition | None = None
        self._estop_stop_at = -math.inf

    # ---- state ---------------------------------------------------------------------

    @property
    def moving(self) -> bool:
        """A RUN has been sent whose >END has not arrived."""
        return self._runs_pending > 0

    @property
    def resyncing(self) -> bool:
        """Replies are being discarded until the line has been quiet (see `heard`)."""
        return self._desync_since is not None

    def next_deadline(self) -> float:
        """When the earliest outstanding request is late (infinite: none): call `expire` then."""
        return min((r.deadline for r in self._outstanding), default=math.inf)

    def take_outputs(self) -> list[Output]:
        """What the session decided since the last call, in order (and forgets it)."""
        out, self._outputs = self._outputs, []
        return out

    # ---- checks (pure: nothing changes) ----------------------------------------------

    def check_setpoint(self, setpoint: JointPosition) -> p.Counts:
        """The setpoint's counts, or SetpointRejected naming the limit it breaks: the pose,
        and the pose its counts stand for (what the controller is really sent), are both
        within the limits."""
        try:
            self.arm.check_limits(setpoint)
        except JointLimitViolation as exc:
            raise errors.SetpointRejected(f"setpoint refused: {exc}") from exc
        counts = self.arm.to_counts(setpoint)
        return self._pose_checked(counts, f"setpoint refused, its counts {counts}")

    def check_counts(self, counts: Sequence[int]) -> p.Counts:
        """Raw counts (controller order) checked like a setpoint, relative limits included."""
        if len(counts) != len(AXES) or not all(
            isinstance(c, int) and not isinstance(c, bool) for c in counts
        ):
            raise errors.SetpointRejected(f"expected {len(AXES)} integer counts, got {counts!r}")
        g, wr, wp, el, sh, ba = counts
        return self._pose_checked((g, wr, wp, el, sh, ba), "counts refused")

    def check_run(self, speed: int) -> None:
        """Whether a RUN at `speed` may go now (speed, homing, e-stop latch), or why not."""
        self._speed(speed)
        self._refuse_unhomed()
        if self.estop_latched:
            raise errors.EstopActive(_LATCHED)

    def following_error(
        self, reading: events.PositionReading, target: JointPosition, why: str
    ) -> errors.FollowingError | None:
        """A FollowingError naming the worst axis beyond its tolerance, if any."""
        s = self.settings
        worst: tuple[float, str, float] | None = None
        for name in (*JOINTS, "gripper_mm"):
            tol = s.following_error_mm if name == "gripper_mm" else s.following_error_deg
            if tol is None:
                continue
            err = abs(float(getattr(reading.joints, name)) - float(getattr(target, name)))
            if err > tol and (worst is None or err / tol > worst[0]):
                worst = (err / tol, name, err)
        if worst is None or not math.isfinite(worst[2]):
            return None
        _, name, err = worst
        unit = "mm" if name == "gripper_mm" else "deg"
        return errors.FollowingError(f"{why}: {name} is {err:.2f} {unit} off", name, err, reading)

    # ---- requests ------------------------------------------------------------------

    def request(self, cmd: PlainCommand, now: float) -> Write:
        """REMOTE, SET ESTOP 0, FREE, TORQUE, SHUTDOWN (answered `>OK`), GET POS (`P`), `?`."""
        t = self.settings.timeouts
        match cmd:
            case p.GetPos():
                kind, timeout = _Kind.POSITION, t.position_s
            case p.Status():
                kind, timeout = _Kind.STATUS, t.position_s
            case _:
                kind, timeout = _Kind.ACK, t.ack_s
        return self._open([cmd], p.command_text(cmd), kind, timeout, now)

    def stop(self, now: float) -> Write:
        """STOP now, whatever is pending: its `>OK` is awaited (while the line resynchronises
        it goes out raw, since no reply can be matched).

        A HARDHOME in progress ends here, unhomed: HomingAborted now rather than the homing
        timeout (up to a minute) for an `>END` that never comes."""
        aborted = errors.HomingAborted("HARDHOME stopped before it ended: not homed")
        for req in self._of_kind(_Kind.HOME):
            self._fail(req, aborted)
        self._forget_motion()
        timeout = self.settings.timeouts.ack_s
        return self._open([p.Stop()], "STOP", _Kind.ACK, timeout, now, raw_if_resyncing=True)

    def latch_estop(self, now: float) -> bool:
        """An e-stop from software: no RUN, MOVE or HARDHOME leaves from now on until a SET
        ESTOP 0 sent after this is answered. True: send STOP now (a repeat while latched
        sends it at most every `stop_repeat_s`, so a flood of e-stops cannot fill the line)."""
        again = self.estop_latched
        self.estop_latched = True
        for req in self._outstanding:
            if isinstance(req.command, p.ClearEstop):
                req.clears_latch = False
        if again and now - self._estop_stop_at < self.settings.stop_repeat_s:
            return False
        self._estop_stop_at = now
        return True

    def hardhome(self, now: float, *, timeout_s: float | None = None) -> Write:
        """HARDHOME: homing ends here, whatever happens next (the controller re-zeroes the
        axes, so nothing measured or commanded before, the following-error reference
        included, still holds); each `>STEP` is a Progress, the `>END` homes."""
        if self._runs_pending:
            raise errors.Busy("a RUN is still moving; stop() before HARDHOME")
        timeout = timeout_s or self.settings.timeouts.hardhome_s
        write = self._open([p.HardHome()], "HARDHOME", _Kind.HOME, timeout, now, motion=True)
        self.homed = False
        self._forget_motion()
        return write

    def jog(self, axis: int, direction: int, speed: int, now: float) -> Write:
        """MOVE: jog one axis until a switch or STOP; done at its >OK (>LIMIT: an event)."""
        cmd = self._move(speed, axis, direction)
        if axis == GRIPPER_AXIS and direction > 0:
            raise errors.Rejected(
                "opening the gripper by jogging can jam its worm drive; use gripper_open"
            )
        return self._open([cmd], "MOVE", _Kind.ACK, self.settings.timeouts.ack_s, now, motion=True)

    def gripper_close(
        self, speed: int | None, now: float, *, timeout_s: float | None = None
    ) -> Write:
        """MOVE s 0 -1: close until the fingers meet (`>OK`, then `>GRIP_CLOSED`)."""
        s = self.settings
        cmd = self._move(s.gripper_speed if speed is None else speed, GRIPPER_AXIS, -1)
        timeout = timeout_s or s.timeouts.gripper_close_s
        return self._open([cmd], "gripper close", _Kind.GRIP, timeout, now, motion=True)

    def run(
        self,
        counts: p.Counts,
        target: JointPosition,
        speed: int,
        now: float,
        *,
        wait: bool = True,
        timeout_s: float | None = None,
    ) -> Write:
        """RUN to checked counts (`target` in joint units); with `wait`, until its >END.

        A waited RUN still moving at its deadline is judged by a GET POS the session sends
        itself: FollowingError naming the axis that did not follow, or else Timeout."""
        cmd = p.Run(self._speed(speed), counts, self.settings.controller.run_fixed_fields)
        self._refuse_unhomed()
        kind, timeout = None, math.inf
        if wait:
            t = self.settings.timeouts
            kind = _Kind.RUN_END
            expected_s = self._expected_run_s(counts, speed)
            timeout = expected_s * t.run_slack + t.run_margin_s if timeout_s is None else timeout_s
        write = self._open([cmd], "RUN", kind, timeout, now, motion=True, expect=target)
        self._prev_setpoint = None
        self._count_run()
        return write

    def stream(
        self, setpoint: JointPosition | None, speed: int, now: float, *, timeout_s: float | None
    ) -> Write:
        """One tick of a fixed-rate loop: RUN (if a setpoint) + GET POS in one write.

        Never waits: Resyncing (a Busy) while the line resynchronises. The RUN expects no
        reply (its `>END` is a MoveDone event); the reading is checked against the previous
        tick's setpoint (FollowingError) and fails with EstopActive / LimitTripped if such a
        line arrived before it."""
        commands: list[p.Command] = []
        if setpoint is not None:
            counts = self.check_setpoint(setpoint)
            self._refuse_unhomed()
            commands.append(
                p.Run(self._speed(speed), counts, self.settings.controller.run_fixed_fields)
            )
        write = self._open(
            [*commands, p.GetPos()],
            "RUN + GET POS" if commands else "GET POS",
            _Kind.POSITION,
            timeout_s or self.settings.timeouts.position_s,
            now,
            streamed=True,
            expect=self._prev_setpoint,
        )
        if setpoint is not None:
            self._count_run()
            self._prev_setpoint = setpoint
        return write

    def write_failed(self, write: Write) -> None:
        """The shell could not write `write` (the link is down): its request never left."""
        self._outstanding = [r for r in self._outstanding if r.id != write.request]

    def abandon(self, request: RequestId, now: float) -> None:
        """The caller gives up on `request` (its own time limit): Timeout (see `expire`)."""
        for req in [r for r in self._outstanding if r.id == request]:
            self._late(req, now)

    def fail_all(self, error: errors.DriverError) -> None:
        """Every outstanding request fails with `error` (the driver closes)."""
        for req in list(self._outstanding):
            self._fail(req, error)

    # ---- what arrives ----------------------------------------------------------------

    def heard(self, t: float) -> None:
        """Bytes arrived at `t` (a partial line too): the line is not quiet."""
        self._last_rx = max(self._last_rx, t)

    def expire(self, now: float) -> None:
        """Time passed: every request whose deadline is not after `now` is late.

        A late prompt request fails with Timeout and desynchronises the line; a late waited
        RUN is judged by a GET POS (see `run`); the others fail with Timeout."""
        for req in [r for r in self._outstanding if r.deadline <= now]:
            if req in self._outstanding:
                if req.kind is _Kind.RUN_END and req.expect is not None:
                    self._judge_late_run(req, now)
                else:
                    self._late(req, now)

    def receive(self, event: events.LinkEvent, now: float) -> None:
        """One event from the link at `now` (replies already late are expired first)."""
        self.expire(now)
        match event:
            case events.LinkUp():
                self._desync_since = None
                self._outputs.append(event)
            case events.LinkLost(reason=reason):
                self.fail_all(errors.LinkDown(f"link lost: {reason}"))
                self._forget_motion()
                self._desync_since = None
                self.remote_ok = False
                if self.settings.controller.homing_after_link_loss == "lost":
                    self.homed = False
                self._outputs.append(event)
            case p.ProtocolError(reason=reason):
                self.heard(now)
                self._desync(
                    now, errors.ProtocolViolation(f"bad line from the controller: {reason}")
                )
                self._outputs.append(events.BadLine(event))
            case _:
                self.heard(now)
                self._reply(event, now)

    def _reply(self, reply: p.Reply, now: float) -> None:
        match reply:
            case p.EstopReply():
                self.estop_latched = True
                self._async_fault(errors.EstopActive("emergency stop (>ESTOP)"))
                self._outputs.append(events.EstopPressed())
            case p.LimitReply(text=text):
                self._async_fault(
                    errors.LimitTripped(f"limit switch tripped ({p.reply_text(reply)})")
                )
                self._outputs.append(events.LimitHit(text))
            case p.Err(text=text):
                self._refused(text, now)
            case p.Ok() | p.Position() | p.StatusReport() if self._desync_since is not None:
                # every prompt request failed with the desync and none is sent until the line
                # is quiet: only a gripper close's >OK may still be due, and a late one must
                # not stand in for it
                self._outputs.append(events.Stray(reply))
            case p.Ok():
                self._ok(reply)
            case p.Position(counts=counts, extra=extra):
                req = self._oldest([_Kind.POSITION])
                if req is None:  # of unknown age: not even the last reading
                    self._outputs.append(events.Stray(reply))
                else:
                    reading = events.PositionReading(
                        counts, extra, self.arm.from_counts(counts), now
                    )
                    self.last_reading = reading
                    self._position(req, reading)
            case p.StatusReport():
                req = self._oldest([_Kind.STATUS])
                if req is None:
                    self._outputs.append(events.Stray(reply))
                else:
                    self._complete(req, reply)
            case p.Step(text=text):
                req = self._oldest([_Kind.HOME], unacked=False)
                if req is not None:
                    req.acked = True
                    self._outputs.append(Progress(req.id, text))
                self._outputs.append(events.HomingStep(text))
            case p.End():
                self._end(reply)
            case p.GripObject():
                req = self._oldest([_Kind.GRIP], unacked=False)
                if req is not None:
                    req.on_object = True
            case p.GripClosed():
                req = self._oldest([_Kind.GRIP], unacked=False)
                if req is None:
                    self._outputs.append(events.Stray(reply))
                else:
                    self._complete(req, events.GripResult(req.on_object))
            case _:
                assert_never(reply)

    def _refused(self, text: str, now: float) -> None:
        """`>ERR`: the oldest request still waiting for its first line, a waited RUN
        counting as one for `ack_s` (a refused RUN answers at once); else an UnmatchedErr event."""
        ack_s = self.settings.timeouts.ack_s
        req = next(
            (
                r
                for r in self._outstanding
                if (r.kind in _FIRST_LINE_KINDS and not r.acked)
                or (r.kind is _Kind.RUN_END and now - r.sent_at < ack_s)
            ),
            None,
        )
        if req is None:
            self._outputs.append(events.UnmatchedErr(text))
            return
        self._fail(req, errors.ControllerError(f"{req.label} refused by the controller (>ERR)"))
        if req.streamed:  # the >ERR may have been the RUN's: the P may still come
            self._desync(now, errors.ControllerError(f"{req.label}: >ERR, resynchronising"))

    def _ok(self, reply: p.Ok) -> None:
        req = self._oldest([_Kind.ACK, _Kind.GRIP])
        if req is None:
            self._outputs.append(events.Stray(reply))
            return
        if req.kind is _Kind.GRIP:
            req.acked = True
            return
        match req.command:
            case p.Remote():
                self.remote_ok = True
            case p.ClearEstop() if req.clears_latch:
                self.estop_latched = False
            case p.Shutdown():
                self.remote_ok = False
        self._complete(req, None)

    def _end(self, reply: p.End) -> None:
        home = self._oldest([_Kind.HOME], unacked=False)
        if home is not None and (home.acked or not self.settings.hardhome_end_needs_step):
            self._complete(home, None)
            self.homed = True
            return
        if self._runs_pending == 0:
            self._outputs.append(events.Stray(reply))
            return
        self._runs_pending -= 1
        if self._runs_pending:
            return
        for req in self._of_kind(_Kind.RUN_END):
            self._complete(req, None)
        self._outputs.append(events.MoveDone())

    def _position(self, req: _Pending, reading: events.PositionReading) -> None:
        if req.async_error is not None:
            self._fail(req, req.async_error)
            return
        if req.expect is not None:
            why = "RUN did not end in time" if req.overdue_run else "following error"
            error = self.following_error(reading, req.expect, why)
            if error is not None:
                self._fail(req, error)
                return
        if req.overdue_run:
            self._fail(req, errors.Timeout(f"RUN: {_LATE}"))
            return
        self._complete(req, reading)

    def _async_fault(self, error: errors.DriverError) -> None:
        """>ESTOP / >LIMIT: motion fails now; a tick fails once its P has arrived."""
        self._forget_motion()
        for req in list(self._outstanding):
            if req.motion:
                self._fail(req, error)
            elif req.streamed:
                req.async_error = error

    # ---- internals -------------------------------------------------------------------

    def _open(
        self,
        commands: list[p.Command],
        label: str,
        kind: _Kind | None,
        timeout_s: float,
        now: float,
        *,
        motion: bool = False,
        streamed: bool = False,
        expect: JointPosition | None = None,
        raw_if_resyncing: bool = False,
    ) -> Write:
        """The one gate to the wire: the Write for `commands`, registering the request that
        awaits `kind` of reply (None: no reply awaited), after the checks every command
        passes. Each goes through here in the call the shell writes it from, so an e-stop
        latched a moment ago always wins against a motion command. While the line
        resynchronises: Resyncing, or (`raw_if_resyncing`) the commands with no reply awaited.
        """
        if self.estop_latched and any(isinstance(c, MOTION_COMMANDS) for c in commands):
            raise errors.EstopActive(_LATCHED)
        if not self._quiet(now):
            if not raw_if_resyncing:
                raise errors.Resyncing(
                    "resynchronising the serial line after a lost or mangled reply"
                )
            kind = None
        if kind is None:
            return Write(tuple(commands), None, label, math.inf)
        req = _Pending(
            RequestId(self._next_id),
            label,
            kind,
            commands[-1],
            now + timeout_s,
            now,
            motion=motion,
            streamed=streamed,
            expect=expect,
        )
        self._next_id += 1
        self._outstanding.append(req)
        return Write(tuple(commands), req.id, label, req.deadline)

    def _count_run(self) -> None:
        """How many `>END`s the RUNs sent so far still owe (the last one ends the motion)."""
        match self.settings.controller.run_during_move:
            case "replace":
                self._runs_pending = 1
            case "queue":
                self._runs_pending += 1
            case "refuse":  # one sent while moving is answered >ERR: the first one still ends
                self._runs_pending = max(self._runs_pending, 1)
            case never:
                assert_never(never)

    def _quiet(self, now: float) -> bool:
        """Whether the line may carry a new request: not resyncing, or quiet long enough."""
        since = self._desync_since
        if since is None:
            return True
        if now - max(since, self._last_rx) >= self.settings.resync_quiet_s:
            self._desync_since = None
            return True
        return False

    def _judge_late_run(self, req: _Pending, now: float) -> None:
        """A waited RUN past its deadline: ask where the arm is (unless nothing can be matched
        now); the answer fails it with FollowingError or Timeout (see _position)."""
        self._outstanding.remove(req)
        if not self._quiet(now):
            self._outputs.append(Failed(req.id, errors.Timeout(f"{req.label}: {_LATE}")))
            return
        position_s = self.settings.timeouts.position_s
        judge = _Pending(
            req.id,
            "GET POS after a late RUN",
            _Kind.POSITION,
            p.GetPos(),
            now + position_s,
            now,
            expect=req.expect,
            overdue_run=True,
        )
        self._outstanding.append(judge)
        self._outputs.append(Write((p.GetPos(),), None, judge.label, judge.deadline))

    def _late(self, req: _Pending, now: float) -> None:
        self._fail(req, errors.Timeout(f"{req.label}: {_LATE}"))
        if req.kind in PROMPT_KINDS:
            self._desync(now, errors.Timeout(f"{req.label}: abandoned, resynchronising"))

    def _desync(self, now: float, error: errors.DriverError) -> None:
        """Fail every prompt request; discard replies until the line is quiet."""
        self._desync_since = now
        for req in list(self._outstanding):
            if req.kind in PROMPT_KINDS:
                self._fail(req, error)

    def forget_motion(self) -> None:
        """The caller gave the controller up for lost while the link stayed open (it fell
        silent): the RUNs sent meanwhile may never have arrived, so neither the
        following-error reference (the last setpoint sent) nor a pending `>END` holds. Without
        this, the first reading after the outage is judged against a setpoint the arm never
        got: a false following error on the next motion."""
        self._forget_motion()

    def _forget_motion(self) -> None:
        self._runs_pending = 0
        self._prev_setpoint = None

    def _of_kind(self, kind: _Kind) -> list[_Pending]:
        return [r for r in self._outstanding if r.kind is kind]

    def _oldest(self, kinds: Sequence[_Kind], *, unacked: bool = True) -> _Pending | None:
        for req in self._outstanding:
            if req.kind in kinds and not (unacked and req.acked):
                return req
        return None

    def _complete(self, req: _Pending, value: Result) -> None:
        self._outstanding.remove(req)
        self._outputs.append(Completed(req.id, value))

    def _fail(self, req: _Pending, error: errors.DriverError) -> None:
        self._outstanding.remove(req)
        self._outputs.append(Failed(req.id, error))

    def _expected_run_s(self, counts: p.Counts, speed: int) -> float:
        if self.last_reading is None:
            return self.settings.timeouts.hardhome_s
        target = self.arm.from_counts(counts)
        return self.speed_law.run_time_s(self.last_reading.joints, target, speed)

    def _speed(self, speed: int) -> int:
        if isinstance(speed, bool) or not isinstance(speed, int):
            raise errors.Rejected(f"speed must be an integer percent, got {speed!r}")
        if not p.SPEED_MIN <= speed <= p.SPEED_MAX:
            raise errors.Rejected(f"speed must be in {p.SPEED_MIN}..{p.SPEED_MAX} %, got {speed}")
        return speed

    def _move(self, speed: int, axis: int, direction: int) -> p.Move:
        try:
            return p.Move(self._speed(speed), axis, direction)
        except ValueError as exc:
            raise errors.Rejected(str(exc)) from exc

    def _pose_checked(self, counts: p.Counts, refused: str) -> p.Counts:
        """`counts` if within the axes' ranges and the pose they stand for within the limits
        (relative ones included), else SetpointRejected: `refused`, then the limit."""
        self._check_ranges(counts)
        try:
            self.arm.check_limits(self.arm.from_counts(counts))
        except JointLimitViolation as exc:
            raise errors.SetpointRejected(f"{refused}: {exc}") from exc
        return counts

    def _check_ranges(self, counts: p.Counts) -> None:
        for name, c, (lo, hi) in zip(AXES, counts, self._ranges, strict=True):
            if not lo <= c <= hi:
                raise errors.SetpointRejected(
                    f"setpoint refused: {name} at {c} counts is outside [{lo}, {hi}]"
                )

    def _refuse_unhomed(self) -> None:
        if self.settings.require_home and not self.homed:
            raise errors.NotHomed(
                "absolute moves need HARDHOME first (the limits hold only after it)"
            )

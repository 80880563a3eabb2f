"""The control loop's decisions as pure code: typed inputs and a time in, typed outputs out.

No clock, thread, lock, queue or port here (daemon/executor.py is the threaded shell that
feeds it, under one lock, and carries out what it returns), so every safety rule below runs
the same under a test's simulated time as on the wire (tests/test_loop_core_states.py drives
it against the emulated controller in memory).

The one motion slot lives here, and only here. A motion request takes it with a `Ticket`
before it is planned; the slot is given back only by its holder (`Release`, when the request
ends without a start) or by the end of the motion the holder started. A replacement takes it
over from a running motion atomically: from that instant the old motion's end releases
nothing, and the old motion is stopped at once. `Stop` means that nothing accepted before it
moves afterwards: the holder is revoked (a motion still being planned can no longer start),
the motion about to start and the one streaming are dropped, and STOP goes out, all in one
step, so no RUN of theirs can leave after the stop returns. An e-stop does the same and
latches. Homing is refused while the slot is held and clears every trajectory.

Safety rules kept here:
- A motion starts only at a tick where its ticket still holds the slot, the measured pose is
  still the one it was planned from, its scene is still the daemon's, and its acceptance is
  recent (StartMotion).
- The trajectory clock advances one period per tick, never by the wall clock: a late tick
  continues where the last setpoint left off, and a tick later than `max_late_periods`
  stops the motion with an `overrun` fault. The arm never skips ahead along its path.
- After a reconnection, a reset or homing, nothing moves until a fresh reading has re-synced
  the setpoint (never a jump to a stale one).
- A reset clears the e-stop only if no e-stop came while it ran and the driver's latch is
  really clear: the published state is never `idle` while a latch holds.
- When the controller falls silent, STOP is queued behind what is already on the line, so a
  controller that wakes runs no more than the bytes already sent, then stops.
- The loop ticks slower only at rest (`period_s`): never while anything holds the slot,
  moves, stops, homes or re-syncs, nor while a reading is missing; any request, driver event
  or reading that shows the arm moved brings the full rate back before its own effect.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal, assert_never

from daemon import loop_events
from daemon.streaming import MotionStream
from daemon.wire.events import AbortOutcome, EstopSource
from daemon.wire.schema import ErrorCode, FaultKind, Mode
from drivers.labvolt5250 import errors
from drivers.labvolt5250 import events as driver
from drivers.labvolt5250.assumptions import ControllerAssumptions
from drivers.labvolt5250.joints import AXES, JOINTS
from drivers.labvolt5250.model import ArmModel, JointPosition
from drivers.labvolt5250.protocol import Counts
from drivers.labvolt5250.speed import SpeedLaw

Ticket = int
"""One motion request's claim on the slot (the daemon numbers them)."""

# A closing gripper that has stopped (two readings within GRIP_STILL_MM) this far behind its
# setpoint has met an object. The setpoint closes by (max_gripper_speed_mm_s / 2) x period
# = 1 mm a tick; the driver's check, one tick behind and tripping at following_error_mm
# (5 mm), then sees at most 2 + 1 mm.
GRIP_LAG_MM = 2.0
GRIP_STILL_MM = 0.05

JobKind = Literal["connect", "home", "reset"]
Activity = Literal["moving", "stopping", "homing"]


@dataclass(frozen=True)
class CoreSettings:
    """What the core needs of the configuration (plain values, so tests build it directly)."""

    period_s: float
    max_missed_replies: int
    max_late_periods: float
    settle_timeout_s: float
    position_tolerance_deg: float
    reply_timeout_s: float
    controller: ControllerAssumptions = field(default_factory=ControllerAssumptions)
    stop_repeat_s: float = 1.0  # with nothing known to move, one STOP a second is enough
    # at rest (see LoopCore.period_s) a tick every this long instead of period_s; None: never
    rest_period_s: float | None = None
    rest_after_s: float = 2.0  # nothing asked of the loop and the arm still for this long

    @property
    def reply_budget_s(self) -> float:
        """How late a tick's reading may be before it counts as missed."""
        return self.period_s * (self.max_missed_replies + 1)


# ---------------------------------------------------------------- inputs: the daemon's requests


@dataclass(frozen=True)
class Reserve:
    """Take the slot for `ticket`; `replace`: take it over from the running motion. `keep`:
    the end of one of its motions does not free it (a task of several motions holds it from
    its first to its last, so nothing else moves in between); only Release or a revocation
    (a stop, an e-stop, a fault, the link lost) does."""

    ticket: Ticket
    replace: bool = False
    keep: bool = False


@dataclass(frozen=True)
class Release:
    """The holder's request ended without a start: give the slot back (and drop its start if
    it is still waiting). A no-op for anyone who is not the holder, or once it has started."""

    ticket: Ticket


@dataclass(frozen=True)
class Start:
    """Start `motion` at the next tick if `ticket` still holds the slot then."""

    ticket: Ticket
    motion: loop_events.StartMotion


@dataclass(frozen=True)
class Stop:
    """Controlled stop. `controller_moving`: the driver has a RUN whose >END has not come."""

    controller_moving: bool = False


@dataclass(frozen=True)
class Estop:
    """An e-stop (the driver's latch is already set by the shell)."""

    source: EstopSource


@dataclass(frozen=True)
class HomeRequest:
    """HARDHOME; by `ticket`, the holder's (a task's step) while it keeps the slot."""

    ticket: Ticket | None = None


@dataclass(frozen=True)
class ResetRequest:
    """SET ESTOP 0, then re-read the position."""


@dataclass(frozen=True)
class SceneChange:
    """The daemon's scene becomes `version` (refused while the slot is held, but by its
    holder `ticket` while nothing moves: a task sets its own scene under its claim)."""

    version: int
    ticket: Ticket | None = None


# ---------------------------------------------------------------- inputs: the wire and the jobs


@dataclass(frozen=True)
class Tick:
    """A tick of the fixed-rate loop. `late_s`: how far past its period it woke; `link_up`:
    the serial port is open."""

    late_s: float
    link_up: bool


@dataclass(frozen=True)
class Sent:
    """The tick's write (RUN + GET POS, or GET POS) left."""


NotSentWhy = Literal["rejected", "estop", "unhomed", "busy"]


@dataclass(frozen=True)
class NotSent:
    """The tick's write did not leave: the driver's limit check (`rejected`), its e-stop latch
    (`estop`), homing state (`unhomed`) or a resynchronising / down line (`busy`)."""

    why: NotSentWhy
    message: str


@dataclass(frozen=True)
class ReadingIn:
    """A tick's GET POS answered. `following_error`: the driver's message if the reading is too
    far from the setpoint it answers."""

    counts: Counts
    position: JointPosition
    t: float  # when the P line arrived
    sent_at: float  # when its request left
    following_error: str | None = None


@dataclass(frozen=True)
class ReadingLost:
    """A tick's GET POS was not answered within the reply budget."""


@dataclass(frozen=True)
class ReadingFailed:
    """A tick's reading failed for a reason a driver event already reports (e-stop, limit)."""


@dataclass(frozen=True)
class StopAnswered:
    """The STOP's `>OK` (error None) or why not; `sent_at`: when the STOP left."""

    sent_at: float
    error: str | None = None


@dataclass(frozen=True)
class HomeStep:
    """One `>STEP` line of HARDHOME."""

    text: str


@dataclass(frozen=True)
class ConnectDone:
    """The reconnection job: `session_kept` (None: not asked) and the counts after REMOTE,
    or the error that ended it."""

    counts: Counts | None
    session_kept: bool | None = None
    error: str | None = None


@dataclass(frozen=True)
class HomeDone:
    """HARDHOME ended: error None (homed), or why not; `stopped`: by a STOP or an e-stop."""

    error: str | None = None
    stopped: bool = False


@dataclass(frozen=True)
class ResetJobDone:
    """SET ESTOP 0 answered (error None) or why not. `refused`: `>ERR` (the button is still
    pressed). `still_latched`: the driver's latch after it (a later e-stop set it again)."""

    error: str | None
    refused: bool
    still_latched: bool


CoreInput = (
    Reserve | Release | Start | Stop | Estop | HomeRequest | ResetRequest | SceneChange
    | Tick | Sent | NotSent | ReadingIn | ReadingLost | ReadingFailed | StopAnswered
    | driver.DriverEvent | HomeStep | ConnectDone | HomeDone | ResetJobDone
)  # fmt: skip
"""What the core is told. The driver's events (drivers/labvolt5250/events.py) come as they
are: the link going up or down, `>ESTOP`, `>LIMIT`, an unanswered `>ERR`, a bad line."""

NOT_SENT = (
    errors.SetpointRejected, errors.EstopActive, errors.NotHomed, errors.Busy, errors.LinkDown
)  # fmt: skip
"""The driver's refusals of a tick's write (nothing left): the shell hands each over as
`not_sent(error)`."""


def not_sent(error: errors.DriverError) -> NotSent:
    """Why the tick's write did not leave, in the core's words (one of NOT_SENT)."""
    match error:
        case errors.SetpointRejected():
            why: NotSentWhy = "rejected"
        case errors.EstopActive():
            why = "estop"
        case errors.NotHomed():
            why = "unhomed"
        case _:  # Busy, LinkDown: resynchronising, or the link event is on its way
            why = "busy"
    return NotSent(why, str(error))


def reading_of(
    outcome: driver.PositionReading | errors.DriverError, sent_at: float
) -> ReadingIn | ReadingLost | ReadingFailed:
    """A tick's GET POS, answered or not, as the core takes it: a reading (with the driver's
    following error, if it judged one), lost (no answer within the reply budget), or failed
    for a reason a driver event already reports."""
    match outcome:
        case driver.PositionReading(counts=counts, joints=joints, t=t):
            return ReadingIn(counts, joints, t, sent_at)
        case errors.FollowingError(reading=r):
            return ReadingIn(r.counts, r.joints, r.t, sent_at, str(outcome))
        case errors.Timeout():
            return ReadingLost()
        case _:
            return ReadingFailed()


def home_done(error: errors.DriverError | None) -> HomeDone:
    """HARDHOME's outcome: a HomingAborted or an e-stop ended it on purpose (`stopped`)."""
    if error is None:
        return HomeDone()
    return HomeDone(
        str(error), stopped=isinstance(error, errors.HomingAborted | errors.EstopActive)
    )


def reset_done(error: errors.DriverError | None, still_latched: bool) -> ResetJobDone:
    """SET ESTOP 0's outcome: `>ERR` (a ControllerError) means the button is still pressed."""
    if error is None:
        return ResetJobDone(None, refused=False, still_latched=still_latched)
    return ResetJobDone(
        str(error), refused=isinstance(error, errors.ControllerError), still_latched=still_latched
    )


# ---------------------------------------------------------------- outputs


@dataclass(frozen=True)
class SendSetpoint:
    """Stream this tick: RUN to `target` at `speed` % (None: GET POS only). Answer with Sent
    or NotSent."""

    target: JointPosition | None
    speed: int


@dataclass(frozen=True)
class SendStop:
    """STOP now (ends a HARDHOME too). `answer`: report its `>OK` as StopAnswered. `behind`:
    the controller is silent; STOP goes out behind whatever is still in the line."""

    answer: bool = False
    behind: bool = False


@dataclass(frozen=True)
class ForgetMotion:
    """Tell the driver that what it sent since the controller fell silent may never arrive."""


@dataclass(frozen=True)
class RunJob:
    """Run a blocking session job on the worker (its outcome comes back as an input)."""

    kind: JobKind


@dataclass(frozen=True)
class SetHomed:
    """Whether the driver may send motion (the homing survived the outage or not)."""

    homed: bool


@dataclass(frozen=True)
class Emit:
    event: loop_events.LoopEvent


@dataclass(frozen=True)
class Refusal:
    """A request of the daemon's is refused: the API's error code and words for a person."""

    code: ErrorCode
    message: str


@dataclass(frozen=True)
class Replaced:
    """The reservation took the slot over from the running motion `motion_id` (stopped now)."""

    motion_id: str


@dataclass(frozen=True)
class AlreadyStarted:
    """Release came for a ticket whose motion is already streaming: the slot stays its own."""

    motion_id: str


CoreOutput = (
    SendSetpoint | SendStop | ForgetMotion | RunJob | SetHomed | Emit | Refusal | Replaced
    | AlreadyStarted
)  # fmt: skip


# ---------------------------------------------------------------- the core


@dataclass
class _Motion:
    ticket: Ticket
    stream: MotionStream
    t_s: float = 0.0  # trajectory time of the last setpoint sent (one period per tick)
    started: bool = False  # its first RUN has left
    finished_streaming: bool = False
    settle_deadline: float = 0.0
    grip: bool = False  # a closing gripper, which may stop on an object
    hold: JointPosition | None = None  # it did: the pose to hold instead of the goal
    last_width_mm: float | None = None  # the gripper's previous reading, while gripping

    @property
    def goal(self) -> JointPosition:
        """Where it ends: the stream's goal, or where the gripper met an object."""
        return self.hold if self.hold is not None else self.stream.goal


@dataclass
class _Outage:
    """Where the arm was when the controller fell silent, and the last setpoint sent."""

    measured: Counts
    sent: Counts


@dataclass
class LoopCore:
    settings: CoreSettings
    arm: ArmModel
    speed_law: SpeedLaw
    scene_version: int = 1
    # the slot
    holder: Ticket | None = None
    _kept: Ticket | None = None  # a holder that keeps the slot across its motions' ends
    _pending: tuple[Ticket, loop_events.StartMotion] | None = None
    _motion: _Motion | None = None
    # the wire
    connected: bool = False  # REMOTE answered since the port last opened
    estop_latched: bool = False
    _estop_count: int = 0  # e-stops so far: a reset clears only if none came while it ran
    _reset_from: int = 0
    measured: tuple[Counts, JointPosition, float] | None = None  # counts, pose, arrival time
    setpoint: JointPosition | None = None
    _stopping: bool = False
    _stop_asked: bool = False  # a STOP whose >OK is awaited
    _stop_acked_at: float | None = None  # readings sent after this are at rest
    _last_stop_at: float = -1e9
    _sync_wanted: bool = False
    _after_sync: list[loop_events.LoopEvent] = field(default_factory=list)
    _outage: _Outage | None = None
    _next_connect: float = 0.0
    _missed: int = 0
    _jobs: list[JobKind] = field(default_factory=list)  # queued or running, in order
    _home_steps: int = 0
    _stirred_at: float = -math.inf  # the last request, driver event or reading that moved
    _out: list[CoreOutput] = field(default_factory=list)

    # ------------------------------------------------------------ what the shell reads

    @property
    def activity(self) -> Activity | None:
        """What the loop is doing to the arm right now: the published mode's source."""
        if self._motion is not None and self._motion.started:
            return "moving"
        if self._stopping:
            return "stopping"
        if "home" in self._jobs:
            return "homing"
        return None

    @property
    def motion_id(self) -> str | None:
        m = self._motion
        return m.stream.motion_id if m is not None and m.started else None

    @property
    def progress(self) -> float | None:
        m = self._motion
        return m.stream.progress(m.t_s) if m is not None and m.started else None

    @property
    def streaming_ticket(self) -> Ticket | None:
        m = self._motion
        return m.ticket if m is not None else None

    def holds(self, ticket: Ticket) -> bool:
        return self.holder == ticket

    def period_s(self, now: float) -> float:
        """How long until the next tick. At rest, the rest period: nothing holds the slot or
        waits to start, no motion, stop, job or re-sync is under way, the link is up with
        every reading in, and for `rest_after_s` no request, driver event or moved reading
        came. An arm that stands still needs no setpoint; its reading every rest period still
        shows it standing, and the first request brings the full rate back (the shell wakes
        at once: `stirs`)."""
        rest = self.settings.rest_period_s
        if (
            rest is None
            or now - self._stirred_at < self.settings.rest_after_s
            or self.holder is not None
            or self._pending is not None
            or self._motion is not None
            or self._stopping
            or self._stop_asked
            or self._sync_wanted
            or self._jobs
            or not self.connected
            or self._missed
        ):
            return self.settings.period_s
        return max(rest, self.settings.period_s)

    @property
    def jobs(self) -> Sequence[JobKind]:
        return tuple(self._jobs)

    # ------------------------------------------------------------ the one entry point

    def step(self, inp: CoreInput, now: float) -> list[CoreOutput]:
        """Apply one input at time `now` (monotonic s); what to do about it, in order."""
        self._out = []
        if stirs(inp):
            self._stirred_at = now
        match inp:
            case Reserve(ticket=t, replace=replace, keep=keep):
                self._reserve(t, replace, keep, now)
            case Release(ticket=t):
                self._release(t)
            case Start(ticket=t, motion=cmd):
                self._start(t, cmd)
            case Stop(controller_moving=moving):
                self._stop(now, moving)
            case Estop(source=source):
                self._estop(source)
            case HomeRequest(ticket=t):
                self._home(t)
            case ResetRequest():
                self._reset()
            case SceneChange(version=v, ticket=t):
                self._scene(v, t)
            case Tick(late_s=late, link_up=up):
                self._tick(now, late, up)
            case Sent():
                self._sent(now)
            case NotSent(why=why, message=msg):
                self._not_sent(why, msg)
            case ReadingIn():
                self._reading(inp)
            case ReadingLost():
                self._silent(now)
            case ReadingFailed():
                pass  # the driver's event says why; the tick only lost its reading
            case StopAnswered(sent_at=at, error=error):
                self._stop_answered(at, error)
            case driver.LinkUp():
                self.connected = False
                self._next_connect = 0.0
            case driver.LinkLost(reason=reason):
                self._lost(f"link lost: {reason}", now, behind=False)
            case driver.EstopPressed():
                self._estop_count += 1
                self.estop_latched = True
                self._drop_all("estop", "emergency stop on the controller")
                self._emit(loop_events.EstopSeen("controller"))
            case driver.LimitHit(text=text):
                self._fault("limit", f"a limit switch tripped (>LIMIT {text})".strip())
            case driver.UnmatchedErr(text=text):
                self._fault("controller", f"the controller refused a command (>ERR {text})")
            case driver.BadLine(error=error):
                if self._motion is not None:
                    self._fault("protocol", f"protocol error: {error.reason}")
            case driver.MoveDone() | driver.HomingStep() | driver.Stray():
                pass  # never sent: see heeds()
            case HomeStep(text=text):
                self._home_steps += 1
                total = self.settings.controller.hardhome_steps
                self._emit(loop_events.HomingProgress(text, self._home_steps, total))
            case ConnectDone():
                self._connect_done(inp)
            case HomeDone(error=error, stopped=stopped):
                self._job_ended("home")
                self._home_done(error, stopped)
            case ResetJobDone():
                self._job_ended("reset")
                self._reset_done(inp)
            case _:
                assert_never(inp)
        return self._out

    # ------------------------------------------------------------ the slot

    def _reserve(self, ticket: Ticket, replace: bool, keep: bool, now: float) -> None:
        problem = self._reserve_problem()
        if problem is not None:
            self._out.append(problem)
            return
        m = self._motion
        if self.holder is not None:
            if self._kept == self.holder:  # a task's: only a stop ends it, never a replacement
                self._out.append(Refusal("busy", "a task is running: stop it first"))
                return
            replaceable = replace and m is not None and m.started and m.ticket == self.holder
            if not replaceable:
                busy = "the arm is moving" if m is not None else "another motion is being planned"
                self._out.append(Refusal("busy", f"{busy} or started"))
                return
            assert m is not None
            self.holder = ticket  # taken over: the old motion's end releases nothing now
            self._motion = None
            self._emit(
                loop_events.MotionAborted(m.stream.motion_id, "replaced by a new motion", "stopped")
            )
            self._send_stop(now)
            self._out.append(Replaced(m.stream.motion_id))
            return
        if self._stopping:
            self._out.append(Refusal("busy", "the arm is stopping"))
            return
        self.holder = ticket
        self._kept = ticket if keep else None

    def _reserve_problem(self) -> Refusal | None:
        if self.estop_latched:
            return Refusal("estop_active", "emergency stop is latched; send reset first")
        if not self.connected:
            return Refusal("link_down", "the controller's serial link is down")
        if "home" in self._jobs:
            return Refusal("busy", "homing in progress")
        if self._sync_wanted:
            return Refusal("busy", "re-reading the arm's position before anything moves")
        return None

    def _release(self, ticket: Ticket) -> None:
        m = self._motion
        if m is not None and m.ticket == ticket:
            self._out.append(AlreadyStarted(m.stream.motion_id))
            return
        p = self._pending
        if p is not None and p[0] == ticket:
            self._pending = None
            self._emit(
                loop_events.MotionRefused(
                    p[1].stream.motion_id, "its request ended before it started"
                )
            )
        if self.holder == ticket:
            self.holder = None
        if self._kept == ticket:
            self._kept = None

    def _start(self, ticket: Ticket, cmd: loop_events.StartMotion) -> None:
        mid = cmd.stream.motion_id
        if self.holder != ticket:
            why = "a stop, an e-stop or a replacement came while it was planned: not run"
            self._emit(loop_events.MotionRefused(mid, why))
        elif self._pending is not None or self._motion is not None:
            self._emit(loop_events.MotionRefused(mid, "another motion waits"))
        else:
            self._pending = (ticket, cmd)

    def _scene(self, version: int, ticket: Ticket | None) -> None:
        claimed = self.holder is not None and self.holder != ticket
        if claimed or self._motion is not None or self._pending is not None or self._stopping:
            word = "moving" if self._motion is not None else "about to move"
            self._out.append(
                Refusal("busy", f"the arm is {word}: the scene changes only while idle")
            )
            return
        self.scene_version = version

    def _end_motion(self, m: _Motion) -> None:
        """The motion is over: its ticket's slot is free (unless a replacement holds it, or
        its ticket keeps it for the next motion of its task)."""
        if self.holder == m.ticket and self._kept != m.ticket:
            self.holder = None

    def _drop_all(self, outcome: AbortOutcome, reason: str) -> None:
        """Revoke the slot and end every trajectory without another setpoint."""
        self.holder = self._kept = None
        p, self._pending = self._pending, None
        if p is not None:
            self._emit(loop_events.MotionRefused(p[1].stream.motion_id, f"{outcome}: {reason}"))
        m, self._motion = self._motion, None
        if m is not None:
            if m.started:
                self._emit(loop_events.MotionAborted(m.stream.motion_id, reason, outcome))
            else:
                self._emit(loop_events.MotionRefused(m.stream.motion_id, f"{outcome}: {reason}"))

    # ------------------------------------------------------------ stop, e-stop, home, reset

    def _stop(self, now: float, controller_moving: bool) -> None:
        moving = self._motion is not None or self._pending is not None or controller_moving
        self._drop_all("stopped", "stop requested")
        if "home" in self._jobs:
            self._out.append(SendStop())  # the HARDHOME job ends with HomingAborted
            return
        if not moving and now - self._last_stop_at < self.settings.stop_repeat_s:
            return
        self._send_stop(now)

    def _send_stop(self, now: float) -> None:
        self._last_stop_at = now
        self._stopping, self._stop_acked_at, self._stop_asked = True, None, True
        self._out.append(SendStop(answer=True))

    def _stop_answered(self, sent_at: float, error: str | None) -> None:
        if not self._stop_asked:
            return
        self._stop_asked = False
        if error is None:
            self._stop_acked_at = sent_at
        elif self._stopping:
            self._stopping = False
            self._fault("controller", f"STOP was not acknowledged: {error}")

    def _estop(self, source: EstopSource) -> None:
        self._estop_count += 1
        self.estop_latched = True
        self._drop_all("estop", "emergency stop requested")

    def _home(self, ticket: Ticket | None) -> None:
        if self.estop_latched:
            self._out.append(Refusal("estop_active", "emergency stop is latched; reset first"))
            return
        if not self.connected:
            self._out.append(Refusal("link_down", "the controller's serial link is down"))
            return
        claimed = self.holder is not None and not (ticket is not None and self.holder == ticket)
        busy = (
            claimed or self._motion is not None or self._pending is not None
            or self._stopping or "home" in self._jobs
        )  # fmt: skip
        if busy:
            self._out.append(Refusal("busy", f"the arm is {self.activity or 'about to move'}"))
            return
        # HARDHOME re-zeroes the axes: no trajectory, setpoint or outage reference survives it
        self.setpoint = None
        self._outage = None
        self._home_steps = 0
        self._submit("home")

    def _home_done(self, error: str | None, stopped: bool) -> None:
        if error is None:
            self.setpoint = None
            self._sync_wanted = True
            self._after_sync.append(loop_events.Homed())
        else:
            self._emit(loop_events.HomingEnded(f"homing ended unhomed: {error}", stopped))

    def _reset(self) -> None:
        self._reset_from = self._estop_count
        self._submit("reset")

    def _reset_done(self, done: ResetJobDone) -> None:
        if done.error is not None:
            if done.refused:
                msg = (
                    "the controller refused SET ESTOP 0 (>ERR): is its emergency-stop "
                    "button still pressed? Release it, then reset again"
                )
            else:
                msg = f"SET ESTOP 0 failed: {done.error}"
            self._emit(loop_events.ResetFailed(msg, refused=done.refused))
            return
        if done.still_latched or self._estop_count != self._reset_from:
            self._emit(
                loop_events.ResetFailed(
                    "another emergency stop came while the reset ran: it stays latched; "
                    "reset again",
                    refused=True,
                )
            )
            return
        self.estop_latched = False
        self._sync_wanted = True
        self._after_sync.append(loop_events.ResetDone())

    def _submit(self, kind: JobKind) -> None:
        if kind in self._jobs:
            return
        self._jobs.append(kind)
        self._out.append(RunJob(kind))

    def _job_ended(self, kind: JobKind) -> None:
        if kind in self._jobs:
            self._jobs.remove(kind)

    # ------------------------------------------------------------ the tick

    def _tick(self, now: float, late_s: float, link_up: bool) -> None:
        if link_up and not self.connected:
            if now >= self._next_connect and not self._jobs:
                self._next_connect = now + max(self.settings.reply_timeout_s, 1.0)
                self._submit("connect")
            return
        if not (link_up and self.connected) or "home" in self._jobs:
            return
        max_late = self.settings.period_s * self.settings.max_late_periods
        if late_s > max_late and self._motion is not None and self._motion.started:
            self._fault(
                "overrun",
                f"the control loop ran {late_s * 1e3:.0f} ms late (limit "
                f"{max_late * 1e3:.0f} ms, control.max_late_periods): stopped",
            )
        self._begin_pending(now)
        self._out.append(self._next_setpoint(now))

    def _begin_pending(self, now: float) -> None:
        p, self._pending = self._pending, None
        if p is None:
            return
        ticket, cmd = p
        why = self._start_problem(ticket, cmd, now)
        if why is not None:
            self._emit(loop_events.MotionRefused(cmd.stream.motion_id, why))
            return
        self._motion = _Motion(ticket, cmd.stream, grip=cmd.grip)

    def _start_problem(
        self, ticket: Ticket, cmd: loop_events.StartMotion, now: float
    ) -> str | None:
        """Why `cmd` may not start at this tick (None: it may)."""
        if self.estop_latched:
            return "the emergency stop is latched"
        if self.holder != ticket:
            return "its reservation was revoked (a stop or an e-stop came)"
        if now > cmd.not_after:
            late = (now - cmd.not_after) * 1e3
            return f"the control loop reached it {late:.0f} ms after its start deadline"
        if cmd.scene_version != self.scene_version:
            return "the scene changed after the motion was planned"
        if self._motion is not None or self._stopping or self._sync_wanted:
            return "the arm is not at rest with a re-synced setpoint"
        m = self.measured
        budget = self.settings.reply_budget_s
        if m is None or now - m[2] > 3 * self.settings.period_s + budget:
            return "no fresh position reading of the arm"
        name, off = largest_offset(m[1], cmd.stream.start)
        if off > cmd.start_tolerance_deg:
            unit = "mm" if name == "gripper_mm" else "deg"
            return (
                f"the arm is {off:.2f} {unit} ({name}) from the pose the motion was planned "
                f"from (tolerance {cmd.start_tolerance_deg:g}); plan again"
            )
        return None

    def _next_setpoint(self, now: float) -> SendSetpoint:
        """The setpoint for the end of this tick (None: GET POS only) and its RUN speed."""
        m = self._motion
        if m is None or self.estop_latched:
            return SendSetpoint(None, 0)
        if m.hold is not None and not m.finished_streaming:  # gripped: one RUN to hold there
            return SendSetpoint(m.hold, self.settings.controller.min_speed_pct)
        if m.finished_streaming:
            if now > m.settle_deadline:
                self._fault("following_error", "the arm did not settle at the goal")
            return SendSetpoint(None, 0)
        start = self.setpoint if m.t_s > 0 and self.setpoint is not None else m.stream.start
        t_next = min(m.t_s + self.settings.period_s, m.stream.duration_s)
        target = m.stream.setpoint_at(t_next)
        s = self.settings
        speed = self.speed_law.speed_for(
            start, target, s.period_s, s.controller.min_speed_pct, s.controller.max_speed_pct
        )
        return SendSetpoint(target, speed)

    def _sent(self, now: float) -> None:
        """The tick's write left: only a setpoint that left moves the trajectory clock on."""
        m = self._motion
        if m is None or m.finished_streaming or self.estop_latched:
            return
        if m.hold is not None:  # the hold's RUN left: settle there, the motion's goal now
            self.setpoint = m.hold
            m.finished_streaming = True
            m.settle_deadline = now + self.settings.settle_timeout_s
            return
        m.t_s = min(m.t_s + self.settings.period_s, m.stream.duration_s)
        self.setpoint = m.stream.setpoint_at(m.t_s)
        if not m.started:
            m.started = True
            self._emit(loop_events.MotionStarted(m.stream.motion_id))
        if m.t_s >= m.stream.duration_s:
            m.finished_streaming = True
            m.settle_deadline = now + self.settings.settle_timeout_s

    def _not_sent(self, why: NotSentWhy, message: str) -> None:
        m = self._motion
        match why:
            case "rejected":
                self._fault("joint_limit", message)
            case "estop":  # latched in the driver by an e-stop this core has not seen yet
                self._estop_count += 1
                self.estop_latched = True
                self._drop_all("estop", "emergency stop latched")
            case "unhomed":
                self._fault("protocol", f"setpoint not sent: {message}")
            case "busy":  # resynchronising, or the link event is on its way
                if m is not None and not m.started:
                    self._motion = None
                    self._end_motion(m)
                    self._emit(
                        loop_events.MotionRefused(
                            m.stream.motion_id, "the serial line is resynchronising; try again"
                        )
                    )
            case _:
                assert_never(why)

    # ------------------------------------------------------------ readings

    def _reading(self, r: ReadingIn) -> None:
        self._missed = 0
        if self.measured is not None and self.measured[0] != r.counts:
            self._stirred_at = r.t  # the arm moved (pushed at rest?): watched at the full rate
        self.measured = (r.counts, r.position, r.t)
        if r.following_error is not None and self._motion is not None:
            self._fault("following_error", r.following_error)
        if self._sync_wanted:
            self._sync_wanted = False
            self.setpoint = r.position  # re-sync: never a jump to a stale setpoint
            for event in self._after_sync:  # homed / reset count only once re-synced
                self._emit(event)
            self._after_sync.clear()
            self._emit(loop_events.Synced(r.counts))
        m = self._motion
        if m is not None and m.grip and m.hold is None and m.started:
            self._grip_check(m, r)
        if m is not None and m.finished_streaming and self._arrived(r.position, m.goal):
            self._motion = None
            self._end_motion(m)
            self._emit(loop_events.MotionDone(m.stream.motion_id, r.counts))
        acked = self._stop_acked_at
        if self._stopping and acked is not None and r.sent_at > acked:
            self._stopping, self._stop_acked_at = False, None
            self.setpoint = r.position
            self._emit(loop_events.Stopped(r.counts))

    def _grip_check(self, m: _Motion, r: ReadingIn) -> None:
        """A closing gripper that has stopped GRIP_LAG_MM behind its setpoint has met an
        object: it holds there (one RUN at the measured width) instead of closing on into a
        following error. The lag is judged against this tick's setpoint, one step ahead of
        the driver's check (the previous tick's), which trips at following_error_mm; a
        gripper still closing, however far behind, has met nothing."""
        sp = self.setpoint
        width, last = r.position.gripper_mm, m.last_width_mm
        m.last_width_mm = width
        if sp is None or last is None or abs(width - last) > GRIP_STILL_MM:
            return  # still closing (or its first reading): nothing met yet
        if width - sp.gripper_mm < GRIP_LAG_MM or width - m.stream.goal.gripper_mm < GRIP_LAG_MM:
            return
        m.hold = replace(sp, gripper_mm=width)
        m.finished_streaming = False
        self._emit(loop_events.Gripped(m.stream.motion_id, width))

    def _arrived(self, pos: JointPosition, goal: JointPosition) -> bool:
        tol = self.settings.position_tolerance_deg
        return all(abs(getattr(pos, n) - getattr(goal, n)) <= tol for n in JOINTS) and abs(
            pos.gripper_mm - goal.gripper_mm
        ) <= max(tol, 0.01)

    def _silent(self, now: float) -> None:
        self._missed += 1
        if self._missed > self.settings.max_missed_replies:
            self._missed = 0
            self._next_connect = now + self.settings.reply_timeout_s
            self._lost("the controller stopped answering GET POS", now, behind=True)

    def _lost(self, message: str, now: float, *, behind: bool) -> None:
        """The controller is unreachable: stop streaming, remember where the arm was, and (when
        it only fell silent) queue a STOP behind what the line still holds."""
        if self.connected and self.measured is not None:
            here = self.measured[0]
            sent = self.setpoint
            self._outage = _Outage(here, self.arm.to_counts(sent) if sent else here)
        self.connected = False
        self._stopping, self._stop_asked, self._stop_acked_at = False, False, None
        self._out.append(ForgetMotion())
        if behind:
            self._out.append(SendStop(behind=True))
        self._drop_all("fault", message)
        self._emit(loop_events.LinkUnavailable(message))

    def _connect_done(self, done: ConnectDone) -> None:
        self._job_ended("connect")
        if done.error is not None or done.counts is None:
            return  # tried again at a later tick
        kept, why = self._homing_kept(done)
        self._out.append(SetHomed(kept))
        self._outage = None
        self.connected = True
        self._sync_wanted = True
        self._emit(loop_events.Connected(kept, why))

    def _homing_kept(self, probe: ConnectDone) -> tuple[bool, str]:
        """Whether the homing survived the outage: only if the counts prove it."""
        s = self.settings
        ref = self._outage
        if ref is None:
            return False, "no homing to keep"
        if s.controller.homing_after_link_loss == "lost":
            return False, "controller.homing_after_link_loss = 'lost'"
        if probe.session_kept is False:
            return False, "the controller lost its session (power cycle or reset): home again"
        assert probe.counts is not None
        tol = s.controller.homing_counts_tolerance
        for axis, c, a, b in zip(AXES, probe.counts, ref.measured, ref.sent, strict=True):
            if not min(a, b) - tol <= c <= max(a, b) + tol:
                return False, (
                    f"the {axis} counts jumped to {c} (were {a}, last sent {b}): the controller "
                    "lost its position; home again"
                )
        return True, "the counts match the last position: homing kept"

    # ------------------------------------------------------------ faults

    def _fault(self, kind: FaultKind, message: str) -> None:
        """Stop at once: no RUN from this tick on, STOP on the wire, a typed fault reported."""
        self._drop_all("fault", message)
        self._out.append(SendStop())
        self._emit(loop_events.Fault(kind, message))

    def _emit(self, event: loop_events.LoopEvent) -> None:
        self._out.append(Emit(event))


def stirs(inp: CoreInput) -> bool:
    """Whether an input wakes a resting loop: anything but the loop's own ticks, writes and
    readings (a reading that shows the arm moved wakes it too: `_reading`)."""
    return not isinstance(inp, Tick | Sent | ReadingIn | ReadingFailed)


def heeds(event: driver.DriverEvent) -> bool:
    """Whether the core acts on a driver event. Asked on the serial reader thread, so that
    what it ignores never takes a place in the shell's bounded queue: arrival is judged from
    positions (not `>END`), homing's progress comes with its request (HomeStep), and a stray
    reply says nothing."""
    return not isinstance(event, driver.MoveDone | driver.HomingStep | driver.Stray)


def published_mode(supervised: Mode, activity: Activity | None) -> Mode:
    """The mode `state` shows: what the loop is doing to the arm, where it is doing something
    (setpoints flowing, a stop coming to rest, homing), else the supervisor's latched mode."""
    if activity == "moving":
        return "moving"
    if supervised in ("estop", "fault", "disconnected"):
        return supervised
    if activity is not None:
        return activity
    return "idle" if supervised in ("moving", "stopping") else supervised


def largest_offset(a: JointPosition, b: JointPosition) -> tuple[str, float]:
    """The joint (or gripper) where two poses differ most, and by how much (deg / mm)."""
    worst = ("", 0.0)
    for name in (*JOINTS, "gripper_mm"):
        off = abs(float(getattr(a, name)) - float(getattr(b, name)))
        if off > worst[1]:
            worst = (name, off)
    return worst

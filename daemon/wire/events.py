"""The `events` publication, typed: one model per `kind`, each with its own `details` model.

`Event` is a pydantic union discriminated on `kind`, so a reader gets the one model its kind
names and `match`es on it (ending in `assert_never`: a new kind is a type error wherever
events are read, never an event silently ignored). The JSON on the wire is what the daemon
always sent: `{"seq", "stamp", "kind", "details": {...}}`, the details' keys in the order
docs/api.md lists them (tests/test_wire_events.py pins every kind's JSON), so a client that
reads `details` as a plain JSON object keeps working.

Read leniently, like every publication: unknown details fields are ignored. No import beyond
pydantic and daemon/wire/schema.py.
"""

from __future__ import annotations

from typing import Annotated, Literal, assert_never, get_args

from pydantic import Field, TypeAdapter

from daemon.wire.schema import FaultKind, Message

AbortOutcome = Literal["stopped", "estop", "fault"]
"""How a motion that did not arrive ended (`motion_aborted`'s `outcome`)."""
EstopSource = Literal["controller", "cmd/estop"]
"""Who stopped the arm: the controller's button (`>ESTOP`) or a client's `cmd/estop`."""
TaskAction = Literal["home", "move", "gripper", "wait"]
"""What one leg of a task does (docs/tasks.md)."""


# ---------------------------------------------------------------- details, one per kind


class ConnectedDetails(Message):
    port: str
    homing_kept: bool
    why: str


class DisconnectedDetails(Message):
    message: str


class HomingProgressDetails(Message):
    step: str  # the controller's text
    index: int  # 1-based
    total: int | None  # the assumed step count, None if unknown


class HomedDetails(Message):
    pass


class HomingStoppedDetails(Message):
    message: str
    stopped: bool  # by a stop or an e-stop; false: it failed


class MotionStartedDetails(Message):
    motion_id: str
    duration_s: float
    key: str  # the request's key: cmd/move, cmd/jog, cmd/gripper


class MotionDoneDetails(Message):
    motion_id: str
    counts: tuple[int, int, int, int, int, int]  # the controller's order (docs/api.md)


class MotionAbortedDetails(Message):
    motion_id: str
    reason: str
    outcome: AbortOutcome


class FaultDetails(Message):
    code: FaultKind
    message: str


class EstopDetails(Message):
    source: EstopSource


class ResetDetails(Message):
    pass


class TaskStepDetails(Message):
    """A leg of a task began (`started`), arrived (`done`) or ended it (`aborted`)."""

    run_id: str
    index: int  # 1-based, among the task's `of` legs
    of: int
    step: str  # the task file's step number: "3", "3.2" inside a repeat
    line: int | None  # its line in the task file, null when the task came as JSON
    action: TaskAction
    outcome: Literal["started", "done", "aborted"]
    motion_id: str | None = None  # a move's or a gripper's motion
    reason: str | None = None  # with `aborted`

    @property
    def where(self) -> str:
        """`step 3.2 (line 14)`, as every refusal names a task's step."""
        return f"step {self.step}" + (f" (line {self.line})" if self.line is not None else "")


class TaskEndedDetails(Message):
    """A task ended: every leg done, or aborted at `step` for `reason`."""

    run_id: str
    name: str
    outcome: Literal["done", "aborted"]
    legs_done: int
    of: int
    step: str | None = None
    reason: str | None = None


EventDetails = (
    ConnectedDetails
    | DisconnectedDetails
    | HomingProgressDetails
    | HomedDetails
    | HomingStoppedDetails
    | MotionStartedDetails
    | MotionDoneDetails
    | MotionAbortedDetails
    | FaultDetails
    | EstopDetails
    | ResetDetails
    | TaskStepDetails
    | TaskEndedDetails
)


# ---------------------------------------------------------------- the envelopes


class _Envelope(Message):
    seq: int
    stamp: float  # Unix s, the daemon's clock


class ConnectedEvent(_Envelope):
    kind: Literal["connected"] = "connected"
    details: ConnectedDetails


class DisconnectedEvent(_Envelope):
    kind: Literal["disconnected"] = "disconnected"
    details: DisconnectedDetails


class HomingProgressEvent(_Envelope):
    kind: Literal["homing_progress"] = "homing_progress"
    details: HomingProgressDetails


class HomedEvent(_Envelope):
    kind: Literal["homed"] = "homed"
    details: HomedDetails = HomedDetails()


class HomingStoppedEvent(_Envelope):
    kind: Literal["homing_stopped"] = "homing_stopped"
    details: HomingStoppedDetails


class MotionStartedEvent(_Envelope):
    kind: Literal["motion_started"] = "motion_started"
    details: MotionStartedDetails


class MotionDoneEvent(_Envelope):
    kind: Literal["motion_done"] = "motion_done"
    details: MotionDoneDetails


class MotionAbortedEvent(_Envelope):
    kind: Literal["motion_aborted"] = "motion_aborted"
    details: MotionAbortedDetails


class FaultEvent(_Envelope):
    kind: Literal["fault"] = "fault"
    details: FaultDetails


class EstopEvent(_Envelope):
    kind: Literal["estop"] = "estop"
    details: EstopDetails


class ResetEvent(_Envelope):
    kind: Literal["reset"] = "reset"
    details: ResetDetails = ResetDetails()


class TaskStepEvent(_Envelope):
    kind: Literal["task_step"] = "task_step"
    details: TaskStepDetails


class TaskEndedEvent(_Envelope):
    kind: Literal["task_ended"] = "task_ended"
    details: TaskEndedDetails


Event = Annotated[
    ConnectedEvent
    | DisconnectedEvent
    | HomingProgressEvent
    | HomedEvent
    | HomingStoppedEvent
    | MotionStartedEvent
    | MotionDoneEvent
    | MotionAbortedEvent
    | FaultEvent
    | EstopEvent
    | ResetEvent
    | TaskStepEvent
    | TaskEndedEvent,
    Field(discriminator="kind"),
]
EVENT: TypeAdapter[Event] = TypeAdapter(Event)
EVENT_KINDS: tuple[str, ...] = tuple(
    m.model_fields["kind"].default for m in get_args(get_args(Event)[0])
)
"""Every `kind`, in the order docs/api.md lists them."""


def parse_event(data: bytes | str | dict[str, object]) -> Event:
    """One event from its JSON (or its JSON as a dict: a recording's line); a ValidationError
    if it is none."""
    if isinstance(data, dict):
        return EVENT.validate_python(data)
    return EVENT.validate_json(data)


def event_of(seq: int, stamp: float, details: EventDetails) -> Event:
    """The event that says `details` (its kind follows from their type)."""
    match details:
        case ConnectedDetails():
            return ConnectedEvent(seq=seq, stamp=stamp, details=details)
        case DisconnectedDetails():
            return DisconnectedEvent(seq=seq, stamp=stamp, details=details)
        case HomingProgressDetails():
            return HomingProgressEvent(seq=seq, stamp=stamp, details=details)
        case HomedDetails():
            return HomedEvent(seq=seq, stamp=stamp, details=details)
        case HomingStoppedDetails():
            return HomingStoppedEvent(seq=seq, stamp=stamp, details=details)
        case MotionStartedDetails():
            return MotionStartedEvent(seq=seq, stamp=stamp, details=details)
        case MotionDoneDetails():
            return MotionDoneEvent(seq=seq, stamp=stamp, details=details)
        case MotionAbortedDetails():
            return MotionAbortedEvent(seq=seq, stamp=stamp, details=details)
        case FaultDetails():
            return FaultEvent(seq=seq, stamp=stamp, details=details)
        case EstopDetails():
            return EstopEvent(seq=seq, stamp=stamp, details=details)
        case ResetDetails():
            return ResetEvent(seq=seq, stamp=stamp, details=details)
        case TaskStepDetails():
            return TaskStepEvent(seq=seq, stamp=stamp, details=details)
        case TaskEndedDetails():
            return TaskEndedEvent(seq=seq, stamp=stamp, details=details)
        case _:
            assert_never(details)


def motion_id_of(e: Event) -> str | None:
    """The motion an event is about, or None (it is about no one motion)."""
    match e:
        case (
            MotionStartedEvent(details=d)
            | MotionDoneEvent(details=d)
            | MotionAbortedEvent(details=d)
        ):
            return d.motion_id
        case TaskStepEvent(details=d):
            return d.motion_id
        case (
            ConnectedEvent()
            | DisconnectedEvent()
            | HomingProgressEvent()
            | HomedEvent()
            | HomingStoppedEvent()
            | FaultEvent()
            | EstopEvent()
            | ResetEvent()
            | TaskEndedEvent()
        ):
            return None
        case _:
            assert_never(e)

"""What the daemon and its control loop say to each other: typed commands in, typed events out.

The loop (daemon/executor.py around daemon/loop_core.py) runs on its own thread; the daemon
(daemon/service.py) on an asyncio loop. The daemon's requests are calls into the loop's core
(under its lock); the loop hands every `LoopEvent` back through one callback, and the daemon
`match`es on the type.
"""

from __future__ import annotations

from dataclasses import dataclass

from daemon.streaming import MotionStream
from daemon.wire.events import AbortOutcome, EstopSource
from daemon.wire.schema import FaultKind
from drivers.labvolt5250.protocol import Counts

# ---------------------------------------------------------------- daemon -> loop


@dataclass(frozen=True)
class StartMotion:
    """Stream `stream` if, at the tick its first RUN would leave, every check still holds:
    the measured pose is within `start_tolerance_deg` of `stream.start`, the scene is still
    version `scene_version`, and that tick is no later than `not_after` (monotonic s)."""

    stream: MotionStream
    scene_version: int
    not_after: float
    start_tolerance_deg: float
    grip: bool = False  # a gripper closing: it may stop on an object (see Gripped)


# ---------------------------------------------------------------- loop -> daemon


@dataclass(frozen=True)
class Connected:
    """The controller answers again (REMOTE done). `homing_kept`: the counts prove that the
    controller kept its homing across the outage (see Executor._reconnect)."""

    homing_kept: bool
    why: str


@dataclass(frozen=True)
class Synced:
    """The setpoint now equals the measured counts: motion may start from here."""

    counts: Counts


@dataclass(frozen=True)
class LinkUnavailable:
    message: str


@dataclass(frozen=True)
class HomingProgress:
    """One `>STEP` line of HARDHOME: step `index` (1-based) of `total` (None if unknown)."""

    step: str
    index: int
    total: int | None


@dataclass(frozen=True)
class Homed:
    """HARDHOME ended and the zeroed position has been read back."""


@dataclass(frozen=True)
class HomingEnded:
    """HARDHOME ended without homing the arm: stopped (a stop or an e-stop) or failed."""

    message: str
    stopped: bool


@dataclass(frozen=True)
class MotionStarted:
    """The motion's first RUN has left."""

    motion_id: str


@dataclass(frozen=True)
class MotionRefused:
    """A StartMotion failed its checks at the first tick: nothing was sent for it."""

    motion_id: str
    message: str


@dataclass(frozen=True)
class MotionDone:
    motion_id: str
    counts: Counts


@dataclass(frozen=True)
class Gripped:
    """A closing gripper stopped short of its goal, on an object `width_mm` wide: the
    motion ends there (MotionDone follows), holding it."""

    motion_id: str
    width_mm: float


@dataclass(frozen=True)
class MotionAborted:
    motion_id: str
    reason: str
    outcome: AbortOutcome


@dataclass(frozen=True)
class Stopped:
    """A requested STOP came to rest; the setpoint is the measured position again."""

    counts: Counts


@dataclass(frozen=True)
class EstopSeen:
    """An emergency stop: the controller's button (`>ESTOP`) or cmd/estop."""

    source: EstopSource


@dataclass(frozen=True)
class Fault:
    kind: FaultKind
    message: str


@dataclass(frozen=True)
class ResetDone:
    """SET ESTOP 0 answered and the position re-read."""


@dataclass(frozen=True)
class ResetFailed:
    """SET ESTOP 0 was refused (`>ERR`: the button is still pressed) or not answered."""

    message: str
    refused: bool


LoopEvent = (
    Connected
    | Synced
    | LinkUnavailable
    | HomingProgress
    | Homed
    | HomingEnded
    | MotionStarted
    | MotionRefused
    | MotionDone
    | Gripped
    | MotionAborted
    | Stopped
    | EstopSeen
    | Fault
    | ResetDone
    | ResetFailed
)

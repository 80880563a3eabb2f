"""What a controller session hears and tells: the link's events in, readings and events out.

Plain frozen values, no I/O: the link (link.py) produces `LinkEvent`s, the session
(session.py) turns them into results (`PositionReading`, `GripResult`) and `DriverEvent`s,
which the driver (driver.py) hands to its callers.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.labvolt5250.model import JointPosition
from drivers.labvolt5250.protocol import Counts, ProtocolError, Reply

# --------------------------------------------------------------------------- the link's


@dataclass(frozen=True)
class LinkUp:
    """The port is open (again); any reply pending from before is gone."""

    port: str


@dataclass(frozen=True)
class LinkLost:
    """The port failed or vanished; the link keeps trying to reopen it."""

    reason: str


LinkEvent = Reply | ProtocolError | LinkUp | LinkLost
"""What the link reports: each parsed line (or bad line), and the port going up or down."""

# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class PositionReading:
    """One `P` line: counts (controller order), the two undecoded integers, joint units."""

    counts: Counts
    extra: tuple[int, int]
    joints: JointPosition
    t: float  # when the line arrived (the shell's monotonic clock)


@dataclass(frozen=True)
class GripResult:
    """The gripper closed; `on_object` if `>GRIP_OBJECT` came first (reported unreliable)."""

    on_object: bool


# --------------------------------------------------------------------------- the session's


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
class UnmatchedErr:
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
    LinkUp
    | LinkLost
    | EstopPressed
    | LimitHit
    | MoveDone
    | HomingStep
    | UnmatchedErr
    | BadLine
    | Stray
)

"""What can go wrong in a controller session, as types: every error the driver raises.

The session (session.py) produces them as a request's outcome; the driver (driver.py) raises
them to its callers. `Rejected` and its subclasses mean nothing reached the wire.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from drivers.labvolt5250.events import PositionReading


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


class Resyncing(Busy):
    """The line is resynchronising after a lost or mangled reply: nothing new may be sent
    until it has been quiet (a blocking caller waits for that, a tick does not)."""


class HomingAborted(DriverError):
    """STOP (a stop or an e-stop) ended HARDHOME before its `>END`: the arm is not homed."""

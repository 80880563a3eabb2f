"""What the planner needs of an arm, in its own words: a `typing.Protocol` that an arm model
satisfies (the Lab-Volt 5250's is `drivers.labvolt5250.model.ArmModel`), and the failures its
inverse kinematics reports. The planner imports nothing of a driver; a driver's model
imports these to say how it fails, so the dependency points from the hardware to the
planner's interface and never back.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class IKError(ValueError):
    """No pose of the arm puts the tool point at the target."""


class Unreachable(IKError):
    """The target is outside the arm's reach for the requested tool pitch; `reason` says by
    how much, without the target (a caller that names the target itself adds only this)."""

    def __init__(self, message: str, reason: str | None = None) -> None:
        super().__init__(message)
        self.reason = message if reason is None else reason


def readable(value: float) -> str:
    """Two decimals for a person, not 300 digits for a requested 1e300 (the fuzz found it)."""
    return f"{value:.2f}" if abs(value) < 1e6 else f"{value:.3g}"


class JointLimitViolation(IKError):
    """A pose (or every pose that reaches a target) breaks a named joint limit."""

    def __init__(self, joint: str, value: float, low: float, high: float, detail: str = "") -> None:
        self.joint, self.value, self.low, self.high = joint, value, low, high
        where = f" ({detail})" if detail else ""
        unit = " mm" if joint.startswith("gripper") else " deg"
        beyond = value - high if value > high else low - value
        amount = readable(beyond) if beyond >= 0.01 else f"{beyond:.1e}"
        by = f", {amount}{unit} beyond" if math.isfinite(beyond) and beyond > 0 else ""
        super().__init__(
            f"{joint} would be {readable(value)}{unit}, outside its limits "
            f"[{low:g}, {high:g}]{unit}{by}{where}"
        )


class Pose(Protocol):
    """An arm pose: degrees (the four joints that move the tool point, and the roll) and the
    gripper's opening, mm."""

    @property
    def base(self) -> float: ...
    @property
    def shoulder(self) -> float: ...
    @property
    def elbow(self) -> float: ...
    @property
    def wrist_pitch(self) -> float: ...
    @property
    def wrist_roll(self) -> float: ...
    @property
    def gripper_mm(self) -> float: ...
    def as_array(self) -> FloatArray:
        """[base, shoulder, elbow, wrist_pitch]."""
        ...


class Lengths(Protocol):
    """The link lengths the reach bounds are made of, cm."""

    @property
    def shoulder_height_cm(self) -> float: ...
    @property
    def upper_arm_cm(self) -> float: ...
    @property
    def forearm_cm(self) -> float: ...
    @property
    def tool_cm(self) -> float: ...
    @property
    def radial_offset_cm(self) -> float: ...


class Thickness(Protocol):
    """The radii of the three link capsules, cm."""

    @property
    def upper_arm_cm(self) -> float: ...
    @property
    def forearm_cm(self) -> float: ...
    @property
    def gripper_cm(self) -> float: ...


class Arm(Protocol):
    """An arm the planner can plan for: kinematics in arrays, capsules, limits as margins."""

    @property
    def geometry(self) -> Lengths: ...
    @property
    def radii(self) -> Thickness: ...
    @property
    def table_z_cm(self) -> float: ...

    def fk(self, j: Pose) -> FloatArray:
        """The tool point (3,) of a pose."""
        ...

    def fk_array(self, q: ArrayLike) -> FloatArray:
        """Tool points (N, 3) of poses q (N, 4)."""
        ...

    def link_points(self, q: ArrayLike) -> FloatArray:
        """(N, 4, 3): shoulder joint, elbow, wrist-pitch joint and tool point of each pose."""
        ...

    def ik_array(
        self, xyz: ArrayLike, pitch_deg: ArrayLike, elbow_up: bool = True, over_top: bool = False
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Closed-form IK of N targets on one branch: poses (N, 4) and which exist."""
        ...

    def ik(self, xyz_cm: ArrayLike, pitch_deg: float) -> Sequence[Pose]:
        """Every pose within the limits that reaches the target at that pitch; else raise
        `Unreachable` or `JointLimitViolation`, with a message a person reads."""
        ...

    def check_limits(self, j: Pose) -> None:
        """Raise `JointLimitViolation` naming the first limit the pose breaks."""
        ...

    def limit_margins_deg(self, q: ArrayLike) -> FloatArray:
        """Signed degrees inside each joint limit (N, 8), < 0 outside."""
        ...

    def limit_excess_deg(self, q: ArrayLike) -> FloatArray:
        """How far each pose's worst limit is exceeded (N,); 0 when all hold."""
        ...

    def raise_for_limits(self, q: ArrayLike, detail: str = "") -> None:
        """Raise `JointLimitViolation` naming the worst limit pose q (4,) breaks, if any."""
        ...

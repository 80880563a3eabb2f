"""RUN's speed %, as axis speed: the one place the controller's speed law is written.

Assumed (docs/protocol.md: nobody has measured it): speed % maps linearly to axis speed,
`max_joint_speed_deg_s` (the gripper: `max_gripper_speed_mm_s`) at speed 99, and the axes of
a RUN arrive together, paced by the one with the farthest to go. The driver uses it one way
(how long a RUN takes, for its timeout), the daemon's streaming loop the other (the slowest
speed that completes a step within a tick).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.labvolt5250.model import JOINTS, JointPosition
from drivers.labvolt5250.protocol import SPEED_MAX, SPEED_MIN


@dataclass(frozen=True)
class SpeedLaw:
    max_joint_speed_deg_s: float = 60.0
    max_gripper_speed_mm_s: float = 20.0

    def __post_init__(self) -> None:
        if not (self.max_joint_speed_deg_s > 0 and self.max_gripper_speed_mm_s > 0):
            raise ValueError("maximum axis speeds must be positive")

    def full_speed_time_s(self, a: JointPosition, b: JointPosition) -> float:
        """How long a RUN from a to b takes at speed 99."""
        joint = max(abs(float(getattr(b, n)) - float(getattr(a, n))) for n in JOINTS)
        return max(
            joint / self.max_joint_speed_deg_s,
            abs(b.gripper_mm - a.gripper_mm) / self.max_gripper_speed_mm_s,
        )

    def run_time_s(self, a: JointPosition, b: JointPosition, speed: int) -> float:
        """How long a RUN from a to b takes at `speed` %."""
        return self.full_speed_time_s(a, b) * SPEED_MAX / speed

    def speed_for(
        self,
        a: JointPosition,
        b: JointPosition,
        within_s: float,
        low: int = SPEED_MIN,
        high: int = SPEED_MAX,
    ) -> int:
        """The smallest speed % in [low, high] whose RUN from a to b ends within `within_s`."""
        need = self.full_speed_time_s(a, b)
        pct = math.ceil(SPEED_MAX * need / within_s - 1e-9) if within_s > 0 else high
        return int(min(max(pct, low), high))

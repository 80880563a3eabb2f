"""Pure pieces of the streaming loop: setpoints along a timed plan and the loop's
own statistics. No clock, thread or port: times are passed in. (The following-error check
belongs to the driver, which knows which setpoint each reading answers; the RUN speed to
drivers/labvolt5250/speed.py, the one statement of the controller's speed law.)
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from drivers.labvolt5250.model import TOOL_JOINTS, JointPosition
from planner.timing import Trajectory


@dataclass(frozen=True)
class MotionStream:
    """A motion as setpoints: the plan's four joints, roll and gripper blended linearly."""

    @classmethod
    def straight(
        cls, motion_id: str, start: JointPosition, goal: JointPosition, duration_s: float
    ) -> MotionStream:
        """A motion that keeps the four tool-moving joints still (roll or gripper only)."""
        q = start.as_array()
        hold = Trajectory(np.array([0.0, duration_s]), np.vstack([q, q]), np.zeros((2, 3)))
        return cls(motion_id, hold, start, dataclasses.replace(goal, **_joints4(start)))

    motion_id: str
    trajectory: Trajectory
    start: JointPosition
    goal: JointPosition

    @property
    def duration_s(self) -> float:
        return float(self.trajectory.duration_s)

    def setpoint_at(self, t: float) -> JointPosition:
        d = self.duration_s
        tt = min(max(t, 0.0), d)
        q = np.asarray(self.trajectory.joints_at(tt), dtype=float)
        f = tt / d if d > 0 else 1.0
        roll = self.start.wrist_roll + f * (self.goal.wrist_roll - self.start.wrist_roll)
        grip = self.start.gripper_mm + f * (self.goal.gripper_mm - self.start.gripper_mm)
        if tt >= d:
            q = self.goal.as_array()
        return JointPosition.from_array(q, roll, grip)

    def progress(self, t: float) -> float:
        d = self.duration_s
        return 1.0 if d <= 0 else min(max(t / d, 0.0), 1.0)


@dataclass(frozen=True)
class LoopReport:
    ticks: int
    rate_hz: float
    jitter_p50_ms: float
    jitter_p99_ms: float
    jitter_max_ms: float
    overruns: int
    tx_utilization: float
    errors: int


RATE_WINDOW_S = 3.0  # what the published rate and link use average over


class LoopStats:
    """Rate, period jitter (wake time minus deadline), overruns and link utilisation."""

    def __init__(self, period_s: float, baud: int, window: int = 600) -> None:
        self.period_s = period_s
        self.byte_s = 10.0 / baud
        self._lateness: deque[float] = deque(maxlen=window)
        self._wakes: deque[float] = deque(maxlen=window)
        self._tx: deque[int] = deque(maxlen=window)
        self.ticks = 0
        self.overruns = 0
        self.errors = 0
        self.total_tx_bytes = 0

    def tick(self, deadline: float, woke: float, tx_bytes: int, overran: bool) -> None:
        self.ticks += 1
        self._lateness.append(max(woke - deadline, 0.0))
        self._wakes.append(woke)
        self._tx.append(tx_bytes)
        self.total_tx_bytes += tx_bytes
        if overran:
            self.overruns += 1

    def error(self) -> None:
        self.errors += 1

    def report(self) -> LoopReport:
        late = np.asarray(self._lateness, dtype=float) * 1000.0
        # the rate and the link's use over the last RATE_WINDOW_S: at the rest rate the
        # window of ticks spans minutes, and a moving arm's 10 Hz must show at once
        n = 1
        while n < len(self._wakes) and self._wakes[-1] - self._wakes[-1 - n] <= RATE_WINDOW_S:
            n += 1
        if n >= 2:
            span = self._wakes[-1] - self._wakes[-n]
            rate = (n - 1) / span if span > 0 else 0.0
            recent_tx = sum(self._tx[-k] for k in range(1, n))
            tx_util = recent_tx * self.byte_s / span if span > 0 else 0.0
        else:
            rate, tx_util = 0.0, 0.0

        # both at once: a report is made every tick, and each percentile call sorts anew
        p50, p99 = (float(x) for x in np.percentile(late, (50, 99))) if late.size else (0.0, 0.0)
        return LoopReport(
            ticks=self.ticks,
            rate_hz=rate,
            jitter_p50_ms=p50,
            jitter_p99_ms=p99,
            jitter_max_ms=float(late.max()) if late.size else 0.0,
            overruns=self.overruns,
            tx_utilization=tx_util,
            errors=self.errors,
        )


def next_deadline(deadline: float, now: float, period: float) -> tuple[float, bool]:
    """The next absolute deadline after `deadline`; skips whole missed periods (overrun)."""
    nxt = deadline + period
    if now <= nxt:
        return nxt, False
    missed = math.floor((now - deadline) / period)
    return deadline + (missed + 1) * period, True


def _joints4(p: JointPosition) -> dict[str, float]:
    return {name: getattr(p, name) for name in TOOL_JOINTS}

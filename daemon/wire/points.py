"""Taught points on the wire: `cmd/teach`, `cmd/points`, `cmd/forget`, and their file.

A taught point is the arm's measured pose under a name (RoboCIM's "positions"): its joints,
and the tool point and pitch they put the tool at, so a person can read where it is and a
task can move there by name."""

from __future__ import annotations

from daemon.wire.schema import Finite, JointsDeg, Message, PointName, Reply, Strict, Vec3

MAX_POINTS = 1000  # a lab's whole set of programs; a bound so the file stays small


class TeachRequest(Strict):
    """`cmd/teach`: store the pose measured now under `name` (an existing name is replaced)."""

    name: PointName


class ForgetRequest(Strict):
    """`cmd/forget`: remove the point `name`."""

    name: PointName


class TaughtPoint(Message):
    name: str
    joints_deg: JointsDeg
    gripper_mm: Finite
    xyz_cm: Vec3  # the tool point the joints put the tool at (forward kinematics)
    pitch_deg: Finite
    taught_at: float  # Unix s


class PointsReply(Reply):
    """The reply of `cmd/teach` (the `point` stored), `cmd/points` (every point, by name)
    and `cmd/forget` (the `point` removed)."""

    point: TaughtPoint | None = None
    points: list[TaughtPoint] | None = None

"""A task judged against the arm and the scene before anything moves: every move's target
(and its approach) reachable, within the joint limits, and clear of the obstacles and the
table by the planner's margin, the whole arm as the planner judges it. Pure: no clock, no
I/O.

Every problem is found, not only the first (an operator fixes a file once), each naming the
step, its line and the point. A task without problems comes back checked: each move's
target as the runner sends it (a tool point with the pitch the planner would choose, or
joint angles) and its approach point.

The planner judges every motion again when it plans it; this check makes the refusals come
before the first motion instead of halfway through. Tool-point targets are judged on the
elbow-up branch, the one the arm is on after homing and that moves to tool points keep.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal, assert_never

import numpy as np
from numpy.typing import NDArray

from daemon.wire.schema import JointsDeg, SceneMessage, Target
from daemon.wire.task import (
    GripperStep,
    HomeStep,
    MoveStep,
    RepeatStep,
    StepNumber,
    Task,
    WaitStep,
    step_where,
)
from drivers.labvolt5250.model import ArmModel, JointLimitViolation, JointPosition, Unreachable
from planner.clearance import capsule_plane_clearance, capsule_sphere_clearance
from planner.problem import endpoint_pitch
from planner.results import PlanError
from planner.scene import Obstacles

FloatArray = NDArray[np.float64]
ProblemCode = Literal["invalid_request", "unreachable", "joint_limit", "collision"]
APPROACH_STEP_CM = 0.25  # the straight approach is judged at poses this far apart (at most)
_LINKS = ("upper arm", "forearm", "gripper")


@dataclass(frozen=True)
class TaskProblem:
    """One reason the task cannot run, coded as the API's refusals are."""

    step: StepNumber
    line: int | None
    point: str | None  # the point's name, when the step names one
    code: ProblemCode
    message: str

    def __str__(self) -> str:
        point = f", point '{self.point}'" if self.point is not None else ""
        return f"{step_where(self.step, self.line)}{point}: {self.message}"


@dataclass(frozen=True)
class TaskProblems:
    problems: tuple[TaskProblem, ...]


@dataclass(frozen=True)
class ResolvedMove:
    """A move as the runner sends it: the target, and the approach point (None: no
    approach), a tool point with its pitch or joint angles like the target."""

    target: Target
    approach: Target | None


@dataclass(frozen=True)
class CheckedTask:
    """A task whose every target was judged clear; `moves` by the move steps' numbers."""

    task: Task
    moves: Mapping[StepNumber, ResolvedMove]


class _Refused(Exception):
    def __init__(self, code: ProblemCode, message: str) -> None:
        super().__init__(message)
        self.code, self.message = code, message


def task_obstacles(task: Task) -> Obstacles:
    """The task's scene as the planner holds obstacles."""
    return Obstacles.of_diameters(*SceneMessage(obstacles=task.obstacles).arrays())


def check_task(
    task: Task,
    arm: ArmModel,
    obstacles: Obstacles,
    margin_cm: float,
    taught: Mapping[str, JointPosition],
) -> CheckedTask | TaskProblems:
    """Judge every target of `task` among `obstacles` and above the arm's table
    (`arm.table_z_cm`, the plane the planner keeps the arm above), keeping `margin_cm` (the
    planner's margin). A move may name one of the task's points or of `taught`."""
    problems: list[TaskProblem] = []
    moves: dict[StepNumber, ResolvedMove] = {}
    for step in task.walk():
        point = step.move if isinstance(step, MoveStep) and isinstance(step.move, str) else None
        try:
            match step:
                case MoveStep():
                    target = _target(task, step, taught)
                    moves[step.number] = _judge_move(step, target, arm, obstacles, margin_cm)
                case GripperStep():
                    _judge_gripper(arm, step.gripper)
                case HomeStep() | WaitStep() | RepeatStep():
                    pass  # no target of the task's: homing goes to the switches
                case _:
                    assert_never(step)
        except _Refused as err:
            problems.append(TaskProblem(step.number, step.line, point, err.code, err.message))
    if problems:
        return TaskProblems(tuple(problems))
    return CheckedTask(task, moves)


def _target(task: Task, step: MoveStep, taught: Mapping[str, JointPosition]) -> Target:
    """The step's target: its own, the task's point, else the taught pose of that name."""
    if isinstance(step.move, Target):
        return step.move
    if step.move in task.points:
        return task.points[step.move]
    pose = taught.get(step.move)
    if pose is None:
        why = task.unknown_point(step.move, taught.keys())
        raise _Refused("invalid_request", why or f"no point '{step.move}'")
    return Target(joints_deg=JointsDeg.model_validate(pose.as_dict()))


def _judge_gripper(arm: ArmModel, setting: float | str) -> None:
    """An opening in mm within the gripper's limits ('open' and 'close' are the driver's)."""
    lim = arm.limits.gripper_mm
    if isinstance(setting, float) and not lim.contains(setting):
        why = JointLimitViolation("gripper_mm", setting, lim.low, lim.high)
        raise _Refused("joint_limit", str(why))


def _judge_move(
    step: MoveStep, target: Target, arm: ArmModel, obstacles: Obstacles, margin_cm: float
) -> ResolvedMove:
    q, elbow_up, resolved = _pose(arm, target)
    _judge_clearance(arm, q[None, :], obstacles, margin_cm, "at the target")
    if step.approach_cm is None:
        return ResolvedMove(resolved, None)
    approach = _judge_approach(arm, q, elbow_up, target, step.approach_cm, obstacles, margin_cm)
    return ResolvedMove(resolved, approach)


def _pose(arm: ArmModel, target: Target) -> tuple[FloatArray, bool, Target]:
    """The target's pose [base, shoulder, elbow, wrist_pitch], its elbow branch, and the
    target as the runner sends it (a tool point with the planner's pitch)."""
    if target.joints_deg is not None:
        j = target.joints_deg
        pose = JointPosition(j.base, j.shoulder, j.elbow, j.wrist_pitch, j.wrist_roll)
        try:
            arm.check_limits(pose)
        except JointLimitViolation as err:
            raise _Refused("joint_limit", f"the target pose: {err}") from None
        q = pose.as_array()
        up, _ = arm.ik_array(arm.fk(pose)[None], np.array([pose.wrist_pitch]), True)
        return q, bool(np.allclose(up[0, 1:3], q[1:3], atol=1e-6)), target
    assert target.xyz_cm is not None
    p = np.array(target.xyz_cm, dtype=float)
    try:
        pitch = endpoint_pitch(arm, "target", p, target.pitch_deg, True)
    except PlanError as err:
        assert err.code != "no_path"
        raise _Refused(err.code, err.message) from None
    qs, _ = arm.ik_array(p[None], np.array([pitch]), True)
    try:
        arm.raise_for_limits(qs[0], detail=f"elbow up, the tool pitched at {pitch:g} deg")
    except JointLimitViolation as err:
        raise _Refused("joint_limit", f"the target {_cm(p)}: {err}") from None
    return qs[0], True, Target(xyz_cm=target.xyz_cm, pitch_deg=pitch)


def _judge_approach(
    arm: ArmModel,
    q: FloatArray,
    elbow_up: bool,
    target: Target,
    approach_cm: float,
    obstacles: Obstacles,
    margin_cm: float,
) -> Target:
    """The point `approach_cm` back along the tool axis at the target, and the straight
    segment from it to the target, judged at poses APPROACH_STEP_CM apart; the approach
    point in the target's kind (a tool point and pitch, or joint angles)."""
    base, pitch = math.radians(q[0]), math.radians(q[3])
    axis = np.array(
        [math.cos(pitch) * math.cos(base), math.cos(pitch) * math.sin(base), math.sin(pitch)]
    )
    end = arm.fk_array(q[None, :])[0]
    start = end - approach_cm * axis
    where = f"the approach point {_cm(start)} ({approach_cm:g} cm back along the tool axis)"
    n = max(2, math.ceil(approach_cm / APPROACH_STEP_CM)) + 1
    points = start[None, :] + np.linspace(0.0, 1.0, n)[:, None] * (end - start)[None, :]
    poses, reached = _segment_poses(arm, points, float(q[3]), q, elbow_up)
    if not reached[0]:
        try:
            arm.ik(start, float(q[3]))
        except Unreachable as err:
            raise _Refused("unreachable", f"{where} is out of reach {err.reason}") from None
        except JointLimitViolation as err:
            raise _Refused("joint_limit", f"{where}: {err}") from None
        raise _Refused(
            "unreachable", f"{where} is out of reach with the arm posed as at the target"
        )
    if not reached.all():
        out = _cm(points[int(np.flatnonzero(~reached)[0])])
        raise _Refused(
            "unreachable",
            f"the straight approach from {_cm(start)} leaves the arm's reach at {out}",
        )
    excess = arm.limit_excess_deg(poses)
    if excess.max() > 0:
        k = int(np.flatnonzero(excess > 0)[0])
        at = where if k == 0 else f"the straight approach at {_cm(points[k])}"
        try:
            arm.raise_for_limits(poses[k])
        except JointLimitViolation as err:
            raise _Refused("joint_limit", f"{at}: {err}") from None
    _judge_clearance(
        arm, poses, obstacles, margin_cm, f"on the straight approach from {_cm(start)}"
    )
    if target.joints_deg is not None:
        pose = JointPosition.from_array(poses[0], target.joints_deg.wrist_roll)
        return Target(joints_deg=JointsDeg.model_validate(pose.as_dict()))
    return Target(xyz_cm=(float(start[0]), float(start[1]), float(start[2])), pitch_deg=float(q[3]))


def _segment_poses(
    arm: ArmModel, points: FloatArray, pitch_deg: float, q_end: FloatArray, elbow_up: bool
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """The poses along the segment on the IK branch of the target's pose (the one that ends
    there: leaning over the base or not), and which of them reach their point."""
    pitches = np.full(points.shape[0], pitch_deg)
    branches = [arm.ik_array(points, pitches, elbow_up, over_top) for over_top in (False, True)]
    for poses, reached in branches:
        if np.allclose(poses[-1], q_end, atol=1e-6):
            return poses, reached
    return branches[0]


def _judge_clearance(
    arm: ArmModel, poses: FloatArray, obstacles: Obstacles, margin_cm: float, where: str
) -> None:
    """Every link capsule of every pose `margin_cm` clear of every sphere and the table (the
    planner's whole-arm check); between poses, less half the largest link-point move."""
    lp = arm.link_points(poses)
    a, b = lp[:, :-1], lp[:, 1:]
    r = arm.radii
    radii = np.array([r.upper_arm_cm, r.forearm_cm, r.gripper_cm])
    between = 0.0
    if poses.shape[0] > 1:
        between = 0.5 * float(np.linalg.norm(np.diff(lp, axis=0), axis=-1).max())
    table = capsule_plane_clearance(a, b, radii, arm.table_z_cm) - between  # (N, 3)
    spheres = (
        capsule_sphere_clearance(a, b, radii, obstacles.centers_cm, obstacles.radii_cm) - between
    )  # (N, 3, K)
    worst_table = float(table.min())
    worst_sphere = float(spheres.min()) if spheres.size else math.inf
    if min(worst_table, worst_sphere) >= margin_cm - 1e-9:
        return
    if worst_sphere < worst_table:
        _, link, k = np.unravel_index(int(np.argmin(spheres)), spheres.shape)
        c, d = obstacles.centers_cm[k], obstacles.diameters_cm[k]
        what = f"obstacle {k + 1} (centre {_cm(c)}, diameter {d:g} cm)"
        how = "inside" if worst_sphere < 0 else f"{worst_sphere:.2f} cm from"
        gap = worst_sphere
    else:
        _, link = np.unravel_index(int(np.argmin(table)), table.shape)
        what = f"the table (z = {arm.table_z_cm:g} cm)"
        how = "below" if worst_table < 0 else f"{worst_table:.2f} cm above"
        gap = worst_table
    margin = "" if gap < 0 else f", less than the margin {margin_cm:g} cm"
    raise _Refused("collision", f"the {_LINKS[int(link)]} {where} is {how} {what}{margin}")


def _cm(p: FloatArray | tuple[float, ...]) -> str:
    x, y, z = (float(v) for v in p)
    return f"({x:.2f}, {y:.2f}, {z:.2f}) cm"

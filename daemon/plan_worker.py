"""The planner worker's own side of daemon/planning.py: what its process runs.

A spawned worker imports this module (its target's) and what a job unpickles to, so it is all
the worker loads of the daemon: the planner, the arm model, numpy and scipy. Were it in
daemon/planning.py, every worker would load the daemon's supervisor, events, structlog and
pydantic too (~9 MiB of its memory, measured), for nothing it runs. Refusals go back as plain
values; the daemon makes them its Refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Literal

from drivers.labvolt5250.model import ArmModel, IKError, JointLimitViolation, JointPosition
from planner.plan import load_solvers, plan_motion
from planner.presets import Preset
from planner.results import Plan, PlanError, PlanErrorCode
from planner.scene import Obstacles
from planner.timing import TimingLimits

Goal = JointPosition | tuple[tuple[float, float, float], float | None]
"""A pose, or a tool point with an optional pitch (deg)."""


@dataclass(frozen=True)
class PlanJob:
    """Everything one plan needs: plain values, picklable for the worker process."""

    start: JointPosition
    goal: Goal
    obstacles: Obstacles
    arm: ArmModel
    preset: Preset
    margin_cm: float
    limits: TimingLimits
    speed_scale: float
    time_budget_s: float
    held_radius_cm: float = 0.0  # what the gripper holds, as a sphere about the tool point
    straight: bool = False  # along the straight segment to the goal (an approach), unsearched
    optimise: bool = True  # False: the paper's unoptimised curve, judged like any plan


@dataclass(frozen=True)
class WorkerRefusal:
    """No plan, and why: the planner's PlanError, or `fault` for a planner bug."""

    code: PlanErrorCode | Literal["fault"]
    message: str


def plan_job(job: PlanJob) -> Plan:
    """The planner's one entry point does the whole judgement (reach, joint limits, table,
    obstacles, then the search within the budget) and names what is wrong; the daemon wires."""
    try:
        return plan_motion(
            job.start, job.goal, job.obstacles, job.arm, preset=job.preset,
            margin_cm=job.margin_cm, limits=job.limits, speed_scale=job.speed_scale,
            time_budget_s=job.time_budget_s, held_radius_cm=job.held_radius_cm,
            straight=job.straight, optimise=job.optimise,
        )  # fmt: skip
    except JointLimitViolation as exc:  # the model's own refusals, should one slip through
        raise PlanError("joint_limit", str(exc)) from None
    except IKError as exc:
        raise PlanError("unreachable", str(exc)) from None


def worker_main(conn: Connection) -> None:
    """The worker process: jobs in, Plans or WorkerRefusals out, until the pipe closes."""
    load_solvers()
    conn.send("ready")
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        result: Plan | WorkerRefusal
        try:
            result = plan_job(job)
        except PlanError as exc:
            result = WorkerRefusal(exc.code, exc.message)
        except Exception as exc:  # a planner bug is a refusal with its name, never silence
            result = WorkerRefusal("fault", f"planner error: {exc!r}")
        conn.send(result)

"""Planned against executed, for one motion or a task run, from its journal records alone.

Pure: the journal's motions (daemon/journal_motions.py) and the arm model in, numbers out.
Every executed measure is of the tool point, through the arm model's forward kinematics of
the counts the journal holds:

- length: the path through the measured counts of every tick, then where the arm came to
  rest (the `motion_done` counts), summed chord by chord. At 10 Hz and the paper's 7.5 cm/s
  a chord is 0.75 cm, so it falls short of the arc by about curvature^2 * chord^2 / 24 of
  its length: under 0.01 % on the paper's paths.
- duration: from `motion_started` (the first setpoint sent) to the outcome record (the arm
  at rest at its goal, or stopped), as a stopwatch on the arm would, including the settling
  after the last setpoint that the ticks may not cover; both stamps are the daemon's, within
  a few ms of the events, not rounded to a tick. An interrupted motion's outcome was written
  at the next daemon start, so it ends at its last tick.
- min_clearance: the surface distance of the measured tool points to the spheres of the
  plan's scene (None without obstacles, or without its `scene` record).
- max_following_error: the tool-point distance between the setpoint sent at a tick and the
  position read at that tick (it includes the lag of a moving arm behind its setpoint).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from daemon.journal_motions import NO_OBSTACLES_CM, Counts, Motion, Outcome
from daemon.wire.schema import PlanSummary
from drivers.labvolt5250.model import ArmModel
from planner import spline
from planner.scene import Obstacles

FloatArray = NDArray[np.float64]
RunningOutcome = Outcome | None  # None: no outcome journalled yet


class ReportError(ValueError):
    """The journal cannot tell what was asked (one line, for a person)."""


@dataclass(frozen=True)
class Planned:
    length_cm: float
    duration_s: float
    min_clearance_cm: float | None  # None: no obstacles


@dataclass(frozen=True)
class Executed:
    length_cm: float
    duration_s: float
    min_clearance_cm: float | None  # None: no obstacles, or the scene was not journalled
    max_following_error_mm: float


@dataclass(frozen=True)
class MotionReport:
    motion_id: str
    outcome: RunningOutcome
    ticks: int
    planned: Planned
    executed: Executed


@dataclass(frozen=True)
class RunReport:
    """A task run: each motion, and the totals (lengths and durations summed, the worst
    clearance and following error)."""

    run_id: str
    motions: tuple[MotionReport, ...]
    planned: Planned
    executed: Executed


@dataclass(frozen=True)
class Trace:
    """A motion's ticks through the arm model: what the report measures and the plot draws."""

    t_s: FloatArray  # (N,) from the motion's start
    sent_deg: FloatArray  # (N, 4) base, shoulder, elbow, wrist_pitch (absolute)
    measured_deg: FloatArray  # (N, 4)
    sent_cm: FloatArray  # (N, 3) tool points
    measured_cm: FloatArray  # (N, 3)
    rest_cm: FloatArray | None  # (3,) where it came to rest (`motion_done`), if it did

    @property
    def executed_cm(self) -> FloatArray:
        """The tool point's path: the measured ticks, then where the arm came to rest."""
        if self.rest_cm is None:
            return self.measured_cm
        return np.vstack([self.measured_cm, self.rest_cm])


def _joints_deg(arm: ArmModel, counts: Sequence[Counts]) -> FloatArray:
    return np.array([arm.from_counts(c).as_array() for c in counts]).reshape(-1, 4)


def trace(motion: Motion, arm: ArmModel) -> Trace:
    """The motion's ticks as joint angles and tool points; ReportError if it has none."""
    if motion.started_t_s is None:
        raise ReportError(f"motion {motion.motion_id} never started (refused at its start)")
    if not motion.ticks:
        raise ReportError(
            f"motion {motion.motion_id} has no motion_tick records: its executed path is not "
            "in the journal (a daemon that does not journal its ticks)"
        )
    sent = _joints_deg(arm, [t.sent for t in motion.ticks])
    measured = _joints_deg(arm, [t.measured for t in motion.ticks])
    rest = motion.outcome.counts if motion.outcome is not None else None
    return Trace(
        t_s=np.array([t.t_s for t in motion.ticks]) - motion.started_t_s,
        sent_deg=sent,
        measured_deg=measured,
        sent_cm=arm.fk_array(sent),
        measured_cm=arm.fk_array(measured),
        rest_cm=None if rest is None else arm.fk_array(_joints_deg(arm, [rest]))[0],
    )


def planned_curve_cm(plan: PlanSummary, samples: int = 2001) -> FloatArray:
    """The plan's tool path: its control points as the spline they are (api.md: piece k is
    points[k*d : k*d + d + 1]; no piece_degree, one Bezier curve of them all)."""
    points = np.asarray(plan.control_points_cm, dtype=float)
    pieces = spline.split(points, plan.piece_degree or len(points) - 1)
    return spline.evaluate(pieces, np.linspace(0.0, 1.0, samples))


def path_length_cm(points_cm: FloatArray) -> float:
    return float(np.linalg.norm(np.diff(points_cm, axis=0), axis=1).sum())


def points_clearance_cm(points_cm: FloatArray, obstacles: Obstacles) -> float | None:
    """The least surface distance from the points to the spheres (None: no sphere)."""
    if not len(obstacles):
        return None
    c, r = obstacles.centers_cm, obstacles.radii_cm
    return float((np.linalg.norm(points_cm[:, None, :] - c[None], axis=2) - r[None]).min())


def _clearance_cm(motion: Motion, points_cm: FloatArray) -> float | None:
    scene = motion.scene
    return None if scene is None else points_clearance_cm(points_cm, scene.obstacles)


def _duration_s(motion: Motion) -> float:
    assert motion.started_t_s is not None  # trace() said so
    end = motion.outcome
    if end is None or end.kind == "interrupted":
        return motion.ticks[-1].t_s - motion.started_t_s
    return end.t_s - motion.started_t_s


def report_motion(motion: Motion, arm: ArmModel) -> MotionReport:
    tr = trace(motion, arm)
    plan = motion.plan
    no_obstacles = plan.min_clearance_cm >= NO_OBSTACLES_CM or (
        motion.scene is not None and not len(motion.scene.obstacles)
    )
    return MotionReport(
        motion_id=motion.motion_id,
        outcome=None if motion.outcome is None else motion.outcome.kind,
        ticks=len(motion.ticks),
        planned=Planned(
            plan.length_cm, plan.duration_s, None if no_obstacles else plan.min_clearance_cm
        ),
        executed=Executed(
            length_cm=path_length_cm(tr.executed_cm),
            duration_s=_duration_s(motion),
            min_clearance_cm=_clearance_cm(motion, tr.executed_cm),
            max_following_error_mm=_following_error_mm(tr),
        ),
    )


def _following_error_mm(tr: Trace) -> float:
    """The worst tool-point distance between where the arm was measured at a tick and the
    setpoint it was to have reached by then: the tick before's (a tick's reading is taken as
    its own RUN leaves, so it says how far the previous one got)."""
    if len(tr.sent_cm) < 2:
        return 0.0
    return float(10.0 * np.linalg.norm(tr.sent_cm[:-1] - tr.measured_cm[1:], axis=1).max())


def _least(values: Sequence[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return min(known) if known else None


def report_run(run_id: str, motions: Sequence[Motion], arm: ArmModel) -> RunReport:
    if not motions:
        raise ReportError(f"task run {run_id} moved nothing (no task_step names a motion)")
    each = tuple(report_motion(m, arm) for m in motions)
    return RunReport(
        run_id=run_id,
        motions=each,
        planned=Planned(
            sum(r.planned.length_cm for r in each),
            sum(r.planned.duration_s for r in each),
            _least([r.planned.min_clearance_cm for r in each]),
        ),
        executed=Executed(
            sum(r.executed.length_cm for r in each),
            sum(r.executed.duration_s for r in each),
            _least([r.executed.min_clearance_cm for r in each]),
            max(r.executed.max_following_error_mm for r in each),
        ),
    )

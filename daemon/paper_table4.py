"""The paper's Table 4 (what its arm executed) beside ours, from a journal: each of its two
cases without and with the optimisation, time and length, with the lengths it planned
(its Table 3) and executed over planned.

Which motion is which is read from its plan record, so a journal needs nothing added to it:

- the case: the plan's first and last control points (where it started, measured, and its
  goal) within `MATCH_CM` of a case's scene-file start and goal, and the scene it was
  planned in holding that file's spheres (unless its `scene` record is not journalled);
- the variant: "without" if the plan's inner control points are the case's unoptimised
  curve's (its `[initial]` points: the paper's obstacle centres), else "with".

A label (`Label`, given per motion id) overrides both. Of several motions of one case and
variant, the last counts (`runs` says how many there were).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from numpy.typing import ArrayLike

from daemon.journal_motions import Motion
from daemon.report import MotionReport, report_motion
from drivers.labvolt5250.model import ArmModel
from planner.scene import Scene

CaseName = Literal["case1", "case2"]
CASES: tuple[CaseName, ...] = get_args(CaseName)
Variant = Literal["without", "with"]  # the optimisation (the paper's PSO)
VARIANTS: tuple[Variant, ...] = get_args(Variant)
Label = tuple[CaseName, Variant]
MATCH_CM = 0.5  # a daemon's plan starts at the measured pose: within a mm of the start
SAME_CM = 1e-6  # the journal's numbers are the planner's, unrounded


@dataclass(frozen=True)
class Cell:
    """One case and variant: executed time and length, and the length planned."""

    time_s: float
    length_cm: float
    planned_length_cm: float
    runs: int = 1
    motion_id: str | None = None  # ours: the motion it was measured on

    @property
    def executed_over_planned_pct(self) -> float:
        return 100.0 * (self.length_cm / self.planned_length_cm - 1.0)


@dataclass(frozen=True)
class Row:
    case: CaseName
    paper: Mapping[Variant, Cell]
    ours: Mapping[Variant, Cell]  # a variant not in the journal is missing


# Table 4 (time, length executed) and Table 3 (length planned), without and with PSO
PAPER: Mapping[CaseName, Mapping[Variant, Cell]] = {
    "case1": {"without": Cell(8.961, 67.21, 64.511), "with": Cell(8.547, 64.104, 63.499)},
    "case2": {"without": Cell(7.397, 55.482, 53.109), "with": Cell(6.848, 51.365, 49.773)},
}


def _near(a: ArrayLike, b: ArrayLike, tol_cm: float) -> bool:
    return bool(np.linalg.norm(np.subtract(a, b)) <= tol_cm)


def _same_spheres(motion: Motion, scene: Scene) -> bool:
    if motion.scene is None:  # not journalled: the start and goal decide
        return True
    mine, theirs = motion.scene.obstacles, scene.obstacles
    return len(mine) == len(theirs) and bool(
        np.allclose(mine.centers_cm, theirs.centers_cm, rtol=0, atol=SAME_CM)
        and np.allclose(mine.radii_cm, theirs.radii_cm, rtol=0, atol=SAME_CM)
    )


def identify(motion: Motion, scenes: Mapping[CaseName, Scene]) -> Label | None:
    """The case and variant a motion's plan is (see the module docstring), or None."""
    plan = motion.plan
    for case, scene in scenes.items():
        if not (
            _near(plan.start_cm, scene.start_cm, MATCH_CM)
            and _near(plan.goal_cm, scene.goal_cm, MATCH_CM)
            and _same_spheres(motion, scene)
        ):
            continue
        inner = np.asarray(plan.control_points_cm[1:-1], dtype=float)
        initial = scene.initial_curve()[1:-1]
        unoptimised = inner.shape == initial.shape and bool(
            np.allclose(inner, initial, rtol=0, atol=SAME_CM)
        )
        return case, "without" if unoptimised else "with"
    return None


def table4(
    motions: Sequence[Motion],
    scenes: Mapping[CaseName, Scene],
    arm: ArmModel,
    labels: Mapping[str, Label] | None = None,
) -> tuple[Row, ...]:
    """Both cases' rows; only motions that started and ended at their goal count."""
    found: dict[Label, list[MotionReport]] = {}
    for m in motions:
        label = (labels or {}).get(m.motion_id) or identify(m, scenes)
        if label is None or m.outcome is None or m.outcome.kind != "done":
            continue
        found.setdefault(label, []).append(report_motion(m, arm))
    rows = []
    for case in CASES:
        ours = {}
        for variant in VARIANTS:
            reports = found.get((case, variant), [])
            if reports:
                r = reports[-1]
                ours[variant] = Cell(
                    r.executed.duration_s,
                    r.executed.length_cm,
                    r.planned.length_cm,
                    len(reports),
                    r.motion_id,
                )
        rows.append(Row(case, PAPER[case], ours))
    return tuple(rows)

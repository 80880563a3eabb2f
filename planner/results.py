"""What planning answers: a Plan, or a PlanError saying why there is none.

A plan's curve is `spans` pieces of degree `piece_degree` joined into one list of control
points, first = start, last = goal, each shared joint point once: spans * piece_degree + 1
points, piece k being points[k*d : k*d + d + 1] (one piece: one Bézier curve). The tool
pitch along it is given by its Bernstein coefficients over the curve's global parameter
s in [0, 1] (span k covers [k/spans, (k+1)/spans]), first = start pitch, last = goal pitch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planner import bezier, spline
from planner.presets import Preset
from planner.timing import Trajectory

FloatArray = NDArray[np.float64]


PlanErrorCode = Literal["invalid_request", "unreachable", "joint_limit", "collision", "no_path"]


class PlanError(Exception):
    """No plan, and why, in the API's words (a test keeps the codes within the API's).

    `invalid_request` a bad argument; `unreachable` / `joint_limit` / `collision` the start or
    goal itself (out of reach, beyond a limit, inside an obstacle or the table); `no_path`
    only a clear goal that no collision-free path reaches within the budget."""

    def __init__(self, code: PlanErrorCode, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass(frozen=True)
class CurveReport:
    control_points_cm: FloatArray
    length_cm: float
    paper_time_s: float
    min_clearance_cm: float | None
    piece_degree: int
    spans: int = 1

    def to_json(self) -> dict[str, Any]:
        return {
            "control_points_cm": self.control_points_cm.tolist(),
            "piece_degree": self.piece_degree,
            "spans": self.spans,
            "length_cm": self.length_cm,
            "paper_time_s": self.paper_time_s,
            "min_clearance_cm": self.min_clearance_cm,
        }


@dataclass(frozen=True)
class Plan:
    preset: Preset
    seed: int
    control_points_cm: FloatArray  # the pieces joined (module docstring)
    piece_degree: int
    spans: int
    pitch_control_deg: FloatArray  # Bernstein coefficients of the pitch over s
    length_cm: float
    paper_time_s: float
    duration_s: float
    min_clearance_cm: float | None  # None: no obstacles
    arm_clearance_cm: float | None  # None: whole arm not checked
    joint_path_ok: bool
    plan_time_s: float
    trajectory: Trajectory
    pitch_deg: tuple[float, float]
    margin_cm: float
    initial: CurveReport | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def planned_for(self) -> str:
        """What the plan keeps clear, in the words any of its lengths needs (a length is always
        that of the tool point's path): "tool point, margin 0" or "whole arm, margin 1"."""
        what = "tool point" if self.arm_clearance_cm is None else "whole arm"
        return f"{what}, margin {self.margin_cm:g}"

    @property
    def pieces_cm(self) -> FloatArray:
        """The pieces' control points, (spans, piece_degree + 1, 3)."""
        return spline.split(self.control_points_cm, self.piece_degree)

    def points_at(self, s: ArrayLike) -> FloatArray:
        """Tool points (M, 3) at global curve parameters s in [0, 1]."""
        return spline.evaluate(self.pieces_cm, s)

    def pitch_at(self, s: ArrayLike) -> FloatArray:
        """Tool pitch (M,) in degrees at global curve parameters s in [0, 1]."""
        out: FloatArray = bezier.evaluate(self.pitch_control_deg[:, None], s)[:, 0]
        return out

    def to_json(self) -> dict[str, Any]:
        """The `labvolt plan --json` object of docs/scenes.md (the curve: module docstring)."""
        return {
            "preset": self.preset,
            "seed": self.seed,
            "unoptimized": None if self.initial is None else self.initial.to_json(),
            "optimized": {
                "control_points_cm": self.control_points_cm.tolist(),
                "piece_degree": self.piece_degree,
                "spans": self.spans,
                "pitch_control_deg": self.pitch_control_deg.tolist(),
                "length_cm": self.length_cm,
                "paper_time_s": self.paper_time_s,
                "duration_s": self.duration_s,
                "min_clearance_cm": self.min_clearance_cm,
                "arm_clearance_cm": self.arm_clearance_cm,
                "joint_path_ok": self.joint_path_ok,
            },
            "plan_time_s": self.plan_time_s,
        }

"""OMPL's planners on the same scene as a point robot: the peers of the Bezier planner.

The checks are exact for spheres, so OMPL is judged on its search, not on a coarse collision
check: a state is valid outside every inflated sphere, and a motion is valid when the whole
straight segment clears every sphere (closest point on the segment, no sampling). The state
space is a box around the scene. OMPL's answer is a polyline; its corners are reported.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from bench.lower_bound import polyline_clearance, segment_sphere_distance

FloatArray = NDArray[np.float64]

BOX_PAD_CM = 10.0  # the state space: the scene's bounding box grown by this much each side
PLANNERS: dict[str, type] = {
    "RRTConnect": og.RRTConnect,
    "BITstar": og.BITstar,
    "AORRTC": og.AORRTC,
}


@dataclass(frozen=True)
class PeerRun:
    solved: bool
    length_cm: float
    time_s: float
    clearance_cm: float  # exact, of the returned polyline
    max_corner_deg: float  # largest turn between consecutive segments
    vertices: int
    status: str  # OMPL's PlannerStatus, to explain a failure


def quiet() -> None:
    """OMPL logs every solve at INFO (and some failures at ERROR); the tables say what failed."""
    ou.setLogLevel(ou.LOG_NONE)


def seed(value: int) -> None:
    """OMPL seeds every RNG it creates from this; call once, before the first solve."""
    ou.RNG.setSeed(value)


def max_corner_deg(points: FloatArray) -> float:
    d = np.diff(points, axis=0)
    n = np.linalg.norm(d, axis=1)
    d = d[n > 1e-12] / n[n > 1e-12, None]
    if len(d) < 2:
        return 0.0
    cos = np.clip(np.einsum("ij,ij->i", d[:-1], d[1:]), -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)).max())


class _SegmentValidator(ob.MotionValidator):  # type: ignore[misc]
    """Exact motion check: the segment's closest point to each centre is outside the sphere."""

    def __init__(self, si: ob.SpaceInformation, centers: FloatArray, radii: FloatArray) -> None:
        super().__init__(si)
        self._centers = centers
        self._radii = radii

    def checkMotion(self, a: ob.State, b: ob.State) -> bool:
        p = np.array([[a[0], a[1], a[2]]])
        q = np.array([[b[0], b[1], b[2]]])
        for c, r in zip(self._centers, self._radii, strict=True):
            if segment_sphere_distance(p, q, c)[0][0] <= r:
                return False
        return True


def solve(
    start: FloatArray,
    goal: FloatArray,
    centers: FloatArray,
    radii: FloatArray,
    planner: str,
    budget_s: float,
    *,
    simplify: bool = False,
) -> PeerRun:
    """One OMPL run; `time_s` is solve (and simplification) wall time."""
    lo = np.vstack([start, goal, centers - radii[:, None]]).min(axis=0) - BOX_PAD_CM
    hi = np.vstack([start, goal, centers + radii[:, None]]).max(axis=0) + BOX_PAD_CM
    space = ob.RealVectorStateSpace(3)
    bounds = ob.RealVectorBounds(3)
    for k in range(3):
        bounds.setLow(k, float(lo[k]))
        bounds.setHigh(k, float(hi[k]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    r2 = radii**2

    def valid(s: ob.State) -> bool:
        x, y, z = s[0], s[1], s[2]
        rel = centers - (x, y, z)
        return bool(np.all(np.einsum("ij,ij->i", rel, rel) > r2))

    ss.setStateValidityChecker(valid)
    si = ss.getSpaceInformation()
    validator = _SegmentValidator(si, centers, radii)
    si.setMotionValidator(validator)
    a, b = space.allocState(), space.allocState()
    for k in range(3):
        a[k], b[k] = float(start[k]), float(goal[k])
    ss.setStartAndGoalStates(a, b)
    ss.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    ss.setPlanner(PLANNERS[planner](si))
    t0 = time.perf_counter()
    status = ss.solve(budget_s)
    solved = bool(status) and ss.haveExactSolutionPath()
    if solved and simplify:
        ss.simplifySolution()
    elapsed = time.perf_counter() - t0
    if not solved:
        return PeerRun(False, float("nan"), elapsed, float("nan"), float("nan"), 0, str(status))
    path = ss.getSolutionPath()
    pts = np.array([[path.getState(i)[k] for k in range(3)] for i in range(path.getStateCount())])
    length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
    return PeerRun(
        True,
        length,
        elapsed,
        polyline_clearance(pts, centers, radii),
        max_corner_deg(pts),
        len(pts),
        str(status),
    )

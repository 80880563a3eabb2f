"""OMPL's planners on the same scene: the peers of the Bezier planner.

The tool point: a point robot among the spheres (`solve`). The whole arm: OMPL in the
joint space with the planner's own capsule checks (`solve_joint_space`).

The checks are exact for spheres, so OMPL is judged on its search, not on a coarse collision
check: a state is valid outside every inflated sphere, and a motion is valid when the whole
straight segment clears every sphere (closest point on the segment, no sampling). The state
space is a box around the scene. OMPL's answer is a polyline; its corners are reported.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from bench.lower_bound import polyline_clearance, segment_sphere_distance
from drivers.labvolt5250.model import ArmModel
from planner.arm_path import absolute, limited
from planner.clearance import capsule_plane_clearance, capsule_sphere_clearance
from planner.joint_path import densify

FloatArray = NDArray[np.float64]

BOX_PAD_CM = 10.0  # the state space: the scene's bounding box grown by this much each side
PLANNERS: dict[str, type] = {
    "RRTConnect": og.RRTConnect,
    "RRTstar": og.RRTstar,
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
    points: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))  # the polyline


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


# Every OMPL object a run made, kept to the end of the process: the nanobind bindings were seen
# to crash (segfault in libompl) when a setup holding Python validators or objectives was freed.
_KEEP: list[object] = []


def _run(
    ss: og.SimpleSetup, budget_s: float, simplify: bool, dims: int, *keep: object
) -> tuple[bool, float, str, FloatArray]:
    """Solve (and simplify): solved, wall time of both, OMPL's status, the path's states."""
    _KEEP.append((ss, *keep))
    t0 = time.perf_counter()
    status = ss.solve(budget_s)
    solved = bool(status) and ss.haveExactSolutionPath()
    if solved and simplify:
        ss.simplifySolution()
    elapsed = time.perf_counter() - t0
    if not solved:
        return False, elapsed, str(status), np.zeros((0, dims))
    path = ss.getSolutionPath()
    states = [[path.getState(i)[k] for k in range(dims)] for i in range(path.getStateCount())]
    return True, elapsed, str(status), np.array(states)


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
    solved, elapsed, status, pts = _run(ss, budget_s, simplify, 3, si, validator, space, valid)
    if not solved:
        return PeerRun(False, float("nan"), elapsed, float("nan"), float("nan"), 0, status)
    length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
    return PeerRun(
        True,
        length,
        elapsed,
        polyline_clearance(pts, centers, radii),
        max_corner_deg(pts),
        len(pts),
        status,
        pts,
    )


# ---- the whole arm: OMPL in the joint space ------------------------------------------------

JOINT_STEP_DEG = 0.5  # motion checks sample every joint at least this finely


class _ArmCheck:
    """The planner's whole-arm judgement of poses: capsules (upper arm, forearm, gripper)
    against every sphere and the table, by the planner's own clearance functions; along a
    motion, the sampled minimum less half the largest link-point move between samples."""

    def __init__(
        self, arm: ArmModel, centers: FloatArray, radii: FloatArray, table_z: float, margin: float
    ) -> None:
        self.arm, self.centers, self.radii = arm, centers, radii
        self.table_z, self.margin = table_z, margin
        r = arm.radii
        self.link_radii = np.array([r.upper_arm_cm, r.forearm_cm, r.gripper_cm])

    def clearance(self, rel: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Per pose (N, 4 relative angles): arm clearance, and the link points (N, 4, 3)."""
        lp = self.arm.link_points(absolute(rel.reshape(-1, 4)))
        a, b = lp[:, :-1], lp[:, 1:]
        table = capsule_plane_clearance(a, b, self.link_radii, self.table_z).min(axis=1)
        if self.centers.shape[0]:
            spheres = capsule_sphere_clearance(a, b, self.link_radii, self.centers, self.radii)
            table = np.minimum(table, spheres.min(axis=(1, 2)))
        return table, lp

    def motion(self, a: FloatArray, b: FloatArray) -> float:
        """Conservative clearance of the straight joint-space motion a -> b."""
        clr, lp = self.clearance(densify(np.array([a, b]), JOINT_STEP_DEG))
        move = np.linalg.norm(np.diff(lp, axis=0), axis=-1).max()
        return float(clr.min() - 0.5 * move)


class _JointMotionValidator(ob.MotionValidator):  # type: ignore[misc]
    def __init__(self, si: ob.SpaceInformation, check: _ArmCheck) -> None:
        super().__init__(si)
        self._check = check

    def checkMotion(self, a: ob.State, b: ob.State) -> bool:
        pa = np.array([a[k] for k in range(4)])
        pb = np.array([b[k] for k in range(4)])
        return self._check.motion(pa, pb) >= self._check.margin


class _ToolLength(ob.OptimizationObjective):  # type: ignore[misc]
    """Cost of a joint-space motion: the length of the tool point's path along it (the
    planner's objective); heuristic: the straight distance between its ends (admissible)."""

    def __init__(self, si: ob.SpaceInformation, arm: ArmModel) -> None:
        super().__init__(si)
        self._arm = arm

    def _tool(self, s: ob.State, t: ob.State, n: int) -> FloatArray:
        a = np.array([s[k] for k in range(4)])
        b = np.array([t[k] for k in range(4)])
        lam = np.linspace(0.0, 1.0, n)[:, None]
        return self._arm.fk_array(absolute(a + lam * (b - a)))

    def stateCost(self, s: ob.State) -> ob.Cost:
        return ob.Cost(0.0)

    def motionCost(self, s: ob.State, t: ob.State) -> ob.Cost:
        pts = self._tool(s, t, 9)
        return ob.Cost(float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()))

    def motionCostHeuristic(self, s: ob.State, t: ob.State) -> ob.Cost:
        pts = self._tool(s, t, 2)
        return ob.Cost(float(np.linalg.norm(pts[1] - pts[0])))


@dataclass(frozen=True)
class ArmPeerRun:
    solved: bool
    length_cm: float  # the tool point's path along the joint-space polyline (dense FK)
    time_s: float
    arm_clearance_cm: float  # conservative, by the same capsule check
    status: str


def tool_path_length(arm: ArmModel, rel_path: FloatArray, step_deg: float = 0.05) -> float:
    """Length of the tool point's path along a joint-space polyline (relative angles)."""
    pts = arm.fk_array(absolute(densify(rel_path, step_deg)))
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def solve_joint_space(
    arm: ArmModel,
    q_start: FloatArray,
    q_goal: FloatArray,
    centers: FloatArray,
    radii: FloatArray,
    table_z: float,
    margin: float,
    planner: str,
    budget_s: float,
    *,
    simplify: bool = False,
) -> ArmPeerRun:
    """One OMPL run for the whole arm between two poses (absolute [base, shoulder, elbow,
    wrist_pitch] degrees). The state is [base, shoulder, elbow - shoulder, wrist_pitch -
    elbow], so the state space's box is exactly the joint limits; a state is valid, and a
    motion too, when the planner's capsule check keeps `margin` from spheres and table; the
    objective is the tool point's path length."""
    lim = arm.limits
    ranges = (lim.base_deg, lim.shoulder_deg, lim.elbow_rel_deg, lim.wrist_pitch_rel_deg)
    space = ob.RealVectorStateSpace(4)
    bounds = ob.RealVectorBounds(4)
    for k, rg in enumerate(ranges):
        bounds.setLow(k, float(rg.low))
        bounds.setHigh(k, float(rg.high))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    check = _ArmCheck(arm, centers, radii, table_z, margin)

    def valid(s: ob.State) -> bool:
        return bool(check.clearance(np.array([s[k] for k in range(4)]))[0][0] >= margin)

    ss.setStateValidityChecker(valid)
    si = ss.getSpaceInformation()
    validator = _JointMotionValidator(si, check)
    si.setMotionValidator(validator)
    a, b = space.allocState(), space.allocState()
    low = np.array([rg.low for rg in ranges])
    high = np.array([rg.high for rg in ranges])
    # poses exactly at a limit come out of IK a rounding error beyond it: OMPL would refuse
    ends = np.clip(limited(np.array([q_start, q_goal])), low, high)
    for k in range(4):
        a[k], b[k] = float(ends[0, k]), float(ends[1, k])
    ss.setStartAndGoalStates(a, b)
    objective = _ToolLength(si, arm)
    ss.setOptimizationObjective(objective)
    ss.setPlanner(PLANNERS[planner](si))
    solved, elapsed, status, rel = _run(
        ss, budget_s, simplify, 4, si, validator, objective, space, valid
    )
    if not solved and check.motion(ends[0], ends[1]) >= margin:
        # AORRTC refuses a free straight motion ("zero-length path found"): that is its answer
        return ArmPeerRun(
            True, tool_path_length(arm, ends), elapsed, check.motion(ends[0], ends[1]),
            "straight joint motion (refused by the planner as zero-length)",
        )  # fmt: skip
    if not solved:
        return ArmPeerRun(False, float("nan"), elapsed, float("nan"), status)
    clr = min(check.motion(p, q) for p, q in itertools.pairwise(rel))
    return ArmPeerRun(True, tool_path_length(arm, rel), elapsed, clr, status)

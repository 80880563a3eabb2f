"""The planning problem: start, goal, spheres, table and arm, and how one curve is judged.

A curve is the tool point's path (spline pieces) and the tool pitch along it. With the whole
arm, IK is solved on the curve's elbow branch at the curve's pitch, and the upper-arm,
forearm and gripper capsules are checked against every sphere and the table at the samples
of the timing grid; the arm's clearance is the sampled minimum less half the largest
link-point move between samples (a conservative allowance for what happens between them).
Spheres that cannot come within reach of any link (beyond the arm's length from the
shoulder) are left out of every optimiser and check; they still count in the reported tool
clearance. The start and goal are judged before any search (`build`), so a curve that
collides is `no_path` (`defect`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from planner import bezier, clearance, spline, tool_path
from planner.arm import Arm, JointLimitViolation, Unreachable
from planner.results import PlanError
from planner.scene import Obstacles

FloatArray = NDArray[np.float64]
PREFERRED_PITCH_DEG = -90.0  # tool pointing down, as in most of the paper's poses
PITCH_SLACK_DEG = 5.0
OPT_SAMPLES = 100  # samples of the curve seen by the optimisers' sampled checks
FINAL_SAMPLES = 401  # samples of the timing grid and of the final whole-arm check
LIMIT_BUFFER_DEG = 0.5  # sampled joint-limit constraints aim this far inside (at most)
ARM_BUFFER_CM = 0.1  # sampled whole-arm constraints aim this far inside (samples ~1 cm apart)
CHUNK = 512  # spheres per batch in the final checks, between deadline checks


@dataclass(frozen=True)
class Curve:
    """What a plan follows: the pieces (K, d+1, 3) and the pitch's Bernstein coefficients."""

    pieces: FloatArray
    pitch: FloatArray

    def key(self) -> bytes:
        return self.pieces.tobytes() + b"|" + self.pitch.tobytes()


@dataclass
class Problem:
    arm: Arm
    start: FloatArray
    goal: FloatArray
    centers: FloatArray  # the spheres within reach of the arm (see build)
    radii: FloatArray
    index: NDArray[np.int64]  # their numbers in the scene (0-based)
    far_centers: FloatArray  # the others: out of reach of every link
    far_radii: FloatArray
    table_z: float
    margin: float
    pitch0: float
    pitch1: float
    elbow_up: bool
    whole_arm: bool
    gripper_cm: float  # the tool's capsule radius: the gripper's, grown to what it holds
    # Curves already judged (the pipeline judges its answer, then reports it).
    evaluations: dict[bytes, Evaluation] = field(default_factory=dict, repr=False)
    exact_failures: bool = False  # refine the whole-arm clearance of failing curves too
    budget_s: float | None = None  # planning time allowed, from `deadline`'s start
    deadline: float | None = None  # time.perf_counter() value when the budget runs out

    def check_time(self) -> None:
        """Called by every optimiser iteration and between batches of spheres: a caller must
        never wait past its budget."""
        if self.deadline is not None and time.perf_counter() > self.deadline:
            g = self.goal
            raise PlanError(
                "no_path",
                f"no collision-free path to the goal ({g[0]:g}, {g[1]:g}, {g[2]:g}) cm found "
                f"within the planning budget of {self.budget_s:g} s",
            )

    def link_radii(self) -> FloatArray:
        r = self.arm.radii
        return np.array([r.upper_arm_cm, r.forearm_cm, self.gripper_cm])

    def linear_pitch(self) -> FloatArray:
        """The pitch rule without freedom: linear from the start pitch to the goal pitch."""
        return np.array([self.pitch0, self.pitch1])

    def reach_slack(self, xyz: FloatArray, pitch: FloatArray) -> FloatArray:
        """cm by which the wrist centre is inside the arm's annulus of reach (<0: out)."""
        g = self.arm.geometry
        w = np.radians(pitch)
        rw = np.hypot(xyz[..., 0], xyz[..., 1]) - g.radial_offset_cm - g.tool_cm * np.cos(w)
        zw = xyz[..., 2] - g.shoulder_height_cm - g.tool_cm * np.sin(w)
        d = np.hypot(rw, zw)
        l1, l2 = g.upper_arm_cm, g.forearm_cm
        out: FloatArray = np.minimum(l1 + l2 - d, d - abs(l1 - l2))
        return out

    def limit_buffer(self) -> float:
        """Degrees the sampled limit constraints keep inside: LIMIT_BUFFER_DEG, less where an
        endpoint itself is closer to a limit (it cannot move)."""
        ends = np.array([self.start, self.goal])
        q, _ = self.arm.ik_array(ends, self.linear_pitch(), self.elbow_up)
        slack = float(self.arm.limit_margins_deg(q).min())
        return float(min(LIMIT_BUFFER_DEG, 0.5 * max(slack, 0.0)))

    def sampled(
        self, pts: FloatArray, pitch: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per sample (..., M): reach slack, joint-limit slack and whole-arm clearance of
        points (..., M, 3) at pitches (M,)."""
        shape = pts.shape[:-1]
        flat = pts.reshape(-1, 3)
        w = np.broadcast_to(pitch, shape).reshape(-1)
        reach = self.reach_slack(flat, w)
        q, _ = self.arm.ik_array(flat, w, self.elbow_up)
        slack = self.arm.limit_margins_deg(q).min(axis=1)
        arm_clr = self.arm_clearance(q) if self.whole_arm else np.full(flat.shape[0], np.inf)
        return reach.reshape(shape), slack.reshape(shape), arm_clr.reshape(shape)

    def arm_clearances(self, q: FloatArray, which: NDArray[np.int64] | None = None) -> FloatArray:
        """(N, K+1): smallest clearance of the three link capsules to each sphere (or to the
        spheres `which`) and, last column, to the table, per pose; spheres in batches of
        CHUNK between deadline checks."""
        lp = self.arm.link_points(q)  # (N, 4, 3)
        a, b = lp[:, :-1], lp[:, 1:]
        lr = self.link_radii()
        centers, radii = (
            (self.centers, self.radii)
            if which is None
            else (self.centers[which], self.radii[which])
        )
        out = np.empty((q.shape[0], centers.shape[0] + 1))
        out[:, -1] = clearance.capsule_plane_clearance(a, b, lr, self.table_z).min(axis=1)
        for k in range(0, centers.shape[0], CHUNK):
            self.check_time()
            spheres = clearance.capsule_sphere_clearance(
                a, b, lr, centers[k : k + CHUNK], radii[k : k + CHUNK]
            )
            out[:, k : k + spheres.shape[-1]] = spheres.min(axis=1)
        return out

    def arm_clearance(self, q: FloatArray) -> FloatArray:
        """Smallest clearance of the three link capsules to any sphere or the table, per pose."""
        out: FloatArray = self.arm_clearances(q).min(axis=1)
        return out

    def tool_clearances(self, pieces: FloatArray) -> FloatArray:
        """Exact clearance of the curve to each sphere within reach, in batches."""
        out = np.empty(self.centers.shape[0])
        for k in range(0, self.centers.shape[0], CHUNK):
            self.check_time()
            out[k : k + CHUNK] = clearance.composite_sphere_clearance(
                pieces, self.centers[k : k + CHUNK], self.radii[k : k + CHUNK]
            )
        return out

    def tool_task(self, extra_cm: float) -> tool_path.ToolPathProblem:
        """The tool-point problem: clear every sphere by margin + extra_cm."""
        box = _workspace_box(self)
        return tool_path.ToolPathProblem(
            self.start, self.goal, self.centers, self.radii + self.margin + extra_cm, box,
            self.check_time,
        )  # fmt: skip


def _workspace_box(prob: Problem) -> tuple[FloatArray, FloatArray]:
    """Box for the de Boor points: the arm's reach around its base, grown by half.

    Control points need not be reachable (only the curve must be), hence the slack; without
    a box an infeasible subproblem can send them kilometres away."""
    g = prob.arm.geometry
    reach = g.upper_arm_cm + g.forearm_cm + g.tool_cm + abs(g.radial_offset_cm)
    lo = np.array([-1.5 * reach, -1.5 * reach, prob.table_z - 0.5 * reach])
    hi = np.array([1.5 * reach, 1.5 * reach, g.shoulder_height_cm + 1.5 * reach])
    return lo, hi


def endpoint_pitch(
    arm: Arm, name: str, xyz: FloatArray, pitch: float | None, elbow_up: bool
) -> float:
    """The pitch the planner uses at an endpoint (the given one, else the reachable one
    nearest PREFERRED_PITCH_DEG with room around it), or PlanError naming why there is none;
    the daemon's task check (daemon/task_check.py) asks it of every target."""
    where = f"the {name} ({xyz[0]:g}, {xyz[1]:g}, {xyz[2]:g}) cm"
    if pitch is not None:
        try:
            arm.ik(xyz, pitch)
        except JointLimitViolation as err:
            raise PlanError(
                "joint_limit", f"{where} with the tool pitched at {pitch:g} deg: {err}"
            ) from None
        except Unreachable as err:
            raise PlanError("unreachable", f"{where} is out of reach {err.reason}") from None
        return float(pitch)
    grid = np.arange(-150.0, 150.5, 1.0)
    q, ok = arm.ik_array(np.repeat(xyz[None], grid.size, 0), grid, elbow_up)
    feasible = ok & (arm.limit_excess_deg(q) == 0)
    if not feasible.any():
        down = f"pitched at {PREFERRED_PITCH_DEG:g} deg"
        try:
            arm.ik(xyz, PREFERRED_PITCH_DEG)
        except JointLimitViolation as err:
            raise PlanError(
                "joint_limit", f"{where}: no tool pitch reaches it within the joint limits "
                f"(with the tool {down}, {err})",
            ) from None  # fmt: skip
        except Unreachable as err:
            raise PlanError(
                "unreachable", f"{where} is out of reach at every tool pitch ({err.reason})"
            ) from None
        raise PlanError("unreachable", f"{where} is out of reach at every tool pitch")
    k = round(PITCH_SLACK_DEG)
    padded = np.pad(feasible, k, constant_values=False)
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * k + 1)
    robust: NDArray[np.bool_] = np.all(windows, axis=1)
    pool = robust if robust.any() else feasible
    order = np.argsort(np.abs(grid - PREFERRED_PITCH_DEG), kind="stable")
    best = next(int(i) for i in order if pool[i])
    return float(grid[best])


@dataclass(frozen=True)
class Evaluation:
    length: float
    clearance: float | None
    clearances: FloatArray  # per sphere within reach
    reach_ok: bool
    max_excess: float
    arm_clearance: float | None
    joints: FloatArray
    tcp: FloatArray
    t: FloatArray


def evaluate(prob: Problem, curve: Curve) -> Evaluation:
    key = curve.key()
    if key not in prob.evaluations:
        prob.evaluations[key] = _judge(prob, curve)
    return prob.evaluations[key]


def pitch_at(pitch: FloatArray, s: FloatArray) -> FloatArray:
    out: FloatArray = bezier.bernstein(pitch.size - 1, s) @ pitch
    return out


def _judge(prob: Problem, curve: Curve) -> Evaluation:
    length = spline.arc_length(curve.pieces)
    clr = prob.tool_clearances(curve.pieces)
    cmin = _tool_clearance_all(prob, curve.pieces, float(clr.min()) if clr.size else np.inf)
    t = np.linspace(0.0, 1.0, FINAL_SAMPLES)
    pts = spline.evaluate(curve.pieces, t)
    pitch = pitch_at(curve.pitch, t)
    reach = prob.reach_slack(pts, pitch)
    q, _ = prob.arm.ik_array(pts, pitch, prob.elbow_up)
    excess = prob.arm.limit_excess_deg(q)
    arm_clr: float | None = None
    if prob.whole_arm:
        arm_clr = _refined_arm_clearance(prob, curve, t, q)
    return Evaluation(
        length, cmin, clr, bool(np.all(reach >= -1e-9)), float(excess.max()), arm_clr, q, pts, t
    )


def _tool_clearance_all(prob: Problem, pieces: FloatArray, near_min: float) -> float | None:
    """The exact smallest tool clearance over every sphere of the scene: the far spheres
    are computed only where their certain bound could beat the near ones' minimum."""
    if not prob.far_centers.shape[0]:
        return None if not np.isfinite(near_min) else near_min
    g = prob.arm.geometry
    reach = g.upper_arm_cm + g.forearm_cm + g.tool_cm + abs(g.radial_offset_cm)
    shoulder = np.array([0.0, 0.0, g.shoulder_height_cm])
    bound = np.linalg.norm(prob.far_centers - shoulder, axis=1) - prob.far_radii - reach
    best = near_min
    for k in np.argsort(bound):
        if bound[k] >= best:
            break
        prob.check_time()
        d, _ = clearance.curve_sphere_clearance(
            pieces, prob.far_centers[k : k + 1], prob.far_radii[k : k + 1]
        )
        best = min(best, float(d.min()))
    return best


def _refined_arm_clearance(prob: Problem, curve: Curve, t: FloatArray, q: FloatArray) -> float:
    """Sampled whole-arm clearance, resampled 32x finer between every sample that could hide
    the minimum and its neighbours, less half the largest link-point move left between the
    fine samples. A sample could hide it when its clearance less the links' largest move to
    a neighbour is not above the minimum; only spheres (and the table) that pass that test
    at some such sample are resampled."""
    per = prob.arm_clearances(q)  # (N, K+1)
    clr = per.min(axis=1)
    low = float(clr.min())
    lp = prob.arm.link_points(q)
    step = np.linalg.norm(np.diff(lp, axis=0), axis=-1).max(axis=1)  # (N-1,)
    if low < prob.margin and not prob.exact_failures:
        # it fails already (finer samples can only lower it): a cheaper conservative value
        return low - 0.5 * float(step.max())
    around = np.maximum(np.concatenate([[0.0], step]), np.concatenate([step, [0.0]]))
    suspect = np.flatnonzero(clr - around <= low + 1e-9)
    gaps = np.unique(np.clip(np.concatenate([suspect - 1, suspect]), 0, t.size - 2))
    columns = np.flatnonzero((per[suspect] - around[suspect, None]).min(axis=0) <= low + 1e-9)
    tf = t[gaps, None] + (t[gaps + 1] - t[gaps])[:, None] * np.linspace(0.0, 1.0, 33)[None, :]
    pf = spline.evaluate(curve.pieces, tf.ravel())
    qf, _ = prob.arm.ik_array(pf, pitch_at(curve.pitch, tf.ravel()), prob.elbow_up)
    spheres = columns[columns < prob.centers.shape[0]]
    fine = prob.arm_clearances(qf, spheres)
    if prob.centers.shape[0] not in columns:
        fine = fine[:, :-1]
    best = min(low, float(fine.min())) if fine.size else low
    lpf = prob.arm.link_points(qf).reshape(*tf.shape, 4, 3)
    fine_step = float(np.linalg.norm(np.diff(lpf, axis=1), axis=-1).max())
    return best - 0.5 * fine_step


def build(
    arm: Arm,
    start: FloatArray,
    goal: FloatArray,
    obstacles: Obstacles,
    table_z: float,
    margin: float,
    pitch0: float | None,
    pitch1: float | None,
    *,
    elbow_up: bool,
    whole_arm: bool,
    held_radius_cm: float = 0.0,
) -> Problem:
    """The planning problem, its start and goal judged first. A held object is an envelope
    about the tool point (`held_radius_cm`, the radius of a sphere that holds it): the
    gripper's capsule grows to it, so every check that keeps the gripper clear of the
    spheres and the table keeps the object clear too."""
    if margin < 0 or not np.isfinite(margin):
        raise PlanError("invalid_request", f"margin_cm must be a finite number >= 0, got {margin}")
    if held_radius_cm < 0 or not np.isfinite(held_radius_cm):
        raise PlanError(
            "invalid_request", f"held_radius_cm must be a finite number >= 0, got {held_radius_cm}"
        )
    gripper_cm = max(arm.radii.gripper_cm, held_radius_cm)
    centers, radii = obstacles.centers_cm, obstacles.radii_cm
    for name, p in (("start", start), ("goal", goal)):
        i = obstacles.containing(p, margin)
        if i is not None:
            c, rad = centers[i], float(radii[i])
            gap = float(np.linalg.norm(p - c) - rad)
            how = "inside" if gap < 0 else f"{gap:.2f} cm from (margin {margin:g} cm)"
            raise PlanError(
                "collision",
                f"the {name} ({p[0]:g}, {p[1]:g}, {p[2]:g}) cm is {how} obstacle {i + 1} "
                f"(centre ({c[0]:g}, {c[1]:g}, {c[2]:g}) cm, diameter {2 * rad:g} cm)",
            )
    p0 = endpoint_pitch(arm, "start", start, pitch0, elbow_up)
    p1 = endpoint_pitch(arm, "goal", goal, pitch1, elbow_up)
    # the goal's own problem with the table, named before any search (after its reach): its
    # tool point must clear the table by the margin (and, for the whole arm, the gripper)
    need = margin + (gripper_cm if whole_arm else 0.0)
    gap = float(goal[2]) - table_z
    if gap < need:
        where = "below" if gap < 0 else f"only {gap:.2f} cm above"
        grip = f" + the gripper's radius {gripper_cm:g} cm" if whole_arm else ""
        raise PlanError(
            "collision",
            f"the goal's tool point is at z = {goal[2]:.2f} cm, {where} the table plane "
            f"z = {table_z:g} cm; it must be at least {need:g} cm above it "
            f"(margin {margin:g} cm{grip})",
        )
    # Every link point lies within the arm's length of the shoulder joint: a sphere further
    # than that plus the thickest link and the margin can touch nothing.
    g, r = arm.geometry, arm.radii
    reach = g.upper_arm_cm + g.forearm_cm + g.tool_cm + abs(g.radial_offset_cm)
    reach += max(r.upper_arm_cm, r.forearm_cm, gripper_cm) + margin
    shoulder = np.array([0.0, 0.0, g.shoulder_height_cm])
    near = np.linalg.norm(centers - shoulder, axis=1) - radii <= reach
    return Problem(
        arm, start, goal, centers[near], radii[near], np.flatnonzero(near), centers[~near],
        radii[~near], table_z, margin, p0, p1, elbow_up, whole_arm, gripper_cm,
    )  # fmt: skip


def defect(prob: Problem, ev: Evaluation) -> PlanError | None:
    """Why this curve cannot be executed (the first reason), or None if it can.

    The goal itself was judged before the search (build), so a curve that collides is
    `no_path` (docs/api.md: no collision-free path was found), and that comes before its
    joint limits: `joint_limit` is for collision-free paths that all break one (a goal
    caged by spheres is no_path, whatever limits the best curve through them breaks)."""
    if not ev.reach_ok:
        return PlanError("unreachable", "no curve found that stays inside the arm's reach")
    g = prob.goal
    to_goal = f"no collision-free path to the goal ({g[0]:g}, {g[1]:g}, {g[2]:g}) cm"
    if ev.clearance is not None and ev.clearance < prob.margin - 1e-9:
        k = int(np.argmin(ev.clearances))
        return PlanError(
            "no_path",
            f"{to_goal}: none keeps {prob.margin:g} cm from obstacle {prob.index[k] + 1} "
            f"(centre {np.round(prob.centers[k], 3).tolist()}): best clearance "
            f"{ev.clearances[k]:.4f} cm",
        )
    if ev.arm_clearance is not None and ev.arm_clearance < prob.margin - 1e-9:
        return PlanError(
            "no_path",
            f"{to_goal}: none keeps the whole arm {prob.margin:g} cm from the obstacles and "
            f"the table (best arm clearance {ev.arm_clearance:.3f} cm)",
        )
    if ev.max_excess > 0:
        worst = ev.joints[int(np.argmax(prob.arm.limit_excess_deg(ev.joints)))]
        try:
            prob.arm.raise_for_limits(worst)
        except JointLimitViolation as err:
            return PlanError("joint_limit", f"every path found breaks a joint limit: {err}")
        return PlanError("joint_limit", "every path found breaks a joint limit")
    return None

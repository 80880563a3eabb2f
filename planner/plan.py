"""The planning pipeline: scene (or measured pose) + goal + arm -> a checked, timed Plan.

The problem is built and its start and goal judged (planner.problem), a preset finds a
curve (planner.presets), the curve is judged again as a whole (reach, joint limits, tool and
whole-arm clearance: PlanError if it cannot be executed) and timed (planner.timing). A goal
pose that no tool path reaches (its elbow bent the other way than the arm's, or leaning
over the base) is reached by a straight joint motion, checked the same way.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any, TypeVar, assert_never, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import ThreadpoolController

from planner import clearance, spline
from planner.arm import Arm, JointLimitViolation, Pose
from planner.presets import PRESETS, Preset, default, paper
from planner.problem import FINAL_SAMPLES, Curve, Problem, build, defect, evaluate
from planner.results import CurveReport, Plan, PlanError
from planner.scene import Obstacles, Scene
from planner.timing import TimingLimits, paper_time_s, time_parametrize

FloatArray = NDArray[np.float64]
DEFAULT_LIMITS = TimingLimits()


_Entry = TypeVar("_Entry", bound=Callable[..., Any])


def load_solvers() -> None:
    """Import scipy's solvers now; the planner's modules otherwise load them at the first
    plan (so a process that only reads plans never does). A planner worker calls this before
    it says it is ready: no plan's time budget pays for the import."""
    import scipy.interpolate
    import scipy.optimize  # noqa: F401


@functools.cache
def _blas() -> ThreadpoolController:
    """Planning runs with one BLAS thread: SLSQP's small dense LAPACK steps were 10x slower
    with OpenBLAS's threads on a busy 2-core machine (0.9 ms a step instead of 0.07), and a
    threaded reduction sums in another order (a plan not bit for bit the same). threadpoolctl
    sets the thread count of the BLAS libraries loaded when it is made, so it is made once
    scipy's solvers (and their own BLAS) are loaded, at the first plan."""
    load_solvers()
    return ThreadpoolController()


def _one_blas_thread(entry: _Entry) -> _Entry:
    """The public entry points run with one BLAS thread (see _blas)."""

    @functools.wraps(entry)
    def run(*args: Any, **kwargs: Any) -> Any:
        with _blas().limit(limits=1, user_api="blas"):
            return entry(*args, **kwargs)

    return cast(_Entry, run)


def _deadline(t0: float, budget_s: float | None) -> float | None:
    if budget_s is None:
        return None
    if not (np.isfinite(budget_s) and budget_s > 0):
        raise PlanError(
            "invalid_request", f"time_budget_s must be a finite number > 0, got {budget_s}"
        )
    return t0 + float(budget_s)


def _finish(
    prob: Problem,
    curve: Curve,
    preset: Preset,
    seed: int,
    t_start: float,
    limits: TimingLimits,
    initial: CurveReport | None,
) -> Plan:
    ev = evaluate(prob, curve)
    why = defect(prob, ev)
    if why is not None:
        raise why
    traj = time_parametrize(ev.t, ev.joints, ev.tcp, limits)
    return Plan(
        preset=preset,
        seed=seed,
        control_points_cm=spline.join(curve.pieces),
        piece_degree=curve.pieces.shape[1] - 1,
        spans=curve.pieces.shape[0],
        pitch_control_deg=curve.pitch,
        length_cm=ev.length,
        paper_time_s=paper_time_s(ev.length),
        duration_s=traj.duration_s,
        min_clearance_cm=ev.clearance,
        arm_clearance_cm=ev.arm_clearance,
        joint_path_ok=True,
        plan_time_s=time.perf_counter() - t_start,
        trajectory=traj,
        pitch_deg=(prob.pitch0, prob.pitch1),
        margin_cm=prob.margin,
        initial=initial,
    )


def _optimise(
    prob: Problem,
    preset: Preset,
    seed: int,
    initial: FloatArray | None,
    degree: int | None,
    swarm: int | None,
    iterations: int | None,
) -> Curve:
    if preset not in PRESETS:  # a caller's string, typed or not
        raise PlanError(
            "invalid_request", f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})"
        )
    match preset:
        case "paper":
            return paper.optimise(prob, seed, initial, degree, swarm, iterations)
        case "default":
            return default.optimise(prob)
        case _:
            assert_never(preset)


@_one_blas_thread
def plan_path(
    scene: Scene,
    arm: Arm,
    preset: Preset | None = "default",
    *,
    whole_arm: bool | None = None,
    margin_cm: float | None = None,
    seed: int | None = None,
    limits: TimingLimits = DEFAULT_LIMITS,
    time_budget_s: float | None = None,
) -> Plan:
    """Plan a scene (the `labvolt plan` command). Arguments override the scene's [planner].

    With `time_budget_s`, PlanError("no_path") once that much time has gone without a plan."""
    t0 = time.perf_counter()
    deadline = _deadline(t0, time_budget_s)
    cfg = scene.planner
    preset = preset or cfg.preset
    whole = cfg.whole_arm if whole_arm is None else whole_arm
    margin = (cfg.margin_cm or 0.0) if margin_cm is None else margin_cm
    seed_v = cfg.seed if seed is None else seed
    prob = build(
        arm,
        scene.start_cm,
        scene.goal_cm,
        scene.obstacles,
        scene.table_z_cm,
        margin,
        scene.start_pitch_deg,
        scene.goal_pitch_deg,
        elbow_up=True,
        whole_arm=whole,
    )
    prob.budget_s, prob.deadline = time_budget_s, deadline
    init = scene.initial_curve()
    init_report: CurveReport | None = None
    paper_init: FloatArray | None = None
    if init.shape[0] - 1 <= paper.MAX_PAPER_DEGREE:  # the paper's rule: one control point a sphere
        init_length = spline.arc_length(init[None])  # one piece: batched, adaptive if need be
        init_report = CurveReport(
            init,
            init_length,
            paper_time_s(init_length),
            float(
                clearance.curve_sphere_clearance(
                    init, scene.obstacles.centers_cm, scene.obstacles.radii_cm
                )[0].min()
            )
            if len(scene.obstacles)
            else None,
            init.shape[0] - 1,
        )
        paper_init = init if (preset == "paper" and cfg.degree is None) else None
    curve = _optimise(prob, preset, seed_v, paper_init, cfg.degree, cfg.swarm, cfg.iterations)
    return _finish(prob, curve, preset, seed_v, t0, limits, init_report)


@_one_blas_thread
def curve_arm_clearance(
    scene: Scene,
    arm: Arm,
    control_points_cm: ArrayLike,
    margin_cm: float = 0.0,
    *,
    piece_degree: int | None = None,
    pitch_control_deg: ArrayLike | None = None,
) -> float:
    """Whole-arm clearance (cm) of any curve of the scene, judged exactly as a plan's own
    (elbow branch, capsules and refinement): to ask whether a tool-point-only curve, such as
    the paper's, would be safe for the real arm. A composite curve gives its piece degree
    (default: one Bézier curve) and a plan its pitch (default: the linear rule)."""
    prob = build(
        arm, scene.start_cm, scene.goal_cm, scene.obstacles, scene.table_z_cm, margin_cm,
        scene.start_pitch_deg, scene.goal_pitch_deg, elbow_up=True, whole_arm=True,
    )  # fmt: skip
    prob.exact_failures = True
    points = np.asarray(control_points_cm, dtype=float)
    pieces = spline.split(points, piece_degree or points.shape[0] - 1)
    pitch = (
        prob.linear_pitch()
        if pitch_control_deg is None
        else np.asarray(pitch_control_deg, dtype=float)
    )
    value = evaluate(prob, Curve(pieces, pitch)).arm_clearance
    assert value is not None
    return value


@_one_blas_thread
def plan_motion(
    start: Pose,
    goal: Pose | tuple[ArrayLike, float | None],
    obstacles: Obstacles,
    arm: Arm,
    *,
    preset: Preset = "default",
    margin_cm: float = 1.0,
    limits: TimingLimits = DEFAULT_LIMITS,
    speed_scale: float = 1.0,
    seed: int = 0,
    time_budget_s: float | None = None,
    held_radius_cm: float = 0.0,
    straight: bool = False,
    optimise: bool = True,
) -> Plan:
    """Plan from a measured pose to a goal pose or (xyz_cm, pitch_deg | None): the daemon's call.

    The whole arm is always checked, and an object the gripper holds with it (`held_radius_cm`:
    see problem.build). `straight`: the tool point goes along the straight segment to the
    goal (a task's approach and retreat, along the tool axis), with the same checks and time
    law, or PlanError if that segment is not free; nothing is searched. `optimise` False: the
    paper's unoptimised curve instead (one Bézier curve of the start, the obstacles' centres
    in order and the goal), judged like any plan and refused where it is not safe. The start's elbow
    branch is kept along the path. With `time_budget_s`, PlanError("no_path") once that much
    time has gone without a plan.
    """
    t0 = time.perf_counter()
    deadline = _deadline(t0, time_budget_s)
    try:
        arm.check_limits(start)
    except JointLimitViolation as err:
        raise PlanError("joint_limit", f"the start pose (the arm's measured pose): {err}") from None
    start_xyz = arm.fk(start)
    q_up, _ = arm.ik_array(start_xyz[None], np.array([start.wrist_pitch]), elbow_up=True)
    elbow_up = bool(np.allclose(q_up[0, 1:3], [start.shoulder, start.elbow], atol=1e-6))
    goal_xyz, goal_pitch = _goal_point(arm, goal)
    try:
        scaled = limits.scaled(speed_scale)
    except ValueError as err:
        raise PlanError("invalid_request", str(err)) from None
    if np.linalg.norm(goal_xyz - start_xyz) < 1e-6:
        raise PlanError("invalid_request", "the goal is where the arm already is")
    prob = build(
        arm,
        start_xyz,
        goal_xyz,
        obstacles,
        arm.table_z_cm,
        margin_cm,
        float(start.wrist_pitch),
        goal_pitch,
        elbow_up=elbow_up,
        whole_arm=True,
        held_radius_cm=held_radius_cm,
    )
    prob.budget_s, prob.deadline = time_budget_s, deadline
    if straight or not optimise:
        return _unsearched(prob, obstacles, preset, seed, t0, scaled, straight=straight)
    if not isinstance(goal, tuple) and not _on_tool_paths(arm, goal, elbow_up):
        return _joint_line(prob, start.as_array(), goal.as_array(), preset, seed, t0, scaled)
    curve = _optimise(prob, preset, seed, None, None, None, None)
    return _finish(prob, curve, preset, seed, t0, scaled, None)


def _goal_point(
    arm: Arm, goal: Pose | tuple[ArrayLike, float | None]
) -> tuple[FloatArray, float | None]:
    """The goal's tool point and pitch (None: the planner's choice); a goal pose within its
    joint limits."""
    if not isinstance(goal, tuple):
        try:
            arm.check_limits(goal)
        except JointLimitViolation as err:
            raise PlanError("joint_limit", f"the goal pose: {err}") from None
        return arm.fk(goal), float(goal.wrist_pitch)
    xyz = np.asarray(goal[0], dtype=float).reshape(3)
    if not np.all(np.isfinite(xyz)):
        raise PlanError("invalid_request", "the goal is not a finite point")
    return xyz, None if goal[1] is None else float(goal[1])


def _unsearched(
    prob: Problem,
    obstacles: Obstacles,
    preset: Preset,
    seed: int,
    t0: float,
    limits: TimingLimits,
    *,
    straight: bool,
) -> Plan:
    """A curve given, not searched for, judged and timed like any plan: the straight segment
    to the goal, or the paper's unoptimised curve (the start, the spheres' centres, the goal)."""
    if straight:
        line = Curve(np.array([[prob.start, prob.goal]]), prob.linear_pitch())
        return _finish(prob, line, preset, seed, t0, limits, None)
    points = np.vstack([prob.start, obstacles.centers_cm, prob.goal])
    if points.shape[0] - 1 > paper.MAX_PAPER_DEGREE:
        raise PlanError(
            "invalid_request",
            f"the unoptimised curve has one control point a sphere: at most "
            f"{paper.MAX_PAPER_DEGREE - 1} spheres, the scene has {len(obstacles)}",
        )
    try:
        return _finish(
            prob, Curve(points[None], prob.linear_pitch()), preset, seed, t0, limits, None
        )
    except PlanError as err:
        why = f"the unoptimised curve (start, spheres' centres, goal): {err}"
        raise PlanError(err.code, why) from None


def _on_tool_paths(arm: Arm, goal: Pose, elbow_up: bool) -> bool:
    """Whether a tool path ends at the goal's joints: the tool-point planner solves the IK
    of its tool point and pitch on the start's elbow branch, in front of the base, which is
    another pose when the goal's elbow is bent the other way (or it leans over the base)."""
    q, _ = arm.ik_array(arm.fk(goal)[None], np.array([goal.wrist_pitch]), elbow_up)
    return bool(np.allclose(q[0], goal.as_array(), atol=1e-6))


def _joint_line(
    prob: Problem,
    q0: FloatArray,
    q1: FloatArray,
    preset: Preset,
    seed: int,
    t_start: float,
    limits: TimingLimits,
) -> Plan:
    """A joint goal no tool path reaches (`_on_tool_paths`): a straight line in the joint
    space, within the limits all along (they are a box in the limited coordinates, which
    are linear in the angles, and both ends are in it), the whole arm checked at the samples
    of the timing grid like a curve's (less half the largest link-point move between them);
    `no_path` where it comes closer than the margin to a sphere or the table. The reported
    curve is the tool path as a polyline (degree-1 pieces); the pitch is linear."""
    t = np.linspace(0.0, 1.0, FINAL_SAMPLES)
    q = q0[None, :] + t[:, None] * (q1 - q0)[None, :]
    tcp = prob.arm.fk_array(q)
    lp = prob.arm.link_points(q)
    step = float(np.linalg.norm(np.diff(lp, axis=0), axis=-1).max())
    arm_clr = float(prob.arm_clearance(q).min()) - 0.5 * step
    if arm_clr < prob.margin:
        g = prob.goal
        raise PlanError(
            "no_path",
            f"no collision-free path to the goal ({g[0]:g}, {g[1]:g}, {g[2]:g}) cm: its joints "
            "(the elbow bent the other way than the arm's, or leaning over the base) are "
            f"reached by a straight joint motion, which comes within {arm_clr:.2f} cm of an "
            f"obstacle or the table (margin {prob.margin:g} cm)",
        )
    centers = np.concatenate([prob.centers, prob.far_centers])
    radii = np.concatenate([prob.radii, prob.far_radii])
    tool_step = float(np.linalg.norm(np.diff(tcp, axis=0), axis=1).max())
    tool_clr: float | None = None
    if centers.shape[0]:
        gaps = np.linalg.norm(tcp[:, None, :] - centers[None, :, :], axis=2) - radii[None, :]
        tool_clr = float(gaps.min()) - 0.5 * tool_step
    length = float(np.linalg.norm(np.diff(tcp, axis=0), axis=1).sum())
    points = tcp[:: (FINAL_SAMPLES - 1) // 40]
    traj = time_parametrize(t, q, tcp, limits)
    return Plan(
        preset=preset,
        seed=seed,
        control_points_cm=points,
        piece_degree=1,
        spans=points.shape[0] - 1,
        pitch_control_deg=np.array([q0[3], q1[3]]),
        length_cm=length,
        paper_time_s=paper_time_s(length),
        duration_s=traj.duration_s,
        min_clearance_cm=tool_clr,
        arm_clearance_cm=arm_clr,
        joint_path_ok=True,
        plan_time_s=time.perf_counter() - t_start,
        trajectory=traj,
        pitch_deg=(float(q0[3]), float(q1[3])),
        margin_cm=prob.margin,
    )

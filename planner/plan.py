"""The planning pipeline: scene (or measured pose) + goal + arm -> a checked, timed Plan.

Two presets:

- `paper`: the paper's method, a particle swarm (planner.pso.PAPER) on the inner control
  points of ONE Bézier curve of the paper's degree (its initial curve's), cost = true length
  + a penalty for clearance below the margin, unreachable samples and joint-limit excess
  along the curve; the tool pitch is interpolated linearly from start to goal.
- `default`: deterministic (the seed changes nothing) and fast. The curve is a C2 cubic
  spline (planner.spline) and the tool pitch along it is a decision variable:
  1. planner.tool_path finds the shortest tool paths around the spheres (energy, then each
     touched sphere tried on its other side, then the true length on more spans); with the
     whole arm the tool point must clear every sphere by margin + gripper radius (a
     necessary condition, exact), and the energy answers are taken as they are;
  2. candidates are taken shortest first (whole arm: by length plus how deep the arm, at
     the linear pitch, goes into the spheres). One that can be executed as it is (reach,
     joint limits and, with the whole arm, every link capsule against every sphere and the
     table) is the answer. Otherwise SLSQP re-solves it with those sampled checks as
     constraints (exact Jacobians, planner.arm_path; the worst sample of each limit and of
     the reach, a smooth lower bound per sphere and table for the arm) and the pitch free:
     PITCH_DEGREE-1 Bernstein coefficients added to the linear pitch, zero at the ends;
     with the tool point only, first the pitch alone (the shortest tool path kept if the arm
     can follow it), then the curve too. The shortest executable curve is kept; a
     candidate that cannot beat it is not tried. With the whole arm, where a link goes
     through a sphere the tool path passes, that sphere's other side becomes a candidate
     too when the first answers are no good or ARM_FLIP_WORTH longer than estimated. If
     they still are, the sampled stage also starts from a curve free for every link: the
     tool path of a joint-space search (planner.joint_path, RRT-Connect and shortcuts,
     fixed seed) fitted by a spline, its pitch fitted too. From candidates that need a
     link on another side of a sphere SLSQP can diverge; from a free start it shortens.
  3. Last resort, when no candidate can be executed: a converging swarm (fixed seed,
     FALLBACK_BUDGET_S at most) over the spline, polished as in 2.

Whole arm: IK is solved on the curve's elbow branch at the curve's pitch, and the upper-arm,
forearm and gripper capsules are checked against every sphere and the table at the samples
of the timing grid. `arm_clearance_cm` is the sampled minimum less half the largest
link-point move between samples (a conservative allowance for what happens between them).
Spheres that cannot come within reach of any link (beyond the arm's length from the
shoulder) are left out of every optimiser and check; they still count in the reported tool
clearance.

`labvolt plan --json` (docs/scenes.md), what changed with composite curves: `control_points_cm`
is still one list of points, first = start, last = goal, but it holds the pieces' Bézier
control points joined, each shared joint point once: `spans` pieces of degree
`piece_degree`, spans * piece_degree + 1 points, piece k being points[k*d : k*d + d + 1];
one piece (the paper preset, the unoptimised curve) is one Bézier curve as before. Both
`optimized` and `unoptimized` gain `piece_degree` and `spans`; `optimized` gains
`pitch_control_deg`: the Bernstein coefficients of the tool pitch over the curve's global
parameter s in [0, 1] (span k covers [k/spans, (k+1)/spans]), first = start pitch, last =
goal pitch. Every other field means what it meant.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import ThreadpoolController

from planner import arm_path, bezier, clearance, joint_path, pso, slsqp, spline, tool_path
from planner.arm import Arm, JointLimitViolation, Pose, Unreachable
from planner.scene import Obstacles, Scene
from planner.timing import TimingLimits, Trajectory, paper_time_s, time_parametrize

FloatArray = NDArray[np.float64]
PresetName = Literal["paper", "default"]
PRESETS: tuple[str, ...] = ("paper", "default")
DEFAULT_LIMITS = TimingLimits()
# The default preset's last resort when no candidate can be executed: a converging swarm.
FALLBACK_SWARM = pso.PSOSettings(swarm=60, iterations=80, w=0.72, vmax_start=0.2, vmax_end=2e-3)
FALLBACK_SEED = 0  # the default preset gives the same plan whatever the seed
FALLBACK_BUDGET_S = 1.0

DEFAULT_DEGREE = 4  # the paper preset's curve when the scene names neither degree nor curve
# The paper's initial curve has a control point per sphere: beyond this degree (a scene's
# [planner] degree has the same cap) there is no unoptimised curve to report or start from.
MAX_PAPER_DEGREE = 20
PREFERRED_PITCH_DEG = -90.0  # tool pointing down, as in most of the paper's poses
PITCH_SLACK_DEG = 5.0
PITCH_DEGREE = 4  # the pitch along the path: degree-4 Bernstein, 3 free coefficients
PITCH_FREEDOM_DEG = 60.0  # each free coefficient within this of the linear pitch
PITCH_RANGE_DEG = 175.0  # and every pitch coefficient within +-this (IK's angle range)
PITCH_COST = 1e-4  # cm per deg^2 of free pitch: a 10 deg dip costs ~0.03 cm (and the wrist's time)
PITCH_STEP_DEG = 10.0  # SLSQP's first steps in the pitch coefficients are about this large
OPT_SAMPLES = 100  # samples of the curve seen by the optimisers' sampled checks
FINAL_SAMPLES = 401  # samples of the timing grid and of the final whole-arm check
PENALTY = 1e3  # cost per cm (or degree) of constraint violation in the swarm's cost
SAFETY_CM = 1e-6  # constraints aim this far inside, so the verified clearance is >= margin
LIMIT_BUFFER_DEG = 0.5  # sampled joint-limit constraints aim this far inside (at most)
SOFTMIN_PER_CM = 30.0
ARM_BUFFER_CM = 0.1  # sampled whole-arm constraints aim this far inside (samples ~1 cm apart)
STAGE_ITERATIONS = 100
PITCH_ITERATIONS = 15  # the pitch alone: a quick try (SLSQP wanders when it cannot succeed)
STAGE_FTOL_CM = 1e-4  # the sampled stage stops when an iteration gains less length than this
ARM_CANDIDATES = 3  # whole arm: candidates given the (costly) sampled stage
ARM_FLIP_WORTH = 0.05  # whole arm: flips around the arm's spheres when the best is this much
# longer than the first candidate's estimate (or none could be executed)
JOINT_SEARCH = joint_path.SearchSettings()
JOINT_SEED = 0  # the joint-space start's samples: fixed, so a scene gives one plan
JOINT_BUFFER_CM = 0.5  # the joint-space start clears the margin by this (its fit moves it)
JOINT_SPANS = 8  # spans of the spline fitted to the joint-space start's tool path
RADIAL_MIN_CM = 1.0  # joint-space states keep the tool point this far in front of the base
CHUNK = 512  # spheres per batch in the final checks, between deadline checks


# Planning runs with one BLAS thread: SLSQP's small dense LAPACK steps were 10x slower with
# OpenBLAS's threads on a busy 2-core machine (0.9 ms a step instead of 0.07). threadpoolctl
# sets the loaded BLAS libraries' thread count for the call and restores it after.
_BLAS = ThreadpoolController()
_Entry = TypeVar("_Entry", bound=Callable[..., Any])


def _one_blas_thread(entry: _Entry) -> _Entry:
    """The public entry points run with one BLAS thread (see _BLAS)."""

    @functools.wraps(entry)
    def run(*args: Any, **kwargs: Any) -> Any:
        with _BLAS.limit(limits=1, user_api="blas"):
            return entry(*args, **kwargs)

    return cast(_Entry, run)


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
    preset: str
    seed: int
    control_points_cm: FloatArray  # joined pieces (module docstring)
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
        """The `labvolt plan --json` object of docs/scenes.md (extended: module docstring)."""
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


# ---- the problem: everything the optimisers evaluate --------------------------------------


@dataclass(frozen=True)
class _Curve:
    """What a plan follows: the pieces (K, d+1, 3) and the pitch's Bernstein coefficients."""

    pieces: FloatArray
    pitch: FloatArray

    def key(self) -> bytes:
        return self.pieces.tobytes() + b"|" + self.pitch.tobytes()


@dataclass
class _Problem:
    arm: Arm
    start: FloatArray
    goal: FloatArray
    centers: FloatArray  # the spheres within reach of the arm (see _build)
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
    # Curves already judged (the pipeline judges its answer, then reports it).
    evaluations: dict[bytes, _Evaluation] = field(default_factory=dict, repr=False)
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
        return np.array([r.upper_arm_cm, r.forearm_cm, r.gripper_cm])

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

    def tool_task(self, extra_cm: float) -> tool_path.Task:
        """The tool-point problem: clear every sphere by margin + extra_cm."""
        box = _workspace_box(self)
        return tool_path.Task(
            self.start, self.goal, self.centers, self.radii + self.margin + extra_cm, box,
            self.check_time,
        )  # fmt: skip


def _workspace_box(prob: _Problem) -> tuple[FloatArray, FloatArray]:
    """Box for the de Boor points: the arm's reach around its base, grown by half.

    Control points need not be reachable (only the curve must be), hence the slack; without
    a box an infeasible subproblem can send them kilometres away."""
    g = prob.arm.geometry
    reach = g.upper_arm_cm + g.forearm_cm + g.tool_cm + abs(g.radial_offset_cm)
    lo = np.array([-1.5 * reach, -1.5 * reach, prob.table_z - 0.5 * reach])
    hi = np.array([1.5 * reach, 1.5 * reach, g.shoulder_height_cm + 1.5 * reach])
    return lo, hi


def _check_endpoint(
    arm: Arm, name: str, xyz: FloatArray, pitch: float | None, elbow_up: bool
) -> float:
    """The pitch to use at an endpoint, or PlanError naming why there is none."""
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


# ---- evaluation of one curve --------------------------------------------------------------


@dataclass(frozen=True)
class _Evaluation:
    length: float
    clearance: float | None
    clearances: FloatArray  # per sphere within reach
    reach_ok: bool
    max_excess: float
    arm_clearance: float | None
    joints: FloatArray
    tcp: FloatArray
    t: FloatArray


def _evaluate(prob: _Problem, curve: _Curve) -> _Evaluation:
    key = curve.key()
    if key not in prob.evaluations:
        prob.evaluations[key] = _judge(prob, curve)
    return prob.evaluations[key]


def _pitch_at(pitch: FloatArray, s: FloatArray) -> FloatArray:
    out: FloatArray = bezier.bernstein(pitch.size - 1, s) @ pitch
    return out


def _judge(prob: _Problem, curve: _Curve) -> _Evaluation:
    length = spline.arc_length(curve.pieces)
    clr = prob.tool_clearances(curve.pieces)
    cmin = _tool_clearance_all(prob, curve.pieces, float(clr.min()) if clr.size else np.inf)
    t = np.linspace(0.0, 1.0, FINAL_SAMPLES)
    pts = spline.evaluate(curve.pieces, t)
    pitch = _pitch_at(curve.pitch, t)
    reach = prob.reach_slack(pts, pitch)
    q, _ = prob.arm.ik_array(pts, pitch, prob.elbow_up)
    excess = prob.arm.limit_excess_deg(q)
    arm_clr: float | None = None
    if prob.whole_arm:
        arm_clr = _refined_arm_clearance(prob, curve, t, q)
    return _Evaluation(
        length, cmin, clr, bool(np.all(reach >= -1e-9)), float(excess.max()), arm_clr, q, pts, t
    )


def _tool_clearance_all(prob: _Problem, pieces: FloatArray, near_min: float) -> float | None:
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


def _refined_arm_clearance(prob: _Problem, curve: _Curve, t: FloatArray, q: FloatArray) -> float:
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
    qf, _ = prob.arm.ik_array(pf, _pitch_at(curve.pitch, tf.ravel()), prob.elbow_up)
    spheres = columns[columns < prob.centers.shape[0]]
    fine = prob.arm_clearances(qf, spheres)
    if prob.centers.shape[0] not in columns:
        fine = fine[:, :-1]
    best = min(low, float(fine.min())) if fine.size else low
    lpf = prob.arm.link_points(qf).reshape(*tf.shape, 4, 3)
    fine_step = float(np.linalg.norm(np.diff(lpf, axis=1), axis=-1).max())
    return best - 0.5 * fine_step


# ---- the swarm (the paper preset; the default preset's last resort) -----------------------


def _swarm_cost(prob: _Problem, family: spline.Spline) -> pso.Cost:
    rule = family.length_rule
    t = np.linspace(0.0, 1.0, OPT_SAMPLES)
    basis = family.basis(t)
    pitch = _pitch_at(prob.linear_pitch(), t)
    lr_tool = prob.arm.radii.gripper_cm if prob.whole_arm else 0.0
    buffer_deg = prob.limit_buffer()
    ends = np.array([prob.start, prob.goal])

    def cost(x: FloatArray) -> FloatArray:
        prob.check_time()
        deboor = _with_ends(ends, x, family.size)
        total = rule.lengths(deboor)
        if prob.centers.shape[0]:
            # Exact clearance only where a certain lower bound cannot rule a violation out:
            # the penalty is the same, at about a quarter of the root finding.
            pieces = (family.to_pieces @ deboor).reshape(-1, family.degree + 1, 3)
            need = prob.radii + prob.margin + lr_tool
            rows, cols = np.nonzero(clearance.distance_lower_bound(pieces, prob.centers) < need)
            if rows.size:
                d, _ = clearance.pair_distances(pieces[rows], prob.centers[cols])
                short = np.zeros(deboor.shape[0])
                np.add.at(short, rows // family.spans, np.maximum(need[cols] - d, 0.0))
                total = total + PENALTY * short
        reach, slack, arm_clr = prob.sampled(basis @ deboor, pitch)
        total = total + PENALTY * np.maximum(-reach, 0.0).sum(axis=1)
        total = total + PENALTY * 0.1 * np.maximum(buffer_deg - slack, 0.0).sum(axis=1)
        if prob.whole_arm:
            total = total + PENALTY * np.maximum(prob.margin + ARM_BUFFER_CM - arm_clr, 0.0).sum(
                axis=1
            )
        out: FloatArray = total
        return out

    return cost


def _with_ends(ends: FloatArray, x: FloatArray, size: int) -> FloatArray:
    """De Boor points (S, size, 3) of particles x (S, 3 (size - 2)) between fixed ends."""
    xs = np.asarray(x, dtype=float).reshape(-1, size - 2, 3)
    out = np.empty((xs.shape[0], size, 3))
    out[:, 0], out[:, -1], out[:, 1:-1] = ends[0], ends[1], xs
    return out


def _swarm(
    prob: _Problem,
    family: spline.Spline,
    initial: FloatArray,
    rng: np.random.Generator,
    settings: pso.PSOSettings,
    stop: Callable[[], bool] | None = None,
) -> FloatArray:
    """De Boor points of the swarm's best, seeded with `initial` (de Boor points)."""
    pts = np.vstack([prob.start, prob.goal, prob.centers, initial])
    lo = np.tile(pts.min(axis=0) - 10.0, family.size - 2)
    hi = np.tile(pts.max(axis=0) + 10.0, family.size - 2)
    seeds = initial[1:-1].reshape(1, -1)
    result = pso.minimize(_swarm_cost(prob, family), lo, hi, settings, rng, seeds, stop)
    out: FloatArray = _with_ends(np.array([prob.start, prob.goal]), result.x, family.size)[0]
    return out


def _optimise_paper(
    prob: _Problem, initial: FloatArray, seed: int, settings: pso.PSOSettings
) -> _Curve:
    family = spline.family(initial.shape[0] - 1, 1)
    deboor = _swarm(prob, family, initial, np.random.default_rng(seed), settings)
    return _Curve(family.pieces(deboor), prob.linear_pitch())


# ---- the default preset -------------------------------------------------------------------


def _pitch_box(prob: _Problem) -> tuple[FloatArray, FloatArray]:
    """Bounds of the free pitch coefficients: within PITCH_FREEDOM_DEG of the linear pitch
    and, by the convex hull of the Bernstein form, the whole pitch within +-PITCH_RANGE_DEG."""
    lin = prob.pitch0 + (prob.pitch1 - prob.pitch0) * np.arange(1, PITCH_DEGREE) / PITCH_DEGREE
    lo = np.maximum(-PITCH_FREEDOM_DEG, -PITCH_RANGE_DEG - lin)
    hi = np.minimum(PITCH_FREEDOM_DEG, PITCH_RANGE_DEG - lin)
    return lo, hi


def _pitch_control(prob: _Problem, free: FloatArray) -> FloatArray:
    """Bernstein coefficients of the linear pitch (degree-elevated) plus the free ones."""
    lin = prob.pitch0 + (prob.pitch1 - prob.pitch0) * np.arange(PITCH_DEGREE + 1) / PITCH_DEGREE
    out: FloatArray = lin.copy()
    out[1:-1] += free
    return out


def _executable(
    prob: _Problem,
    path: tool_path.Path,
    extra_cm: float,
    move_curve: bool,
    pitch_free: FloatArray | None = None,
) -> _Curve:
    """SLSQP on a candidate with the sampled reach, limit and (whole arm) capsule checks as
    constraints and the pitch free (module docstring, step 2); the curve too if move_curve,
    else only the pitch (a shortest tool path kept as it is, if the arm can follow it)."""
    family = path.family
    solver = tool_path.Solver(prob.tool_task(extra_cm), family)
    nx, npitch = 3 * (family.size - 2) if move_curve else 0, PITCH_DEGREE - 1
    t = np.linspace(0.0, 1.0, OPT_SAMPLES)
    basis = family.basis(t)
    inner = basis[:, 1:-1]
    pitch_inner = bezier.bernstein(PITCH_DEGREE, t)[:, 1:-1]  # (M, P)
    pitch_lin = _pitch_at(prob.linear_pitch(), t)
    buffer_deg = prob.limit_buffer()
    link_radii = prob.link_radii()

    def deboor(v: FloatArray) -> FloatArray:
        return solver.full(v[:nx]) if move_curve else path.deboor

    def objective(v: FloatArray) -> tuple[float, FloatArray]:
        prob.check_time()
        length, grad = solver.length(v[:nx]) if move_curve else (0.0, np.zeros(0))
        c = v[nx:]
        return length + PITCH_COST * float(c @ c), np.concatenate([grad, 2 * PITCH_COST * c])

    def sphere_terms(v: FloatArray) -> tuple[FloatArray, FloatArray]:
        values, jac = solver.sphere_terms(v[:nx])
        return values, np.hstack([jac, np.zeros((jac.shape[0], npitch))])

    cache: dict[bytes, tuple[FloatArray, FloatArray]] = {}

    def sampled_terms(v: FloatArray) -> tuple[FloatArray, FloatArray]:
        key = v.tobytes()
        if key in cache:
            return cache[key]
        pitch = pitch_lin + pitch_inner @ v[nx:]
        s = arm_path.arm_samples(prob.arm, basis @ deboor(v), pitch, prob.elbow_up)
        # the worst sample of the reach and of each joint limit (one constraint each: SLSQP's
        # QP grows with the constraint count and the worst sample is what matters)
        lim, dlim = arm_path.limit_slacks(prob.arm, s)
        worst = np.concatenate([[np.argmin(s.reach)], np.argmin(lim, axis=0)])
        cols = np.arange(lim.shape[1])
        values = [
            np.concatenate([[s.reach[worst[0]] - SAFETY_CM], lim[worst[1:], cols] - buffer_deg])
        ]
        grads = np.concatenate([s.dreach[worst[:1]], dlim[worst[1:], cols]])  # (9, 4)
        rows = [_chain(inner[worst], pitch_inner[worst], grads, move_curve)]
        if prob.whole_arm:
            clr, dclr = arm_path.capsule_clearances(
                s, link_radii, prob.centers, prob.radii, prob.table_z
            )
            soft, weights = slsqp.softmin_weights(clr, SOFTMIN_PER_CM)
            wd = weights[:, :, None] * dclr  # (M, K+1, 4)
            jac = [(pitch_inner.T @ wd[..., 3]).T]
            if move_curve:
                geo = (inner.T @ wd[..., :3].reshape(len(t), -1)).reshape(inner.shape[1], -1, 3)
                jac.insert(0, geo.transpose(1, 0, 2).reshape(clr.shape[1], -1))
            rows.append(np.hstack(jac))
            values.append(soft - prob.margin - ARM_BUFFER_CM)
        cache.clear()
        cache[key] = (np.concatenate(values), np.vstack(rows))
        return cache[key]

    plo, phi = _pitch_box(prob)
    # The pitch hardly changes the objective: its scale is set instead (one step ~ this much).
    hess = np.eye(nx + npitch) / PITCH_STEP_DEG**2
    terms = [sampled_terms]
    if move_curve:
        pitch_start = np.zeros(npitch) if pitch_free is None else pitch_free
        v0 = np.concatenate([path.deboor[1:-1].ravel(), pitch_start])
        box = (np.concatenate([solver.box[0], plo]), np.concatenate([solver.box[1], phi]))
        hess[:nx, :nx] = family.length_rule.hessian(path.deboor)
        if prob.centers.shape[0]:
            terms.insert(0, sphere_terms)
    else:
        v0, box = np.zeros(npitch), (plo, phi)
    iterations = STAGE_ITERATIONS if move_curve else PITCH_ITERATIONS
    v = slsqp.minimize(objective, v0, terms, iterations, box, hess, STAGE_FTOL_CM)
    return _Curve(family.pieces(deboor(v)), _pitch_control(prob, v[nx:]))


def _chain(
    inner: FloatArray, pitch_inner: FloatArray, grads: FloatArray, move_curve: bool
) -> FloatArray:
    """Jacobian rows w.r.t. [inner de Boor points (if move_curve), free pitch] of per-sample
    quantities whose gradients w.r.t. (tool point, pitch) are `grads` (R, 4), at samples with
    curve weights `inner` (R, m-2) and pitch weights `pitch_inner` (R, P)."""
    out: FloatArray = pitch_inner * grads[:, 3:4]
    if move_curve:
        geo = (inner[:, :, None] * grads[:, None, :3]).reshape(inner.shape[0], -1)
        out = np.hstack([geo, out])
    return out


def _optimise_default(prob: _Problem) -> _Curve:
    extra = prob.arm.radii.gripper_cm if prob.whole_arm else 0.0
    # With the whole arm the sampled stage optimises the length itself: it starts from the
    # energy answers, and moving the pitch alone seldom clears a link.
    task = prob.tool_task(extra)
    paths = tool_path.candidates(task, polish=not prob.whole_arm)
    if not prob.whole_arm:
        best, _ = _best_executable(prob, [(p.length_cm, p) for p in paths], extra)
    else:
        # cheapest estimate first; where the arm (not the tool) meets a sphere, the tool
        # path's other side of it too, when the first answers are no good or much longer
        order = sorted(((_arm_estimate(prob, p), p) for p in paths), key=lambda e: e[0])
        worth = order[0][0] * (1.0 + ARM_FLIP_WORTH)
        best, tried = _best_executable(prob, order[:ARM_CANDIDATES], extra)
        length = np.inf if best is None else _evaluate(prob, best).length
        if length > worth:
            flips = [(_arm_estimate(prob, p), p) for p in _arm_flips(prob, task, paths[0])]
            more, _ = _best_executable(
                prob, sorted(flips, key=lambda e: e[0])[: ARM_CANDIDATES - tried], extra, length
            )
            best = more or best
            length = np.inf if best is None else _evaluate(prob, best).length
        if length > worth:
            # every answer far from its estimate: a start free for every link (the sampled
            # stage diverges from candidates that need a link on another side of a sphere)
            start = _joint_start(prob, task)
            if start is not None:
                fit = _Curve(start[0].pieces, _pitch_control(prob, start[1]))
                for curve in (_executable(prob, start[0], extra, True, start[1]), fit):
                    ev = _evaluate(prob, curve)
                    if _defect(prob, ev) is None and ev.length < length:
                        best, length = curve, ev.length
    return best if best is not None else _fallback(prob, extra)


def _joint_start(prob: _Problem, task: tool_path.Task) -> tuple[tool_path.Path, FloatArray] | None:
    """A start for the whole arm's sampled stage that is free for every link (planner.
    joint_path): the tool path of a joint-space search fitted by a spline, and the free
    pitch coefficients fitted to its wrist pitch; None if the search finds none."""
    low, high = arm_path.limit_box_deg(prob.arm)
    buffer_deg = prob.limit_buffer()
    q_ends, _ = prob.arm.ik_array(
        np.array([prob.start, prob.goal]), prob.linear_pitch(), prob.elbow_up
    )
    ends = arm_path.limited(q_ends)
    # the buffer, where the ends allow it (a free state next to an end must be possible)
    ends_clr = float(prob.arm_clearance(q_ends).min())
    need = max(prob.margin, min(prob.margin + JOINT_BUFFER_CM, ends_clr))

    def free(u: FloatArray) -> NDArray[np.bool_]:
        q = arm_path.absolute(u)
        lp = prob.arm.link_points(q)
        b = np.radians(q[:, 0])
        radial = lp[:, 3, 0] * np.cos(b) + lp[:, 3, 1] * np.sin(b)
        branch = u[:, 2] < 0 if prob.elbow_up else u[:, 2] > 0
        ok: NDArray[np.bool_] = branch & (radial > RADIAL_MIN_CM)
        if ok.any():
            ok[ok] = prob.arm_clearance(q[ok]) >= need
        return ok

    if not free(ends).all():
        return None
    rng = np.random.default_rng(JOINT_SEED)
    found = joint_path.connect(
        ends[0], ends[1], low + buffer_deg, high - buffer_deg, free, rng, JOINT_SEARCH,
        prob.check_time,
    )  # fmt: skip
    if found is None:
        return None
    # the polyline's tool path, densely, and a spline through it by least squares
    dense = joint_path.densify(found, 1.0)
    q = arm_path.absolute(dense)
    pts = prob.arm.fk_array(q)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1) + 1e-9
    s = np.concatenate([[0.0], np.cumsum(seg)]) / seg.sum()
    family = spline.family(tool_path.DEGREE, JOINT_SPANS)
    path = tool_path.Solver(task, family).judge(family.fit(pts, s))
    plo, phi = _pitch_box(prob)
    pitch_inner = bezier.bernstein(PITCH_DEGREE, s)[:, 1:-1]
    rest = (q[:, 3] - _pitch_at(prob.linear_pitch(), s) + 180.0) % 360.0 - 180.0
    coef, *_ = np.linalg.lstsq(pitch_inner, rest, rcond=None)
    return path, np.clip(coef, plo, phi)


def _best_executable(
    prob: _Problem,
    order: Sequence[tuple[float, tool_path.Path]],
    extra: float,
    to_beat: float = np.inf,
) -> tuple[_Curve | None, int]:
    """The shortest executable curve from candidates in order of what they may cost (a
    candidate that may cost no less than an executable answer is not tried), and how many
    were tried. Each is tried as it is, then with the pitch free (tool point only), then
    with the curve free as well (module docstring, step 2)."""
    stages = (True,) if prob.whole_arm else (False, True)
    best: _Curve | None = None
    tried = 0
    for estimate, path in order:
        if estimate >= to_beat:
            break
        tried += 1
        curve = _Curve(path.pieces, prob.linear_pitch())
        for move_curve in stages:
            # (an estimate above the tool path's length: its samples already fail)
            if estimate <= path.length_cm and _defect(prob, _evaluate(prob, curve)) is None:
                break
            curve = _executable(prob, path, extra, move_curve)
        ev = _evaluate(prob, curve)
        if _defect(prob, ev) is None and ev.length < to_beat:
            best, to_beat = curve, ev.length
    return best, tried


def _arm_flips(prob: _Problem, task: tool_path.Task, path: tool_path.Path) -> list[tool_path.Path]:
    """More candidates for the whole arm: where a link of the arm (at the linear pitch) goes
    through a sphere that the tool path passes, the tool path tried on its other side."""
    t = np.linspace(0.0, 1.0, OPT_SAMPLES)
    q, _ = prob.arm.ik_array(
        spline.evaluate(path.pieces, t), _pitch_at(prob.linear_pitch(), t), prob.elbow_up
    )
    per = prob.arm_clearances(q)[:, :-1]  # per sphere
    out: list[tool_path.Path] = []
    for sphere in np.flatnonzero(per.min(axis=0) < prob.margin):
        where = float(t[int(np.argmin(per[:, sphere]))])
        other = tool_path.flip(task, path, int(sphere), where, np.inf)
        if other is not None:
            out.append(other)
    return out


def _arm_estimate(prob: _Problem, path: tool_path.Path) -> float:
    """What a candidate may cost with the whole arm, to try the cheapest first: its length
    plus the sampled depth of the arm in obstacles (cm) and of the limits' excess (0.1 cm
    per degree) with the linear pitch; the tool path's length is only a lower bound."""
    t = np.linspace(0.0, 1.0, OPT_SAMPLES)
    reach, slack, arm_clr = prob.sampled(
        spline.evaluate(path.pieces, t), _pitch_at(prob.linear_pitch(), t)
    )
    deficit = max(0.0, prob.margin - float(arm_clr.min())) + max(0.0, -float(reach.min()))
    return path.length_cm + deficit + 0.1 * max(0.0, -float(slack.min()))


def _fallback(prob: _Problem, extra: float) -> _Curve:
    """The last resort (module docstring, step 3): the least bad curve if nothing works."""
    family = spline.family(tool_path.DEGREE, tool_path.SCREEN_SPANS)
    ends = prob.start, prob.goal
    until = time.perf_counter() + FALLBACK_BUDGET_S
    found = _swarm(
        prob,
        family,
        family.line(*ends),
        np.random.default_rng(FALLBACK_SEED),
        FALLBACK_SWARM,
        stop=lambda: time.perf_counter() > until,
    )
    solver = tool_path.Solver(prob.tool_task(extra), family)
    curve = _executable(prob, solver.judge(found), extra, True)
    linear = _Curve(family.pieces(found), prob.linear_pitch())
    valid = [c for c in (curve, linear) if _defect(prob, _evaluate(prob, c)) is None]
    return min(valid, key=lambda c: _evaluate(prob, c).length) if valid else curve


# ---- public entry points ------------------------------------------------------------------


def _build(
    arm: Arm,
    start: FloatArray,
    goal: FloatArray,
    obstacles: Obstacles,
    table_z: float,
    margin: float,
    pitch0: float | None,
    pitch1: float | None,
    elbow_up: bool,
    whole_arm: bool,
) -> _Problem:
    if margin < 0 or not np.isfinite(margin):
        raise PlanError("invalid_request", f"margin_cm must be a finite number >= 0, got {margin}")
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
    p0 = _check_endpoint(arm, "start", start, pitch0, elbow_up)
    p1 = _check_endpoint(arm, "goal", goal, pitch1, elbow_up)
    # the goal's own problem with the table, named before any search (after its reach): its
    # tool point must clear the table by the margin (and, for the whole arm, the gripper)
    need = margin + (arm.radii.gripper_cm if whole_arm else 0.0)
    gap = float(goal[2]) - table_z
    if gap < need:
        where = "below" if gap < 0 else f"only {gap:.2f} cm above"
        grip = f" + the gripper's radius {arm.radii.gripper_cm:g} cm" if whole_arm else ""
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
    reach += max(r.upper_arm_cm, r.forearm_cm, r.gripper_cm) + margin
    shoulder = np.array([0.0, 0.0, g.shoulder_height_cm])
    near = np.linalg.norm(centers - shoulder, axis=1) - radii <= reach
    return _Problem(
        arm, start, goal, centers[near], radii[near], np.flatnonzero(near), centers[~near],
        radii[~near], table_z, margin, p0, p1, elbow_up, whole_arm,
    )  # fmt: skip


def _deadline(t0: float, budget_s: float | None) -> float | None:
    if budget_s is None:
        return None
    if not (np.isfinite(budget_s) and budget_s > 0):
        raise PlanError(
            "invalid_request", f"time_budget_s must be a finite number > 0, got {budget_s}"
        )
    return t0 + float(budget_s)


def _defect(prob: _Problem, ev: _Evaluation) -> PlanError | None:
    """Why this curve cannot be executed (the first reason), or None if it can.

    The goal itself was judged before the search (_build), so a curve that collides is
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


def _finish(
    prob: _Problem,
    curve: _Curve,
    preset: str,
    seed: int,
    t_start: float,
    limits: TimingLimits,
    initial: CurveReport | None,
) -> Plan:
    ev = _evaluate(prob, curve)
    defect = _defect(prob, ev)
    if defect is not None:
        raise defect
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
    prob: _Problem,
    preset: str,
    seed: int,
    initial: FloatArray | None,
    degree: int | None,
    swarm: int | None,
    iterations: int | None,
) -> _Curve:
    if preset == "paper":
        if initial is None:
            n = degree or DEFAULT_DEGREE
            initial = np.vstack([prob.start, prob.centers[: max(n - 1, 0)], prob.goal])
            if initial.shape[0] < n + 1:
                initial = np.linspace(prob.start, prob.goal, n + 1)
        settings = pso.PSOSettings(
            swarm=swarm or pso.PAPER.swarm, iterations=iterations or pso.PAPER.iterations
        )
        return _optimise_paper(prob, initial, seed, settings)
    if preset == "default":
        return _optimise_default(prob)
    raise PlanError(
        "invalid_request", f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})"
    )


@_one_blas_thread
def plan_path(
    scene: Scene,
    arm: Arm,
    preset: str | None = "default",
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
    prob = _build(
        arm,
        scene.start_cm,
        scene.goal_cm,
        scene.obstacles,
        scene.table_z_cm,
        margin,
        scene.start_pitch_deg,
        scene.goal_pitch_deg,
        True,
        whole,
    )
    prob.budget_s, prob.deadline = time_budget_s, deadline
    init = scene.initial_curve()
    init_report: CurveReport | None = None
    paper_init: FloatArray | None = None
    if init.shape[0] - 1 <= MAX_PAPER_DEGREE:  # the paper's rule: one control point a sphere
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
    prob = _build(
        arm, scene.start_cm, scene.goal_cm, scene.obstacles, scene.table_z_cm, margin_cm,
        scene.start_pitch_deg, scene.goal_pitch_deg, True, True,
    )  # fmt: skip
    prob.exact_failures = True
    points = np.asarray(control_points_cm, dtype=float)
    pieces = spline.split(points, piece_degree or points.shape[0] - 1)
    pitch = (
        prob.linear_pitch()
        if pitch_control_deg is None
        else np.asarray(pitch_control_deg, dtype=float)
    )
    value = _evaluate(prob, _Curve(pieces, pitch)).arm_clearance
    assert value is not None
    return value


@_one_blas_thread
def plan_motion(
    start: Pose,
    goal: Pose | tuple[ArrayLike, float | None],
    obstacles: Obstacles,
    arm: Arm,
    *,
    preset: str = "default",
    margin_cm: float = 1.0,
    limits: TimingLimits = DEFAULT_LIMITS,
    speed_scale: float = 1.0,
    seed: int = 0,
    time_budget_s: float | None = None,
) -> Plan:
    """Plan from a measured pose to a goal pose or (xyz_cm, pitch_deg | None): the daemon's call.

    The whole arm is always checked. The start's elbow branch is kept along the path. With
    `time_budget_s`, PlanError("no_path") once that much time has gone without a plan.
    """
    t0 = time.perf_counter()
    deadline = _deadline(t0, time_budget_s)
    try:
        arm.check_limits(start)
    except JointLimitViolation as err:
        raise PlanError("joint_limit", f"the start pose (the arm's measured pose): {err}") from None
    start_xyz = arm.fk(start)
    q_up, _ = arm.ik_array(start_xyz[None], np.array([start.wrist_pitch]), True)
    elbow_up = bool(np.allclose(q_up[0, 1:3], [start.shoulder, start.elbow], atol=1e-6))
    if not isinstance(goal, tuple):
        try:
            arm.check_limits(goal)
        except JointLimitViolation as err:
            raise PlanError("joint_limit", f"the goal pose: {err}") from None
        goal_xyz = arm.fk(goal)
        goal_pitch: float | None = float(goal.wrist_pitch)
    else:
        goal_xyz = np.asarray(goal[0], dtype=float).reshape(3)
        goal_pitch = None if goal[1] is None else float(goal[1])
    if not np.all(np.isfinite(goal_xyz)):
        raise PlanError("invalid_request", "the goal is not a finite point")
    try:
        scaled = limits.scaled(speed_scale)
    except ValueError as err:
        raise PlanError("invalid_request", str(err)) from None
    if np.linalg.norm(goal_xyz - start_xyz) < 1e-6:
        raise PlanError("invalid_request", "the goal is where the arm already is")
    prob = _build(
        arm,
        start_xyz,
        goal_xyz,
        obstacles,
        arm.table_z_cm,
        margin_cm,
        float(start.wrist_pitch),
        goal_pitch,
        elbow_up,
        True,
    )
    prob.budget_s, prob.deadline = time_budget_s, deadline
    if not isinstance(goal, tuple) and not _on_tool_paths(arm, goal, elbow_up):
        return _joint_line(prob, start.as_array(), goal.as_array(), preset, seed, t0, scaled)
    curve = _optimise(prob, preset, seed, None, None, None, None)
    return _finish(prob, curve, preset, seed, t0, scaled, None)


def _on_tool_paths(arm: Arm, goal: Pose, elbow_up: bool) -> bool:
    """Whether a tool path ends at the goal's joints: the tool-point planner solves the IK
    of its tool point and pitch on the start's elbow branch, in front of the base, which is
    another pose when the goal's elbow is bent the other way (or it leans over the base)."""
    q, _ = arm.ik_array(arm.fk(goal)[None], np.array([goal.wrist_pitch]), elbow_up)
    return bool(np.allclose(q[0], goal.as_array(), atol=1e-6))


def _joint_line(
    prob: _Problem,
    q0: FloatArray,
    q1: FloatArray,
    preset: str,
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

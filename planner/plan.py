"""The planning pipeline: scene (or measured pose) + goal + arm -> a checked, timed Plan.

Two presets optimise the inner control points of one Bézier curve (first = start, last = goal):

- `paper`: the paper's method, a particle swarm (planner.pso.PAPER) on the curve of the
  paper's degree (its initial curve's), cost = true length + a penalty for clearance below
  the margin, unreachable samples and joint-limit excess along the curve.
- `default`: deterministic and fast. SLSQP from the straight line on a quartic (degree 4: as
  close to the true shortest path as degrees 5-12 within 1e-5 relative on the paper's cases,
  with fewer variables and iterations), minimising the length with the EXACT clearance of
  each sphere as a constraint (its gradient by the envelope theorem at the nearest point).
  With the whole arm, the tool point must clear every sphere by margin + gripper radius (a
  necessary condition, exact); if the sampled whole-arm check or the joint path then fails, a
  second SLSQP adds those sampled constraints (exact Jacobian, planner.arm_path; the worst
  sample of each sphere, the table, the limits and the reach, as a smooth lower bound). With
  the whole arm, both stages run in variables scaled by the length's Hessian, and the first is
  cut short as a warm start unless the arm already clears everything. If the result
  still cannot be executed, a short converging swarm seeded with it looks for another way
  round and SLSQP polishes the swarm's best.

Whole arm: the tool pitch is interpolated linearly in t from the start pitch to the goal pitch
(given, or chosen near "pointing down" with 5 deg of slack to every limit), IK is solved on the
curve's elbow branch, and the upper-arm, forearm and gripper capsules are checked against every
sphere and the table at the samples of the timing grid. `arm_clearance_cm` is the sampled
minimum less half the largest link-point move between samples (a conservative allowance for
what happens between samples).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize as sp_minimize

from drivers.labvolt5250.model import ArmModel, IKError, JointLimitViolation, JointPosition
from planner import arm_path, bezier, clearance, pso
from planner.scene import Scene, Sphere
from planner.timing import TimingLimits, Trajectory, paper_time_s, time_parametrize

FloatArray = NDArray[np.float64]
PresetName = Literal["paper", "default"]
PRESETS: tuple[str, ...] = ("paper", "default")
DEFAULT_LIMITS = TimingLimits()
# The default preset's fallback search when its local optimum fails: a converging swarm.
FALLBACK_SWARM = pso.PSOSettings(swarm=60, iterations=80, w=0.72, vmax_start=0.2, vmax_end=2e-3)

DEFAULT_DEGREE = 4
PREFERRED_PITCH_DEG = -90.0  # tool pointing down, as in most of the paper's poses
PITCH_SLACK_DEG = 5.0
OPT_SAMPLES = 100  # samples of the curve seen by the optimisers' sampled checks
FINAL_SAMPLES = 401  # samples of the timing grid and of the final whole-arm check
PENALTY = 1e3  # cost per cm (or degree) of constraint violation in the swarm's cost
SAFETY_CM = 1e-6  # constraints aim this far inside, so the verified clearance is >= margin
LIMIT_BUFFER_DEG = 0.5  # sampled joint-limit constraints aim this far inside (at most)
SOFTMIN_PER_CM = 30.0
ARM_BUFFER_CM = 0.1  # sampled whole-arm constraints aim this far inside (samples ~1 cm apart)
# Whole-arm SLSQP runs in variables scaled by the length's Hessian, its eigenvalues floored at
# this fraction of the largest (sliding control points along the curve is nearly free).
CURVATURE_FLOOR = 0.05
ARM_FTOL_CM = 1e-6  # the whole-arm stage stops when an iteration gains less length than this
WARM_START_ITERATIONS = 5  # whole arm: tool-point-only iterations before the sampled stage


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

    def to_json(self) -> dict[str, Any]:
        return {
            "control_points_cm": self.control_points_cm.tolist(),
            "length_cm": self.length_cm,
            "paper_time_s": self.paper_time_s,
            "min_clearance_cm": self.min_clearance_cm,
        }


@dataclass(frozen=True)
class Plan:
    preset: str
    seed: int
    control_points_cm: FloatArray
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

    def points_at(self, s: ArrayLike) -> FloatArray:
        """Tool points at curve parameters `s` in [0, 1]."""
        return bezier.evaluate(self.control_points_cm, s)

    def to_json(self) -> dict[str, Any]:
        """The `labvolt plan --json` object of docs/scenes.md."""
        return {
            "preset": self.preset,
            "seed": self.seed,
            "unoptimized": None if self.initial is None else self.initial.to_json(),
            "optimized": {
                "control_points_cm": self.control_points_cm.tolist(),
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


@dataclass
class _Problem:
    arm: ArmModel
    start: FloatArray
    goal: FloatArray
    centers: FloatArray
    radii: FloatArray
    table_z: float
    margin: float
    pitch0: float
    pitch1: float
    elbow_up: bool
    whole_arm: bool
    # Curves already judged (the pipeline judges its answer, then reports it).
    evaluations: dict[bytes, _Evaluation] = field(default_factory=dict, repr=False)
    budget_s: float | None = None  # planning time allowed, from `deadline`'s start
    deadline: float | None = None  # time.perf_counter() value when the budget runs out

    def check_time(self) -> None:
        """Called by every optimiser iteration: a caller must never wait past its budget."""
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

    def pitches(self, t: FloatArray) -> FloatArray:
        out: FloatArray = self.pitch0 + (self.pitch1 - self.pitch0) * t
        return out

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
        q, _ = self.arm.ik_array(ends, np.array([self.pitch0, self.pitch1]), self.elbow_up)
        return float(min(LIMIT_BUFFER_DEG, 0.5 * max(float(self.limit_slack(q).min()), 0.0)))

    def limit_slack(self, q: FloatArray) -> FloatArray:
        """Signed degrees to the nearest joint limit (absolute and relative), <0 outside.

        `ArmModel.limit_excess_deg` is 0 everywhere inside, which gives an optimiser no slope;
        this is the same set of limits, signed."""
        lim = self.arm.limits
        values = np.stack([q[:, 0], q[:, 1], q[:, 2] - q[:, 1], q[:, 3] - q[:, 2]], axis=1)
        ranges = (lim.base_deg, lim.shoulder_deg, lim.elbow_rel_deg, lim.wrist_pitch_rel_deg)
        low = np.array([r.low for r in ranges])
        high = np.array([r.high for r in ranges])
        out: FloatArray = np.minimum(values - low, high - values).min(axis=1)
        return out

    def sampled(self, pts: FloatArray, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per sample (..., M): reach slack, joint-limit slack and whole-arm clearance.

        pts (..., M, 3) on the curve at parameters t (M,)."""
        shape = pts.shape[:-1]
        flat = pts.reshape(-1, 3)
        pitch = np.broadcast_to(self.pitches(t), shape).reshape(-1)
        reach = self.reach_slack(flat, pitch)
        q, _ = self.arm.ik_array(flat, pitch, self.elbow_up)
        slack = self.limit_slack(q)
        arm_clr = self.arm_clearance(q) if self.whole_arm else np.full(flat.shape[0], np.inf)
        return reach.reshape(shape), slack.reshape(shape), arm_clr.reshape(shape)

    def arm_clearances(self, q: FloatArray) -> FloatArray:
        """(N, K+1): smallest clearance of the three link capsules to each sphere and (last
        column) to the table, per pose."""
        lp = self.arm.link_points(q)  # (N, 4, 3)
        a, b = lp[:, :-1], lp[:, 1:]
        lr = self.link_radii()
        table = clearance.capsule_plane_clearance(a, b, lr, self.table_z).min(axis=1)
        spheres = clearance.capsule_sphere_clearance(a, b, lr, self.centers, self.radii)
        out: FloatArray = np.concatenate([spheres.min(axis=1), table[:, None]], axis=1)
        return out

    def arm_clearance(self, q: FloatArray) -> FloatArray:
        """Smallest clearance of the whole arm to anything, per pose."""
        out: FloatArray = self.arm_clearances(q).min(axis=1)
        return out


def _why(err: IKError) -> str:
    """The model's reason without the point it repeats: '... reach with ...: the gap'."""
    text = str(err)
    return text.split(": ", 1)[1] if ": " in text and text.startswith("(") else text


def _check_endpoint(
    arm: ArmModel, name: str, xyz: FloatArray, pitch: float | None, elbow_up: bool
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
        except IKError as err:
            raise PlanError("unreachable", f"{where} is out of reach: {_why(err)}") from None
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
        except IKError as err:
            raise PlanError(
                "unreachable", f"{where} is out of reach at every tool pitch (with the tool "
                f"{down}: {_why(err)})",
            ) from None  # fmt: skip
        raise PlanError("unreachable", f"{where} is out of reach at every tool pitch")
    k = round(PITCH_SLACK_DEG)
    padded = np.pad(feasible, k, constant_values=False)
    robust = np.array([padded[i : i + 2 * k + 1].all() for i in range(grid.size)])
    pool = robust if robust.any() else feasible
    order = np.argsort(np.abs(grid - PREFERRED_PITCH_DEG), kind="stable")
    best = next(int(i) for i in order if pool[i])
    return float(grid[best])


# ---- evaluation of one curve --------------------------------------------------------------


@dataclass(frozen=True)
class _Evaluation:
    length: float
    clearance: float | None
    clearances: FloatArray
    reach_ok: bool
    max_excess: float
    arm_clearance: float | None
    joints: FloatArray
    tcp: FloatArray
    t: FloatArray


def _evaluate(prob: _Problem, ctrl: FloatArray) -> _Evaluation:
    key = np.ascontiguousarray(ctrl, dtype=float).tobytes()
    if key not in prob.evaluations:
        prob.evaluations[key] = _judge(prob, ctrl)
    return prob.evaluations[key]


def _judge(prob: _Problem, ctrl: FloatArray) -> _Evaluation:
    length = bezier.arc_length(ctrl)
    if prob.centers.shape[0]:
        clr, _ = clearance.curve_sphere_clearance(ctrl, prob.centers, prob.radii)
        cmin: float | None = float(clr.min())
    else:
        clr, cmin = np.zeros(0), None
    t = np.linspace(0.0, 1.0, FINAL_SAMPLES)
    pts = bezier.evaluate(ctrl, t)
    pitch = prob.pitches(t)
    reach = prob.reach_slack(pts, pitch)
    q, _ = prob.arm.ik_array(pts, pitch, prob.elbow_up)
    excess = prob.arm.limit_excess_deg(q)
    arm_clr: float | None = None
    if prob.whole_arm:
        arm_clr = _refined_arm_clearance(prob, ctrl, t, q)
    return _Evaluation(
        length, cmin, clr, bool(np.all(reach >= -1e-9)), float(excess.max()), arm_clr, q, pts, t
    )


def _refined_arm_clearance(prob: _Problem, ctrl: FloatArray, t: FloatArray, q: FloatArray) -> float:
    """Sampled whole-arm clearance, resampled 32x finer around every sample that could hide
    the minimum, less half the largest link-point move left between the fine samples."""
    clr = prob.arm_clearance(q)
    lp = prob.arm.link_points(q)
    step = np.linalg.norm(np.diff(lp, axis=0), axis=-1).max(axis=1)  # (N-1,)
    around = np.maximum(np.concatenate([[0.0], step]), np.concatenate([step, [0.0]]))
    suspect = np.flatnonzero(clr - around <= clr.min() + 1e-9)
    # Every suspect's window, 65 fine samples each, as one batch.
    lo, hi = t[np.maximum(suspect - 1, 0)], t[np.minimum(suspect + 1, t.size - 1)]
    tf = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, 65)[None, :]  # (S, 65)
    pf = bezier.evaluate(ctrl, tf.ravel())
    qf, _ = prob.arm.ik_array(pf, prob.pitches(tf.ravel()), prob.elbow_up)
    best = min(float(clr.min()), float(prob.arm_clearance(qf).min()))
    lpf = prob.arm.link_points(qf).reshape(*tf.shape, 4, 3)
    fine_step = float(np.linalg.norm(np.diff(lpf, axis=1), axis=-1).max())
    return best - 0.5 * fine_step


# ---- optimisers ---------------------------------------------------------------------------


def _inner_to_ctrl(prob: _Problem, x: FloatArray, n: int) -> FloatArray:
    xs = np.asarray(x, dtype=float).reshape(-1, n - 1, 3)
    s = xs.shape[0]
    ctrl = np.empty((s, n + 1, 3))
    ctrl[:, 0], ctrl[:, -1], ctrl[:, 1:-1] = prob.start, prob.goal, xs
    return ctrl


def _swarm_cost(prob: _Problem, n: int) -> pso.Cost:
    rule = bezier.LengthRule(n)
    t = np.linspace(0.0, 1.0, OPT_SAMPLES)
    basis = bezier.bernstein(n, t)
    lr_tool = prob.arm.radii.gripper_cm if prob.whole_arm else 0.0
    buffer_deg = prob.limit_buffer()

    def cost(x: FloatArray) -> FloatArray:
        prob.check_time()
        ctrl = _inner_to_ctrl(prob, x, n)
        total = rule.lengths(ctrl)
        if prob.centers.shape[0]:
            # Exact clearance only where a certain lower bound cannot rule a violation out:
            # the penalty is the same, at about a quarter of the root finding.
            need = prob.radii + prob.margin + lr_tool
            rows, cols = np.nonzero(clearance.distance_lower_bound(ctrl, prob.centers) < need)
            if rows.size:
                d, _ = clearance.pair_distances(ctrl[rows], prob.centers[cols])
                short = np.zeros(ctrl.shape[0])
                np.add.at(short, rows, np.maximum(need[cols] - d, 0.0))
                total = total + PENALTY * short
        pts = basis @ ctrl
        reach, slack, arm_clr = prob.sampled(pts, t)
        total = total + PENALTY * np.maximum(-reach, 0.0).sum(axis=1)
        total = total + PENALTY * 0.1 * np.maximum(buffer_deg - slack, 0.0).sum(axis=1)
        if prob.whole_arm:
            total = total + PENALTY * np.maximum(prob.margin + ARM_BUFFER_CM - arm_clr, 0.0).sum(
                axis=1
            )
        out: FloatArray = total
        return out

    return cost


def _optimise_paper(
    prob: _Problem, initial: FloatArray, seed: int, settings: pso.PSOSettings
) -> FloatArray:
    n = initial.shape[0] - 1
    pts = np.vstack([prob.start, prob.goal, prob.centers, initial])
    lo = np.tile(pts.min(axis=0) - 10.0, n - 1)
    hi = np.tile(pts.max(axis=0) + 10.0, n - 1)
    result = pso.minimize(
        _swarm_cost(prob, n),
        lo,
        hi,
        settings,
        np.random.default_rng(seed),
        seeds=initial[1:-1].reshape(1, -1),
    )
    out: FloatArray = _inner_to_ctrl(prob, result.x, n)[0]
    return out


def _softmin_weights(values: FloatArray, beta: float) -> tuple[FloatArray, FloatArray]:
    """Smooth lower bound of the column minima (min - log(N)/beta <= softmin <= min) and its
    derivative w.r.t. every entry (the softmax weights; each column sums to 1)."""
    m = values.min(axis=0)
    e = np.exp(-beta * (values - m))
    total = e.sum(axis=0)
    out: FloatArray = m - np.log(total) / beta
    weights: FloatArray = e / total
    return out, weights


def _slsqp(
    objective: Any,
    x0: FloatArray,
    constraints: list[dict[str, Any]],
    maxiter: int,
    bounds: list[tuple[float, float]],
    ftol: float = 1e-9,
) -> FloatArray:
    """SLSQP inside the arm's workspace box (an infeasible subproblem can otherwise send the
    control points kilometres away)."""
    res = sp_minimize(
        objective,
        np.clip(x0, [b[0] for b in bounds], [b[1] for b in bounds]),
        jac=True,
        method="SLSQP",
        constraints=constraints,
        bounds=bounds,
        options={"maxiter": maxiter, "ftol": ftol},
    )
    out: FloatArray = res.x
    return out


def _length_hessian(rule: bezier.LengthRule, ctrl: FloatArray) -> FloatArray:
    """Hessian of the curve length w.r.t. the inner control points (flattened): the speed's
    second derivative is (I - u u^T) / speed, u the unit tangent."""
    v = rule.dbasis @ ctrl
    speed = np.maximum(np.linalg.norm(v, axis=1), 1e-12)
    unit = v / speed[:, None]
    proj = np.eye(3)[None] - unit[:, :, None] * unit[:, None, :]
    d = rule.dbasis[:, 1:-1]
    h = np.einsum("ki,kab,kj->iajb", d * (rule.weights / speed)[:, None], proj, d)
    m = 3 * d.shape[1]
    out: FloatArray = h.reshape(m, m)
    return out


def _scaled_slsqp(
    objective: Any,
    x0: FloatArray,
    terms: list[Any],
    maxiter: int,
    bounds: list[tuple[float, float]],
    hessian: FloatArray,
    ftol: float = 1e-9,
) -> FloatArray:
    """SLSQP in z, x = x0 + S z with S^T H S ~ I: its quasi-Newton model starts at the
    identity, so it starts near the length's true curvature instead of learning it over
    dozens of iterations (what makes the whole-arm stages slow). `terms` map x to
    (values, Jacobian); the workspace box becomes linear constraints on z."""
    evals, evecs = np.linalg.eigh(hessian)
    evals = np.maximum(evals, CURVATURE_FLOOR * max(float(evals.max()), 1e-12))
    scale = evecs / np.sqrt(evals)[None, :]
    lo, hi = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
    ref = np.clip(x0, lo, hi)

    def at(z: FloatArray) -> FloatArray:
        out: FloatArray = ref + scale @ z
        return out

    def obj(z: FloatArray) -> tuple[float, FloatArray]:
        value, grad = objective(at(z))
        return value, grad @ scale

    box_jac = np.vstack([scale, -scale])
    constraints: list[dict[str, Any]] = [
        {
            "type": "ineq",
            "fun": lambda z: np.concatenate([at(z) - lo, hi - at(z)]),
            "jac": lambda z: box_jac,
        }
    ]
    for f in terms:
        constraints.append(
            {
                "type": "ineq",
                "fun": lambda z, f=f: f(at(z))[0],
                "jac": lambda z, f=f: f(at(z))[1] @ scale,
            }
        )
    res = sp_minimize(
        obj,
        np.zeros(ref.size),
        jac=True,
        method="SLSQP",
        constraints=constraints,
        options={"maxiter": maxiter, "ftol": ftol},
    )
    return at(res.x)


def _workspace_bounds(prob: _Problem, n: int) -> list[tuple[float, float]]:
    """Box for the inner control points: the arm's reach around its base, grown by half.

    Control points need not be reachable (only the curve must be), hence the slack."""
    g = prob.arm.geometry
    reach = g.upper_arm_cm + g.forearm_cm + g.tool_cm + abs(g.radial_offset_cm)
    lo = np.array([-1.5 * reach, -1.5 * reach, prob.table_z - 0.5 * reach])
    hi = np.array([1.5 * reach, 1.5 * reach, g.shoulder_height_cm + 1.5 * reach])
    return [
        (float(a), float(b)) for a, b in zip(np.tile(lo, n - 1), np.tile(hi, n - 1), strict=True)
    ]


def _optimise_default(prob: _Problem, n: int, x0: FloatArray | None = None) -> FloatArray:
    rule = bezier.LengthRule(n)
    base = np.linspace(prob.start, prob.goal, n + 1)
    start_x = base[1:-1].ravel() if x0 is None else x0
    need = prob.radii + prob.margin + SAFETY_CM
    if prob.whole_arm:
        need = need + prob.arm.radii.gripper_cm

    def full(x: FloatArray) -> FloatArray:
        p = base.copy()
        p[1:-1] = x.reshape(-1, 3)
        return p

    def objective(x: FloatArray) -> tuple[float, FloatArray]:
        prob.check_time()
        length, grad = rule.gradient(full(x))
        return length, grad[1:-1].ravel()

    cache: dict[bytes, tuple[FloatArray, FloatArray]] = {}

    def sphere_terms(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        key = x.tobytes()
        if key not in cache:
            p = full(x)
            d, t = clearance.curve_center_distances(p, prob.centers)
            b = bezier.bernstein(n, t)
            unit = (b @ p - prob.centers) / np.maximum(d, 1e-12)[:, None]
            jac = (b[:, 1:-1, None] * unit[:, None, :]).reshape(len(d), -1)
            cache.clear()
            cache[key] = (d - need, jac)
        return cache[key]

    constraints: list[dict[str, Any]] = []
    if prob.centers.shape[0]:
        constraints.append(
            {
                "type": "ineq",
                "fun": lambda x: sphere_terms(x)[0],
                "jac": lambda x: sphere_terms(x)[1],
            }
        )
    bounds = _workspace_bounds(prob, n)
    if not constraints:
        x = start_x
    elif prob.whole_arm:
        # Only a warm start for the whole-arm stage: a few scaled iterations.
        hess = _length_hessian(rule, full(start_x))
        x = _scaled_slsqp(objective, start_x, [sphere_terms], WARM_START_ITERATIONS, bounds, hess)
    else:
        x = _slsqp(objective, start_x, constraints, 200, bounds)
    # The second stage's sampled reach, joint limits and whole-arm clearance, as constraints
    # with exact gradients (planner.arm_path).
    t = np.linspace(0.0, 1.0, OPT_SAMPLES)
    basis = bezier.bernstein(n, t)
    inner = basis[:, 1:-1]
    pitch = prob.pitches(t)
    buffer_deg = prob.limit_buffer()
    link_radii = prob.link_radii()
    arm_cache: dict[bytes, tuple[FloatArray, FloatArray]] = {}

    def sampled_terms(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        # One constraint per quantity (the worst sample), not one per sample: SLSQP's QP
        # grows with the constraint count and the worst sample is what matters.
        key = x.tobytes()
        if key in arm_cache:
            return arm_cache[key]
        s = arm_path.arm_samples(prob.arm, basis @ full(x), pitch, prob.elbow_up)
        lim, dlim = arm_path.limit_slack(prob.arm, s)
        kr, kl = int(np.argmin(s.reach)), int(np.argmin(lim))
        values = [s.reach[kr] - SAFETY_CM, lim[kl] - buffer_deg]
        grads = [np.outer(inner[kr], s.dreach[kr]).ravel(), np.outer(inner[kl], dlim[kl]).ravel()]
        vals = np.array(values)
        jac = np.array(grads)
        if prob.whole_arm:
            clr, dclr = arm_path.capsule_clearances(
                s, link_radii, prob.centers, prob.radii, prob.table_z
            )
            soft, weights = _softmin_weights(clr, SOFTMIN_PER_CM)
            # d softmin / dx_i = sum_n w_n B_ni d clr_n / dP_n
            # (one matmul over the samples; einsum's three-operand loop was slower)
            wd = (weights[:, :, None] * dclr).reshape(len(t), -1)
            per_point = (inner.T @ wd).reshape(inner.shape[1], -1, 3)
            djac = per_point.transpose(1, 0, 2).reshape(clr.shape[1], -1)
            vals = np.concatenate([vals, soft - prob.margin - ARM_BUFFER_CM])
            jac = np.vstack([jac, djac])
        arm_cache.clear()
        arm_cache[key] = (vals, jac)
        return vals, jac

    # The whole-arm warm start is converged without the arm only if its sampled checks pass
    # (else the second stage runs at once; its result gets the full check in any case).
    warm = prob.whole_arm and bool(constraints)
    if warm and bool(np.all(sampled_terms(x)[0] >= 0)):
        x = _scaled_slsqp(objective, x, [sphere_terms], 200, bounds, _length_hessian(rule, full(x)))
    if not warm or bool(np.all(sampled_terms(x)[0] >= 0)):
        ev = _evaluate(prob, full(x))
        arm_bad = prob.whole_arm and (ev.arm_clearance is None or ev.arm_clearance < prob.margin)
        if not (arm_bad or ev.max_excess > 0 or not ev.reach_ok):
            return full(x)
    terms = ([sphere_terms] if prob.centers.shape[0] else []) + [sampled_terms]
    if prob.whole_arm:
        hess = _length_hessian(rule, full(x))
        return full(_scaled_slsqp(objective, x, terms, 300, bounds, hess, ARM_FTOL_CM))
    constraints.append(
        {
            "type": "ineq",
            "fun": lambda x: sampled_terms(x)[0],
            "jac": lambda x: sampled_terms(x)[1],
        }
    )
    return full(_slsqp(objective, x, constraints, 300, bounds))


# ---- public entry points ------------------------------------------------------------------


def _build(
    arm: ArmModel,
    start: FloatArray,
    goal: FloatArray,
    obstacles: Sequence[Sphere],
    table_z: float,
    margin: float,
    pitch0: float | None,
    pitch1: float | None,
    elbow_up: bool,
    whole_arm: bool,
) -> _Problem:
    if margin < 0 or not np.isfinite(margin):
        raise PlanError("invalid_request", f"margin_cm must be a finite number >= 0, got {margin}")
    centers = np.array([o.center_cm for o in obstacles], dtype=float).reshape(-1, 3)
    radii = np.array([o.radius_cm for o in obstacles], dtype=float)
    for name, p in (("start", start), ("goal", goal)):
        for i, (c, r) in enumerate(zip(centers, radii, strict=True)):
            if np.linalg.norm(p - c) < r + margin:
                gap = float(np.linalg.norm(p - c) - r)
                how = "inside" if gap < 0 else f"{gap:.2f} cm from (margin {margin:g} cm)"
                raise PlanError(
                    "collision",
                    f"the {name} ({p[0]:g}, {p[1]:g}, {p[2]:g}) cm is {how} obstacle {i + 1} "
                    f"(centre ({c[0]:g}, {c[1]:g}, {c[2]:g}) cm, diameter {2 * r:g} cm)",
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
    return _Problem(arm, start, goal, centers, radii, table_z, margin, p0, p1, elbow_up, whole_arm)


def _deadline(t0: float, budget_s: float | None) -> float | None:
    if budget_s is None:
        return None
    if not (np.isfinite(budget_s) and budget_s > 0):
        raise PlanError(
            "invalid_request", f"time_budget_s must be a finite number > 0, got {budget_s}"
        )
    return t0 + float(budget_s)


def _defect(prob: _Problem, ev: _Evaluation) -> PlanError | None:
    """Why this curve cannot be executed (the first reason), or None if it can."""
    if not ev.reach_ok:
        return PlanError("unreachable", "no curve found that stays inside the arm's reach")
    if ev.max_excess > 0:
        worst = ev.joints[int(np.argmax(prob.arm.limit_excess_deg(ev.joints)))]
        try:
            prob.arm.check_limits(JointPosition.from_array(worst))
        except JointLimitViolation as err:
            return PlanError("joint_limit", f"every path found breaks a joint limit: {err}")
        return PlanError("joint_limit", "every path found breaks a joint limit")
    if ev.clearance is not None and ev.clearance < prob.margin - 1e-9:
        k = int(np.argmin(ev.clearances))
        return PlanError(
            "collision",
            f"no path keeps {prob.margin:g} cm from obstacle {k + 1} "
            f"(centre {np.round(prob.centers[k], 3).tolist()}): best clearance "
            f"{ev.clearances[k]:.4f} cm",
        )
    if ev.arm_clearance is not None and ev.arm_clearance < prob.margin - 1e-9:
        return PlanError(
            "collision",
            f"no path keeps the whole arm {prob.margin:g} cm from the obstacles and the table "
            f"(best arm clearance {ev.arm_clearance:.3f} cm)",
        )
    return None


def _finish(
    prob: _Problem,
    ctrl: FloatArray,
    preset: str,
    seed: int,
    t_start: float,
    limits: TimingLimits,
    initial: CurveReport | None,
) -> Plan:
    ev = _evaluate(prob, ctrl)
    defect = _defect(prob, ev)
    if defect is not None:
        raise defect
    traj = time_parametrize(ev.t, ev.joints, ev.tcp, limits)
    return Plan(
        preset=preset,
        seed=seed,
        control_points_cm=ctrl,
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
) -> FloatArray:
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
        n = degree or DEFAULT_DEGREE
        ctrl = _optimise_default(prob, n)
        if _defect(prob, _evaluate(prob, ctrl)) is None:
            return ctrl
        # The local optimum from the straight line is not executable: a short swarm looks
        # for another way round, seeded with that optimum, and SLSQP polishes its best.
        found = _optimise_paper(prob, ctrl, seed, FALLBACK_SWARM)
        polished = _optimise_default(prob, n, x0=found[1:-1].ravel())
        valid = [c for c in (polished, found) if _defect(prob, _evaluate(prob, c)) is None]
        return min(valid, key=bezier.arc_length) if valid else ctrl
    raise PlanError(
        "invalid_request", f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})"
    )


def plan_path(
    scene: Scene,
    arm: ArmModel,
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
    init_length = bezier.arc_length(init)
    init_report = CurveReport(
        init,
        init_length,
        paper_time_s(init_length),
        float(clearance.curve_sphere_clearance(init, prob.centers, prob.radii)[0].min())
        if prob.centers.shape[0]
        else None,
    )
    paper_init = init if (preset == "paper" and cfg.degree is None) else None
    ctrl = _optimise(prob, preset, seed_v, paper_init, cfg.degree, cfg.swarm, cfg.iterations)
    return _finish(prob, ctrl, preset, seed_v, t0, limits, init_report)


def curve_arm_clearance(
    scene: Scene, arm: ArmModel, control_points_cm: ArrayLike, margin_cm: float = 0.0
) -> float:
    """Whole-arm clearance (cm) of any curve of the scene, judged exactly as a plan's own
    (same pitch law, elbow branch, capsules and refinement): to ask whether a tool-point-only
    curve, such as the paper's, would be safe for the real arm."""
    prob = _build(
        arm, scene.start_cm, scene.goal_cm, scene.obstacles, scene.table_z_cm, margin_cm,
        scene.start_pitch_deg, scene.goal_pitch_deg, True, True,
    )  # fmt: skip
    value = _evaluate(prob, np.asarray(control_points_cm, dtype=float)).arm_clearance
    assert value is not None
    return value


def plan_motion(
    start: JointPosition,
    goal: JointPosition | tuple[ArrayLike, float | None],
    obstacles: Sequence[Sphere],
    arm: ArmModel,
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
    if isinstance(goal, JointPosition):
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
    ctrl = _optimise(prob, preset, seed, None, None, None, None)
    return _finish(prob, ctrl, preset, seed, t0, scaled, None)

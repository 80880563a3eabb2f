"""The `default` preset: deterministic (the seed changes nothing) and fast. The curve is a C2
cubic spline (planner.spline) and the tool pitch along it is a decision variable:

1. planner.tool_path finds the shortest tool paths around the spheres (energy, then each
   touched sphere tried on its other side, then the true length on more spans); with the
   whole arm the tool point must clear every sphere by margin + gripper radius (a
   necessary condition, exact), and the energy answers are taken as they are;
2. candidates are taken shortest first (whole arm: by length plus how deep the arm, at the
   linear pitch, goes into the spheres). One that can be executed as it is (reach, joint
   limits and, with the whole arm, every link capsule against every sphere and the table)
   is the answer. Otherwise SLSQP re-solves it with those sampled checks as constraints
   (exact Jacobians, planner.arm_path; the worst sample of each limit and of the reach, a
   smooth lower bound per sphere and table for the arm) and the pitch free: PITCH_DEGREE-1
   Bernstein coefficients added to the linear pitch, zero at the ends; with the tool point
   only, first the pitch alone (the shortest tool path kept if the arm can follow it), then
   the curve too. The shortest executable curve is kept; a candidate that cannot beat it
   is not tried. With the whole arm, where a link goes through a sphere the tool path
   passes, that sphere's other side becomes a candidate too when the first answers are no
   good or ARM_FLIP_WORTH longer than estimated. If they still are, the sampled stage also
   starts from a curve free for every link: the tool path of a joint-space search
   (planner.joint_path, RRT-Connect and shortcuts, fixed seed) fitted by a spline, its
   pitch fitted too. From candidates that need a link on another side of a sphere SLSQP
   can diverge; from a free start it shortens.
3. Last resort, when no candidate can be executed: a converging swarm (planner.swarm, fixed
   seed, FALLBACK_BUDGET_S at most) over the spline, polished as in 2.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from planner import arm_path, bezier, joint_path, pso, slsqp, spline, swarm, tool_path
from planner.problem import (
    ARM_BUFFER_CM,
    OPT_SAMPLES,
    Curve,
    Problem,
    defect,
    evaluate,
    pitch_at,
)

FloatArray = NDArray[np.float64]
# The last resort when no candidate can be executed: a converging swarm.
FALLBACK_SWARM = pso.PSOSettings(swarm=60, iterations=80, w=0.72, vmax_start=0.2, vmax_end=2e-3)
FALLBACK_SEED = 0  # the default preset gives the same plan whatever the seed
FALLBACK_BUDGET_S = 1.0
PITCH_DEGREE = 4  # the pitch along the path: degree-4 Bernstein, 3 free coefficients
PITCH_FREEDOM_DEG = 60.0  # each free coefficient within this of the linear pitch
PITCH_RANGE_DEG = 175.0  # and every pitch coefficient within +-this (IK's angle range)
PITCH_COST = 1e-4  # cm per deg^2 of free pitch: a 10 deg dip costs ~0.03 cm (and the wrist's time)
PITCH_STEP_DEG = 10.0  # SLSQP's first steps in the pitch coefficients are about this large
SAFETY_CM = 1e-6  # constraints aim this far inside, so the verified clearance is >= margin
SOFTMIN_PER_CM = 30.0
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


def _pitch_box(prob: Problem) -> tuple[FloatArray, FloatArray]:
    """Bounds of the free pitch coefficients: within PITCH_FREEDOM_DEG of the linear pitch
    and, by the convex hull of the Bernstein form, the whole pitch within +-PITCH_RANGE_DEG."""
    lin = prob.pitch0 + (prob.pitch1 - prob.pitch0) * np.arange(1, PITCH_DEGREE) / PITCH_DEGREE
    lo = np.maximum(-PITCH_FREEDOM_DEG, -PITCH_RANGE_DEG - lin)
    hi = np.minimum(PITCH_FREEDOM_DEG, PITCH_RANGE_DEG - lin)
    return lo, hi


def _pitch_control(prob: Problem, free: FloatArray) -> FloatArray:
    """Bernstein coefficients of the linear pitch (degree-elevated) plus the free ones."""
    lin = prob.pitch0 + (prob.pitch1 - prob.pitch0) * np.arange(PITCH_DEGREE + 1) / PITCH_DEGREE
    out: FloatArray = lin.copy()
    out[1:-1] += free
    return out


def _executable(
    prob: Problem,
    path: tool_path.Path,
    extra_cm: float,
    *,
    move_curve: bool,
    pitch_free: FloatArray | None = None,
) -> Curve:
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
    pitch_lin = pitch_at(prob.linear_pitch(), t)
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
    return Curve(family.pieces(deboor(v)), _pitch_control(prob, v[nx:]))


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


def optimise(prob: Problem) -> Curve:
    extra = prob.gripper_cm if prob.whole_arm else 0.0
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
        length = np.inf if best is None else evaluate(prob, best).length
        if length > worth:
            flips = [(_arm_estimate(prob, p), p) for p in _arm_flips(prob, task, paths[0])]
            more, _ = _best_executable(
                prob, sorted(flips, key=lambda e: e[0])[: ARM_CANDIDATES - tried], extra, length
            )
            best = more or best
            length = np.inf if best is None else evaluate(prob, best).length
        if length > worth:
            # every answer far from its estimate: a start free for every link (the sampled
            # stage diverges from candidates that need a link on another side of a sphere)
            start = _joint_start(prob, task)
            if start is not None:
                fit = Curve(start[0].pieces, _pitch_control(prob, start[1]))
                for curve in (
                    _executable(prob, start[0], extra, move_curve=True, pitch_free=start[1]),
                    fit,
                ):
                    ev = evaluate(prob, curve)
                    if defect(prob, ev) is None and ev.length < length:
                        best, length = curve, ev.length
    return best if best is not None else _fallback(prob, extra)


def _joint_start(
    prob: Problem, task: tool_path.ToolPathProblem
) -> tuple[tool_path.Path, FloatArray] | None:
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
    rest = (q[:, 3] - pitch_at(prob.linear_pitch(), s) + 180.0) % 360.0 - 180.0
    coef, *_ = np.linalg.lstsq(pitch_inner, rest, rcond=None)
    return path, np.clip(coef, plo, phi)


def _best_executable(
    prob: Problem,
    order: Sequence[tuple[float, tool_path.Path]],
    extra: float,
    to_beat: float = np.inf,
) -> tuple[Curve | None, int]:
    """The shortest executable curve from candidates in order of what they may cost (a
    candidate that may cost no less than an executable answer is not tried), and how many
    were tried. Each is tried as it is, then with the pitch free (tool point only), then
    with the curve free as well (module docstring, step 2)."""
    stages = (True,) if prob.whole_arm else (False, True)
    best: Curve | None = None
    tried = 0
    for estimate, path in order:
        if estimate >= to_beat:
            break
        tried += 1
        curve = Curve(path.pieces, prob.linear_pitch())
        for move_curve in stages:
            # (an estimate above the tool path's length: its samples already fail)
            if estimate <= path.length_cm and defect(prob, evaluate(prob, curve)) is None:
                break
            curve = _executable(prob, path, extra, move_curve=move_curve)
        ev = evaluate(prob, curve)
        if defect(prob, ev) is None and ev.length < to_beat:
            best, to_beat = curve, ev.length
    return best, tried


def _arm_flips(
    prob: Problem, task: tool_path.ToolPathProblem, path: tool_path.Path
) -> list[tool_path.Path]:
    """More candidates for the whole arm: where a link of the arm (at the linear pitch) goes
    through a sphere that the tool path passes, the tool path tried on its other side."""
    t = np.linspace(0.0, 1.0, OPT_SAMPLES)
    q, _ = prob.arm.ik_array(
        spline.evaluate(path.pieces, t), pitch_at(prob.linear_pitch(), t), prob.elbow_up
    )
    per = prob.arm_clearances(q)[:, :-1]  # per sphere
    out: list[tool_path.Path] = []
    for sphere in np.flatnonzero(per.min(axis=0) < prob.margin):
        where = float(t[int(np.argmin(per[:, sphere]))])
        other = tool_path.flip(task, path, int(sphere), where, np.inf)
        if other is not None:
            out.append(other)
    return out


def _arm_estimate(prob: Problem, path: tool_path.Path) -> float:
    """What a candidate may cost with the whole arm, to try the cheapest first: its length
    plus the sampled depth of the arm in obstacles (cm) and of the limits' excess (0.1 cm
    per degree) with the linear pitch; the tool path's length is only a lower bound."""
    t = np.linspace(0.0, 1.0, OPT_SAMPLES)
    reach, slack, arm_clr = prob.sampled(
        spline.evaluate(path.pieces, t), pitch_at(prob.linear_pitch(), t)
    )
    deficit = max(0.0, prob.margin - float(arm_clr.min())) + max(0.0, -float(reach.min()))
    return path.length_cm + deficit + 0.1 * max(0.0, -float(slack.min()))


def _fallback(prob: Problem, extra: float) -> Curve:
    """The last resort (module docstring, step 3): the least bad curve if nothing works."""
    family = spline.family(tool_path.DEGREE, tool_path.SCREEN_SPANS)
    ends = prob.start, prob.goal
    until = time.perf_counter() + FALLBACK_BUDGET_S
    found = swarm.search(
        prob,
        family,
        family.line(*ends),
        np.random.default_rng(FALLBACK_SEED),
        FALLBACK_SWARM,
        stop=lambda: time.perf_counter() > until,
    )
    solver = tool_path.Solver(prob.tool_task(extra), family)
    curve = _executable(prob, solver.judge(found), extra, move_curve=True)
    linear = Curve(family.pieces(found), prob.linear_pitch())
    valid = [c for c in (curve, linear) if defect(prob, evaluate(prob, c)) is None]
    return min(valid, key=lambda c: evaluate(prob, c).length) if valid else curve

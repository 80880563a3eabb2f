"""The shortest tool path among spheres: a C2 cubic spline (planner.spline) optimised by SLSQP.

Constraints: the exact clearance of every (piece, sphere) pair, from the nearest point of the
piece to the centre (planner.clearance: roots of the squared distance's derivative), with
its gradient by the envelope theorem (inside SLSQP's iterations each pair's nearest point is
searched from the last iterate's; every answer is judged from all the roots). Why the stages:

1. Energy first. 0.5 * integral |P'(s)|^2 ds is a quadratic of the de Boor points, so in
   variables scaled by its exact, constant Hessian SLSQP needs ~15 steps for any number of
   spans (the length's Hessian is singular along re-parametrisations and SLSQP crawls).
   Its optimum is collision-free and within ~0.1 % of the shortest path on its sides of the
   spheres (a spline minimising energy must also run at constant speed).
2. Sides. From the straight line a path passes each sphere on the side the sphere leaves
   open, which is the wrong one where spheres crowd. Every sphere the answer touches is tried
   on its other side (the answer bumped through it, energy-solved again); distinct answers
   are the candidates, so what is tried follows what the solution touches.
3. Then length, on the candidates within KEEP_REL of the best: SLSQP on the true length in
   variables scaled by the length's Hessian, on SCREEN_SPANS x 2^k spans, enough for two per
   touched sphere (a span cannot follow a sphere and leave it as well); doubled, up to
   MAX_SPANS, while SLSQP ends infeasible.

Every objective call checks the caller's deadline.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from planner import bezier, clearance, slsqp, spline

FloatArray = NDArray[np.float64]

DEGREE = 3
SCREEN_SPANS = 4
MIN_SPANS = 8
MAX_SPANS = 32
SCREEN_ITERATIONS = 60
FLIP_ITERATIONS = 20
POLISH_ITERATIONS = 30
PRE_ENERGY = 0
RESTORE_ITERATIONS = 10
ENERGY_FTOL = 1e-7  # cm^2
LENGTH_FTOL = 1e-7  # cm
TOUCH_CM = 1e-3  # a sphere is touched when the curve comes this close to its required clearance
SAFETY_CM = 1e-5  # constraints aim this far inside (SLSQP's last step may overshoot a little)
KEEP_REL = 5e-4  # energy answers within this fraction of the best are polished
MAX_POLISHED = 2
FLIP_DEPTH = 1.2  # a flipped start passes this many radii beyond the far side of the sphere
SAME_CM = 0.05  # answers whose de Boor points all agree this closely are one
WARM_STEPS = 3  # Newton steps of a pair's nearest point from its last iterate's
BAND_CM = 1.0  # (piece, sphere) pairs certainly further than this beyond their need are skipped


@dataclass(frozen=True)
class ToolPathProblem:
    """Start, goal and the spheres, each with the clearance its centre needs (radius + what
    must stay free), a box for the de Boor points and the caller's deadline check."""

    start: FloatArray
    goal: FloatArray
    centers: FloatArray  # (S, 3)
    need: FloatArray  # (S,)
    box: tuple[FloatArray, FloatArray]  # per-coordinate bounds (3,), (3,)
    check_time: Callable[[], None]


@dataclass(frozen=True)
class Path:
    """A candidate: de Boor points of a family, its length and exact clearance slack."""

    family: spline.Spline
    deboor: FloatArray
    length_cm: float
    slack_cm: float  # smallest clearance less need over the spheres (>= 0: free)

    @property
    def pieces(self) -> FloatArray:
        return self.family.pieces(self.deboor)


class Solver:
    """Objectives and exact sphere terms of one spline family between the task's ends."""

    def __init__(self, task: ToolPathProblem, family: spline.Spline) -> None:
        self.task = task
        self.family = family
        self.rule = family.length_rule
        # de Boor points -> each piece's monomial coefficients (lowest order first)
        blocks = family.to_pieces.reshape(family.spans, family.degree + 1, family.size)
        self.power_blocks = bezier.power_matrix(family.degree) @ blocks
        self.ends = np.zeros((family.size, 3))
        self.ends[0], self.ends[-1] = task.start, task.goal
        self.box = (np.tile(task.box[0], family.size - 2), np.tile(task.box[1], family.size - 2))
        self._cache: tuple[bytes, bool, FloatArray, FloatArray] | None = None
        # each (piece, sphere) pair's nearest parameter at the last iterate (nan: not yet)
        self._near_t = np.full((family.spans, task.centers.shape[0]), np.nan)

    def full(self, x: FloatArray) -> FloatArray:
        p = self.ends.copy()
        p[1:-1] = x.reshape(-1, 3)
        return p

    def energy(self, x: FloatArray) -> tuple[float, FloatArray]:
        self.task.check_time()
        v = self.rule.dbasis @ self.full(x)
        grad = self.rule.dbasis.T @ (self.rule.weights[:, None] * v)
        return 0.5 * float(self.rule.weights @ np.einsum("ij,ij->i", v, v)), grad[1:-1].ravel()

    def length(self, x: FloatArray) -> tuple[float, FloatArray]:
        self.task.check_time()
        value, grad = self.rule.gradient(self.full(x))
        return value, grad[1:-1].ravel()

    def nearest(self, deboor: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per (piece, sphere): distance to the centre and local parameter, exact where the
        pair's certain bound is within TOUCH_CM of its need (inf elsewhere: it cannot touch);
        the pieces."""
        pieces = self.family.pieces(deboor)
        centers, need = self.task.centers, self.task.need
        d = np.full((pieces.shape[0], centers.shape[0]), np.inf)
        t = np.zeros_like(d)
        rows, cols = np.nonzero(clearance.piece_center_bounds(pieces, centers) - need < TOUCH_CM)
        d[rows, cols], t[rows, cols] = clearance.pair_distances(pieces[rows], centers[cols])
        return d, t, pieces

    def sphere_terms(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Clearance slack of every (piece, sphere) pair and its Jacobian, for SLSQP's
        iterations: each pair's nearest point is searched from the last iterate's (see
        `_terms`)."""
        return self._terms(x, warm=True)

    def exact_terms(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """`sphere_terms` from every root of every pair: for the restoring step, whose answer
        must be free."""
        return self._terms(x, warm=False)

    def _terms(self, x: FloatArray, *, warm: bool) -> tuple[FloatArray, FloatArray]:
        """Pairs that a certain bound puts more than BAND_CM beyond their need (the piece lies
        in the ball around its control points' mean that holds them all) keep that bound
        as their value and a zero gradient: they cannot be active, and the roots of their
        distance would cost more than everything else. With `warm`, when every pair was seen
        at the last iterate, each is searched locally from its nearest point there: a value
        that is too high (a farther minimum became the nearest) costs at worst a restoring
        step, as every answer is judged from all the roots."""
        key = x.tobytes()
        if self._cache is None or self._cache[0] != key or self._cache[1] != warm:
            p = self.full(x)
            pieces = self.family.pieces(p)
            k_count, s_count = self.family.spans, self.task.centers.shape[0]
            centers = self.task.centers
            values = (
                clearance.piece_center_bounds(pieces, centers) - self.task.need[None] - SAFETY_CM
            )
            jac = np.zeros((k_count, s_count, x.size))
            rows, cols = np.nonzero(values < BAND_CM)
            if rows.size:
                q = self.power_blocks[rows] @ p
                q[:, 0] -= centers[cols]
                t0 = self._near_t[rows, cols]
                seen = np.isfinite(t0) if warm else np.zeros(rows.size, dtype=bool)
                if seen.all():
                    starts = np.empty((rows.size, 1 + clearance.WARM_STARTS.size))
                    starts[:, 0] = t0
                    starts[:, 1:] = clearance.WARM_STARTS
                    d, t, point = clearance.local_nearest(q, starts, WARM_STEPS)
                    tp = t[:, None] ** np.arange(self.family.degree + 1.0)
                else:  # all the roots, when some pair is new (or `warm` is off)
                    d, t = clearance.pair_distances(pieces[rows], centers[cols])
                    tp = t[:, None] ** np.arange(self.family.degree + 1.0)
                    point = (tp[:, None] @ q)[:, 0]
                self._near_t[rows, cols] = t
                unit = point / np.maximum(d, 1e-12)[:, None]
                weight = np.einsum("pi,pim->pm", tp, self.power_blocks[rows])[:, 1:-1]
                jac[rows, cols] = (weight[:, :, None] * unit[:, None, :]).reshape(rows.size, -1)
                values[rows, cols] = d - self.task.need[cols] - SAFETY_CM
            self._cache = (key, warm, values.ravel(), jac.reshape(k_count * s_count, -1))
        return self._cache[2], self._cache[3]

    def solve(self, deboor: FloatArray, *, energy: bool, maxiter: int) -> Path:
        x0 = deboor[1:-1].ravel()
        if not self.task.centers.shape[0]:
            x = x0
        elif energy:
            x = slsqp.minimize(
                self.energy,
                x0,
                [self.sphere_terms],
                maxiter,
                self.box,
                self.rule.energy_hessian(),
                ENERGY_FTOL,
            )
        else:
            hess = self.rule.hessian(deboor)
            x = slsqp.minimize(
                self.length, x0, [self.sphere_terms], maxiter, self.box, hess, LENGTH_FTOL
            )
            if not _free(self.judge(self.full(x))):
                x = self.restore(x)
        return self.judge(self.full(x))

    def restore(self, x_end: FloatArray) -> FloatArray:
        """The nearest collision-free curve to SLSQP's last (slightly infeasible) iterate, in
        the energy's metric: a quadratic with its exact Hessian, so a few steps."""
        metric = self.rule.energy_hessian()

        def distance(x: FloatArray) -> tuple[float, FloatArray]:
            self.task.check_time()
            dx = metric @ (x - x_end)
            return 0.5 * float((x - x_end) @ dx), dx

        return slsqp.minimize(
            distance, x_end, [self.exact_terms], RESTORE_ITERATIONS, self.box, metric, 1e-12
        )

    def judge(self, deboor: FloatArray) -> Path:
        """The exact clearance slack and the fixed rule's length (candidates are compared
        by it; the plan reports the adaptive, true length)."""
        pieces = self.family.pieces(deboor)
        slack = np.inf
        if self.task.centers.shape[0]:
            centers, need = self.task.centers, self.task.need
            # All the roots only of the pairs whose certain bound does not exceed what some
            # piece's first point already shows: the others cannot hold the minimum.
            ends = np.linalg.norm(pieces[:, 0, None] - centers[None], axis=-1) - need
            rows, cols = np.nonzero(
                clearance.piece_center_bounds(pieces, centers) - need <= ends.min()
            )
            d, _ = clearance.pair_distances(pieces[rows], centers[cols])
            slack = float((d - need[cols]).min())
        return Path(self.family, deboor, float(self.rule.lengths(deboor)), slack)

    def touches(self, deboor: FloatArray) -> tuple[NDArray[np.int64], FloatArray, FloatArray]:
        """Spheres the curve touches: their indices, global parameters and contact points."""
        d, t, pieces = self.nearest(deboor)
        k = np.argmin(d, axis=0)
        cols = np.arange(d.shape[1])
        slack = d[k, cols] - self.task.need
        hit = np.flatnonzero(slack < TOUCH_CM)
        s = (k[hit] + t[k[hit], hit]) / self.family.spans
        return hit, s, spline.evaluate(pieces, s)

    def side(
        self, deboor: FloatArray, s: float, contact: FloatArray, sphere: int
    ) -> tuple[FloatArray, FloatArray]:
        """The curve's unit tangent at s and the unit normal from the sphere's centre to
        the contact, square to the tangent: the side the curve passes on."""
        c = self.task.centers[sphere]
        tangent = self.family.derivative_basis([s])[0] @ deboor
        tangent /= max(float(np.linalg.norm(tangent)), 1e-12)
        normal = contact - c
        normal -= (normal @ tangent) * tangent
        size = float(np.linalg.norm(normal))
        if size < 1e-9:  # the curve runs through the centre: any side is the other side
            normal = np.cross(tangent, [0.0, 0.0, 1.0])
            size = float(np.linalg.norm(normal))
        return tangent, normal / max(size, 1e-12)

    def flip_bound(self, sphere: int, tangent: FloatArray, normal: FloatArray) -> float:
        """A lower bound of the length of any path that crosses the plane through the
        sphere's centre square to `tangent` on the far side (beyond -normal * need):
        the shortest path from start to goal through the line bounding that half-plane,
        in closed form by unfolding the two ends about the line."""
        a, b = self.task.start, self.task.goal
        c, r = self.task.centers[sphere], float(self.task.need[sphere])
        # The best crossing of the whole plane: where the segment from a to b (or to b's
        # mirror image, when both ends are on one side) meets it. If it is on the far side
        # already, that is the bound; else the best is on the half-plane's edge (convexity).
        side_a, side_b = float((a - c) @ tangent), float((b - c) @ tangent)
        mirror = b if side_a * side_b <= 0 else b - 2.0 * side_b * tangent
        span = float((mirror - a) @ tangent)
        if abs(span) > 1e-12:
            cross = a + (-side_a / span) * (mirror - a)
            if float((cross - c) @ normal) <= -r:
                return float(np.linalg.norm(mirror - a))
        q0, e = c - r * normal, np.cross(tangent, normal)
        la, lb = float((a - q0) @ e), float((b - q0) @ e)
        da = float(np.linalg.norm(a - q0 - la * e))
        db = float(np.linalg.norm(b - q0 - lb * e))
        return float(np.hypot(lb - la, da + db))

    def flipped(
        self, deboor: FloatArray, s: float, sphere: int, tangent: FloatArray, normal: FloatArray
    ) -> FloatArray:
        """The curve bumped through `sphere` to its far side, around parameter s."""
        r = float(self.task.need[sphere])
        length = max(float(self.rule.lengths(deboor)), 1e-9)
        width = max(2.5 * r / length, 1.5 / self.family.spans)
        bump = np.clip(1.0 - np.abs(self.family.greville - s) / width, 0.0, 1.0)
        bump[0] = bump[-1] = 0.0
        out: FloatArray = deboor - bump[:, None] * (2.0 + FLIP_DEPTH) * r * normal[None, :]
        return out


def _refined(path: Path, spans: int) -> FloatArray:
    """De Boor points of the same curve on `spans` spans (a multiple of the path's)."""
    family = spline.family(DEGREE, spans)
    s = np.linspace(0.0, 1.0, 8 * spans + 1)
    return family.fit(path.family.basis(s) @ path.deboor, s)


def _spans_for(touched: int) -> int:
    spans = SCREEN_SPANS
    while spans < max(MIN_SPANS, 2 * (touched + 1)) and spans < MAX_SPANS:
        spans *= 2
    return spans


def _distinct(a: Path, b: Path) -> bool:
    """Two answers of one family are the same local optimum (up to SLSQP's tolerance) when
    no de Boor point differs by more than SAME_CM."""
    return bool(np.abs(a.deboor - b.deboor).max() > SAME_CM)


def _free(path: Path) -> bool:
    return path.slack_cm >= 0.0


def candidates(task: ToolPathProblem, polish: bool = True) -> list[Path]:
    """Collision-free local optima around the spheres, shortest first (see the module
    docstring); at least one (the energy answer from the straight line) unless SLSQP found
    no collision-free curve, then the least colliding one. Without `polish`, the energy
    answers (for a caller that optimises the length itself under more constraints)."""
    screen = Solver(task, spline.family(DEGREE, SCREEN_SPANS))
    line = screen.judge(screen.family.line(task.start, task.goal))
    if _free(line):
        return [line]
    first = screen.solve(line.deboor, energy=True, maxiter=SCREEN_ITERATIONS)
    hit, s, _ = screen.touches(first.deboor)
    found = [first]
    for sphere, where in zip(hit, s, strict=True):
        other = flip(task, first, int(sphere), float(where), first.length_cm)
        if other is not None and all(_distinct(other, f) for f in found):
            found.append(other)
    free = [f for f in found if _free(f)]
    if not free:
        return [max(found, key=lambda f: f.slack_cm)]
    free.sort(key=lambda f: f.length_cm)
    if not polish:
        return free
    out: list[Path] = []
    for rank, cand in enumerate(free):
        if rank >= MAX_POLISHED or cand.length_cm > free[0].length_cm * (1.0 + KEEP_REL):
            out.append(cand)  # a longer side, kept unpolished in case the best cannot be driven
            continue
        out.append(_polished(task, screen, cand))
    out.sort(key=lambda f: f.length_cm)
    return out


def flip(task: ToolPathProblem, path: Path, sphere: int, s: float, worth_cm: float) -> Path | None:
    """The energy answer from `path` bumped through `sphere` at parameter s to its other
    side; None when no path on that side can be shorter than worth_cm (a certain bound), or
    SLSQP found none collision-free."""
    solver = Solver(task, path.family)
    point = path.family.basis([s])[0] @ path.deboor
    tangent, normal = solver.side(path.deboor, s, point, sphere)
    if solver.flip_bound(sphere, tangent, normal) >= worth_cm:
        return None
    start = solver.flipped(path.deboor, s, sphere, tangent, normal)
    other = solver.solve(start, energy=True, maxiter=FLIP_ITERATIONS)
    return other if _free(other) else None


def _polished(task: ToolPathProblem, screen: Solver, cand: Path) -> Path:
    """The length optimum near an energy answer; spans doubled while SLSQP ends infeasible."""
    spans = _spans_for(len(screen.touches(cand.deboor)[0]))
    while True:
        solver = Solver(task, spline.family(DEGREE, spans))
        start = _refined(cand, spans)
        if PRE_ENERGY:
            start = solver.solve(start, energy=True, maxiter=SCREEN_ITERATIONS).deboor
        polished = solver.solve(start, energy=False, maxiter=POLISH_ITERATIONS)
        if _free(polished):
            return polished if polished.length_cm < cand.length_cm else cand
        if spans * 2 > MAX_SPANS:
            return cand
        spans *= 2

"""Composite Bézier curves: K pieces of degree d on uniform knots, C^(d-mult) at the joints.

The optimiser's variables are the B-spline's de Boor points (first = start, last = goal);
every other form is a fixed linear map of them, built once per (degree, spans, mult):

- the pieces' Bézier control points (K, d+1, 3), on which the exact clearance
  (planner.clearance) and the true arc length (planner.bezier) work piece by piece;
- the points at any global parameters s in [0, 1] (span k covers [k/K, (k+1)/K]).

Written out, a composite curve is one list of points: the pieces' control points joined,
each shared joint point once (K d + 1 points, first = start, last = goal); `join` and
`split` convert. One piece (K = 1) is a plain Bézier curve of degree d.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planner import bezier

if TYPE_CHECKING:
    from scipy.interpolate import BSpline

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Spline:
    """The linear maps of one (degree, spans, mult) family; see `family`."""

    degree: int
    spans: int
    mult: int  # multiplicity of the interior knots: the joints are C^(degree - mult)
    knots: FloatArray
    to_pieces: FloatArray  # (K (d+1), m): de Boor points -> stacked piece control points

    @property
    def size(self) -> int:
        """Number of de Boor points, start and goal included."""
        return int(self.to_pieces.shape[1])

    @cached_property
    def greville(self) -> FloatArray:
        """Where each de Boor point pulls hardest: the mean of its d interior knots. De Boor
        points at a + g (b - a) make the straight line from a to b at constant speed."""
        d = self.degree
        out: FloatArray = np.array([self.knots[i + 1 : i + d + 1].mean() for i in range(self.size)])
        return out

    @cached_property
    def length_rule(self) -> bezier.LengthRule:
        """The optimisers' fixed length rule: two 16-point panels per span (one curve: the
        Bezier rule itself)."""
        if self.spans == 1:
            return bezier.LengthRule(self.degree)
        t, w = bezier.gauss_nodes(np.linspace(0.0, 1.0, 2 * self.spans + 1))
        return bezier.LengthRule.from_derivative_basis(t, self.derivative_basis(t), w)

    def line(self, start: FloatArray, goal: FloatArray) -> FloatArray:
        """De Boor points of the straight line from start to goal, at constant speed."""
        out: FloatArray = start + self.greville[:, None] * (goal - start)
        return out

    def pieces(self, deboor: ArrayLike) -> FloatArray:
        """Piece control points (K, d+1, 3) of de Boor points (m, 3)."""
        out: FloatArray = (self.to_pieces @ np.asarray(deboor, dtype=float)).reshape(
            self.spans, self.degree + 1, -1
        )
        return out

    def basis(self, s: ArrayLike) -> FloatArray:
        """B[j, i]: weight of de Boor point i in the curve at global parameter s_j, (M, m)."""
        ss = np.clip(np.atleast_1d(np.asarray(s, dtype=float)), 0.0, 1.0)
        if self.spans == 1:  # one Bezier curve: its own basis, to the last bit
            return bezier.bernstein(self.degree, ss)
        out: FloatArray = _bspline()(self.knots, np.eye(self.size), self.degree)(ss)
        return out

    def derivative_basis(self, s: ArrayLike) -> FloatArray:
        """d/ds of `basis` (the curve's tangent in the global parameter), (M, m)."""
        ss = np.clip(np.atleast_1d(np.asarray(s, dtype=float)), 0.0, 1.0)
        out: FloatArray = _bspline()(self.knots, np.eye(self.size), self.degree)(ss, nu=1)
        return out

    def fit(self, points: FloatArray, s: FloatArray) -> FloatArray:
        """De Boor points (m, 3) of the least-squares fit to `points` at parameters s, with
        the first and last held at points[0] and points[-1]."""
        b = self.basis(s)
        ends = np.outer(b[:, 0], points[0]) + np.outer(b[:, -1], points[-1])
        inner, *_ = np.linalg.lstsq(b[:, 1:-1], points - ends, rcond=None)
        out: FloatArray = np.vstack([points[0], inner, points[-1]])
        return out


def _bspline() -> type[BSpline]:
    """scipy's BSpline, imported on first use: the daemon's own process (which reads plans
    but never makes one) then never loads scipy; its planner worker does."""
    from scipy.interpolate import BSpline as bspline

    found: type[BSpline] = bspline  # scipy is untyped: named here once
    return found


@lru_cache(maxsize=64)
def family(degree: int, spans: int, mult: int = 1) -> Spline:
    """The maps of K = spans pieces of degree d with interior knots of multiplicity mult."""
    if degree < 1 or spans < 1 or not 1 <= mult <= degree:
        raise ValueError(f"no spline of degree {degree}, {spans} spans, knot multiplicity {mult}")
    inner = np.repeat(np.arange(1, spans) / spans, mult)
    knots = np.concatenate([np.zeros(degree + 1), inner, np.ones(degree + 1)])
    m = knots.size - degree - 1
    basis = _bspline()(knots, np.eye(m), degree)
    local = np.linspace(0.0, 1.0, degree + 1)
    inv = np.linalg.inv(bezier.bernstein(degree, local))
    rows = [inv @ basis((k + local) / spans) for k in range(spans)]
    to_pieces = np.eye(degree + 1) if spans == 1 else np.vstack(rows)
    to_pieces[np.abs(to_pieces) < 1e-14] = 0.0
    to_pieces.setflags(write=False)
    knots.setflags(write=False)
    return Spline(degree, spans, mult, knots, to_pieces)


def join(pieces: ArrayLike) -> FloatArray:
    """One list of points from pieces (K, d+1, 3): each shared joint point once."""
    p = np.asarray(pieces, dtype=float)
    out: FloatArray = np.vstack([p[0], *(q[1:] for q in p[1:])])
    return out


def split(points: ArrayLike, degree: int) -> FloatArray:
    """Pieces (K, d+1, 3) of a joined list of K d + 1 points (inverse of `join`)."""
    p = np.asarray(points, dtype=float)
    if degree < 1 or (p.shape[0] - 1) % degree:
        raise ValueError(f"{p.shape[0]} points are no whole number of degree-{degree} pieces")
    k = (p.shape[0] - 1) // degree
    idx = np.arange(k)[:, None] * degree + np.arange(degree + 1)[None, :]
    out: FloatArray = p[idx]
    return out


def evaluate(pieces: ArrayLike, s: ArrayLike) -> FloatArray:
    """Points (M, 3) of a composite curve at global parameters s in [0, 1]."""
    p = np.asarray(pieces, dtype=float)
    k_count, n = p.shape[0], p.shape[1] - 1
    ss = np.clip(np.atleast_1d(np.asarray(s, dtype=float)), 0.0, 1.0)
    k = np.minimum((ss * k_count).astype(int), k_count - 1)
    b = bezier.bernstein(n, ss * k_count - k)  # (M, n+1)
    out: FloatArray = np.einsum("mi,mid->md", b, p[k])
    return out


def arc_length(pieces: ArrayLike, tol: float = 1e-9) -> float:
    """True arc length of a composite curve (absolute error well under tol cm per piece).

    Pieces whose hodograph's control points all lie on one side of a plane through the
    origin never stop (the speed is smooth there): they are integrated together, by 4 and 8
    Gauss-Legendre panels, and kept where the two agree to tol. The rest go through
    `bezier.arc_length`, which also splits where the curve can stop."""
    p = np.asarray(pieces, dtype=float)
    if not np.all(np.isfinite(p)):
        raise ValueError("control points must be finite")
    d = bezier.derivative(p)  # (K, n, 3)
    smooth = _never_stops(d)
    if not smooth.all():
        # the control polygon is a loose hull: each half's (de Casteljau at 1/2) is tighter
        left, right = _halves(d[~smooth])
        smooth[np.flatnonzero(~smooth)] = _never_stops(left) & _never_stops(right)
    total = 0.0
    if smooth.any():
        coarse = _panel_lengths(d[smooth], 4)
        fine = _panel_lengths(d[smooth], 8)
        good = np.abs(fine - coarse) <= tol
        total += float(fine[good].sum())
        smooth[np.flatnonzero(smooth)[~good]] = False
    return total + float(sum(bezier.arc_length(q) for q in p[~smooth]))


def _never_stops(hodographs: FloatArray) -> NDArray[np.bool_]:
    """Pieces (K,) whose hodograph's (K, n, 3) control points all lie on the side of a plane
    through the origin that their mean points to: the speed cannot vanish there."""
    mean = hodographs.mean(axis=1)
    side = np.einsum("knj,kj->kn", hodographs, mean)
    out: NDArray[np.bool_] = np.all(
        side > 1e-9 * np.einsum("kj,kj->k", mean, mean)[:, None], axis=1
    )
    return out


def _halves(ctrl: FloatArray) -> tuple[FloatArray, FloatArray]:
    """de Casteljau at t = 1/2 of a batch of curves (K, n+1, 3): both halves' points."""
    work = ctrl.copy()
    left, right = [work[:, 0]], [work[:, -1]]
    for _ in range(ctrl.shape[1] - 1):
        work = 0.5 * (work[:, :-1] + work[:, 1:])
        left.append(work[:, 0])
        right.append(work[:, -1])
    return np.stack(left, axis=1), np.stack(right[::-1], axis=1)


def _panel_lengths(hodographs: FloatArray, panels: int) -> FloatArray:
    """Lengths of pieces from their hodographs (K, n, 3) by `panels` 16-point panels."""
    t, w = bezier.gauss_nodes(np.linspace(0.0, 1.0, panels + 1))
    speed = np.linalg.norm(bezier.bernstein(hodographs.shape[1] - 1, t) @ hodographs, axis=-1)
    out: FloatArray = speed @ w
    return out

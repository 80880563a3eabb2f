"""Bézier curves of any degree: Bernstein basis, derivative, subdivision and true arc length.

Control points are an (n+1, d) array; a swarm of curves is (S, n+1, d). The paper uses the
Bernstein form (its eq. 2-4) and the cubic matrix form (eq. 11); both are here, the second
only as a cross-check. Arc length is integrated, never read off a polyline: the paper's
Table 3 "without PSO" numbers are polyline lengths and fall short of the true length.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import pairwise
from math import comb

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# The cubic's basis in the monomial order [t^3, t^2, t, 1] (paper eq. 11).
CUBIC_MATRIX: FloatArray = np.array(
    [[-1.0, 3.0, -3.0, 1.0], [3.0, -6.0, 3.0, 0.0], [-3.0, 3.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]]
)


def _points(ctrl: ArrayLike) -> FloatArray:
    p = np.asarray(ctrl, dtype=float)
    if p.ndim != 2 or p.shape[0] < 1:
        raise ValueError(f"control points must be an (n+1, d) array, got shape {p.shape}")
    return p


def bernstein(n: int, t: ArrayLike) -> FloatArray:
    """Basis matrix B[j, i] = C(n,i) t_j^i (1-t_j)^(n-i) (eq. 3-4), shape (len(t), n+1)."""
    tt = np.atleast_1d(np.asarray(t, dtype=float))[:, None]
    i = np.arange(n + 1)
    binom = np.array([comb(n, k) for k in range(n + 1)], dtype=float)
    # 0**0 == 1 in numpy, which is the convention the paper states for t = 0.
    out: FloatArray = binom * tt**i * (1.0 - tt) ** (n - i)
    return out


def evaluate(ctrl: ArrayLike, t: ArrayLike) -> FloatArray:
    """Points P(t) (eq. 2), shape (len(t), d)."""
    p = _points(ctrl)
    out: FloatArray = bernstein(p.shape[0] - 1, t) @ p
    return out


def evaluate_cubic_matrix(ctrl: ArrayLike, t: ArrayLike) -> FloatArray:
    """The cubic through the paper's matrix form (eq. 11): [t^3 t^2 t 1] M P."""
    p = _points(ctrl)
    if p.shape[0] != 4:
        raise ValueError("the matrix form (eq. 11) is the cubic's: it needs 4 control points")
    tt = np.atleast_1d(np.asarray(t, dtype=float))[:, None]
    powers = np.hstack([tt**3, tt**2, tt, np.ones_like(tt)])
    out: FloatArray = powers @ CUBIC_MATRIX @ p
    return out


def derivative(ctrl: ArrayLike) -> FloatArray:
    """Control points of P'(t), a Bézier curve of degree n-1: n (P_{i+1} - P_i)."""
    p = np.asarray(ctrl, dtype=float)
    n = p.shape[-2] - 1
    out: FloatArray = n * np.diff(p, axis=-2)
    return out


def split(ctrl: ArrayLike, t: float = 0.5) -> tuple[FloatArray, FloatArray]:
    """de Casteljau subdivision at t: control points of the two halves, same degree."""
    p = _points(ctrl).copy()
    n = p.shape[0] - 1
    left = [p[0].copy()]
    right = [p[n].copy()]
    for k in range(1, n + 1):
        p[: n - k + 1] = (1.0 - t) * p[: n - k + 1] + t * p[1 : n - k + 2]
        left.append(p[0].copy())
        right.append(p[n - k].copy())
    return np.array(left), np.array(right[::-1])


@lru_cache(maxsize=64)
def power_matrix(n: int) -> FloatArray:
    """M with a = M @ P: monomial coefficients a_k of P(t) = sum a_k t^k."""
    m = np.zeros((n + 1, n + 1))
    for k in range(n + 1):
        for i in range(k + 1):
            m[k, i] = comb(n, k) * comb(k, i) * (-1.0) ** (k - i)
    m.setflags(write=False)
    return m


def to_power(ctrl: ArrayLike) -> FloatArray:
    """Monomial coefficients (..., n+1, d), lowest order first, of one curve or a batch."""
    p = np.asarray(ctrl, dtype=float)
    out: FloatArray = power_matrix(p.shape[-2] - 1) @ p
    return out


# ---- arc length ---------------------------------------------------------------------------

_GL_ORDER = 16
_GL_X, _GL_W = np.polynomial.legendre.leggauss(_GL_ORDER)


def _speed_integral(dctrl: FloatArray, a: float, b: float) -> float:
    t = 0.5 * (b - a) * _GL_X + 0.5 * (a + b)
    speed = np.linalg.norm(evaluate(dctrl, t), axis=1)
    return float(0.5 * (b - a) * (_GL_W @ speed))


def _speed_breaks(dctrl: FloatArray) -> FloatArray:
    """Parameters in (0, 1) where |P'| may have a kink: the critical points of |P'|^2.

    |P'| is smooth wherever P' != 0; where the curve stops (a cusp) it has a corner, which
    Gauss-Legendre converges on only slowly and an adaptive rule can misjudge. Every such
    point is a minimum of |P'|^2, so splitting there leaves only smooth pieces.
    """
    if dctrl.shape[0] < 2:
        return np.zeros(0)
    a = to_power(dctrl)  # P' in monomial form
    da = to_power(derivative(dctrl))  # P''
    poly = np.zeros(a.shape[0] + da.shape[0] - 1)
    for d in range(a.shape[1]):
        term = np.polynomial.polynomial.polymul(a[:, d], da[:, d])  # trims trailing zeros
        poly[: term.size] += term
    poly = np.trim_zeros(poly, "b")
    if poly.size < 2 or not np.any(np.abs(poly) > 1e-300):
        return np.zeros(0)
    roots = np.polynomial.polynomial.polyroots(poly)
    real = roots.real[(np.abs(roots.imag) < 1e-9) & (roots.real > 1e-12) & (roots.real < 1 - 1e-12)]
    out: FloatArray = np.unique(real)
    return out


def arc_length(ctrl: ArrayLike, tol: float = 1e-9) -> float:
    """True arc length: adaptive Gauss-Legendre on |P'(t)| (absolute error well under tol cm).

    The interval is first split where |P'| can have corners (see `_speed_breaks`) and into at
    least four pieces; a piece is accepted when its 16-point rule agrees with the sum over its
    two halves.
    """
    p = _points(ctrl)
    if not np.all(np.isfinite(p)):
        raise ValueError("control points must be finite")
    if p.shape[0] < 2:
        return 0.0
    d = derivative(p)
    edges = np.unique(np.concatenate([np.linspace(0.0, 1.0, 5), _speed_breaks(d)]))
    total = 0.0
    stack = [(a, b, _speed_integral(d, a, b), 0) for a, b in pairwise(edges)]
    while stack:
        a, b, whole, depth = stack.pop()
        m = 0.5 * (a + b)
        left, right = _speed_integral(d, a, m), _speed_integral(d, m, b)
        # tol per unit of t, plus a floor at rounding level so that huge curves terminate
        if abs(left + right - whole) <= tol * (b - a) + 1e-13 * abs(whole) or depth >= 30:
            total += left + right
        else:
            stack.append((a, m, left, depth + 1))
            stack.append((m, b, right, depth + 1))
    return total


def gauss_nodes(edges: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Nodes and weights of the composite 16-point Gauss-Legendre rule on panels `edges`."""
    e = np.asarray(edges, dtype=float)
    half = 0.5 * np.diff(e)
    t = (half[:, None] * _GL_X[None, :] + (0.5 * (e[:-1] + e[1:]))[:, None]).ravel()
    w = (half[:, None] * _GL_W[None, :]).ravel()
    return t, w


class LengthRule:
    """Fixed composite Gauss-Legendre rule for lengths of whole swarms of degree-n curves.

    Optimisers call this thousands of times, so the basis is precomputed once; with 8 panels
    of 16 points it matches `arc_length` to ~1e-10 cm on the smooth curves they explore (the
    reported length is always the adaptive one). `gradient` is exact for the rule.
    `from_derivative_basis` makes the same rule for any curve linear in its points (a spline).
    """

    def __init__(self, n: int, panels: int = 8) -> None:
        t, w = gauss_nodes(np.linspace(0.0, 1.0, panels + 1))
        self.t = t
        self.weights = w
        # P'(t_q) = D @ P: derivative basis applied to the control points directly.
        self.dbasis = n * (
            np.hstack([bernstein(n - 1, t), np.zeros((t.size, 1))])
            - np.hstack([np.zeros((t.size, 1)), bernstein(n - 1, t)])
        )

    @classmethod
    def from_derivative_basis(
        cls, t: FloatArray, dbasis: FloatArray, weights: FloatArray
    ) -> LengthRule:
        """The rule of a curve whose tangent at nodes t is dbasis @ points."""
        rule = cls.__new__(cls)
        rule.t, rule.dbasis, rule.weights = t, dbasis, weights
        return rule

    def lengths(self, ctrl: ArrayLike) -> FloatArray:
        """Lengths (S,) of a batch (S, n+1, d) (or one curve, then shape ())."""
        v = self.dbasis @ np.asarray(ctrl, dtype=float)
        out: FloatArray = np.linalg.norm(v, axis=-1) @ self.weights
        return out

    def gradient(self, ctrl: ArrayLike) -> tuple[float, FloatArray]:
        """Length of one curve and its gradient w.r.t. every control point, (n+1, d)."""
        p = np.asarray(ctrl, dtype=float)
        v = self.dbasis @ p
        speed = np.linalg.norm(v, axis=1)
        unit = v / np.maximum(speed, 1e-300)[:, None]
        grad: FloatArray = self.dbasis.T @ (self.weights[:, None] * unit)
        return float(self.weights @ speed), grad

    def hessian(self, ctrl: ArrayLike) -> FloatArray:
        """Hessian of the length w.r.t. the inner points (flattened, first and last held):
        the speed's second derivative is (I - u u^T) / speed, u the unit tangent."""
        v = self.dbasis @ np.asarray(ctrl, dtype=float)
        speed = np.maximum(np.linalg.norm(v, axis=1), 1e-12)
        unit = v / speed[:, None]
        proj = np.eye(3)[None] - unit[:, :, None] * unit[:, None, :]
        d = self.dbasis[:, 1:-1]
        h = np.einsum("ki,kab,kj->iajb", d * (self.weights / speed)[:, None], proj, d)
        m = 3 * d.shape[1]
        out: FloatArray = h.reshape(m, m)
        return out

    def energy_hessian(self) -> FloatArray:
        """Hessian of 0.5 * integral |P'|^2 w.r.t. the inner points (flattened): constant."""
        d = self.dbasis[:, 1:-1]
        out: FloatArray = np.kron(d.T @ (self.weights[:, None] * d), np.eye(3))
        return out


def polyline_length(ctrl: ArrayLike, steps: int) -> float:
    """Length of the polyline through P(k/steps), k = 0..steps (what a coarse tool reports)."""
    pts = evaluate(ctrl, np.linspace(0.0, 1.0, steps + 1))
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())

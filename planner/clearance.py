"""Exact distances between the planned geometry and spherical obstacles.

Curve <-> sphere: the squared distance f(t) = |P(t) - c|^2 is a polynomial of degree 2n,
so its minimum over [0, 1] is at an end or at a real root of f'(t). All roots come from the
eigenvalues of f''s companion matrix (batched over curves and spheres, so a whole swarm is
one LAPACK call), are polished by Newton steps and tried together with both ends. Every
candidate is a point of the curve, so a spurious one can only raise the minimum it competes
with, never hide it: the result cannot step over a thin obstacle the way fixed samples do.
`local_nearest` is the optimiser's cheap local search (Newton from the last iterate's
nearest point): it may miss a minimum, so it is never a final check.

Segment/capsule <-> sphere is closed form (projection clipped to the segment).
Negative clearance means penetration.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planner.bezier import bernstein, to_power

FloatArray = NDArray[np.float64]

WARM_STARTS = np.array([0.0, 0.5, 1.0])  # local searches start here too
LOCAL_TOL = 1e-10  # and stop when no Newton step moves a parameter more than this


@lru_cache(maxsize=32)
def _product_scatter(n: int) -> FloatArray:
    """S with f = S @ vec(a_i . a_j): collects the (n+1)^2 products into degree i+j."""
    s = np.zeros((2 * n + 1, (n + 1) * (n + 1)))
    for i in range(n + 1):
        for j in range(n + 1):
            s[i + j, i * (n + 1) + j] = 1.0
    s.setflags(write=False)
    return s


def _powers(t: FloatArray, degree: int) -> FloatArray:
    """Vandermonde rows t^0..t^degree for every entry of t: shape t.shape + (degree+1,)."""
    out: FloatArray = t[..., None] ** np.arange(degree + 1)
    return out


@lru_cache(maxsize=32)
def _derivative_scatter(n: int) -> FloatArray:
    """D with f' = vec(a_i . a_j) @ D: the squared distance's derivative, degree 2n - 1."""
    out: FloatArray = _product_scatter(n).T[:, 1:] * np.arange(1, 2 * n + 1)
    out.setflags(write=False)
    return out


def _nearest(q: FloatArray, newton_steps: int) -> tuple[FloatArray, FloatArray]:
    """Nearest approach to the origin of a batch of curves in monomial form q (B, n+1, 3)."""
    b_count, n = q.shape[0], q.shape[1] - 1
    if not b_count:
        return np.zeros(0), np.zeros(0)
    m = 2 * n - 1
    cand = np.zeros((b_count, 2 + m))
    cand[:, 1] = 1.0
    if m >= 1:
        prod = (q @ q.transpose(0, 2, 1)).reshape(b_count, -1)
        df = prod @ _derivative_scatter(n)  # f'(t) = sum df_k t^k, f = |P(t) - c|^2
        lead = df[:, -1]
        scale = np.abs(df).max(axis=1)
        # A vanishing leading coefficient (the curve is really of lower degree) would divide
        # by zero; nudging it adds only a huge spurious root, far outside [0, 1].
        tiny = np.abs(lead) <= 1e-13 * scale
        if tiny.any():
            lead = np.where(tiny, 1e-13 * scale + (scale == 0.0), lead)
        comp = np.zeros((b_count, m, m))
        comp[:, 0, :] = df[:, m - 1 :: -1] / -lead[:, None]
        idx = np.arange(m - 1)
        comp[:, idx + 1, idx] = 1.0
        roots = np.clip(np.linalg.eigvals(comp).real, 0.0, 1.0)
        ddf = df[:, 1:] * np.arange(1, m + 1)
        for _ in range(newton_steps):
            tp = _powers(roots, m)
            g = np.einsum("bki,bi->bk", tp, df)
            h = np.einsum("bki,bi->bk", tp[..., :-1], ddf)
            roots = np.clip(roots - g / np.where(h == 0.0, np.inf, h), 0.0, 1.0)
        cand[:, 2:] = roots
    d, t, _ = _closest_points(q, cand)
    return d, t


def _closest_points(q: FloatArray, cand: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The candidate parameters (B, C) nearest the origin: their distance, parameter and
    point (B, 3). Distances from the curve points themselves (not from f's coefficients)
    for accuracy."""
    pts = _powers(cand, q.shape[1] - 1) @ q
    sq = np.einsum("bkj,bkj->bk", pts, pts)
    best = sq.argmin(axis=1)
    rows = np.arange(q.shape[0])
    point: FloatArray = pts[rows, best]
    tmin: FloatArray = cand[rows, best]
    return np.sqrt(sq[rows, best]), tmin, point


def local_nearest(
    q: FloatArray, t0: FloatArray, newton_steps: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The nearest of the local minima of |P(t)| reached from the starts t0 (B, S) for
    curves in monomial form q (B, n+1, 3), and both ends: its distance, parameter and point.
    Newton steps on the squared distance's derivative (none where it is not convex: that
    way lies a maximum), at most newton_steps, fewer once none moves. It can miss a minimum
    none of the starts leads to, so its distance may be too high: for the optimiser's
    iterations, never for a final check."""
    b_count, n = q.shape[0], q.shape[1] - 1
    if not b_count:
        return np.zeros(0), np.zeros(0), np.zeros((0, 3))
    m = 2 * n - 1
    prod = (q @ q.transpose(0, 2, 1)).reshape(b_count, -1)
    df = prod @ _derivative_scatter(n)  # (B, m+1)
    ddf = df[:, 1:] * _exponents(m)[1:]
    t = t0
    for _ in range(newton_steps):
        tp = t[..., None] ** _exponents(m)  # (B, S, m+1)
        g = np.einsum("bsi,bi->bs", tp, df)
        h = np.einsum("bsi,bi->bs", tp[..., :-1], ddf)
        step = g * ((h > 0.0) / np.maximum(h, 1e-30))
        t = np.minimum(np.maximum(t - step, 0.0), 1.0)
        if float(np.abs(step).max()) < LOCAL_TOL:
            break
    cand = np.empty((b_count, t.shape[1] + 2))
    cand[:, 0], cand[:, 1], cand[:, 2:] = 0.0, 1.0, t
    return _closest_points(q, cand)


@lru_cache(maxsize=32)
def _exponents(m: int) -> FloatArray:
    out = np.arange(m + 1.0)
    out.setflags(write=False)
    return out


def curve_center_distances(
    ctrl: ArrayLike, centers: ArrayLike, newton_steps: int = 1
) -> tuple[FloatArray, FloatArray]:
    """Smallest distance from each curve to each point, and the parameter where it occurs.

    ctrl: (n+1, 3) or (S, n+1, 3); centers (K, 3). Returns (S, K) distances and t (shapes
    without S for a single curve).
    """
    p = np.asarray(ctrl, dtype=float)
    single = p.ndim == 2
    if single:
        p = p[None]
    c = np.asarray(centers, dtype=float).reshape(-1, 3)
    s_count, k_count = p.shape[0], c.shape[0]
    if k_count == 0:
        empty = np.zeros((s_count, 0))
        return (empty[0], empty[0]) if single else (empty, empty)
    a = to_power(p)  # (S, n+1, 3)
    q = np.broadcast_to(a[:, None], (s_count, k_count, *a.shape[1:])).copy()
    q[:, :, 0, :] -= c[None, :, :]
    d, t = _nearest(q.reshape(s_count * k_count, *a.shape[1:]), newton_steps)
    d, t = d.reshape(s_count, k_count), t.reshape(s_count, k_count)
    return (d[0], t[0]) if single else (d, t)


def pair_distances(ctrl: ArrayLike, points: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Smallest distance from curve i (B, n+1, 3) to point i (B, 3): only the pairs asked for."""
    q = to_power(np.asarray(ctrl, dtype=float)).copy()
    q[:, 0, :] -= np.asarray(points, dtype=float).reshape(-1, 3)
    return _nearest(q, 1)


def pair_distances_from(
    ctrl: ArrayLike, points: ArrayLike, t0: ArrayLike, newton_steps: int = 3
) -> tuple[FloatArray, FloatArray]:
    """`pair_distances` searched locally from the parameters t0 (B,) of a nearby curve's
    answer and from WARM_STARTS (see `local_nearest`): a distance that may be too high,
    never too low for the point it names, cheaper than all the roots."""
    q = to_power(np.asarray(ctrl, dtype=float)).copy()
    q[:, 0, :] -= np.asarray(points, dtype=float).reshape(-1, 3)
    tt = np.asarray(t0, dtype=float).reshape(-1, 1)
    starts = np.concatenate([tt, np.broadcast_to(WARM_STARTS, (tt.shape[0], WARM_STARTS.size))], 1)
    d, t, _ = local_nearest(q, starts, newton_steps)
    return d, t


def piece_center_bounds(pieces: FloatArray, centers: FloatArray) -> FloatArray:
    """A certain lower bound (K, S) of each piece's (K, n+1, 3) distance to each centre
    (S, 3): the piece lies in the ball around its control points' mean that holds them all."""
    mid = pieces.sum(axis=1) * (1.0 / pieces.shape[1])
    off = pieces - mid[:, None]
    ball = np.sqrt(np.einsum("kij,kij->ki", off, off).max(axis=1))
    rel = centers[None] - mid[:, None]
    out: FloatArray = np.sqrt(np.einsum("ksj,ksj->ks", rel, rel)) - ball[:, None]
    return out


def composite_sphere_clearance(
    pieces: ArrayLike, centers: ArrayLike, radii: ArrayLike
) -> FloatArray:
    """Exact clearance (S,) of a composite curve (K pieces (K, n+1, 3)) to each sphere: all
    the roots only of the pairs whose certain bound does not exceed the distance of some
    piece's first point to that centre (the others cannot hold the sphere's minimum)."""
    p = np.asarray(pieces, dtype=float)
    c = np.asarray(centers, dtype=float).reshape(-1, 3)
    r = np.asarray(radii, dtype=float).reshape(-1)
    ends = np.linalg.norm(p[:, 0, None] - c[None], axis=-1).min(axis=0)  # (S,)
    rows, cols = np.nonzero(piece_center_bounds(p, c) <= ends[None])
    d, _ = pair_distances(p[rows], c[cols])
    out = np.full(c.shape[0], np.inf)
    np.minimum.at(out, cols, d)
    result: FloatArray = out - r
    return result


def distance_lower_bound(ctrl: ArrayLike, centers: ArrayLike, samples: int = 33) -> FloatArray:
    """A cheap, certain lower bound (S, K) of curve-to-point distances, for pruning.

    Every point of the curve is within max|P'| h/2 of one of `samples` equally spaced ones
    (h = their spacing), and max|P'| <= n max|P_i+1 - P_i| (the derivative's control points
    bound it): so the sampled minimum less that much never exceeds the true distance.
    """
    p = np.asarray(ctrl, dtype=float)
    c = np.asarray(centers, dtype=float).reshape(-1, 3)
    n = p.shape[1] - 1
    pts = _sample_basis(n, samples) @ p
    nearest = np.linalg.norm(pts[:, :, None, :] - c[None, None], axis=-1).min(axis=1)
    speed = n * np.linalg.norm(np.diff(p, axis=1), axis=-1).max(axis=1)
    out: FloatArray = nearest - (0.5 / (samples - 1)) * speed[:, None]
    return out


@lru_cache(maxsize=32)
def _sample_basis(n: int, samples: int) -> FloatArray:
    b = bernstein(n, np.linspace(0.0, 1.0, samples))
    b.setflags(write=False)
    return b


def curve_sphere_clearance(
    ctrl: ArrayLike, centers: ArrayLike, radii: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Exact clearance of each curve to each sphere surface (negative = inside), and its t."""
    d, t = curve_center_distances(ctrl, centers)
    out: FloatArray = d - np.asarray(radii, dtype=float).reshape(-1)
    return out, t


def point_segment_distance(points: ArrayLike, a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Distance from points (..., 3) to segments a-b (..., 3), broadcasting."""
    pa = np.asarray(points, dtype=float) - np.asarray(a, dtype=float)
    ab = np.asarray(b, dtype=float) - np.asarray(a, dtype=float)
    denom = np.sum(ab * ab, axis=-1)
    lam = np.clip(np.sum(pa * ab, axis=-1) / np.where(denom > 0, denom, 1.0), 0.0, 1.0)
    out: FloatArray = np.linalg.norm(pa - lam[..., None] * ab, axis=-1)
    return out


def capsule_sphere_clearance(
    a: ArrayLike, b: ArrayLike, capsule_radius: ArrayLike, centers: ArrayLike, radii: ArrayLike
) -> FloatArray:
    """Clearance of capsules (segments a-b (N, L, 3) with radius (L,)) to spheres (K, 3).

    Returns (N, L, K): surface-to-surface distance, negative when they overlap.
    """
    aa = np.asarray(a, dtype=float)[..., None, :]
    bb = np.asarray(b, dtype=float)[..., None, :]
    c = np.asarray(centers, dtype=float).reshape(-1, 3)
    d = point_segment_distance(c, aa, bb)
    out: FloatArray = (
        d
        - np.asarray(capsule_radius, dtype=float).reshape(-1)[:, None]
        - np.asarray(radii, dtype=float).reshape(-1)
    )
    return out


def capsule_plane_clearance(
    a: ArrayLike, b: ArrayLike, capsule_radius: ArrayLike, plane_z: float
) -> FloatArray:
    """Height of capsules (N, L) above the horizontal plane z = plane_z (negative = below)."""
    za = np.asarray(a, dtype=float)[..., 2]
    zb = np.asarray(b, dtype=float)[..., 2]
    out: FloatArray = (
        np.minimum(za, zb) - np.asarray(capsule_radius, dtype=float).reshape(-1) - plane_z
    )
    return out

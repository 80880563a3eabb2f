"""The physical limit: the shortest path for a point from start to goal around spheres.

No Bezier curve can be shorter than this, so it is the yardstick for the planner's gap.
Two independent estimates keep it honest:

1. a dense polyline (uniformly spaced vertices, so its error falls as 1/N^2) optimised by
   SLSQP with exact segment-sphere constraints: every SEGMENT clears every sphere, so the
   polyline is itself a feasible path and an upper bound on the optimum; solved at N and 2N
   vertices and Richardson-extrapolated;
2. the exact path of that local minimum: straight tangent segments and great-circle arcs on
   the spheres it touches (the geodesics of a sphere), with the touch points optimised.

R^3 minus balls is simply connected, so there is one homotopy class; the local minima differ
in which side of each blocking sphere the path passes. Multi-start covers those sides.
Pure numpy/scipy: no clock, no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize

FloatArray = NDArray[np.float64]

# A constraint pair (segment, sphere) enters SLSQP when the segment is this close to the
# sphere's surface, in units of the sphere's radius (plus an absolute floor in cm).
_BAND_REL = 1.0
_BAND_ABS_CM = 1.0
# A sphere counts as touched by the polyline when a segment comes this close (cm).
_CONTACT_TOL_CM = 1e-6
# Screened local minima this close to the best (relative) are refined, at most SCREEN_MAX.
SCREEN_KEEP = 0.005
SCREEN_MAX = 2


@dataclass(frozen=True)
class ShortestPath:
    """The lower bound and the evidence for its accuracy."""

    length_cm: float  # best estimate: the exact path if it verified, else the extrapolation
    straight_cm: float  # |goal - start|: a cruder lower bound
    polyline_cm: dict[int, float]  # segments -> length of the optimised feasible polyline
    extrapolated_cm: float  # Richardson (1/N^2) from the two resolutions
    exact_cm: float | None  # tangent segments + great-circle arcs, None if it did not verify
    accuracy_cm: float  # |estimate - independent estimate|: a fair error bar
    vertices_cm: FloatArray  # the finest polyline, (N+1, 3)
    touched: tuple[int, ...]  # indices of the spheres the path wraps, in path order
    local_minima_cm: tuple[float, ...]  # distinct local minima at the screening resolution
    starts: int  # how many initial guesses were tried

    @property
    def source(self) -> str:
        if self.exact_cm is not None:
            return "exact arcs" if self.touched else "straight line"
        return "extrapolated polyline"


def _closest_offset(
    p: FloatArray, q: FloatArray, center: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Closest point of each segment p->q (M,3) minus the centre(s), and its parameter t."""
    d = q - p
    dd = np.einsum("ij,ij->i", d, d)
    t = np.clip(np.einsum("ij,ij->i", center - p, d) / np.maximum(dd, 1e-300), 0.0, 1.0)
    return np.asarray(p + t[:, None] * d - center, dtype=float), t


def segment_sphere_distance(
    p: FloatArray, q: FloatArray, center: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Distance from segments p->q (M,3) to one centre, and the closest parameter t (M,)."""
    e, t = _closest_offset(p, q, center)
    return np.linalg.norm(e, axis=1), t


def polyline_clearance(points: FloatArray, centers: FloatArray, radii: FloatArray) -> float:
    """Exact smallest distance from a polyline's segments to any sphere surface (cm)."""
    if len(centers) == 0:
        return float("inf")
    p, q = points[:-1], points[1:]
    return min(
        float(segment_sphere_distance(p, q, c)[0].min() - r)
        for c, r in zip(centers, radii, strict=True)
    )


def _sine_basis(n_seg: int) -> FloatArray:
    """Map z -> interior displacement that turns the discrete path energy into 0.5*|z|^2.

    The energy's Hessian is the path Laplacian, diagonal in the sine basis; scaling each
    mode by 1/sqrt(eigenvalue) makes it the identity, which is SLSQP's starting Hessian,
    so the optimiser converges in a few iterations even for hundreds of vertices.
    """
    k = np.arange(1, n_seg)
    s = np.sqrt(2.0 / n_seg) * np.sin(np.pi * np.outer(k, k) / n_seg)
    lam = 4.0 * np.sin(np.pi * k / (2.0 * n_seg)) ** 2
    return np.asarray(s / np.sqrt(lam)[None, :], dtype=float)


def _optimise_polyline(
    interior0: FloatArray,
    start: FloatArray,
    goal: FloatArray,
    centers: FloatArray,
    radii: FloatArray,
    max_rounds: int = 6,
) -> FloatArray | None:
    """Minimum-energy polyline with every segment outside every sphere; None if it fails."""
    n_seg = len(interior0) + 1
    base = start + np.linspace(0.0, 1.0, n_seg + 1)[1:-1, None] * (goal - start)
    phi = _sine_basis(n_seg)
    z0 = np.linalg.lstsq(phi, interior0 - base, rcond=None)[0].ravel()

    def points(z: FloatArray) -> FloatArray:
        return np.vstack([start, base + phi @ z.reshape(-1, 3), goal])

    def energy(z: FloatArray) -> tuple[float, FloatArray]:
        pts = points(z)
        d = np.diff(pts, axis=0)
        grad_x = d[:-1] - d[1:]  # d(0.5*sum|d|^2)/d(interior vertex)
        return 0.5 * float(np.sum(d * d)), (phi.T @ grad_x).ravel()

    z: FloatArray = np.asarray(z0, dtype=float)
    for _ in range(max_rounds):
        pts = points(z)
        seg_idx: list[NDArray[np.int64]] = []
        sph_idx: list[NDArray[np.int64]] = []
        for j, (c, r) in enumerate(zip(centers, radii, strict=True)):
            dist, _ = segment_sphere_distance(pts[:-1], pts[1:], c)
            near = np.flatnonzero(dist < r * (1.0 + _BAND_REL) + _BAND_ABS_CM)
            seg_idx.append(near)
            sph_idx.append(np.full(len(near), j))
        segs = np.concatenate(seg_idx) if seg_idx else np.zeros(0, np.int64)
        sphs = np.concatenate(sph_idx) if sph_idx else np.zeros(0, np.int64)
        if len(segs) == 0:
            return pts
        c_of = centers[sphs]
        r2_of = radii[sphs] ** 2

        def cons(
            z: FloatArray,
            segs: NDArray[np.int64] = segs,
            c_of: FloatArray = c_of,
            r2_of: FloatArray = r2_of,
        ) -> FloatArray:
            pts = points(z)
            e, _ = _closest_offset(pts[segs], pts[segs + 1], c_of)
            return np.asarray(np.einsum("ij,ij->i", e, e) - r2_of, dtype=float)

        def cons_jac(
            z: FloatArray,
            segs: NDArray[np.int64] = segs,
            c_of: FloatArray = c_of,
        ) -> FloatArray:
            pts = points(z)
            e, t = _closest_offset(pts[segs], pts[segs + 1], c_of)
            e = 2.0 * e  # envelope theorem: t's own change drops out of the gradient
            jac_x = np.zeros((len(segs), n_seg + 1, 3))
            rows = np.arange(len(segs))
            jac_x[rows, segs] = (1.0 - t)[:, None] * e
            jac_x[rows, segs + 1] = t[:, None] * e
            inner = jac_x[:, 1:-1, :]  # (m, N-1, 3); z is (N-1, 3) flattened row-major
            return np.asarray(np.einsum("mik,ij->mjk", inner, phi).reshape(len(segs), -1))

        res = minimize(
            energy,
            z,
            jac=True,
            method="SLSQP",
            constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
            options={"maxiter": 500, "ftol": 1e-13},
        )
        z = np.asarray(res.x, dtype=float)
        pts = points(z)
        # status 8 ("positive directional derivative in line search") means SLSQP stands at
        # its precision floor; the point is as optimal as it gets, so accept it if feasible.
        if polyline_clearance(pts, centers, radii) >= -1e-9 and res.status in (0, 8):
            return pts
    return None


def _push_out(
    pts: FloatArray, centers: FloatArray, radii: FloatArray, dirs: FloatArray
) -> FloatArray:
    """Move every vertex inside a sphere out of it along that sphere's chosen side."""
    out = pts.copy()
    for _ in range(3):  # a vertex pushed out of one sphere may land in a neighbour
        for c, r, u in zip(centers, radii, dirs, strict=True):
            rel = out - c
            inside = np.einsum("ij,ij->i", rel, rel) < (r * 1.02) ** 2
            if not inside.any():
                continue
            b = rel[inside] @ u
            cc = np.einsum("ij,ij->i", rel[inside], rel[inside]) - (r * 1.02) ** 2
            s = -b + np.sqrt(b * b - cc)
            out[inside] += s[:, None] * u
    return out


def _initial_guesses(
    start: FloatArray,
    goal: FloatArray,
    centers: FloatArray,
    radii: FloatArray,
    n_seg: int,
    n_sides: int,
    n_mixed: int,
    seed: int,
) -> list[FloatArray]:
    """Straight line pushed out of the spheres, each sphere passed on a chosen side."""
    line = start + np.linspace(0.0, 1.0, n_seg + 1)[:, None] * (goal - start)
    axis = (goal - start) / np.linalg.norm(goal - start)
    e1 = np.cross(axis, [0.0, 0.0, 1.0])
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(axis, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    angles = 2.0 * np.pi * np.arange(n_sides) / n_sides
    sides = np.cos(angles)[:, None] * e1 + np.sin(angles)[:, None] * e2
    k = len(centers)
    choices = [np.full(k, i) for i in range(n_sides)]
    rng = np.random.default_rng(seed)
    choices += [rng.integers(0, n_sides, size=k) for _ in range(n_mixed if k > 1 else 0)]
    return [_push_out(line, centers, radii, sides[ch])[1:-1] for ch in choices]


def _resample(pts: FloatArray, n_seg: int) -> FloatArray:
    """The same polyline with n_seg equal-length segments (interior vertices only)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    target = np.linspace(0.0, s[-1], n_seg + 1)[1:-1]
    return np.column_stack([np.interp(target, s, pts[:, k]) for k in range(3)])


def _length(pts: FloatArray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))


def _arc_points(c: FloatArray, r: float, a: FloatArray, b: FloatArray, n: int) -> FloatArray:
    """n points on the great-circle arc of the sphere (c, r) from a to b (slerp)."""
    u, v = (a - c) / r, (b - c) / r
    theta = np.arctan2(np.linalg.norm(np.cross(u, v)), float(u @ v))
    t = np.linspace(0.0, 1.0, n)[:, None]
    if theta < 1e-12:
        return c + r * np.repeat(u[None, :], n, axis=0)
    w = (np.sin((1.0 - t) * theta) * u + np.sin(t * theta) * v) / np.sin(theta)
    return np.asarray(c + r * w, dtype=float)


def _exact_path(
    poly: FloatArray, start: FloatArray, goal: FloatArray, centers: FloatArray, radii: FloatArray
) -> tuple[float, tuple[int, ...]] | None:
    """Length of the tangent-segment + great-circle-arc path the polyline approximates.

    The touched spheres and their order come from the polyline; the entry and exit point on
    each are optimised on its surface. Unconstrained, the tangent point is only an inflection
    (a segment may cut into the sphere and look shorter), so each straight piece must leave
    the surface outwards: (other end - point) . normal >= 0, active at the optimum.
    Returns None unless the result verifies: every piece clears every other sphere.
    """
    p, q = poly[:-1], poly[1:]
    touched: list[tuple[int, int, int]] = []
    for j, (c, r) in enumerate(zip(centers, radii, strict=True)):
        dist, _ = segment_sphere_distance(p, q, c)
        idx = np.flatnonzero(dist - r < _CONTACT_TOL_CM * max(1.0, r))
        if len(idx):
            touched.append((int(idx[0]), int(idx[-1]), j))
    touched.sort()
    order = list(j for _, _, j in touched)
    if not order:
        return None
    c_of, r_of = centers[order], radii[order]

    def closest(seg: int, j: int) -> FloatArray:
        e, _ = _closest_offset(p[seg : seg + 1], q[seg : seg + 1], centers[j])
        return np.asarray(e[0] + centers[j], dtype=float)

    x0 = np.concatenate(
        [np.concatenate([closest(f, j), closest(last, j)]) for f, last, j in touched]
    )

    def split(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        pts = x.reshape(-1, 2, 3)
        return pts[:, 0], pts[:, 1]  # entry points, exit points

    def length(x: FloatArray) -> float:
        ins, outs = split(x)
        u, v = ins - c_of, outs - c_of
        arcs = r_of * np.arctan2(
            np.linalg.norm(np.cross(u, v), axis=1), np.einsum("ij,ij->i", u, v)
        )
        chain = np.vstack([start, np.column_stack([ins, outs]).reshape(-1, 3), goal])
        straight = np.linalg.norm(chain[1::2] - chain[0::2], axis=1)
        return float(arcs.sum() + straight.sum())

    def on_surface(x: FloatArray) -> FloatArray:
        ins, outs = split(x)
        return np.concatenate(
            [np.linalg.norm(ins - c_of, axis=1) - r_of, np.linalg.norm(outs - c_of, axis=1) - r_of]
        )

    def outwards(x: FloatArray) -> FloatArray:
        ins, outs = split(x)
        before = np.vstack([start, outs[:-1]])
        after = np.vstack([ins[1:], goal])
        return np.concatenate(
            [
                np.einsum("ij,ij->i", before - ins, ins - c_of),
                np.einsum("ij,ij->i", after - outs, outs - c_of),
            ]
        )

    res = minimize(
        length,
        x0,
        method="SLSQP",
        constraints=[{"type": "eq", "fun": on_surface}, {"type": "ineq", "fun": outwards}],
        options={"maxiter": 500, "ftol": 1e-15},
    )
    if not res.success or np.abs(on_surface(res.x)).max() > 1e-9:
        return None
    ins, outs = split(res.x)
    # project exactly onto the spheres so the arcs are exact, then verify every piece
    ins = c_of + r_of[:, None] * (ins - c_of) / np.linalg.norm(ins - c_of, axis=1)[:, None]
    outs = c_of + r_of[:, None] * (outs - c_of) / np.linalg.norm(outs - c_of, axis=1)[:, None]
    value = length(np.column_stack([ins, outs]).ravel())
    pieces = [(np.vstack([start, ins[0]]), -1)]
    for i, j in enumerate(order):
        pieces.append((_arc_points(centers[j], float(radii[j]), ins[i], outs[i], 400), j))
        pieces.append((np.vstack([outs[i], ins[i + 1] if i + 1 < len(order) else goal]), -1))
    for piece, own in pieces:
        others = [j for j in range(len(centers)) if j != own]
        if polyline_clearance(piece, centers[others], radii[others]) < -1e-7:
            return None
    if value > _length(poly) + 1e-9:  # a feasible polyline of the same class is never shorter
        return None
    return value, tuple(order)


def shortest_path(
    start_cm: ArrayLike,
    goal_cm: ArrayLike,
    centers_cm: ArrayLike,
    radii_cm: ArrayLike,
    *,
    margin_cm: float = 0.0,
    segments: int = 200,
    n_sides: int = 8,
    n_mixed: int = 8,
    seed: int = 0,
    starts: Sequence[ArrayLike] = (),
    screen_segments: int = 40,
) -> ShortestPath:
    """Shortest point path keeping `margin_cm` from every sphere; see the module docstring.

    `starts`: more initial guesses, any polylines from start to goal (other planners'
    answers: each is re-polished in its own class). Every guess is first optimised at
    `screen_segments`; those within SCREEN_KEEP of the best are refined at `segments`, the
    best of them again at 2 x `segments`."""
    start = np.asarray(start_cm, dtype=float).reshape(3)
    goal = np.asarray(goal_cm, dtype=float).reshape(3)
    centers = np.asarray(centers_cm, dtype=float).reshape(-1, 3)
    radii = np.asarray(radii_cm, dtype=float).reshape(-1) + float(margin_cm)
    if len(radii) != len(centers):
        raise ValueError(f"{len(centers)} centres but {len(radii)} radii")
    for name, pt in (("start", start), ("goal", goal)):
        inside = np.linalg.norm(centers - pt, axis=1) < radii
        if inside.any():
            raise ValueError(f"{name} lies inside sphere {int(np.argmax(inside))} (with margin)")
    straight = float(np.linalg.norm(goal - start))
    line = np.vstack([start, goal])
    if polyline_clearance(line, centers, radii) >= 0.0:
        fine = start + np.linspace(0.0, 1.0, 2 * segments + 1)[:, None] * (goal - start)
        return ShortestPath(
            straight,
            straight,
            {segments: straight, 2 * segments: straight},
            straight,
            straight,
            0.0,
            fine,
            (),
            (straight,),
            0,
        )

    coarse = min(screen_segments, segments)
    guesses = _initial_guesses(start, goal, centers, radii, coarse, n_sides, n_mixed, seed)
    guesses += [_resample(np.asarray(g, dtype=float), coarse) for g in starts]
    screened: list[FloatArray] = []
    for g in guesses:
        pts = _optimise_polyline(g, start, goal, centers, radii)
        if pts is not None:
            screened.append(pts)
    if not screened:
        raise RuntimeError("no feasible polyline found from any start")
    screen_len = np.array([_length(f) for f in screened])
    minima = sorted({round(float(v), 6) for v in screen_len})
    keep = np.flatnonzero(screen_len <= screen_len.min() * (1.0 + SCREEN_KEEP))
    found: list[FloatArray] = []
    for i in keep[np.argsort(screen_len[keep])][:SCREEN_MAX]:
        pts = _optimise_polyline(_resample(screened[i], segments), start, goal, centers, radii)
        if pts is not None:
            found.append(pts)
    if not found:
        raise RuntimeError(f"the {segments}-segment refinement failed")
    lengths = np.array([_length(f) for f in found])
    best = found[int(np.argmin(lengths))]

    fine = _optimise_polyline(_resample(best, 2 * segments), start, goal, centers, radii)
    if fine is None:
        raise RuntimeError(f"the {2 * segments}-segment refinement failed")
    coarse_len, fine_len = float(lengths.min()), _length(fine)
    extrapolated = fine_len - (coarse_len - fine_len) / 3.0
    exact = _exact_path(fine, start, goal, centers, radii)
    if exact is not None:
        value, touched = exact
        accuracy = abs(value - extrapolated)
        exact_cm: float | None = value
    else:
        # no independent check: the extrapolation's own change is the honest error bar
        value, touched, exact_cm = extrapolated, (), None
        accuracy = abs(coarse_len - fine_len) / 3.0
    return ShortestPath(
        length_cm=value,
        straight_cm=straight,
        polyline_cm={segments: coarse_len, 2 * segments: fine_len},
        extrapolated_cm=extrapolated,
        exact_cm=exact_cm,
        accuracy_cm=accuracy,
        vertices_cm=fine,
        touched=touched,
        local_minima_cm=tuple(minima),
        starts=len(guesses),
    )

"""The geometry of the fake robot's collision check: how far a segment passes from a point
(the arm's capsules and the spheres) and how deep something penetrates a cube (a box of any
orientation: a carried or standing object, against the spheres, the table and the capsules).

A box is its centre (N, 3), its axes (N, 3, 3: the edges' directions as columns, in the base
frame) and its half edge. Depths are positive inside, like the arm's own collision depths.
Exact for a sphere and the table plane; for a capsule that comes near, the box's signed distance
is minimised along the capsule's axis, where it is convex, by a golden-section search (error
~1e-9 of the segment's length); one that passes beyond the box's corners gets a bound <= 0
from its distance to the centre, without the search (the pacing thread runs this).
"""

from __future__ import annotations

import math

import numpy as np

TOUCH_CM = 1e-9
"""A depth up to this is touching, not a collision: a carried cube set on the table reads
+-1e-15 cm deep, the rounding of its pose through the tool frame."""

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_SEARCH_STEPS = 44  # 0.618^44: 6e-10 of a segment


def segment_point_distance(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The distance (N,) from segments a-b (N, 3) to the point c."""
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    t = np.where(denom > 0, np.einsum("ij,ij->i", c - a, ab) / np.where(denom > 0, denom, 1), 0)
    closest = a + np.clip(t, 0.0, 1.0)[:, None] * ab
    dist: np.ndarray = np.linalg.norm(closest - c, axis=1)
    return dist


def segments_points_distance(a: np.ndarray, b: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The distances (N, M) from segments a-b (N, 3) to points (M, 3): column j is
    `segment_point_distance(a, b, points[j])`, the same operations element by element (so
    the same bits: a test holds them equal), in one pass instead of one a point."""
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)[:, None]
    ac = points[None, :, :] - a[:, None, :]
    along = np.einsum("nmk,nmk->nm", ac, np.broadcast_to(ab[:, None, :], ac.shape))
    t = np.where(denom > 0, along / np.where(denom > 0, denom, 1), 0)
    closest = a[:, None, :] + np.clip(t, 0.0, 1.0)[:, :, None] * ab[:, None, :]
    dist: np.ndarray = np.linalg.norm(closest - points[None, :, :], axis=2)
    return dist


def signed_distance(local_cm: np.ndarray, half_cm: float) -> np.ndarray:
    """Signed distance of points (..., 3), given in the box's own frame, to its surface."""
    q = np.abs(local_cm) - half_cm
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    out: np.ndarray = outside + inside
    return out


def in_box_frame(points_cm: np.ndarray, centers_cm: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Points (N, 3) in the frames of boxes (N): R^T (p - c)."""
    local: np.ndarray = np.einsum("nij,ni->nj", axes, points_cm - centers_cm)
    return local


def lowest_z(centers_cm: np.ndarray, axes: np.ndarray, half_cm: float) -> np.ndarray:
    """The height (N,) of each box's lowest corner."""
    low: np.ndarray = centers_cm[:, 2] - half_cm * np.abs(axes[:, 2, :]).sum(axis=1)
    return low


def sphere_depth(
    centers_cm: np.ndarray,
    axes: np.ndarray,
    half_cm: float,
    sphere_cm: np.ndarray,
    radius_cm: float,
) -> np.ndarray:
    """How deep one sphere reaches into each box (N,)."""
    local = in_box_frame(np.broadcast_to(sphere_cm, centers_cm.shape), centers_cm, axes)
    depth: np.ndarray = radius_cm - signed_distance(local, half_cm)
    return depth


def capsule_depth(
    a_cm: np.ndarray,
    b_cm: np.ndarray,
    radius_cm: float,
    center_cm: np.ndarray,
    axes: np.ndarray,
    half_cm: float,
) -> np.ndarray:
    """How deep capsules (N: segments a-b of `radius_cm`) reach into one box (exact where the
    capsule comes within the box's corners, else a bound <= 0)."""
    corner_cm = half_cm * math.sqrt(3.0)
    depth = radius_cm + corner_cm - segment_point_distance(a_cm, b_cm, center_cm)
    near = np.flatnonzero(depth > 0)
    if near.size == 0:
        return depth
    n = near.size
    la = in_box_frame(
        a_cm[near], np.broadcast_to(center_cm, (n, 3)), np.broadcast_to(axes, (n, 3, 3))
    )
    lb = in_box_frame(
        b_cm[near], np.broadcast_to(center_cm, (n, 3)), np.broadcast_to(axes, (n, 3, 3))
    )

    def dist(t: np.ndarray) -> np.ndarray:
        return signed_distance(la + t[:, None] * (lb - la), half_cm)

    lo, hi = np.zeros(n), np.ones(n)
    for _ in range(_SEARCH_STEPS):
        m1, m2 = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
        left = dist(m1) < dist(m2)  # the minimum lies in [lo, m2]
        lo, hi = np.where(left, lo, m1), np.where(left, m2, hi)
    nearest = np.minimum(np.minimum(dist((lo + hi) / 2), dist(np.zeros(n))), dist(np.ones(n)))
    depth[near] = radius_cm - nearest
    return depth

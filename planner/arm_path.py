"""The arm along a tool-point path, with exact first derivatives for the optimiser.

With the tool pitch fixed per sample, every link point of the arm is a function of the tool
point P alone (closed-form IK on one elbow branch). Differentiating that closed form gives
d(link point)/dP and d(joint angle)/dP per sample; the curve point is linear in the control
points, so the sampled whole-arm, joint-limit and reach constraints get exact gradients for
the price of one IK batch, instead of one batch per finite-difference step.

Derivation (the arm's vertical plane, coordinates r (radial) and z): the wrist-pitch joint W
is P moved back along the tool, so dW_r = dr, dW_z = dz. The elbow E keeps |E - S| = l1 and
|W - E| = l2, hence a . dE = 0 and c . (dW - dE) = 0 with a = E - S, c = W - E: the elbow
turns about the shoulder by ds = c . dW / (a x c). Out of the plane, a point at radius rho
moves by rho db tangentially, db = v . dP / r.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivers.labvolt5250.model import ArmModel

FloatArray = NDArray[np.float64]
_EPS = 1e-9


@dataclass(frozen=True)
class ArmSamples:
    """Joint angles, link points and their derivatives w.r.t. the tool point, per sample."""

    q: FloatArray  # (N, 4) deg [base, shoulder, elbow, wrist_pitch]
    points: FloatArray  # (N, 4, 3) shoulder joint, elbow, wrist-pitch joint, tool point
    dpoints: FloatArray  # (N, 4, 3, 3) d points[:, k, i] / d P_j
    dq: FloatArray  # (N, 4, 3) deg per cm
    reach: FloatArray  # (N,) cm by which the wrist is inside the annulus of reach
    dreach: FloatArray  # (N, 3)


def arm_samples(
    arm: ArmModel, pts: FloatArray, pitch_deg: FloatArray, elbow_up: bool
) -> ArmSamples:
    """IK of tool points (N, 3) at pitches (N,) on one elbow branch, with derivatives."""
    g = arm.geometry
    q, _ = arm.ik_array(pts, pitch_deg, elbow_up)
    lp = arm.link_points(q)
    n = pts.shape[0]
    x, y = pts[:, 0], pts[:, 1]
    r = np.maximum(np.hypot(x, y), _EPS)
    u = np.stack([x / r, y / r, np.zeros(n)], axis=1)  # radial unit
    v = np.stack([-y / r, x / r, np.zeros(n)], axis=1)  # tangential unit
    ez = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (n, 3))
    db = v / r[:, None]
    s, w = np.radians(q[:, 1]), np.radians(pitch_deg)
    l1, l2, h = g.upper_arm_cm, g.forearm_cm, g.shoulder_height_cm
    w_r = r - g.radial_offset_cm - g.tool_cm * np.cos(w)
    w_z = pts[:, 2] - g.tool_cm * np.sin(w)
    a_r, a_z = l1 * np.cos(s), l1 * np.sin(s)
    c_r, c_z = w_r - a_r, w_z - h - a_z
    cross = a_r * c_z - a_z * c_r
    cross = np.where(np.abs(cross) < _EPS, np.where(cross < 0, -_EPS, _EPS), cross)
    ds = (c_r[:, None] * u + c_z[:, None] * ez) / cross[:, None]  # rad per cm
    de_r, de_z = -a_z[:, None] * ds, a_r[:, None] * ds
    dc_r, dc_z = u - de_r, ez - de_z
    de = (c_r[:, None] * dc_z - c_z[:, None] * dc_r) / (c_r * c_r + c_z * c_z)[:, None]
    dq = np.degrees(np.stack([db, ds, de, np.zeros((n, 3))], axis=1))

    def outer(a: FloatArray, b: FloatArray) -> FloatArray:
        out: FloatArray = a[:, :, None] * b[:, None, :]
        return out

    dpts = np.zeros((n, 4, 3, 3))
    dpts[:, 1] = outer(u, de_r) + outer(v, a_r[:, None] * db) + outer(ez, de_z)
    dpts[:, 2] = outer(u, u) + outer(v, w_r[:, None] * db) + outer(ez, ez)
    dpts[:, 3] = np.eye(3)
    d = np.maximum(np.hypot(w_r, w_z - h), _EPS)
    dd = (w_r[:, None] * u + (w_z - h)[:, None] * ez) / d[:, None]
    outer_slack, inner_slack = l1 + l2 - d, d - abs(l1 - l2)
    use_outer = outer_slack <= inner_slack
    reach = np.where(use_outer, outer_slack, inner_slack)
    dreach = np.where(use_outer[:, None], -dd, dd)
    return ArmSamples(q, lp, dpts, dq, reach, dreach)


def capsule_clearances(
    samples: ArmSamples,
    link_radii: FloatArray,
    centers: FloatArray,
    radii: FloatArray,
    table_z: float,
) -> tuple[FloatArray, FloatArray]:
    """Per sample, the smallest clearance of the three link capsules to each sphere and (last
    column) to the table, (N, K+1), and its gradient w.r.t. the tool point, (N, K+1, 3).

    The gradient is the envelope theorem's: at the nearest point of the nearest link, the
    segment parameter is optimal (or at an end), so only the link ends' motion counts.
    """
    lp, dlp = samples.points, samples.dpoints
    n = lp.shape[0]
    a, b = lp[:, :-1, None, :], lp[:, 1:, None, :]  # (N, 3, 1, 3)
    ab = b - a
    pa = centers[None, None] - a  # (N, 3, K, 3)
    denom = np.maximum(np.sum(ab * ab, axis=-1), _EPS)
    lam = np.clip(np.sum(pa * ab, axis=-1) / denom, 0.0, 1.0)  # (N, 3, K)
    diff = a + lam[..., None] * ab - centers[None, None]
    dist = np.linalg.norm(diff, axis=-1)
    unit = diff / np.maximum(dist, _EPS)[..., None]
    clr = dist - link_radii[None, :, None] - radii[None, None, :]
    best = np.argmin(clr, axis=1)  # (N, K): the nearest link per sphere
    rows = np.arange(n)[:, None]
    cols = np.arange(centers.shape[0])[None, :]
    sphere_clr = clr[rows, best, cols]
    # d dist / dP = (1 - lam) unit . dA + lam unit . dB, for the nearest link only
    lam_b, unit_b = lam[rows, best, cols], unit[rows, best, cols]  # (N, K), (N, K, 3)
    jac = (1.0 - lam_b)[..., None, None] * dlp[rows, best] + lam_b[..., None, None] * dlp[
        rows, best + 1
    ]  # (N, K, 3, 3)
    sphere_grad = (unit_b[..., None, :] @ jac)[..., 0, :]
    # Table: the lowest link end, less that link's radius.
    heights = np.minimum(lp[:, :-1, 2], lp[:, 1:, 2]) - link_radii[None, :] - table_z  # (N, 3)
    lower_end = np.where(lp[:, :-1, 2] <= lp[:, 1:, 2], 0, 1)  # (N, 3)
    link = np.argmin(heights, axis=1)
    end = link + lower_end[np.arange(n), link]
    table_clr = heights[np.arange(n), link]
    table_grad = dlp[np.arange(n), end, 2, :]
    out_clr: FloatArray = np.concatenate([sphere_clr, table_clr[:, None]], axis=1)
    out_grad: FloatArray = np.concatenate([sphere_grad, table_grad[:, None, :]], axis=1)
    return out_clr, out_grad


def limit_slack(arm: ArmModel, samples: ArmSamples) -> tuple[FloatArray, FloatArray]:
    """Signed degrees to the nearest joint limit (absolute and relative) per sample, <0
    outside, and its gradient w.r.t. the tool point, (N, 3)."""
    lim = arm.limits
    q, dq = samples.q, samples.dq
    values = np.stack([q[:, 0], q[:, 1], q[:, 2] - q[:, 1], q[:, 3] - q[:, 2]], axis=1)
    dvalues = np.stack([dq[:, 0], dq[:, 1], dq[:, 2] - dq[:, 1], dq[:, 3] - dq[:, 2]], axis=1)
    ranges = (lim.base_deg, lim.shoulder_deg, lim.elbow_rel_deg, lim.wrist_pitch_rel_deg)
    low = np.array([rg.low for rg in ranges])
    high = np.array([rg.high for rg in ranges])
    slack = np.concatenate([values - low, high - values], axis=1)  # (N, 8)
    dslack = np.concatenate([dvalues, -dvalues], axis=1)
    k = np.argmin(slack, axis=1)
    rows = np.arange(q.shape[0])
    out: FloatArray = slack[rows, k]
    dout: FloatArray = dslack[rows, k]
    return out, dout

"""The arm along a tool-point path, with exact first derivatives for the optimiser.

Every link point of the arm is a function of the tool point P and the tool pitch w alone
(closed-form IK on one elbow branch). Differentiating that closed form gives d(link point)
and d(joint angle) w.r.t. (P, w) per sample; the curve point and the pitch are linear in the
optimiser's variables, so the sampled whole-arm, joint-limit and reach constraints get exact
gradients for the price of one IK batch, instead of one batch per finite-difference step.
Derivatives have a last axis of 4: d/dP_x, d/dP_y, d/dP_z (per cm) and d/dw (per degree).

Derivation (the arm's vertical plane, coordinates r (radial) and z): the wrist-pitch joint W
is P moved back along the tool, so dW_r = dr, dW_z = dz. The elbow E keeps |E - S| = l1 and
|W - E| = l2, hence a . dE = 0 and c . (dW - dE) = 0 with a = E - S, c = W - E: the elbow
turns about the shoulder by ds = c . dW / (a x c). Out of the plane, a point at radius rho
moves by rho db tangentially, db = v . dP / r. A change of pitch dw moves W (P fixed) by
tool (sin w, -cos w) dw in (r, z), which the elbow follows as it follows a radial dP; the
wrist-pitch angle itself changes by dw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from planner.arm import Arm

FloatArray = NDArray[np.float64]
_EPS = 1e-9
# The limited quantities as combinations of [base, shoulder, elbow, wrist_pitch]: base,
# shoulder, elbow - shoulder, wrist_pitch - elbow.
_LIMITED = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, -1.0, 1.0, 0], [0, 0, -1.0, 1.0]])
_ABSOLUTE = np.linalg.inv(_LIMITED)


def limited(q: FloatArray) -> FloatArray:
    """[base, shoulder, elbow, wrist_pitch] (N, 4) -> the limited coordinates (N, 4)."""
    out: FloatArray = q @ _LIMITED.T
    return out


def absolute(u: FloatArray) -> FloatArray:
    """The limited coordinates (N, 4) -> [base, shoulder, elbow, wrist_pitch] (N, 4)."""
    out: FloatArray = u @ _ABSOLUTE.T
    return out


def limit_box_deg(arm: Arm) -> tuple[FloatArray, FloatArray]:
    """The joint limits as a box of the limited coordinates (their margins are linear in the
    angles: at the zero pose they are minus the lower bounds and the upper bounds)."""
    m = arm.limit_margins_deg(np.zeros((1, 4)))[0]
    return -m[:4], m[4:]


@dataclass(frozen=True)
class ArmSamples:
    """Joint angles, link points and their derivatives w.r.t. the tool point, per sample."""

    q: FloatArray  # (N, 4) deg [base, shoulder, elbow, wrist_pitch]
    points: FloatArray  # (N, 4, 3) shoulder joint, elbow, wrist-pitch joint, tool point
    dpoints: FloatArray  # (N, 4, 3, 4) d points[:, k, i] / d (P_j, w)
    dq: FloatArray  # (N, 4, 4) deg per cm (deg per deg for w)
    reach: FloatArray  # (N,) cm by which the wrist is inside the annulus of reach
    dreach: FloatArray  # (N, 4)


def arm_samples(arm: Arm, pts: FloatArray, pitch_deg: FloatArray, elbow_up: bool) -> ArmSamples:
    """IK of tool points (N, 3) at pitches (N,) on one elbow branch, with derivatives."""

    g = arm.geometry
    q, _ = arm.ik_array(pts, pitch_deg, elbow_up)
    lp = arm.link_points(q)
    n = pts.shape[0]
    x, y = pts[:, 0], pts[:, 1]
    r = np.maximum(np.hypot(x, y), _EPS)
    ur, vr = x / r, y / r  # radial unit (ur, vr, 0); tangential (-vr, ur, 0)
    s, w = np.radians(q[:, 1]), np.radians(pitch_deg)
    l1, l2, h = g.upper_arm_cm, g.forearm_cm, g.shoulder_height_cm
    w_r = r - g.radial_offset_cm - g.tool_cm * np.cos(w)
    w_z = pts[:, 2] - g.tool_cm * np.sin(w)
    a_r, a_z = l1 * np.cos(s), l1 * np.sin(s)
    c_r, c_z = w_r - a_r, w_z - h - a_z
    cross = a_r * c_z - a_z * c_r
    cross = np.where(np.abs(cross) < _EPS, np.where(cross < 0, -_EPS, _EPS), cross)
    # Rows: d(base, shoulder, elbow, wrist pitch)/dP in rad per cm, written component-wise
    # (the unit vectors have known zeros: fewer temporaries than outer products).
    dang = np.zeros((n, 4, 3))
    dang[:, 0, 0], dang[:, 0, 1] = -vr / r, ur / r
    k = c_r / cross
    dang[:, 1, 0], dang[:, 1, 1], dang[:, 1, 2] = k * ur, k * vr, c_z / cross
    ds = dang[:, 1]
    de_r, de_z = -a_z[:, None] * ds, a_r[:, None] * ds
    inv = 1.0 / (c_r * c_r + c_z * c_z)
    dc_r = -de_r
    dc_r[:, 0] += ur
    dc_r[:, 1] += vr
    dc_z = -de_z
    dc_z[:, 2] += 1.0
    dang[:, 2] = (c_r[:, None] * dc_z - c_z[:, None] * dc_r) * inv[:, None]
    dq = np.zeros((n, 4, 4))
    dq[:, :, :3] = np.degrees(dang)
    db = dang[:, 0]
    dpts = np.zeros((n, 4, 3, 4))
    # elbow: u de_r + v a_r db + ez de_z; wrist-pitch joint: u u^T + v w_r db + ez ez^T
    adb = a_r[:, None] * db
    dpts[:, 1, 0, :3] = ur[:, None] * de_r - vr[:, None] * adb
    dpts[:, 1, 1, :3] = vr[:, None] * de_r + ur[:, None] * adb
    dpts[:, 1, 2, :3] = de_z
    wdb = w_r[:, None] * db
    dpts[:, 2, 0, :3] = -vr[:, None] * wdb
    dpts[:, 2, 1, :3] = ur[:, None] * wdb
    dpts[:, 2, 0, 0] += ur * ur
    dpts[:, 2, 0, 1] += ur * vr
    dpts[:, 2, 1, 0] += vr * ur
    dpts[:, 2, 1, 1] += vr * vr
    dpts[:, 2, 2, 2] = 1.0
    dpts[:, 3, 0, 0] = dpts[:, 3, 1, 1] = dpts[:, 3, 2, 2] = 1.0
    # Pitch: the wrist joint moves by `shift` (per degree), radially and vertically, which
    # the rest of the arm follows as it would a tool-point move; the tool point stays.
    shift = np.radians(g.tool_cm) * np.stack([np.sin(w) * ur, np.sin(w) * vr, -np.cos(w)], axis=1)
    dq[:, :3, 3] = (dq[:, :3, :3] @ shift[:, :, None])[..., 0]
    dq[:, 3, 3] = 1.0
    dpts[:, 1:3, :, 3] = (dpts[:, 1:3, :, :3] @ shift[:, None, :, None])[..., 0]
    wz = w_z - h
    d = np.maximum(np.hypot(w_r, wz), _EPS)
    outer_slack, inner_slack = l1 + l2 - d, d - abs(l1 - l2)
    use_outer = outer_slack <= inner_slack
    reach = np.where(use_outer, outer_slack, inner_slack)
    sign = np.where(use_outer, -1.0, 1.0) / d
    dreach = np.empty((n, 4))
    dreach[:, 0] = sign * w_r * ur
    dreach[:, 1] = sign * w_r * vr
    dreach[:, 2] = sign * wz
    dreach[:, 3] = np.einsum("nj,nj->n", dreach[:, :3], shift)
    return ArmSamples(q, lp, dpts, dq, reach, dreach)


def capsule_clearances(
    samples: ArmSamples,
    link_radii: FloatArray,
    centers: FloatArray,
    radii: FloatArray,
    table_z: float,
) -> tuple[FloatArray, FloatArray]:
    """Per sample, the smallest clearance of the three link capsules to each sphere and (last
    column) to the table, (N, K+1), and its gradient w.r.t. the tool point and pitch,
    (N, K+1, 4).

    The gradient is the envelope theorem's: at the nearest point of the nearest link, the
    segment parameter is optimal (or at an end), so only the link ends' motion counts.
    """
    lp, dlp = samples.points, samples.dpoints
    n, k, dim = lp.shape[0], centers.shape[0], samples.dpoints.shape[-1]
    a = lp[:, :-1]  # (N, 3, 3)
    ab = lp[:, 1:] - a
    pa = centers[None, None] - a[:, :, None]  # (N, 3, K, 3)
    denom = np.maximum(np.einsum("nlj,nlj->nl", ab, ab), _EPS)
    lam = np.einsum("nlkj,nlj->nlk", pa, ab)
    lam /= denom[..., None]
    np.clip(lam, 0.0, 1.0, out=lam)
    diff = lam[..., None] * ab[:, :, None] - pa
    dist = np.sqrt(np.einsum("nlkj,nlkj->nlk", diff, diff))
    clr = dist - (link_radii[None, :, None] + radii[None, None, :])
    best = np.argmin(clr, axis=1)  # (N, K): the nearest link per sphere
    rows = np.arange(n)[:, None]
    flat = (rows * 3 + best) * k + np.arange(k)
    sphere_clr = clr.reshape(-1)[flat]
    lam_b = lam.reshape(-1)[flat][..., None]
    unit_b = diff.reshape(-1, 3)[flat] / np.maximum(dist.reshape(-1)[flat], _EPS)[..., None]
    # d dist / dP = (1 - lam) unit . dA + lam unit . dB (nearest link's ends A, B): unit . d
    # of all four link points in one batched matmul, then the two ends picked out.
    g = (unit_b @ dlp.transpose(0, 2, 1, 3).reshape(n, 3, 4 * dim)).reshape(-1, dim)
    at_a = (rows * k + np.arange(k)) * 4 + best
    ga = g[at_a]
    sphere_grad = ga + lam_b * (g[at_a + 1] - ga)
    # Table: the lowest link end, less that link's radius.
    z = lp[:, :, 2]
    heights = np.minimum(z[:, :-1], z[:, 1:]) - link_radii[None, :] - table_z
    r1 = np.arange(n)
    tl = np.argmin(heights, axis=1)
    end = tl + (z[r1, tl] > z[r1, tl + 1])
    out_clr = np.empty((n, k + 1))
    out_clr[:, :-1] = sphere_clr
    out_clr[:, -1] = heights[r1, tl]
    out_grad = np.empty((n, k + 1, dim))
    out_grad[:, :-1] = sphere_grad
    out_grad[:, -1] = dlp[r1, end, 2, :]
    return out_clr, out_grad


def limit_slacks(arm: Arm, samples: ArmSamples) -> tuple[FloatArray, FloatArray]:
    """The arm's `limit_margins_deg` of the samples (N, 8) and their gradients w.r.t. the
    tool point and pitch (N, 8, 4)."""
    d = np.einsum("ij,njk->nik", _LIMITED, samples.dq)
    return arm.limit_margins_deg(samples.q), np.concatenate([d, -d], axis=1)

"""Time law along a geometric path: as fast as the joint and tool-speed limits allow.

The path is given densely sampled in its parameter s (joints q(s) and tool point x(s)); the
law is the classic phase-plane one (as in TOPP): u = (ds/dt)^2 is bounded by the speed limits
(the maximum-velocity curve), then a forward pass accelerates from rest as hard as the
acceleration limits allow and a backward pass does the same from the end, each keeping the
minimum. Times follow from dt = 2 ds / (sqrt(u_i) + sqrt(u_i+1)).

The acceleration limit is split conservatively: at most half of it may go to the path's
curvature term q'' u, the other half to the along-path term q' s''. Real joint speed and
acceleration limits of the 5250 are unknown; the defaults (30 deg/s, 60 deg/s^2 per joint)
are ASSUMED and are parameters everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

PAPER_TOOL_SPEED_CM_S = 7.5  # the paper's Table 3 rule: time = length / 7.5 cm/s


@dataclass(frozen=True)
class TimingLimits:
    """Per-joint limits [base, shoulder, elbow, wrist_pitch] (ASSUMED values) and tool cap."""

    joint_speed_deg_s: tuple[float, float, float, float] = (30.0, 30.0, 30.0, 30.0)
    joint_accel_deg_s2: tuple[float, float, float, float] = (60.0, 60.0, 60.0, 60.0)
    tool_speed_cm_s: float = PAPER_TOOL_SPEED_CM_S

    def __post_init__(self) -> None:
        values = (*self.joint_speed_deg_s, *self.joint_accel_deg_s2, self.tool_speed_cm_s)
        if not all(np.isfinite(v) and v > 0 for v in values):
            raise ValueError("timing limits must be finite and positive")

    def scaled(self, speed_scale: float) -> TimingLimits:
        """Speeds times speed_scale, accelerations times its square (same shape, slower)."""
        if not 0 < speed_scale <= 1:
            raise ValueError(f"speed_scale must be in (0, 1], got {speed_scale}")
        k = float(speed_scale)
        return TimingLimits(
            tuple(v * k for v in self.joint_speed_deg_s),  # type: ignore[arg-type]
            tuple(a * k * k for a in self.joint_accel_deg_s2),  # type: ignore[arg-type]
            self.tool_speed_cm_s * k,
        )


def paper_time_s(length_cm: float) -> float:
    return length_cm / PAPER_TOOL_SPEED_CM_S


@dataclass(frozen=True)
class Trajectory:
    """A timed path: samples (t_i, q_i, x_i), linearly interpolated between them."""

    times: FloatArray  # (N,) s, from 0
    joints: FloatArray  # (N, 4) deg [base, shoulder, elbow, wrist_pitch]
    tcp: FloatArray  # (N, 3) cm

    @property
    def duration_s(self) -> float:
        return float(self.times[-1])

    def _interp(self, values: FloatArray, t: float) -> FloatArray:
        tt = float(np.clip(t, 0.0, self.duration_s))
        i = int(np.clip(np.searchsorted(self.times, tt, side="right") - 1, 0, len(self.times) - 2))
        t0, t1 = self.times[i], self.times[i + 1]
        lam = 0.0 if t1 <= t0 else (tt - t0) / (t1 - t0)
        out: FloatArray = (1.0 - lam) * values[i] + lam * values[i + 1]
        return out

    def joints_at(self, t: float) -> FloatArray:
        """Joint setpoint (4,) deg at time t (clamped to [0, duration])."""
        return self._interp(self.joints, t)

    def tcp_at(self, t: float) -> FloatArray:
        return self._interp(self.tcp, t)


def time_parametrize(
    s: ArrayLike, joints: ArrayLike, tcp: ArrayLike, limits: TimingLimits | None = None
) -> Trajectory:
    """Fastest rest-to-rest timing of the sampled path under `limits`."""
    limits = limits or TimingLimits()
    ss = np.asarray(s, dtype=float)
    q = np.asarray(joints, dtype=float)
    x = np.asarray(tcp, dtype=float)
    if ss.ndim != 1 or ss.size < 2 or np.any(np.diff(ss) <= 0):
        raise ValueError("path parameter must be strictly increasing with at least 2 samples")
    vmax = np.asarray(limits.joint_speed_deg_s)
    amax = np.asarray(limits.joint_accel_deg_s2)
    dq = np.gradient(q, ss, axis=0)
    ddq = np.gradient(dq, ss, axis=0)
    dx = np.linalg.norm(np.gradient(x, ss, axis=0), axis=1)
    with np.errstate(divide="ignore"):
        u_speed = np.min((vmax / np.abs(dq)) ** 2, axis=1)
        u_tool = (limits.tool_speed_cm_s / dx) ** 2
        u_curv = np.min(0.5 * amax / np.abs(ddq), axis=1)
    u_max = np.minimum(np.minimum(u_speed, u_tool), u_curv)
    u_max = np.where(np.isfinite(u_max), u_max, 1e12)
    # Half the acceleration budget is left for s'': |q'_j| |s''| <= amax_j / 2.
    with np.errstate(divide="ignore"):
        acc = np.min(0.5 * amax / np.abs(dq), axis=1)
    acc = np.where(np.isfinite(acc), acc, 1e12)
    ds = np.diff(ss)
    n = ss.size
    u = u_max.copy()
    u[0] = 0.0
    for i in range(n - 1):
        u[i + 1] = min(u[i + 1], u[i] + 2.0 * acc[i] * ds[i])
    u[-1] = 0.0
    for i in range(n - 2, -1, -1):
        u[i] = min(u[i], u[i + 1] + 2.0 * acc[i + 1] * ds[i])
    v = np.sqrt(np.maximum(u, 0.0))
    dt = 2.0 * ds / np.maximum(v[:-1] + v[1:], 1e-12)
    times = np.concatenate([[0.0], np.cumsum(dt)])
    return Trajectory(times, q.copy(), x.copy())

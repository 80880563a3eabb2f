"""The time law: rest to rest, never faster than any joint, acceleration or tool-speed limit."""

from __future__ import annotations

import numpy as np
import pytest

from planner.timing import PAPER_TOOL_SPEED_CM_S, TimingLimits, paper_time_s, time_parametrize


def test_paper_time_rule() -> None:
    # The paper's Table 3 times are its lengths / 7.5 cm/s, cut (not rounded) to 3 decimals.
    for length, printed in ((64.5115, 8.601), (63.499, 8.466), (53.109, 7.081), (49.773, 6.636)):
        assert int(paper_time_s(length) * 1000) / 1000 == printed
    assert PAPER_TOOL_SPEED_CM_S == 7.5


def _line(length: float, n: int = 401) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = np.linspace(0, 1, n)
    tcp = np.stack([length * s, np.zeros(n), np.zeros(n)], axis=1)
    joints = np.stack([s * 0.1, np.zeros(n), np.zeros(n), np.zeros(n)], axis=1)  # barely moves
    return s, joints, tcp


def test_tool_speed_cap_with_acceleration_phases() -> None:
    s, q, x = _line(60.0)
    traj = time_parametrize(s, q, x, TimingLimits())
    # cruise at 7.5 cm/s; ramps at half of 60 deg/s^2 on a joint moving 0.1 deg per unit s
    assert traj.duration_s >= 60.0 / 7.5
    assert traj.duration_s < 60.0 / 7.5 + 0.5
    v = np.linalg.norm(np.diff(traj.tcp, axis=0), axis=1) / np.diff(traj.times)
    assert v.max() <= 7.5 * (1 + 1e-6)


def test_joint_limits_rest_to_rest() -> None:
    n = 801
    s = np.linspace(0, 1, n)
    q = np.stack([90 * s, 45 * np.sin(np.pi * s), -30 * s**2, np.zeros(n)], axis=1)
    x = np.stack([s, np.zeros(n), np.zeros(n)], axis=1)  # tool barely moves: joints limit
    lim = TimingLimits(joint_speed_deg_s=(30, 20, 30, 30), joint_accel_deg_s2=(60, 60, 60, 60))
    traj = time_parametrize(s, q, x, lim)
    dt = np.diff(traj.times)
    qd = np.diff(traj.joints, axis=0) / dt[:, None]
    assert np.all(np.abs(qd) <= np.array(lim.joint_speed_deg_s) * 1.01)
    # starts and ends at rest: the first and last steps are slow
    assert np.abs(qd[0]).max() < 3.0 and np.abs(qd[-1]).max() < 3.0
    tm = 0.5 * (traj.times[1:] + traj.times[:-1])
    qdd = np.diff(qd, axis=0) / np.diff(tm)[:, None]
    assert np.abs(qdd).max() <= 60 * 1.05
    # base must travel 90 deg at <= 30 deg/s
    assert traj.duration_s > 3.0
    slow = time_parametrize(s, q, x, lim.scaled(0.5))
    assert slow.duration_s == pytest.approx(2 * traj.duration_s, rel=1e-6)


def test_trajectory_interpolation_and_clamping() -> None:
    s, q, x = _line(10.0, 11)
    traj = time_parametrize(s, q, x)
    assert np.allclose(traj.tcp_at(0.0), x[0])
    assert np.allclose(traj.tcp_at(traj.duration_s + 5), x[-1])
    assert np.allclose(traj.joints_at(-1.0), q[0])
    mid = 0.5 * (traj.times[3] + traj.times[4])
    assert np.allclose(traj.tcp_at(mid), 0.5 * (x[3] + x[4]))


def test_bad_input() -> None:
    with pytest.raises(ValueError):
        time_parametrize([0, 0], np.zeros((2, 4)), np.zeros((2, 3)))
    with pytest.raises(ValueError):
        TimingLimits(tool_speed_cm_s=0.0)
    with pytest.raises(ValueError):
        TimingLimits().scaled(1.5)

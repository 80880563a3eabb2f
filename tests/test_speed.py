"""The speed law: the slowest RUN speed that arrives in time, and how long a RUN takes."""

from __future__ import annotations

import pytest

from drivers.labvolt5250.model import JointPosition
from drivers.labvolt5250.speed import SpeedLaw

LAW = SpeedLaw(max_joint_speed_deg_s=60.0, max_gripper_speed_mm_s=20.0)


def test_speed_moves_the_farthest_axis_within_the_tick() -> None:
    a = JointPosition(0, 90, 0, -90)
    for delta in (0.05, 0.5, 3.0, 5.9):
        b = JointPosition(0, 90 + delta, 0, -90)
        pct = LAW.speed_for(a, b, 0.1)
        assert delta / (pct / 99 * 60.0) <= 0.1 + 1e-12  # arrives in time
        if pct > 1:
            assert delta / ((pct - 1) / 99 * 60.0) > 0.1  # and is the slowest that does
        assert LAW.run_time_s(a, b, pct) <= 0.1 + 1e-12
    assert LAW.speed_for(a, JointPosition(0, 150, 0, -90), 0.1) == 99  # capped
    assert LAW.speed_for(a, a, 0.1) == 1
    assert LAW.speed_for(a, a, 0.1, low=5, high=80) == 5
    g = LAW.speed_for(a, JointPosition(0, 90, 0, -90, gripper_mm=1.0), 0.1)
    assert g == 50  # 1 mm in 0.1 s = 10 mm/s = half of 20 mm/s


def test_run_time_is_paced_by_the_farthest_axis() -> None:
    a = JointPosition(0, 90, 0, -90, wrist_roll=0.0)
    b = JointPosition(6, 90, 0, -90, wrist_roll=-12.0)
    assert LAW.run_time_s(a, b, 99) == pytest.approx(12.0 / 60.0)
    assert LAW.run_time_s(a, b, 33) == pytest.approx(12.0 / 60.0 * 3)


def test_speeds_must_be_positive() -> None:
    with pytest.raises(ValueError, match="positive"):
        SpeedLaw(max_joint_speed_deg_s=0.0)

"""The arm model: kinematics round trips, limits that always hold, calibration."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from drivers.labvolt5250.model import (
    AXES,
    ArmModel,
    JointLimitViolation,
    JointPosition,
    Unreachable,
)
from tests.profiles import fitted

ARM = ArmModel()
angles = st.floats(min_value=-179.0, max_value=179.0, allow_nan=False)


def build_pose(b: float, s: float, er: float, wr: float) -> JointPosition:
    """A pose from its base, shoulder and the relative elbow and wrist angles."""
    e = s + er
    return JointPosition(b, s, e, e + wr)


def _poses_within_limits() -> st.SearchStrategy[JointPosition]:
    lim = ARM.limits
    return st.builds(
        build_pose,
        st.floats(lim.base_deg.low, lim.base_deg.high),
        st.floats(lim.shoulder_deg.low, lim.shoulder_deg.high),
        st.floats(lim.elbow_rel_deg.low, lim.elbow_rel_deg.high),
        st.floats(lim.wrist_pitch_rel_deg.low, lim.wrist_pitch_rel_deg.high),
    )


def test_documented_forward_kinematics() -> None:
    # r = 360.4 cos s + 228.5 cos e + 165.4 cos w + 3 ; z = 384 + ... (mm, docs/protocol.md in cm)
    s, e, w, b = 40.0, -30.0, -90.0, 25.0
    rs, es, ws, bs = (math.radians(v) for v in (s, e, w, b))
    r = 360.4 * math.cos(rs) + 228.5 * math.cos(es) + 165.4 * math.cos(ws) + 3
    z = 384 + 360.4 * math.sin(rs) + 228.5 * math.sin(es) + 165.4 * math.sin(ws)
    expected = np.array([r * math.cos(bs), r * math.sin(bs), z]) / 10.0
    got = ARM.fk(JointPosition(b, s, e, w))
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_home_is_zero_counts_and_within_limits() -> None:
    home = ARM.home()
    assert (home.base, home.shoulder, home.elbow, home.wrist_pitch) == (0.0, 108.0, 0.0, 0.0)
    ARM.check_limits(home)
    assert ARM.to_counts(home) == (0, 0, 0, 0, 0, 0)


@pytest.mark.slow
@fitted(300)
@given(_poses_within_limits())
@example(build_pose(0.0, 0.0, 0.0005, -60.0))  # near full stretch, at the wrist's limit
@example(build_pose(0.0, 81.0, 2.5, 85.0))  # at the wrist's limit, one ulp from beyond it
def test_ik_of_fk_reaches_the_point_and_keeps_limits(pose: JointPosition) -> None:
    p = ARM.fk(pose)
    solutions = ARM.ik(p, pose.wrist_pitch)
    assert solutions, "a pose within the limits must be found again"
    for sol in solutions:
        np.testing.assert_allclose(ARM.fk(sol), p, atol=1e-9)
        ARM.check_limits(sol)  # never outside the limits
        # the same tool direction; over the top its absolute angle may read 360 deg more
        turns = (sol.wrist_pitch - pose.wrist_pitch) / 360.0
        assert turns == pytest.approx(round(turns), abs=1e-9)
    # the same pose is among them (to 1e-5 deg: at full stretch the two branches meet and
    # arccos near 1 loses half the digits)
    assert any(np.allclose(sol.as_array(), pose.as_array(), atol=1e-5) for sol in solutions)


@pytest.mark.slow
@fitted(300)
@given(st.floats(-80, 80), st.floats(-80, 80), st.floats(-20, 110), st.floats(-180, 180))
def test_ik_never_returns_a_pose_outside_the_limits(x: float, y: float, z: float, w: float) -> None:
    try:
        solutions = ARM.ik([x, y, z], w)
    except (Unreachable, JointLimitViolation) as err:
        assert str(err)  # a typed reason a person can read
        return
    for sol in solutions:
        assert ARM.limit_excess_deg(sol.as_array())[0] == 0.0
        np.testing.assert_allclose(ARM.fk(sol), [x, y, z], atol=1e-9)


@pytest.mark.parametrize(
    "pose",
    [JointPosition(0.0, 120.0, 7.0, 0.0), JointPosition(-155.0, -30.0, -155.0, -215.0)],
)
def test_a_pose_exactly_at_its_limits_is_found_within_them(pose: JointPosition) -> None:
    for sol in ARM.ik(ARM.fk(pose), pose.wrist_pitch):
        ARM.check_limits(sol)
        np.testing.assert_allclose(ARM.fk(sol), ARM.fk(pose), atol=1e-9)


def test_out_of_reach_is_typed() -> None:
    with pytest.raises(Unreachable, match="out of the arm's reach"):
        ARM.ik([200.0, 0.0, 30.0], -90.0)


def test_joint_limit_reason_names_the_limit() -> None:
    # The paper's case 1 goal with the tool straight down needs too much wrist bend.
    with pytest.raises(JointLimitViolation, match="wrist_pitch relative to elbow"):
        ARM.ik([54.521, 20.685, 15.028], -90.0)


def test_check_limits_names_the_joint() -> None:
    with pytest.raises(JointLimitViolation, match="base"):
        ARM.check_limits(JointPosition(170.0, 40.0, 0.0, -30.0))
    with pytest.raises(JointLimitViolation, match="elbow relative to shoulder"):
        ARM.check_limits(JointPosition(0.0, 110.0, -30.0, -60.0))
    with pytest.raises(JointLimitViolation, match="gripper_mm"):
        ARM.check_limits(JointPosition(0.0, 40.0, 0.0, -30.0, 0.0, 200.0))
    with pytest.raises(JointLimitViolation, match="not finite"):
        ARM.check_limits(JointPosition(math.nan, 40.0, 0.0, -30.0))


@fitted(100)
@given(_poses_within_limits(), st.floats(-300, 300), st.floats(0, 100))
def test_counts_round_trip_to_within_one_count(
    pose: JointPosition, roll: float, grip: float
) -> None:
    """The nearest count, or the next one inside a limit the nearest is beyond: an axis
    limited on its own is within a count of its value; one limited relative to its parent,
    whose count moved too, within three."""
    full = JointPosition(pose.base, pose.shoulder, pose.elbow, pose.wrist_pitch, roll, grip)
    counts = ARM.to_counts(full)
    back = ARM.from_counts(counts)
    ARM.check_limits(back)
    assert ARM.to_counts(back) == counts
    for name in AXES:
        cal = ARM.calibration.axis(name)
        value = full.gripper_mm if name == "gripper" else getattr(full, name)
        within = 3 if name in ("elbow", "wrist_pitch") else 1
        assert abs(getattr(back, name if name != "gripper" else "gripper_mm") - value) <= (
            within / abs(cal.counts_per_unit) + 1e-12
        )


def _at_every_limit() -> list[JointPosition]:
    """A pose at each end of each of the six axes' limits (the relative ones relative)."""
    lim = ARM.limits
    out = []
    for end in ("low", "high"):
        out += [
            build_pose(getattr(lim.base_deg, end), 40.0, -30.0, -40.0),
            build_pose(0.0, getattr(lim.shoulder_deg, end), -20.0, -40.0),
            build_pose(0.0, 81.0, getattr(lim.elbow_rel_deg, end), -40.0),
            build_pose(0.0, 81.0, 2.5, getattr(lim.wrist_pitch_rel_deg, end)),
            JointPosition(0.0, 40.0, 10.0, -30.0, getattr(lim.wrist_roll_deg, end)),
            JointPosition(0.0, 40.0, 10.0, -30.0, 0.0, getattr(lim.gripper_mm, end)),
        ]
    return out


@pytest.mark.parametrize("pose", _at_every_limit())
def test_a_pose_at_a_limit_becomes_counts_within_it(pose: JointPosition) -> None:
    """The count nearest a limit can be beyond it: the counts made of a pose within its
    limits stand for a pose within them too, at every end of every axis."""
    ARM.check_limits(pose)
    landed = ARM.on_counts(pose)
    ARM.check_limits(landed)
    assert ARM.measured_start(landed) == landed


@given(
    _poses_within_limits(),
    st.floats(ARM.limits.wrist_roll_deg.low, ARM.limits.wrist_roll_deg.high),
    st.floats(ARM.limits.gripper_mm.low, ARM.limits.gripper_mm.high),
)
@example(build_pose(155.0, 120.0, 125.0, 85.0), 360.0, 105.69)
@example(build_pose(-155.0, -30.0, -125.0, -60.0), -360.0, 0.0)
def test_counts_of_a_pose_within_its_limits_are_within_them(
    pose: JointPosition, roll: float, grip: float
) -> None:
    full = JointPosition(pose.base, pose.shoulder, pose.elbow, pose.wrist_pitch, roll, grip)
    ARM.check_limits(ARM.on_counts(full))


def test_a_full_open_lands_on_the_last_count_within_the_limit() -> None:
    """105.69 mm is 114990.72 counts: the nearest, 114991, reads 2.6e-4 mm beyond."""
    opened = JointPosition(0.0, 108.0, 0.0, 0.0, 0.0, ARM.limits.gripper_mm.high)
    assert ARM.to_counts(opened)[0] == 114990
    assert ARM.on_counts(opened).gripper_mm <= ARM.limits.gripper_mm.high


def test_a_pose_beyond_its_limit_keeps_its_nearest_count_for_the_check_to_refuse() -> None:
    beyond = JointPosition(0.0, 108.0, 0.0, 0.0, 0.0, 105.7)
    assert ARM.to_counts(beyond)[0] == round(1088 * 105.7)
    with pytest.raises(JointLimitViolation, match="gripper_mm"):
        ARM.check_limits(ARM.on_counts(beyond))


def test_a_measured_start_is_judged_to_one_count() -> None:
    """A measured pose a count beyond a limit (the arm reads what its counts say) starts a
    motion from the limit itself; two counts beyond is refused, naming the tolerance."""
    one_beyond = ARM.from_counts((114991, 0, 0, 0, 0, 0))
    assert one_beyond.gripper_mm > ARM.limits.gripper_mm.high
    start = ARM.measured_start(one_beyond)
    assert start.gripper_mm == ARM.limits.gripper_mm.high
    ARM.check_limits(start)
    assert ARM.measured_start(ARM.home()) == ARM.home()  # within: unchanged
    with pytest.raises(JointLimitViolation, match=r"more than the 0\.00092 mm one count"):
        ARM.measured_start(ARM.from_counts((114992, 0, 0, 0, 0, 0)))
    # the base: its limit (155 deg = 102266.7 counts) read two counts beyond
    base_hi = ARM.calibration.base.to_counts(155.0) + 1
    with pytest.raises(JointLimitViolation, match="base"):
        ARM.measured_start(ARM.from_counts((0, 0, 0, 0, 0, base_hi)))
    assert ARM.measured_start(ARM.from_counts((0, 0, 0, 0, 0, base_hi - 1))).base == 155.0


def test_a_relative_limit_is_forgiven_a_count_of_each_axis() -> None:
    tol = ARM.measured_tolerances()
    res = {name: ARM.calibration.axis(name).resolution for name in AXES}
    assert tol["elbow relative to shoulder"] == pytest.approx(res["elbow"] + res["shoulder"])
    over = build_pose(0.0, 81.0, 2.5, 85.0 + 0.9 * tol["wrist_pitch relative to elbow"])
    start = ARM.measured_start(over)
    assert start.wrist_pitch - start.elbow <= 85.0
    with pytest.raises(JointLimitViolation, match="wrist_pitch relative to elbow"):
        ARM.measured_start(
            build_pose(0.0, 81.0, 2.5, 85.0 + 1.1 * tol["wrist_pitch relative to elbow"])
        )


def test_documented_count_limits() -> None:
    ranges = dict(zip(AXES, ARM.count_ranges(), strict=True))
    # shoulder -30 .. 120 deg at 659.785 counts/deg from 108 deg; LABVOLT5250 quotes -91058 .. 7928
    assert ranges["shoulder"][0] == pytest.approx(-91058, abs=10)
    assert ranges["shoulder"][1] == pytest.approx(7928, abs=15)
    # 155 deg is 102266.7 counts: the last count inside the limit, not the nearest beyond it
    assert ranges["base"] == (-102266, 102266)
    assert ranges["gripper"][1] <= 115000


def test_calibration_is_a_setting() -> None:
    other = ArmModel.model_validate(
        {"calibration": {"shoulder": {"counts_per_unit": 666.67, "value_at_zero": 105.0}}}
    )
    assert other.from_counts((0, 0, 0, 0, 0, 0)).shoulder == 105.0
    with pytest.raises(ValueError, match="low"):
        ArmModel.model_validate({"limits": {"base_deg": {"low": 10, "high": -10}}})
    with pytest.raises(ValueError, match="Extra inputs"):
        ArmModel.model_validate({"geometry": {"uper_arm_cm": 30}})


def test_link_points_chain_lengths() -> None:
    q = np.array([[10.0, 50.0, -20.0, -90.0], [-100.0, 100.0, 30.0, 60.0]])
    pts = ARM.link_points(q)
    g = ARM.geometry
    np.testing.assert_allclose(np.linalg.norm(pts[:, 1] - pts[:, 0], axis=1), g.upper_arm_cm)
    np.testing.assert_allclose(np.linalg.norm(pts[:, 2] - pts[:, 1], axis=1), g.forearm_cm)
    np.testing.assert_allclose(pts[:, 3], ARM.fk_array(q))
    np.testing.assert_allclose(pts[:, 0], [[0, 0, g.shoulder_height_cm]] * 2)


def test_over_the_top_solution_exists_behind_the_base() -> None:
    # A point behind the base, high up, reachable by leaning the shoulder back past vertical.
    pose = JointPosition(0.0, 115.0, 100.0, 60.0)
    p = ARM.fk(pose)
    sols = ARM.ik(p, 60.0)
    assert any(np.allclose(s.as_array(), pose.as_array(), atol=1e-6) for s in sols)


def test_the_lab_volt_model_is_an_arm_the_planner_can_plan_for() -> None:
    """Checked by mypy (the assignment) and at run time (the margins' one computation)."""
    import numpy as np

    from drivers.labvolt5250.model import ArmModel
    from planner.arm import Arm

    model = ArmModel()
    arm: Arm = model
    home = model.home().as_array()
    q = np.array([home, home + np.array([0.0, 200.0, 0.0, 0.0])])
    margins = arm.limit_margins_deg(q)
    assert margins.shape == (2, 8) and (margins[0] > 0).all()
    assert arm.limit_excess_deg(q)[1] == -margins[1].min() > 0


@pytest.mark.process  # starts a process
def test_the_planner_imports_nothing_of_a_driver() -> None:
    """planner/ plans for its own `Arm` protocol; the dependency points the other way."""
    import pkgutil
    import subprocess
    import sys

    import planner

    names = [f"planner.{m.name}" for m in pkgutil.iter_modules(planner.__path__)]
    names.remove("planner.figure")  # matplotlib, an optional extra
    loaded = "sorted(m for m in sys.modules if m.startswith('drivers'))"
    code = f"import sys; import {', '.join(names)}; print({loaded})"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout

"""The pure controller model: simulated time in, replies out (no pty, no clock)."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import pytest

from drivers.labvolt5250 import protocol as p
from drivers.labvolt5250.assumptions import ControllerAssumptions
from drivers.labvolt5250.model import ArmModel, JointPosition
from fake_robot import contact
from fake_robot.controller import BASE, ELBOW, SHOULDER, Controller, FakeRobotSettings
from fake_robot.faults import Fault, FaultSpecError, parse_faults
from planner.scene import Obstacles, Scene

ARM = ArmModel()
FAST = FakeRobotSettings(hardhome_duration_s=1.0)


def homed(settings: FakeRobotSettings = FAST, **kw: object) -> Controller:
    c = Controller(settings, ARM, **kw)  # type: ignore[arg-type]
    assert c.handle(p.Remote(), 0.0) == [p.Ok()]
    c.handle(p.HardHome(), 0.0)
    assert c.advance(2.0)[-1] == p.End()
    return c


def test_commands_before_remote_are_refused() -> None:
    c = Controller(FAST, ARM)
    for cmd in (p.GetPos(), p.Status(), p.HardHome(), p.Run(50, (0,) * 6), p.Stop()):
        assert c.handle(cmd, 0.0) == [p.Err()]
    assert c.handle(p.Remote(), 0.0) == [p.Ok()]
    assert c.handle(p.GetPos(), 0.0) == [p.Position((0,) * 6, (0, 0))]


def test_unknown_and_malformed_lines_get_err() -> None:
    c = homed()
    assert c.handle(p.UnknownCommand("FLY"), 3.0) == [p.Err()]
    assert c.handle(p.ProtocolError("bad", b"RUN 1"), 3.0) == [p.Err()]


def test_hardhome_steps_then_end_and_zeroes_counts() -> None:
    power_on = (0, 100, 2000, -3000, -5000, 7000)
    c = Controller(FakeRobotSettings(hardhome_duration_s=2.0, power_on_counts=power_on), ARM)
    c.handle(p.Remote(), 0.0)
    assert c.counts == (0,) * 6  # encoders read zero wherever the arm stood at power-on
    out = c.handle(p.HardHome(), 0.0)
    out += c.advance(0.9)
    assert not c.homed
    out += c.advance(2.5)
    steps = [r for r in out if isinstance(r, p.Step)]
    assert steps == [p.Step(str(i)) for i in range(1, FAST.controller.hardhome_steps + 1)]
    assert out[-1] == p.End() and p.End() not in out[:-1]
    assert c.homed
    # after homing the arm is at the true zero: counts relative to it, not to power-on
    assert c.counts[1:] == (0, 0, 0, 0, 0)


def test_run_arrives_together_linear_in_counts() -> None:
    c = homed()
    target = (0, 0, -5000, 4000, -20000, 30000)
    assert c.handle(p.Run(50, target), 10.0) == []
    vmax = [abs(ARM.calibration.axis(n).counts_per_unit) * 60 * 50 / 99 for n in ("base",)]
    duration = 30000 / vmax[0]  # the base has the longest way in units of its speed
    c.advance(10.0 + duration / 2)
    half = np.array(c.counts)
    assert np.allclose(half, np.array(target) / 2, atol=2)  # every axis half way at once
    assert c.advance(10.0 + duration * 0.99) == []
    assert c.advance(10.0 + duration * 1.01) == [p.End()]
    assert c.counts == target


def test_next_event_is_when_advance_next_says_something() -> None:
    """What the paced server sleeps until: nothing between now and it, the line at it."""
    c = homed()
    assert c.next_event_s() == math.inf  # at rest: nothing until a command
    c.handle(p.Run(50, (0, 0, -5000, 4000, -20000, 30000)), 10.0)
    due = c.next_event_s()
    assert 10.0 < due < math.inf
    assert c.advance(10.0 + (due - 10.0) * 0.5) == []
    assert c.next_event_s() == due  # advancing part of the way does not move it
    assert c.advance(math.nextafter(due, 0.0)) == []
    assert c.advance(due) == [p.End()]
    assert c.next_event_s() == math.inf
    assert c.handle(p.HardHome(), 20.0) == [p.Step("1")]  # the first step at once
    steps = FAST.controller.hardhome_steps
    assert c.next_event_s() == pytest.approx(20.0 + FAST.hardhome_duration_s / steps)


def test_speed_scales_duration() -> None:
    ends = []
    for speed in (25, 99):
        c = homed()
        c.handle(p.Run(speed, (0, 0, 0, 0, 0, 20000)), 5.0)
        t = 5.0
        while c.advance(t) != [p.End()]:
            t += 0.01
        ends.append(t - 5.0)
    assert ends[0] == pytest.approx(ends[1] * 99 / 25, rel=0.03)


def test_run_during_move_replaces_target_and_only_last_ends() -> None:
    c = homed()
    c.handle(p.Run(50, (0, 0, 0, 0, 0, 30000)), 5.0)
    c.advance(5.5)
    assert c.handle(p.Run(50, (0, 0, 0, 0, 0, -1000)), 5.5) == []
    replies = c.advance(30.0)
    assert replies == [p.End()]
    assert c.counts[BASE] == -1000


def test_run_during_move_queue_setting_ends_each() -> None:
    queue = ControllerAssumptions(run_during_move="queue")
    c = homed(FakeRobotSettings(controller=queue, hardhome_duration_s=1.0))
    c.handle(p.Run(99, (0, 0, 0, 0, 0, 3000)), 5.0)
    c.handle(p.Run(99, (0, 0, 0, 0, 0, 0)), 5.01)
    assert c.advance(30.0) == [p.End(), p.End()]
    assert c.counts[BASE] == 0


def test_run_before_home_follows_setting() -> None:
    c = Controller(FAST, ARM)
    c.handle(p.Remote(), 0.0)
    c.handle(p.Run(99, (0, 0, 0, 0, 0, 1000)), 0.0)
    assert c.advance(5.0) == [p.End()]
    strict = Controller(
        FakeRobotSettings(controller=ControllerAssumptions(run_before_home="refuse")), ARM
    )
    strict.handle(p.Remote(), 0.0)
    assert strict.handle(p.Run(99, (0, 0, 0, 0, 0, 1000)), 0.0) == [p.Err()]


def test_run_beyond_switch_stops_there_with_limit() -> None:
    c = homed()
    _lo, hi = ARM.count_ranges()[BASE]
    c.handle(p.Run(99, (0, 0, 0, 0, 0, hi + 50000)), 5.0)
    out = c.advance(60.0)
    assert out == [p.LimitReply()]
    over = 2.0 * ARM.calibration.base.counts_per_unit
    assert c.counts[BASE] == pytest.approx(hi + over, abs=1)
    assert c.limit_mask() & (1 << BASE)
    # the switch stays closed; moving off it is allowed and ends normally
    c.handle(p.Run(99, (0, 0, 0, 0, 0, 0)), 60.0)
    assert c.advance(120.0) == [p.End()]
    assert not c.limit_mask() & (1 << BASE)


def test_jog_runs_to_switch_and_gripper_close() -> None:
    c = homed()
    assert c.handle(p.Move(99, SHOULDER, -1), 5.0) == [p.Ok()]
    assert c.advance(100.0) == [p.LimitReply()]
    lo, _ = ARM.count_ranges()[SHOULDER]
    assert c.counts[SHOULDER] < lo
    c.handle(p.Run(99, (50000, 0, 0, 0, 0, 0)), 100.0)
    c.advance(200.0)
    assert c.handle(p.Move(60, 0, -1), 200.0) == [p.Ok()]
    assert c.advance(300.0) == [p.GripClosed()]
    assert c.counts[0] == 0


def test_gripper_closing_on_object() -> None:
    c = homed(FakeRobotSettings(hardhome_duration_s=1.0, grip_object_mm=20.0))
    c.handle(p.Run(99, (60000, 0, 0, 0, 0, 0)), 5.0)
    c.advance(100.0)
    c.handle(p.Move(60, 0, -1), 100.0)
    assert c.advance(200.0) == [p.GripObject(), p.GripClosed()]
    assert c.counts[0] == pytest.approx(20.0 * 1088, abs=1)


def test_stop_halts_without_end() -> None:
    c = homed()
    c.handle(p.Run(10, (0, 0, 0, 0, 0, 30000)), 5.0)
    c.advance(6.0)
    at_stop = c.counts
    assert c.handle(p.Stop(), 6.0) == [p.Ok()]
    assert c.advance(100.0) == []
    assert c.counts == at_stop and 0 < at_stop[BASE] < 30000


def test_estop_latch() -> None:
    refusals: tuple[tuple[Literal["estop", "err"], p.Reply], ...] = (
        ("estop", p.EstopReply()),
        ("err", p.Err()),
    )
    for refusal, expected in refusals:
        assumed = ControllerAssumptions(estop_refusal=refusal)
        c = homed(FakeRobotSettings(controller=assumed, hardhome_duration_s=1.0))
        c.handle(p.Run(10, (0, 0, 0, 0, 0, 30000)), 5.0)
        assert c.press_estop(6.0) == [p.EstopReply()]
        frozen = c.counts
        assert c.advance(50.0) == []
        assert c.counts == frozen
        assert c.handle(p.Run(10, (0,) * 6), 50.0) == [expected]
        assert c.handle(p.Move(10, BASE, 1), 50.0) == [expected]
        assert c.handle(p.GetPos(), 50.0) == [p.Position(frozen, (0, 0))]
        assert c.handle(p.ClearEstop(), 50.0) == [p.Ok()]
        c.handle(p.Run(99, (0,) * 6), 50.0)
        assert c.advance(100.0) == [p.End()]


def test_free_refuses_motion_until_torque() -> None:
    c = homed()
    assert c.handle(p.Free(), 5.0) == [p.Ok()]
    assert c.handle(p.Run(50, (0, 0, 0, 0, 0, 100)), 5.0) == [p.Err()]
    assert c.handle(p.Torque(), 5.0) == [p.Ok()]
    c.handle(p.Run(50, (0, 0, 0, 0, 0, 100)), 5.0)
    assert c.advance(10.0) == [p.End()]


def test_shutdown_ends_remote_session() -> None:
    c = homed()
    assert c.handle(p.Shutdown(), 5.0) == [p.Ok()]
    assert c.handle(p.GetPos(), 5.0) == [p.Err()]


def test_status_mask_and_counts() -> None:
    c = homed()
    c.handle(p.Run(99, (0, 2000, 0, 0, 0, 1000)), 5.0)
    c.advance(50.0)
    (status,) = c.handle(p.Status(), 50.0)
    assert isinstance(status, p.StatusReport)
    assert len(status.tokens) == 23 and status.tokens[0] == "?"
    assert status.counts == c.counts
    assert not status.switch_closed(1)  # roll away from its centre switch
    c.handle(p.Run(99, (0, 0, 0, 0, 0, 1000)), 50.0)
    c.advance(100.0)
    (status,) = c.handle(p.Status(), 100.0)
    assert isinstance(status, p.StatusReport) and status.switch_closed(1)


def test_tripped_limit_stops_motion() -> None:
    c = homed()
    c.handle(p.Run(10, (0, 0, 0, 0, 0, 30000)), 5.0)
    assert c.trip_limit(ELBOW, 6.0) == [p.LimitReply()]
    assert c.advance(100.0) == []
    assert c.limit_mask() & (1 << ELBOW)


def test_stuck_axis_never_arrives_until_released() -> None:
    c = homed()
    c.set_stuck(BASE, True, 5.0)
    c.handle(p.Run(99, (0, 0, 0, 0, -3000, 20000)), 5.0)
    assert c.advance(60.0) == []  # following error builds: no >END
    assert c.counts[BASE] == 0 and c.counts[SHOULDER] == -3000
    c.set_stuck(BASE, False, 60.0)
    assert c.advance(120.0) == [p.End()]
    assert c.counts[BASE] == 20000


def test_collision_ground_truth_with_obstacle_and_table() -> None:
    start = JointPosition(base=0, shoulder=90, elbow=0, wrist_pitch=-90)
    goal = JointPosition(base=90, shoulder=90, elbow=0, wrist_pitch=-90)
    # an obstacle on the tool's way at base = 45 deg
    mid = ARM.fk(JointPosition(base=45, shoulder=90, elbow=0, wrist_pitch=-90))
    obstacle = Obstacles(mid, np.array([3.0]))
    scene = Scene(start_cm=ARM.fk(start), goal_cm=ARM.fk(goal), obstacles=obstacle)
    c = homed(scene=scene)
    c.handle(p.Run(99, ARM.to_counts(start)), 5.0)
    c.advance(20.0)
    assert c.collisions == []
    c.handle(p.Run(99, ARM.to_counts(goal)), 20.0)
    c.advance(40.0)
    hits = c.collisions
    assert hits and {h.obstacle for h in hits} == {0}
    assert all(h.depth_cm > 0 for h in hits)
    assert max(h.depth_cm for h in hits) == pytest.approx(3.0 + ARM.radii.gripper_cm, abs=0.2)
    assert 20.0 < hits[0].t < hits[-1].t < 40.0
    # now push the tool through the table plane
    low = JointPosition(base=90, shoulder=-10, elbow=-60, wrist_pitch=-90)
    assert ARM.fk(low)[2] < 0
    c.handle(p.Run(99, ARM.to_counts(low)), 40.0)
    c.advance(80.0)
    table = [h for h in c.collisions if h.obstacle is None]
    assert table and table[-1].as_dict()["obstacle"] == "table"


def test_time_never_runs_backwards() -> None:
    c = homed()
    c.handle(p.Run(50, (0, 0, 0, 0, 0, 10000)), 5.0)
    c.advance(6.0)
    before = c.counts
    assert c.advance(1.0) == [] and c.counts == before and c.now == 6.0
    assert math.isfinite(c.now)


def test_fault_spec_grammar() -> None:
    faults = parse_faults("drop@5s:2s, garbage@2s:20,silence@3s:1.5s,stuck@1:base,estop@500ms")
    assert [f.kind for f in faults] == ["estop", "stuck", "garbage", "silence", "drop"]
    assert faults[0].at == 0.5 and faults[1].axis == BASE and faults[1].duration == math.inf
    assert faults[2].count == 20 and faults[3].duration == 1.5 and faults[4].duration == 2.0
    assert parse_faults("delay@1s:200ms:3s")[0].delay == 0.2
    assert parse_faults("limit:elbow")[0].axis == ELBOW
    assert parse_faults("unplug")[0].duration == 2.0 and parse_faults("unplug:0")[0].duration > 9
    assert parse_faults("dropreply:2:>end")[0] == Fault("dropreply", count=2, text=">END")
    for bad in ("fly@1s", "silence@1s", "stuck:knee", "garbage@x", "estop:1", "garbage:0"):
        with pytest.raises(FaultSpecError):
            parse_faults(bad)


def test_all_spheres_at_once_give_the_same_bits_as_one_at_a_time() -> None:
    """The collision check's batched distance is the per-point one, bit for bit, so the
    record's collisions did not change when it was batched (degenerate segments too)."""
    rng = np.random.default_rng(7)
    for trial in range(300):
        n, m = int(rng.integers(1, 30)), int(rng.integers(0, 6))
        scale = 10 ** rng.uniform(-2, 2)
        a = rng.normal(size=(n, 3)) * scale * 10
        b = a + rng.normal(size=(n, 3)) * scale
        if trial % 5 == 0:
            b[: n // 2] = a[: n // 2]
        points = rng.normal(size=(m, 3)) * scale * 10
        one_by_one = [contact.segment_point_distance(a, b, c) for c in points]
        want = np.column_stack(one_by_one) if m else np.zeros((n, 0))
        assert np.array_equal(contact.segments_points_distance(a, b, points), want)

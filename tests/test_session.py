"""The controller session in memory, against the emulated controller, in simulated time.

h11's test_connection.py is the model: the session (drivers/labvolt5250/session.py) and
the fake robot's pure controller (fake_robot/controller.py) joined by a simulated 9600-baud
line (tests/fixtures_session.py) that carries every byte through the real protocol module.
Nothing here waits for a clock, so the fault cases run exactly, the slow ones (a minute of
homing) in microseconds, and the racy ones (a line at the very deadline) on the dot.
"""

from __future__ import annotations

import ast
import contextlib
import math
import subprocess
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given
from hypothesis import strategies as st

from drivers.labvolt5250 import errors, events
from drivers.labvolt5250 import protocol as p
from drivers.labvolt5250.model import JointPosition
from drivers.labvolt5250.session import (
    Completed,
    DriverSettings,
    Failed,
    RequestId,
    Session,
    Write,
)
from fake_robot.controller import FakeRobotSettings
from tests.fixtures_fake_robot import FAST_AXES, FAST_CONTROLLER, FAST_DRIVER, POSE, close_to
from tests.fixtures_session import Script, SimLine
from tests.profiles import fitted

FAR = JointPosition(-150.0, 100.0, -10.0, -60.0)  # a long move from home
WIDE = JointPosition(-150.0, 115.0, -5.0, -60.0, -300.0, 100.0)  # 6-digit counts: a long line


def homed_line(
    controller: FakeRobotSettings = FAST_CONTROLLER,
    settings: DriverSettings = FAST_DRIVER,
    faults: str = "",
) -> SimLine:
    """A line to a homed controller, with the fake robot's `faults` injected from then on."""
    sim = SimLine(controller=controller, settings=settings)
    sim.home()
    sim.inject(faults)
    return sim


def scripted(**update: object) -> SimLine:
    """A line whose far end only says what the test writes (`reply`); no homing needed."""
    return SimLine(
        peer=Script(), settings=FAST_DRIVER.model_copy(update={"require_home": False, **update})
    )


def runs_on_wire(sim: SimLine, since: int = 0) -> list[p.Command]:
    """Motion commands that reached the controller after its `since`-th line."""
    return [c for _, c in sim.received[since:] if isinstance(c, p.Run | p.Move | p.HardHome)]


# ---------------------------------------------------------------- the whole session


@pytest.mark.parametrize("ending", [b"\r", b"\r\n"])
def test_whole_session_remote_to_shutdown(ending: bytes) -> None:
    sim = SimLine(line_ending=ending)
    s = sim.session
    sim.do(p.Remote())
    assert s.remote_ok
    sim.call(lambda now: s.hardhome(now))
    steps = FAST_CONTROLLER.controller.hardhome_steps
    assert sim.progress == [str(i) for i in range(1, steps + 1)]
    assert len(sim.seen(events.HomingStep)) == steps
    assert s.homed and sim.controller.homed

    home = sim.read_position()
    assert home.counts == (0, 0, 0, 0, 0, 0)
    assert close_to(home.joints, s.arm.home())

    sim.run(POSE, 99)
    got = sim.read_position()
    assert close_to(got.joints, POSE, tol=0.01)
    assert got.counts == sim.controller.counts == s.arm.to_counts(POSE)

    grip = sim.call(lambda now: s.gripper_close(None, now))
    assert grip == events.GripResult(on_object=False)
    sim.run(replace(sim.read_position().joints, gripper_mm=30.0), s.settings.gripper_speed)
    assert abs(sim.read_position().joints.gripper_mm - 30.0) < 0.01

    # streaming: RUN + GET POS per tick; the >END of the last RUN is an event, not a reply
    for k in range(1, 6):
        target = JointPosition(20.0 + k, 100.0, -10.0, -60.0, 5.0, 30.0)
        reading = sim.wait(sim.stream(target, 60), 0.5)
        assert isinstance(reading, events.PositionReading)
        sim.run_for(0.1)  # the loop's period
    sim.run_until(sim.now + 2.0, lambda: bool(sim.seen(events.MoveDone)))
    assert sim.seen(events.MoveDone) and not s.moving
    assert abs(sim.read_position().joints.base - 25.0) < 0.01

    sim.call(lambda now: s.jog(5, 1, 10, now))
    sim.call(s.stop)
    status = sim.do(p.Status())
    assert isinstance(status, p.StatusReport) and status.counts == sim.controller.counts
    sim.do(p.Free())
    sim.do(p.Torque())
    sim.do(p.Shutdown())
    assert not s.remote_ok and not sim.controller.remote
    # every line the session wrote ended as asked, and the controller understood every one
    assert sim.sent.count(ending) == len(sim.received)
    assert not any(isinstance(c, p.UnknownCommand | p.ProtocolError) for _, c in sim.received)
    assert not sim.seen(events.Stray) and not sim.seen(events.BadLine)


def test_command_before_remote_is_controller_error() -> None:
    sim = SimLine()
    with pytest.raises(errors.ControllerError, match="GET POS"):
        sim.read_position()
    sim.do(p.Remote())
    assert sim.read_position().counts == (0, 0, 0, 0, 0, 0)


def test_a_tick_takes_its_wire_time_both_ways() -> None:
    sim = homed_line()
    t0, before = sim.now, len(sim.sent)
    request = sim.stream(WIDE, 99)
    tick_bytes = len(sim.sent) - before
    reading = sim.wait(request, 1.0)
    assert isinstance(reading, events.PositionReading)
    reply_bytes = len(p.encode_reply(p.Position(reading.counts, reading.extra)))
    assert tick_bytes >= 50
    # the P line is complete at its CR, once the tick's last byte is in and the P is out
    wire_s = (tick_bytes + reply_bytes - 1) * sim.byte_s
    assert reading.t - t0 == pytest.approx(wire_s, abs=1e-9)
    assert reading.t - t0 >= 0.050


# ---------------------------------------------------------------- safety: nothing reaches the wire


@pytest.mark.parametrize(
    "pose",
    [
        JointPosition(170.0, 90.0, 0.0, -60.0),  # base beyond 155
        JointPosition(0.0, 130.0, 0.0, -60.0),  # shoulder beyond 120
        JointPosition(0.0, 90.0, -50.0, -60.0),  # elbow 140 below the upper arm
        JointPosition(0.0, 90.0, 0.0, 90.0),  # wrist 90 above the forearm
        JointPosition(0.0, 90.0, 0.0, -60.0, gripper_mm=200.0),
        JointPosition(float("nan"), 90.0, 0.0, -60.0),
    ],
)
def test_out_of_limit_setpoints_never_reach_the_wire(pose: JointPosition) -> None:
    sim = homed_line()
    s, sent = sim.session, bytes(sim.sent)
    with pytest.raises(errors.SetpointRejected):
        sim.run(pose, 50)
    with pytest.raises(errors.SetpointRejected):
        sim.stream(pose, 50)
    # the session itself refuses unchecked joint targets behind valid counts too
    with pytest.raises(errors.SetpointRejected):
        s.stream(pose, 50, sim.now, timeout_s=None)
    sim.run_for(0.1)
    assert bytes(sim.sent) == sent and not s.moving


def test_raw_counts_are_checked_too() -> None:
    sim = homed_line()
    s, sent = sim.session, bytes(sim.sent)
    _lo, hi = s.arm.count_ranges()[5]
    with pytest.raises(errors.SetpointRejected, match="base"):
        s.check_counts((0, 0, 0, 0, 0, hi + 1))
    # each count in its own range, but the elbow breaks its limit relative to the shoulder
    sh_lo = s.arm.count_ranges()[4][0]
    el_hi = s.arm.to_counts(JointPosition(0.0, -30.0, 100.0, 100.0))[3]
    with pytest.raises(errors.SetpointRejected, match="relative"):
        s.check_counts((0, 0, 0, el_hi, sh_lo, 0))
    with pytest.raises(errors.SetpointRejected):
        s.check_counts((0, 0, 0, 0, 0))
    with pytest.raises(errors.Rejected, match="speed"):
        sim.run(POSE, 100)
    with pytest.raises(errors.Rejected):
        sim.call(lambda now: s.jog(6, 1, 50, now))
    with pytest.raises(errors.Rejected, match="jam"):
        sim.call(lambda now: s.jog(0, 1, 50, now))
    sim.run_for(0.1)
    assert bytes(sim.sent) == sent


def test_absolute_moves_need_homing() -> None:
    sim = SimLine()
    sim.do(p.Remote())
    sent = bytes(sim.sent)
    with pytest.raises(errors.NotHomed):
        sim.run(POSE, 50)
    with pytest.raises(errors.NotHomed):
        sim.stream(POSE, 50)
    assert bytes(sim.sent) == sent


# ---------------------------------------------------------------- link loss


def test_link_drop_is_link_down_and_the_session_recovers() -> None:
    sim = homed_line(faults="drop:0.5s")
    sim.run_for(0.01)
    assert sim.seen(events.LinkLost) and not sim.session.remote_ok
    t0 = sim.now
    with pytest.raises(errors.LinkDown):
        sim.read_position()
    assert sim.now == t0  # refused at once, not after its timeout
    sim.run_until(sim.now + 1.0, lambda: bool(sim.seen(events.LinkUp)))
    assert sim.seen(events.LinkUp)
    sim.do(p.Remote())
    assert sim.read_position().counts == sim.controller.counts
    assert sim.session.homed  # "if_counts_match": the session keeps it, the daemon proves it


def test_link_drop_fails_the_pending_request_at_once() -> None:
    sim = homed_line(faults="silence:2s")
    t0 = sim.now
    request = sim.stream(None, 50, timeout=1.5)
    sim.inject("drop@0.2s:0.3s")
    with pytest.raises(errors.LinkDown, match="link lost"):
        sim.wait(request)
    assert sim.now == pytest.approx(t0 + 0.2)


def test_homing_is_forgotten_with_the_link_if_so_configured() -> None:
    lost = FAST_AXES.model_copy(update={"homing_after_link_loss": "lost"})
    sim = homed_line(settings=FAST_DRIVER.model_copy(update={"controller": lost}))
    sim.unplug()
    assert not sim.session.homed


def test_a_write_to_a_dead_link_registers_nothing() -> None:
    sim = homed_line()
    sim.link_up = False  # the port died before its LinkLost arrived
    with pytest.raises(errors.LinkDown):
        sim.read_position()
    assert sim.session.next_deadline() == math.inf


# ---------------------------------------------------------------- garbage, silence, lost replies


def test_garbage_is_protocol_violation_then_recovers() -> None:
    sim = homed_line(faults="silence:0.4s")
    request = sim.stream(None, 50, timeout=1.0)  # lost in the silence
    sim.inject("garbage:20")
    with pytest.raises(errors.ProtocolViolation):
        sim.wait(request)
    assert sim.seen(events.BadLine)
    with pytest.raises(errors.Busy):  # a tick never waits for the quiet line
        sim.stream(None, 50)
    sim.run_for(0.4)
    assert sim.read_position().counts == sim.controller.counts


def test_silence_is_timeout_within_the_budget_then_recovers() -> None:
    sim = homed_line(faults="silence:0.6s")
    t0 = sim.now
    with pytest.raises(errors.Timeout):
        sim.wait(sim.stream(None, 50), 0.1)  # a tick's budget
    assert sim.now - t0 == pytest.approx(0.1)
    sim.run_for(0.6)
    assert sim.read_position().counts == sim.controller.counts


def test_slightly_delayed_reply_still_arrives() -> None:
    sim = homed_line(faults="delay:0.15s:1s")
    t0 = sim.now
    assert sim.read_position().counts == sim.controller.counts
    assert sim.now - t0 >= 0.15


def test_late_reply_is_never_taken_for_a_later_one() -> None:
    sim = homed_line()
    sim.read_position()
    sim.run(POSE, 99)
    sim.inject("delay:0.5s:0.45s")  # replies sent in the next 0.45 s arrive 0.5 s late
    with pytest.raises(errors.Timeout):
        sim.read_position()  # 0.3 s timeout: its P (at POSE) comes 0.2 s after
    before = sim.session.last_reading
    target = JointPosition(0.0, 100.0, -10.0, -60.0, 5.0)
    sim.run(target, 99)  # waits for quiet first, so the late P is discarded
    (late,) = [e.reply for e in sim.seen(events.Stray) if isinstance(e.reply, p.Position)]
    assert late.counts == sim.session.arm.to_counts(POSE)
    assert sim.session.last_reading is before  # a stray P is not even the last reading
    assert close_to(sim.read_position().joints, target)


def test_dropped_reply_is_timeout_then_recovers() -> None:
    sim = homed_line(faults="dropreply")
    with pytest.raises(errors.Timeout):
        sim.read_position()
    for _ in range(3):
        assert sim.read_position().counts == sim.controller.counts


def test_a_lost_reply_shifts_answers_forward_never_back() -> None:
    sim = homed_line(faults="dropreply")
    first = sim.ask(p.GetPos())
    sim.run_for(0.001)
    t_second = sim.now
    second = sim.ask(p.GetPos())
    status = sim.ask(p.Status())
    # the first P was lost: the second's (fresher) answers the first, the status its own
    reading = sim.wait(first, 0.3)
    assert isinstance(reading, events.PositionReading) and reading.t > t_second
    assert isinstance(sim.wait(status), p.StatusReport)
    with pytest.raises(errors.Timeout, match="GET POS: no reply"):
        sim.wait(second)
    assert sim.session.resyncing


def test_a_reply_at_the_deadline_is_late_and_one_byte_before_is_in_time() -> None:
    for early, completes in ((0.0, False), (1e-9, True)):
        sim = scripted()
        request = sim.ask(p.GetPos())
        deadline = sim.session.next_deadline()
        # the P line's CR (its end) lands exactly at (or just before) the deadline
        sim.reply(b"P 1 2 3 4 5 6 0 0\r\n", last_at=deadline - early + sim.byte_s)
        sim.run_until(deadline + 0.01)
        assert isinstance(sim.outcomes[request], Completed) is completes
        assert bool(sim.seen(events.Stray)) is not completes


# ---------------------------------------------------------------- resync


def test_resync_waits_for_a_quiet_line_while_noise_keeps_arriving() -> None:
    sim = scripted()
    quiet = sim.session.settings.resync_quiet_s
    sim.reply(b"\xff\xfe\r\n")  # garbage: the line is desynchronised
    sim.run_for(0.01)
    assert sim.session.resyncing
    for k in range(10):  # noise without a line ending every 50 ms: never quiet for 0.1 s
        sim.at(0.05 * k, lambda: sim.reply(b"\x80"))
    request = sim.ask(p.GetPos())
    last_noise = 0.01 + 0.05 * 9 + sim.byte_s
    assert sim.now >= last_noise + quiet
    assert sim.now < last_noise + quiet + 0.02  # and not much later
    assert sim.sent == b"GET POS\r" and request is not None


def test_resync_gives_up_when_the_line_never_goes_quiet() -> None:
    sim = scripted()
    sim.reply(b"\xff\r\n")
    for k in range(100):
        sim.at(0.03 * k, lambda: sim.reply(b"\x80"))
    sim.run_for(0.01)
    with pytest.raises(errors.ProtocolViolation, match="quiet"):
        sim.do(p.GetPos())
    assert not sim.received  # nothing was sent into the noise


def test_a_line_received_counts_as_noise_for_the_quiet_window() -> None:
    s = Session(settings=FAST_DRIVER)  # no line: the session alone, fed by hand
    s.receive(p.ProtocolError("noise", b"\xff"), 0.0)
    s.receive(p.Ok(), 0.05)  # discarded, and the line was not quiet then
    with pytest.raises(errors.Busy):
        s.request(p.GetPos(), 0.05 + 0.9 * FAST_DRIVER.resync_quiet_s)
    assert s.request(p.GetPos(), 0.05 + FAST_DRIVER.resync_quiet_s).request is not None


def test_stop_goes_out_raw_while_resyncing() -> None:
    sim = homed_line()
    sim.reply(b"\xff\r\n")
    sim.run_for(0.01)
    assert sim.open(sim.session.stop) is None  # no >OK can be matched now
    sim.run_for(0.05)
    assert isinstance(sim.received[-1][1], p.Stop)
    assert any(isinstance(e.reply, p.Ok) for e in sim.seen(events.Stray))


# ---------------------------------------------------------------- following error


def test_stuck_axis_is_following_error_in_a_waited_run() -> None:
    sim = homed_line()
    sim.read_position()
    sim.inject("stuck:base")
    t0 = sim.now
    with pytest.raises(errors.FollowingError) as info:
        sim.run(POSE, 99)
    assert info.value.axis == "base"
    assert info.value.error == pytest.approx(20.0, abs=0.1)
    assert "did not end in time" in str(info.value)
    expected = sim.session.speed_law.run_time_s(sim.session.arm.home(), POSE, 99)
    t = sim.session.settings.timeouts
    assert sim.now - t0 == pytest.approx(expected * t.run_slack + t.run_margin_s, abs=0.05)
    assert isinstance(sim.received[-1][1], p.GetPos)  # the session asked where the arm was


def test_a_late_run_that_arrived_is_timeout_not_following_error() -> None:
    sim = homed_line()
    sim.read_position()
    sim.inject("dropreply")  # its >END is lost: the arm is there, the RUN never says so
    with pytest.raises(errors.Timeout, match="RUN"):
        sim.run(POSE, 99)
    assert close_to(sim.read_position().joints, POSE)


def test_a_run_still_moving_at_its_deadline_is_following_error() -> None:
    sim = homed_line()
    sim.read_position()
    with pytest.raises(errors.FollowingError, match="did not end in time"):
        sim.run(POSE, 99, timeout=0.05)  # far too short: the GET POS finds it on its way
    sim.run_until(sim.now + 1.0, lambda: bool(sim.seen(events.MoveDone)))  # and it does arrive
    assert close_to(sim.read_position().joints, POSE)


def test_stuck_axis_is_following_error_while_streaming() -> None:
    sim = homed_line(faults="stuck:shoulder")
    err: errors.FollowingError | None = None
    for k in range(20):
        target = JointPosition(0.0, 108.0 - 2.0 * k, 0.0, 0.0)
        try:
            sim.wait(sim.stream(target, 99), 0.5)
        except errors.FollowingError as exc:
            err = exc
            break
        sim.run_for(0.02)
    assert err is not None and err.axis == "shoulder"
    assert err.error > FAST_DRIVER.following_error_deg  # type: ignore[operator]
    assert err.reading.counts[4] == 0  # the shoulder never left home


def test_hardhome_forgets_the_previous_setpoint() -> None:
    sim = homed_line()
    sim.wait(sim.stream(POSE, 99), 0.5)
    sim.run_until(sim.now + 2.0, lambda: bool(sim.seen(events.MoveDone)))
    sim.call(lambda now: sim.session.hardhome(now))
    # the arm is back at home, 20 degrees from the last setpoint: no following error
    reading = sim.wait(sim.stream(None, 50), 0.5)
    assert isinstance(reading, events.PositionReading) and reading.counts == (0,) * 6


def test_setpoints_lost_in_a_silence_are_forgotten_no_false_following_error() -> None:
    """The daemon gives a silent controller up for lost (the link stays open): the RUNs it
    streamed meanwhile never arrived, so the next reading must not be judged against them
    (the fault campaign found the next motion faulting `following error`)."""
    sim = homed_line()
    sim.inject("silence:0.5s")
    for k in range(3):  # three ticks into the silence: lost, 8 degrees of shoulder
        with contextlib.suppress(errors.Timeout, errors.Busy):
            sim.wait(sim.stream(JointPosition(0.0, 108.0 - 2.0 * (k + 1), 0.0, 0.0), 99), 0.1)
    sim.session.forget_motion()
    sim.run_for(0.7)
    assert not sim.session.moving
    reading = sim.wait(sim.stream(None, 50), 0.5)  # the arm never left home: no error
    assert isinstance(reading, events.PositionReading) and reading.counts == (0,) * 6


# ---------------------------------------------------------------- e-stop and limits


def test_estop_during_move_fails_it_and_latches() -> None:
    sim = homed_line()
    s = sim.session
    sim.inject("estop@0.1s")
    t0 = sim.now
    with pytest.raises(errors.EstopActive):
        sim.run(FAR, 10)  # a long, slow move
    assert sim.now - t0 == pytest.approx(0.1 + len(b">ESTOP\r\n") * sim.byte_s, abs=0.003)
    assert sim.seen(events.EstopPressed) and s.estop_latched and not s.moving
    since = len(sim.received)
    with pytest.raises(errors.EstopActive):
        sim.run(POSE, 50)
    with pytest.raises(errors.EstopActive):
        sim.stream(POSE, 50)
    with pytest.raises(errors.EstopActive):
        sim.call(lambda now: s.jog(5, 1, 50, now))
    with pytest.raises(errors.EstopActive):
        sim.call(lambda now: s.hardhome(now))
    assert len(sim.received) == since
    here = sim.read_position()  # reading is still allowed
    sim.do(p.ClearEstop())
    assert not s.estop_latched
    sim.run(here.joints, 50)
    sim.run(POSE, 99)
    assert close_to(sim.read_position().joints, POSE)


def test_estop_while_idle_is_an_event_and_fails_the_next_tick() -> None:
    sim = homed_line(faults="estop")
    sim.run_for(0.02)
    assert sim.seen(events.EstopPressed) and sim.session.estop_latched
    with pytest.raises(errors.EstopActive):
        sim.stream(POSE, 50)
    reading = sim.wait(sim.stream(None, 50), 0.5)
    assert isinstance(reading, events.PositionReading)  # reading is fine


@pytest.mark.parametrize(
    ("fault", "error"),
    [("estop@0.01s", errors.EstopActive), ("limit@0.01s:base", errors.LimitTripped)],
)
def test_estop_or_limit_between_tick_and_reply_fails_the_tick(
    fault: str, error: type[errors.DriverError]
) -> None:
    # at 9600 baud the tick's ~55 bytes take ~57 ms to arrive: the line comes meanwhile
    sim = homed_line()
    request = sim.stream(WIDE, 50)
    sim.inject(fault)
    with pytest.raises(error):
        sim.wait(request, 1.0)
    assert sim.session.estop_latched == (error is errors.EstopActive)
    assert any(isinstance(c, p.GetPos) for _, c in sim.received[-2:])  # its P did come


def test_software_estop_wins_against_motion_and_repeats_stop_sparingly() -> None:
    sim = homed_line()
    s = sim.session
    sim.run(FAR, 10, wait=False)
    assert s.latch_estop(sim.now)
    sim.call(s.stop)
    since = len(sim.received)
    for build in (
        lambda now: s.run(s.arm.to_counts(POSE), POSE, 50, now),
        lambda now: s.stream(POSE, 50, now, timeout_s=None),
        lambda now: s.jog(5, 1, 50, now),
        lambda now: s.gripper_close(None, now),
        lambda now: s.hardhome(now),
    ):
        with pytest.raises(errors.EstopActive):
            sim.open(build)
    assert runs_on_wire(sim, since) == []
    assert not s.latch_estop(sim.now)  # again within stop_repeat_s: no second STOP
    sim.run_for(s.settings.stop_repeat_s)
    assert s.latch_estop(sim.now)


def test_software_estop_during_a_reset_is_not_cleared_by_its_ok() -> None:
    sim = homed_line()
    s = sim.session
    s.latch_estop(sim.now)
    reset = sim.ask(p.ClearEstop())
    s.latch_estop(sim.now + 0.001)  # pressed again while SET ESTOP 0 is on its way
    sim.wait(reset)
    assert s.estop_latched
    sim.do(p.ClearEstop())
    assert not s.estop_latched


def test_err_to_set_estop_0_keeps_the_latch() -> None:
    sim = SimLine(peer=Script())
    s = sim.session
    s.latch_estop(0.0)
    reset = sim.ask(p.ClearEstop())
    sim.run_for(0.02)
    sim.reply(b">ERR\r\n")  # the button is still pressed
    with pytest.raises(errors.ControllerError, match="SET ESTOP 0 refused"):
        sim.wait(reset)
    assert s.estop_latched and not s.resyncing


def test_tripped_limit_during_move() -> None:
    sim = homed_line()
    sim.inject("limit@0.1s:base")
    with pytest.raises(errors.LimitTripped, match=">LIMIT"):
        sim.run(FAR, 10)
    assert sim.seen(events.LimitHit) and not sim.session.moving


def test_jog_to_switch_reports_limit_event() -> None:
    sim = homed_line()
    sim.call(lambda now: sim.session.jog(5, 1, 99, now))  # towards the +155 switch, 200 deg/s
    sim.run_until(sim.now + 3.0, lambda: bool(sim.seen(events.LimitHit)))
    assert sim.seen(events.LimitHit)
    assert sim.read_position().joints.base > 155.0


# ---------------------------------------------------------------- homing


def slow_homing(duration_s: float) -> SimLine:
    """The default driver settings (a minute for HARDHOME) and a controller this slow; time
    goes in 50 ms steps while it homes."""
    homing = FakeRobotSettings(hardhome_duration_s=duration_s)
    return SimLine(controller=homing, settings=DriverSettings(), step_s=0.05)


def homing_for(elapsed_s: float) -> tuple[SimLine, RequestId]:
    """A 30-second HARDHOME (the request) that has run `elapsed_s`."""
    sim = slow_homing(30.0)
    sim.do(p.Remote())
    home = sim.ask_for(lambda now: sim.session.hardhome(now))
    sim.run_for(elapsed_s)
    return sim, home


def test_hardhome_refused_while_a_run_is_moving() -> None:
    sim = homed_line()
    s = sim.session
    sim.run(FAR, 10, wait=False)
    assert s.moving
    with pytest.raises(errors.Busy):
        sim.call(lambda now: s.hardhome(now))
    sim.call(s.stop)
    sim.call(lambda now: s.hardhome(now))
    assert sim.read_position().counts == (0, 0, 0, 0, 0, 0)


def test_hardhome_times_out_after_a_minute() -> None:
    sim = slow_homing(600.0)
    sim.do(p.Remote())
    t0 = sim.now
    with pytest.raises(errors.Timeout, match="HARDHOME"):
        sim.call(lambda now: sim.session.hardhome(now))
    assert sim.now - t0 == pytest.approx(DriverSettings().timeouts.hardhome_s, abs=0.01)
    assert not sim.session.homed and sim.progress  # it did step, it never ended


def test_stop_ends_hardhome_at_once_unhomed() -> None:
    sim, home = homing_for(6.0)
    s = sim.session
    assert sim.progress and home not in sim.outcomes
    sim.call(s.stop)
    with pytest.raises(errors.HomingAborted):
        sim.result(home)
    assert sim.now < 6.1 and not s.homed
    sim.run_for(40.0)  # the controller never ends it either
    assert not [e for e in sim.seen(events.Stray) if isinstance(e.reply, p.End)]


def test_software_estop_ends_hardhome_at_once() -> None:
    sim, home = homing_for(2.0)
    s = sim.session
    assert s.latch_estop(sim.now)
    sim.call(s.stop)
    with pytest.raises(errors.HomingAborted):
        sim.result(home)


# ---------------------------------------------------------------- gripper


def test_gripper_close_on_an_object() -> None:
    sim = homed_line(controller=FAST_CONTROLLER.model_copy(update={"grip_object_mm": 20.0}))
    s = sim.session
    sim.run(replace(sim.read_position().joints, gripper_mm=60.0), 99)
    assert sim.call(lambda now: s.gripper_close(None, now)) == events.GripResult(on_object=True)


# ---------------------------------------------------------------- matching rules, scripted line


def test_end_of_a_streamed_run_is_not_taken_for_hardhome() -> None:
    sim = scripted()
    home = sim.ask_for(lambda now: sim.session.hardhome(now))
    sim.run_for(0.02)
    assert isinstance(sim.received[-1][1], p.HardHome)
    sim.reply(b">END\r\n")  # a late >END of an earlier RUN: no >STEP yet, so not homing's
    sim.run_for(0.1)
    assert home not in sim.outcomes
    assert any(isinstance(e.reply, p.End) for e in sim.seen(events.Stray))
    sim.reply(b">STEP 1\r\n>END\r\n")
    assert sim.wait(home, 1.0) is None
    assert sim.session.homed and sim.progress == ["1"]


def test_every_run_ends_when_runs_do_not_replace() -> None:
    sim = scripted(controller=FAST_AXES.model_copy(update={"run_during_move": "queue"}))
    sim.run(POSE, 50, wait=False)
    sim.run(POSE, 50, wait=False)
    sim.reply(b">END\r\n")
    sim.run_for(0.1)
    assert sim.session.moving and not sim.seen(events.MoveDone)
    sim.reply(b">END\r\n")
    sim.run_for(0.1)
    assert sim.seen(events.MoveDone) and not sim.session.moving


def test_the_first_run_ends_the_move_when_runs_while_moving_are_refused() -> None:
    sim = scripted(controller=FAST_AXES.model_copy(update={"run_during_move": "refuse"}))
    sim.run(POSE, 50, wait=False)
    sim.run(POSE, 50, wait=False)  # answered >ERR by such a controller: it owes no >END
    sim.reply(b">END\r\n")
    sim.run_for(0.1)
    assert sim.seen(events.MoveDone) and not sim.session.moving


def test_end_of_the_last_run_ends_a_waited_one_when_runs_replace() -> None:
    sim = scripted()
    waited = sim.ask_for(
        lambda now: sim.session.run(sim.session.arm.to_counts(POSE), POSE, 50, now, timeout_s=5)
    )
    sim.run(POSE, 60, wait=False)  # replaces the target: only its >END comes
    sim.reply(b">END\r\n")
    assert sim.wait(waited, 1.0) is None
    assert sim.seen(events.MoveDone)


def test_err_after_a_streamed_run_fails_the_tick_and_resyncs() -> None:
    sim = scripted()
    request = sim.stream(POSE, 50)
    sim.run_for(0.07)
    sim.reply(b">ERR\r\nP 1 2 3 4 5 6 0 0\r\n")  # the RUN refused, then the GET POS answer
    with pytest.raises(errors.ControllerError):
        sim.wait(request, 1.0)
    with pytest.raises(errors.Busy):  # a tick never waits for the line to go quiet
        sim.stream(None, 50)
    sim.run_for(0.15)
    reading = sim.ask(p.GetPos())
    sim.run_for(0.01)
    assert isinstance(sim.received[-1][1], p.GetPos)
    sim.reply(b"P 7 7 7 7 7 7 0 0\r\n")
    got = sim.wait(reading, 1.0)
    assert isinstance(got, events.PositionReading) and got.counts == (7,) * 6
    # the late P: discarded
    assert any(isinstance(e.reply, p.Position) for e in sim.seen(events.Stray))


def test_err_answering_nothing_is_a_refused_event() -> None:
    sim = scripted()
    sim.reply(b">ERR busy\r\n")
    sim.run_for(0.02)
    assert sim.seen(events.UnmatchedErr) == [events.UnmatchedErr("busy")]


def test_err_goes_to_a_just_sent_run_before_a_later_prompt_request() -> None:
    sim = scripted()
    run = sim.ask_for(
        lambda now: sim.session.run(sim.session.arm.to_counts(POSE), POSE, 50, now, timeout_s=5)
    )
    pos = sim.ask(p.GetPos())  # on the wire right after
    sim.run_for(0.05)
    sim.reply(b">ERR\r\nP 1 1 1 1 1 1 0 0\r\n")
    with pytest.raises(errors.ControllerError, match="RUN"):
        sim.wait(run)
    got = sim.wait(pos, 1.0)
    assert isinstance(got, events.PositionReading) and got.counts == (1,) * 6


def test_mangled_position_line_is_never_a_position() -> None:
    sim = scripted()
    request = sim.ask(p.GetPos())
    sim.run_for(0.01)
    sim.reply(b"P 1 2 3 4 5\r\n")  # a P line with fields lost on the wire
    with pytest.raises(errors.ProtocolViolation):
        sim.wait(request, 1.0)
    assert sim.session.last_reading is None


def test_an_ok_while_resyncing_never_acks_a_gripper_close() -> None:
    sim = scripted()
    grip = sim.ask_for(lambda now: sim.session.gripper_close(None, now))
    sim.reply(b"\xff\r\n>OK\r\n")  # noise, then an >OK that may be anybody's
    sim.run_for(0.02)
    assert any(isinstance(e.reply, p.Ok) for e in sim.seen(events.Stray))
    sim.reply(b">ERR\r\n")  # so the close was refused after all: it must fail
    with pytest.raises(errors.ControllerError, match="gripper close"):
        sim.wait(grip, 1.0)


def test_grip_waits_past_its_ok_for_grip_closed() -> None:
    sim = scripted()
    grip = sim.ask_for(lambda now: sim.session.gripper_close(None, now))
    ack = sim.ask(p.Torque())
    sim.reply(b">OK\r\n>OK\r\n")
    sim.run_for(0.05)
    assert ack is not None and sim.wait(ack) is None and grip not in sim.outcomes
    sim.reply(b">GRIP_OBJECT\r\n>GRIP_CLOSED\r\n")
    assert sim.wait(grip, 1.0) == events.GripResult(on_object=True)
    sim.reply(b">GRIP_CLOSED\r\n")
    sim.run_for(0.05)
    assert any(isinstance(e.reply, p.GripClosed) for e in sim.seen(events.Stray))


# ---------------------------------------------------------------- bytes at every boundary


STATUS_LINE = p.encode_reply(p.StatusReport(5, (1, 2, 3, 4, 5, 6)))
STREAM = b">OK\r\nP 1 -2 3 4 5 6 0 0\r\n" + STATUS_LINE


def fresh() -> tuple[Session, list[RequestId]]:
    s = Session(settings=FAST_DRIVER.model_copy(update={"require_home": False}))
    ids = [s.request(cmd, 0.0).request for cmd in (p.Torque(), p.GetPos(), p.Status())]
    return s, [i for i in ids if i is not None]


def feed(s: Session, parser: p.ReplyParser, data: bytes, t: float) -> None:
    for event in parser.feed(data):
        s.receive(event, t)


def outcomes(s: Session) -> list[tuple[RequestId, object]]:
    out: list[tuple[RequestId, object]] = []
    for o in s.take_outputs():
        match o:
            case Completed(request=rid, value=value):
                out.append((rid, value))
            case Failed(request=rid, error=error):
                out.append((rid, type(error)))
    return out


def test_replies_split_at_every_byte_boundary() -> None:
    whole, _ = fresh()
    feed(whole, p.ReplyParser(), STREAM, 0.01)
    expected = outcomes(whole)
    assert [type(v) for _, v in expected] == [type(None), events.PositionReading, p.StatusReport]
    splits = [[STREAM[:cut], STREAM[cut:]] for cut in range(1, len(STREAM))]
    splits.append([bytes([b]) for b in STREAM])  # at every boundary at once
    for pieces in splits:
        s, _ = fresh()
        parser = p.ReplyParser()
        for piece in pieces:
            feed(s, parser, piece, 0.01)
        assert outcomes(s) == expected, pieces


REPLY_LINES = st.sampled_from(
    [
        b">OK\r\n",
        b">END\r\n",
        b">STEP 2\r\n",
        b">ERR\r\n",
        b">ESTOP\r\n",
        b">LIMIT\r\n",
        b">GRIP_CLOSED\r\n",
        b">GRIP_OBJECT\r\n",
        b"P 1 2 3 4 5 6 0 0\r\n",
        b"P 1 2 3\r\n",
        STATUS_LINE,
        b"\r\n",
    ]
)
NOISE = st.one_of(REPLY_LINES, st.binary(max_size=12))
REQUESTS: list[tuple[Callable[[Session, float], Write], type]] = [
    (lambda s, now: s.request(p.Torque(), now), type(None)),
    (lambda s, now: s.request(p.GetPos(), now), events.PositionReading),
    (lambda s, now: s.request(p.Status(), now), p.StatusReport),
    (lambda s, now: s.hardhome(now), type(None)),
    (lambda s, now: s.gripper_close(None, now), events.GripResult),
]
"""A request of each kind of reply, and the kind of value it may complete with."""


@pytest.mark.slow
@fitted(300, suppress_health_check=[HealthCheck.too_slow])
@given(
    order=st.lists(st.sampled_from(range(len(REQUESTS))), min_size=1, max_size=6),
    chunks=st.lists(NOISE, max_size=20),
    gaps=st.lists(st.floats(0.0, 0.4), min_size=20, max_size=20),
)
def test_arbitrary_bytes_never_complete_the_wrong_request(
    order: list[int], chunks: list[bytes], gaps: list[float]
) -> None:
    """Whatever arrives, in whatever pieces and at whatever times: nothing raises, every
    request is decided at most once, and only with the kind of value its command asks for."""
    s = Session(settings=FAST_DRIVER.model_copy(update={"require_home": False}))
    kinds: dict[RequestId, type] = {}
    now = 0.0
    for i in order:
        build, kind = REQUESTS[i]
        write = build(s, now)
        assert write.request is not None
        kinds[write.request] = kind
    parser = p.ReplyParser()
    decided: dict[RequestId, object] = {}
    for chunk, gap in zip(chunks, gaps, strict=False):
        now += gap
        s.heard(now)
        for event in parser.feed(chunk):
            s.receive(event, now)
        for o in s.take_outputs():
            match o:
                case Completed(request=rid, value=value):
                    assert rid not in decided
                    decided[rid] = value
                    assert isinstance(value, kinds[rid]), (rid, value)
                case Failed(request=rid):
                    assert rid not in decided
                    decided[rid] = o
    s.expire(now + 100.0)  # in the end every request is decided
    for o in s.take_outputs():
        if isinstance(o, Completed | Failed):
            assert o.request not in decided
            decided[o.request] = o
    assert set(decided) == set(kinds)


class Echo:
    """A peer that answers the k-th GET POS with `P k k k k k k 0 0` after its own delay
    (None: never) and all else with `>OK`, in order as a controller does: a reading names
    the request it answers."""

    def __init__(self, delays: list[float | None]) -> None:
        self._delays = delays
        self._k = 0
        self._due: list[tuple[float, p.Reply]] = []

    @property
    def moving(self) -> bool:
        return bool(self._due)

    def handle(self, cmd: object, now: float) -> list[p.Reply]:
        if not isinstance(cmd, p.GetPos):
            return [p.Ok()]
        self._k += 1
        delay = self._delays[(self._k - 1) % len(self._delays)]
        if delay is not None:
            after = self._due[-1][0] if self._due else now
            self._due.append((max(now + delay, after), p.Position((self._k,) * 6)))
        return []

    def advance(self, now: float) -> list[p.Reply]:
        out = [r for t, r in self._due if t <= now]
        self._due = [(t, r) for t, r in self._due if t > now]
        return out


@pytest.mark.slow
@fitted(150, suppress_health_check=[HealthCheck.too_slow])
@given(
    delays=st.lists(st.one_of(st.none(), st.floats(0.0, 0.35)), min_size=1, max_size=8),
    pauses=st.lists(st.floats(0.0, 0.3), min_size=10, max_size=10),
)
def test_a_late_reply_is_never_a_later_requests_answer(
    delays: list[float | None], pauses: list[float]
) -> None:
    """Replies in time, lost, or late by up to the quiet window (position_s 0.3 s + 0.1 s):
    every reading that completes a GET POS is its own answer (the k-th gets counts k)."""
    sim = SimLine(
        peer=Echo(delays), settings=FAST_DRIVER.model_copy(update={"require_home": False})
    )
    sent: dict[RequestId, int] = {}
    for pause in pauses:
        sim.run_for(pause)
        rid = sim.ask(p.GetPos())
        sent[rid] = len(sent) + 1
        with contextlib.suppress(errors.Timeout):
            sim.wait(rid)
    sim.run_for(2.0)
    assert len(sim.outcomes) == len(sent)
    for rid, outcome in sim.outcomes.items():
        if isinstance(outcome, Completed):
            assert isinstance(outcome.value, events.PositionReading)
            assert outcome.value.counts == (sent[rid],) * 6


@pytest.mark.process  # starts a process
@pytest.mark.parametrize("module", ["session", "events", "errors"])
def test_the_session_is_pure_code(module: str) -> None:
    """No clock, thread, lock, queue, port or print: time is a parameter (h11's rule)."""
    path = Path(__file__).resolve().parents[1] / "drivers" / "labvolt5250" / f"{module}.py"
    tree = ast.parse(path.read_text())
    imported = {
        alias.name.split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.Import)
        for alias in node.names
    } | {
        node.module.split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom) and node.module
    }
    assert not imported & {"time", "threading", "queue", "serial", "select", "socket", "os"}
    assert not imported & {"asyncio", "concurrent", "multiprocessing", "subprocess", "io"}
    calls = {n.func.id for n in ast.walk(tree) if isinstance(n, ast.Call) and hasattr(n.func, "id")}
    assert "print" not in calls and "open" not in calls
    probe = f"import sys, drivers.labvolt5250.{module}; print('serial' in sys.modules)"
    root = path.parents[2]
    linked = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=root
    )
    assert linked.stdout.strip() == "False"  # not even pyserial behind an import

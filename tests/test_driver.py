"""The driver against the fake robot over a real pty with pyserial: sessions, timing, faults."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Literal

import pytest

from drivers.labvolt5250.driver import (
    Busy,
    ControllerError,
    Driver,
    EstopActive,
    EstopPressed,
    FollowingError,
    LimitHit,
    LimitTripped,
    LinkDown,
    MoveDone,
    NotHomed,
    PositionReading,
    ProtocolViolation,
    Rejected,
    SetpointRejected,
    Stray,
    Timeout,
)
from drivers.labvolt5250.link import LinkLost, LinkSettings, LinkUp
from drivers.labvolt5250.model import JointPosition
from drivers.labvolt5250.protocol import Position
from fake_robot.server import FakeRobotServer
from tests.fixtures_fake_robot import (
    FAST_DRIVER,
    PtyPeer,
    drain_events,
    fake_robot_driver,
    wait_event,
)

POSE = JointPosition(base=20.0, shoulder=100.0, elbow=-10.0, wrist_pitch=-60.0, wrist_roll=5.0)


@pytest.fixture
def session(tmp_path: Path) -> Iterator[tuple[FakeRobotServer, Driver]]:
    """A homed driver on a fake robot at baud 0."""
    with fake_robot_driver(tmp_path) as (server, driver):
        driver.remote()
        driver.hardhome()
        yield server, driver


def close_to(a: JointPosition, b: JointPosition, tol: float = 0.01) -> bool:
    return all(abs(getattr(a, n) - getattr(b, n)) <= tol for n in a.__dataclass_fields__)


def wire_lines(server: FakeRobotServer) -> int:
    return int(server.state()["lines_rx"])


# ---------------------------------------------------------------- whole session


@pytest.mark.parametrize("ending", ["CR", "CRLF"])
def test_whole_session(tmp_path: Path, ending: Literal["CR", "CRLF"]) -> None:
    with fake_robot_driver(tmp_path, line_ending=ending) as (server, drv):
        drv.remote()
        steps: list[str] = []
        drv.hardhome(progress=steps.append)
        assert steps == list(server.controller.settings.hardhome_steps)
        assert drv.homed and server.state()["homed"]

        home = drv.read_position()
        assert home.counts == (0, 0, 0, 0, 0, 0)
        assert close_to(home.joints, drv.arm.home())

        drv.run(POSE, 99)
        got = drv.read_position()
        assert close_to(got.joints, POSE, tol=0.01)
        assert got.counts == tuple(server.state()["counts"])
        assert got.counts == drv.arm.to_counts(POSE)

        assert drv.gripper_close().on_object is False
        drv.gripper_open(30.0)
        assert abs(drv.read_position().joints.gripper_mm - 30.0) < 0.01

        # streaming: RUN + GET POS per tick; the >END of the last RUN is an event, not a reply
        drain_events(drv)
        for k in range(1, 6):
            target = JointPosition(20.0 + k, 100.0, -10.0, -60.0, 5.0, 30.0)
            reading = drv.stream(target, 60).result(0.5)
            assert isinstance(reading.counts, tuple)
        wait_event(drv, lambda e: isinstance(e, MoveDone))
        assert abs(drv.read_position().joints.base - 25.0) < 0.01
        assert not drv.moving

        drv.jog(5, 1, 10)
        drv.stop()
        status = drv.read_status()
        assert status.counts == tuple(server.state()["counts"])
        drv.free()
        drv.torque()
        drv.shutdown()


def test_command_before_remote_is_controller_error(tmp_path: Path) -> None:
    with fake_robot_driver(tmp_path) as (_server, drv):
        with pytest.raises(ControllerError, match="GET POS"):
            drv.read_position()
        drv.remote()
        assert drv.read_position().counts == (0, 0, 0, 0, 0, 0)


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
def test_out_of_limit_setpoints_never_reach_the_wire(
    session: tuple[FakeRobotServer, Driver], pose: JointPosition
) -> None:
    server, drv = session
    before = wire_lines(server)
    with pytest.raises(SetpointRejected):
        drv.run(pose, 50)
    with pytest.raises(SetpointRejected):
        drv.stream(pose, 50)
    time.sleep(0.05)
    assert wire_lines(server) == before


def test_raw_counts_are_checked_too(session: tuple[FakeRobotServer, Driver]) -> None:
    server, drv = session
    before = wire_lines(server)
    _lo, hi = drv.arm.count_ranges()[5]
    with pytest.raises(SetpointRejected, match="base"):
        drv.run_counts((0, 0, 0, 0, 0, hi + 1), 50)
    # each count in its own range, but the elbow breaks its limit relative to the shoulder
    sh_lo = drv.arm.count_ranges()[4][0]
    el_hi = drv.arm.to_counts(JointPosition(0.0, -30.0, 100.0, 100.0))[3]
    with pytest.raises(SetpointRejected, match="relative"):
        drv.run_counts((0, 0, 0, el_hi, sh_lo, 0), 50)
    with pytest.raises(Rejected, match="speed"):
        drv.run(POSE, 100)
    with pytest.raises(Rejected):
        drv.jog(6, 1, 50)
    with pytest.raises(Rejected, match="jam"):
        drv.jog(0, 1, 50)
    time.sleep(0.05)
    assert wire_lines(server) == before


def test_absolute_moves_need_homing(tmp_path: Path) -> None:
    with fake_robot_driver(tmp_path) as (server, drv):
        drv.remote()
        before = wire_lines(server)
        with pytest.raises(NotHomed):
            drv.run(POSE, 50)
        with pytest.raises(NotHomed):
            drv.stream(POSE, 50)
        assert wire_lines(server) == before


# ---------------------------------------------------------------- timing at 9600 baud


def test_lines_take_their_wire_time_at_9600_baud(tmp_path: Path) -> None:
    with fake_robot_driver(tmp_path, baud=9600) as (_server, drv):
        drv.remote()
        drv.hardhome()
        # RUN + GET POS with 6-digit counts: over 50 bytes out, then a P line back
        target = JointPosition(-150.0, 115.0, -5.0, -60.0, -300.0, 100.0)
        t0 = time.monotonic()
        req = drv.stream(target, 99)
        returned = time.monotonic() - t0
        wire_s = req.sent_bytes * 10 / 9600
        assert returned < wire_s, "stream() must return before its bytes are even on the wire"
        reading = req.result(1.0)
        elapsed = reading.t - t0
        assert req.sent_bytes >= 50
        assert elapsed >= req.sent_bytes * 10 / 9600
        assert elapsed >= 0.050


# ---------------------------------------------------------------- faults


def test_link_drop_is_link_down_and_driver_recovers(
    session: tuple[FakeRobotServer, Driver],
) -> None:
    server, drv = session
    drain_events(drv)
    server.inject("drop:0.5s")
    wait_event(drv, lambda e: isinstance(e, LinkLost), timeout=1.0)
    t0 = time.monotonic()
    with pytest.raises(LinkDown):
        drv.read_position()
    assert time.monotonic() - t0 < 0.25  # refused at once, not after its 0.3 s timeout
    wait_event(drv, lambda e: isinstance(e, LinkUp), timeout=3.0)
    drv.remote()
    assert drv.read_position().counts == tuple(server.state()["counts"])


def test_link_drop_fails_pending_request(session: tuple[FakeRobotServer, Driver]) -> None:
    server, drv = session
    server.inject("silence:2s")
    time.sleep(0.05)  # injected faults take effect on the server's next loop turn
    req = drv.stream(None, 50, timeout=1.5)
    server.inject("drop:0.3s")
    t0 = time.monotonic()
    with pytest.raises(LinkDown):
        req.result()
    assert time.monotonic() - t0 < 1.0


def test_garbage_is_protocol_violation_then_recovers(
    session: tuple[FakeRobotServer, Driver],
) -> None:
    server, drv = session
    server.inject("silence:0.4s")
    time.sleep(0.05)
    req = drv.stream(None, 50, timeout=1.0)  # lost in the silence
    server.inject("garbage:20")
    with pytest.raises(ProtocolViolation):
        req.result()
    time.sleep(0.4)
    assert drv.read_position().counts == tuple(server.state()["counts"])


def test_silence_is_timeout_within_budget(session: tuple[FakeRobotServer, Driver]) -> None:
    server, drv = session
    server.inject("silence:0.6s")
    time.sleep(0.05)
    t0 = time.monotonic()
    with pytest.raises(Timeout):
        drv.stream(None, 50).result(0.1)  # a tick's budget
    assert time.monotonic() - t0 < 0.3
    time.sleep(0.6)
    assert drv.read_position().counts == tuple(server.state()["counts"])


def test_slightly_delayed_reply_still_arrives(session: tuple[FakeRobotServer, Driver]) -> None:
    server, drv = session
    server.inject("delay:0.15s:1s")
    time.sleep(0.05)
    t0 = time.monotonic()
    assert drv.read_position().counts == tuple(server.state()["counts"])
    assert time.monotonic() - t0 >= 0.14


def test_late_reply_is_never_taken_for_a_later_one(
    session: tuple[FakeRobotServer, Driver],
) -> None:
    server, drv = session
    drv.run(POSE, 99)
    server.inject("delay:0.5s:0.45s")  # replies sent in the next 0.45 s arrive 0.5 s late
    time.sleep(0.05)
    with pytest.raises(Timeout):
        drv.read_position()  # 0.3 s timeout: its P (at POSE) comes 0.2 s after
    drain_events(drv)
    target = JointPosition(0.0, 100.0, -10.0, -60.0, 5.0)
    drv.run(target, 99)  # waits for quiet first, so the late P is discarded
    assert close_to(drv.read_position().joints, target)
    assert any(isinstance(e, Stray) and isinstance(e.reply, Position) for e in drain_events(drv))


def test_dropped_reply_is_timeout_then_recovers(session: tuple[FakeRobotServer, Driver]) -> None:
    server, drv = session
    server.inject("dropreply")
    time.sleep(0.05)
    with pytest.raises(Timeout):
        drv.read_position()
    for _ in range(3):
        assert drv.read_position().counts == tuple(server.state()["counts"])


def test_stuck_axis_is_following_error_in_a_waited_run(
    session: tuple[FakeRobotServer, Driver],
) -> None:
    server, drv = session
    drv.read_position()
    server.inject("stuck:base")
    time.sleep(0.05)
    t0 = time.monotonic()
    with pytest.raises(FollowingError) as info:
        drv.run(POSE, 99)
    assert info.value.axis == "base"
    assert info.value.error == pytest.approx(20.0, abs=0.1)
    assert time.monotonic() - t0 < 3.0


def test_stuck_axis_is_following_error_while_streaming(
    session: tuple[FakeRobotServer, Driver],
) -> None:
    server, drv = session
    server.inject("stuck:shoulder")
    time.sleep(0.05)
    err: FollowingError | None = None
    for k in range(20):
        target = JointPosition(0.0, 108.0 - 2.0 * k, 0.0, 0.0)
        try:
            drv.stream(target, 99).result(0.5)
        except FollowingError as exc:
            err = exc
            break
        time.sleep(0.02)
    assert err is not None and err.axis == "shoulder"
    assert err.error > FAST_DRIVER.following_error_deg  # type: ignore[operator]


def test_estop_during_move_fails_it_and_latches(session: tuple[FakeRobotServer, Driver]) -> None:
    server, drv = session
    drain_events(drv)
    server.inject("estop@0.1s")
    t0 = time.monotonic()
    with pytest.raises(EstopActive):
        drv.run(JointPosition(-150.0, 100.0, -10.0, -60.0), 10)  # a long, slow move
    assert time.monotonic() - t0 < 0.5
    wait_event(drv, lambda e: isinstance(e, EstopPressed))
    before = wire_lines(server)
    with pytest.raises(EstopActive):
        drv.run(POSE, 50)
    with pytest.raises(EstopActive):
        drv.stream(POSE, 50)
    assert wire_lines(server) == before
    here = drv.read_position()  # reading is still allowed
    drv.clear_estop()
    drv.run(here.joints, 50)
    drv.run(POSE, 99)
    assert close_to(drv.read_position().joints, POSE)


def test_estop_while_idle_is_an_event_and_fails_the_next_tick(
    session: tuple[FakeRobotServer, Driver],
) -> None:
    server, drv = session
    drain_events(drv)
    server.inject("estop")
    wait_event(drv, lambda e: isinstance(e, EstopPressed))
    assert drv.estop_latched
    with pytest.raises(EstopActive):
        drv.stream(POSE, 50)


def test_estop_between_tick_and_reply_fails_the_tick(tmp_path: Path) -> None:
    # at 9600 baud the tick's ~55 bytes take ~57 ms to arrive: the button is pressed meanwhile
    with fake_robot_driver(tmp_path, baud=9600) as (server, drv):
        drv.remote()
        drv.hardhome()
        req = drv.stream(JointPosition(-150.0, 115.0, -5.0, -60.0, -300.0, 100.0), 50)
        server.inject("estop")
        with pytest.raises(EstopActive):
            req.result(1.0)
        assert drv.estop_latched


def test_tripped_limit_during_move(session: tuple[FakeRobotServer, Driver]) -> None:
    server, drv = session
    drain_events(drv)
    server.inject("limit@0.1s:base")
    with pytest.raises(LimitTripped):
        drv.run(JointPosition(-150.0, 100.0, -10.0, -60.0), 10)
    wait_event(drv, lambda e: isinstance(e, LimitHit))
    assert not drv.moving


def test_jog_to_switch_reports_limit_event(session: tuple[FakeRobotServer, Driver]) -> None:
    _server, drv = session
    drain_events(drv)
    drv.jog(5, 1, 99)  # base towards its +155 switch at 200 deg/s
    wait_event(drv, lambda e: isinstance(e, LimitHit), timeout=3.0)
    assert drv.read_position().joints.base > 155.0


def test_hardhome_refused_while_a_run_is_moving(session: tuple[FakeRobotServer, Driver]) -> None:
    _server, drv = session
    drv.run(JointPosition(-150.0, 100.0, -10.0, -60.0), 10, wait=False)
    assert drv.moving
    with pytest.raises(Busy):
        drv.hardhome()
    drv.stop()
    drv.hardhome()
    assert drv.read_position().counts == (0, 0, 0, 0, 0, 0)


# ---------------------------------------------------------------- matching rules, scripted line


@pytest.fixture
def scripted(tmp_path: Path) -> Iterator[tuple[PtyPeer, Driver]]:
    """A driver whose far end is a bare pty the test answers by hand."""
    peer = PtyPeer(tmp_path / "tty")
    link = LinkSettings(port=str(peer.path), presence_check_s=0.05)
    settings = FAST_DRIVER.model_copy(update={"require_home": False})
    drv = Driver(link, settings=settings)
    try:
        drv.start(wait_s=2.0)
        yield peer, drv
    finally:
        drv.close()
        peer.close()


def in_thread(fn: Callable[[], object]) -> Future[object]:
    pool = ThreadPoolExecutor(1)
    fut = pool.submit(fn)
    pool.shutdown(wait=False)
    return fut


def test_end_of_a_streamed_run_is_not_taken_for_hardhome(
    scripted: tuple[PtyPeer, Driver],
) -> None:
    peer, drv = scripted
    fut = in_thread(drv.hardhome)
    assert peer.read(9) == b"HARDHOME\r"
    peer.write(b">END\r\n")  # a late >END of an earlier RUN: no >STEP yet, so not homing's
    time.sleep(0.1)
    assert not fut.done()
    assert any(isinstance(e, Stray) for e in drain_events(drv))
    peer.write(b">STEP 1\r\n>END\r\n")
    fut.result(1.0)
    assert drv.homed


def test_every_run_ends_when_runs_do_not_replace(tmp_path: Path) -> None:
    peer = PtyPeer(tmp_path / "tty")
    settings = FAST_DRIVER.model_copy(update={"require_home": False, "run_replaces_target": False})
    drv = Driver(LinkSettings(port=str(peer.path)), settings=settings)
    try:
        drv.start(wait_s=2.0)
        drv.run(POSE, 50, wait=False)
        drv.run(POSE, 50, wait=False)
        peer.write(b">END\r\n")
        time.sleep(0.1)
        assert drv.moving and not any(isinstance(e, MoveDone) for e in drain_events(drv))
        peer.write(b">END\r\n")
        wait_event(drv, lambda e: isinstance(e, MoveDone))
        assert not drv.moving
    finally:
        drv.close()
        peer.close()


def test_err_after_a_streamed_run_fails_the_tick_and_resyncs(
    scripted: tuple[PtyPeer, Driver],
) -> None:
    peer, drv = scripted
    req = drv.stream(POSE, 50)
    peer.read(60, timeout=0.2)
    peer.write(b">ERR\r\nP 1 2 3 4 5 6 0 0\r\n")  # the RUN refused, then the GET POS answer
    with pytest.raises(ControllerError):
        req.result(1.0)
    with pytest.raises(Busy):  # a tick never waits for the line to go quiet
        drv.stream(None, 50)
    time.sleep(0.15)
    fut = in_thread(drv.read_position)
    assert peer.read(8) == b"GET POS\r"
    peer.write(b"P 7 7 7 7 7 7 0 0\r\n")
    reading = fut.result(1.0)
    assert isinstance(reading, PositionReading) and reading.counts == (7,) * 6


def test_mangled_position_line_is_never_a_position(scripted: tuple[PtyPeer, Driver]) -> None:
    peer, drv = scripted
    fut = in_thread(drv.read_position)
    assert peer.read(8) == b"GET POS\r"
    peer.write(b"P 1 2 3 4 5\r\n")  # a P line with fields lost on the wire
    with pytest.raises(ProtocolViolation):
        fut.result(1.0)

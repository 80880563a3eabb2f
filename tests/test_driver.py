"""The driver over a real pty with pyserial: the real wire, real threads, real time.

Every rule of the session is tested in memory, in simulated time (tests/test_session.py);
these few check what only the threaded shell and the wire can show: a whole session
through pyserial with either line ending, the 9600-baud timing of a tick, a link that drops
and comes back, an e-stop during a tick, deadlines fired by a waiting caller, a tick's
budget, and an e-stop from another thread against RUNs on their way.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Literal

import pytest

from drivers.labvolt5250.driver import (
    Busy,
    Driver,
    EstopActive,
    FollowingError,
    HomingAborted,
    LinkDown,
    MoveDone,
    PositionReading,
    Timeout,
)
from drivers.labvolt5250.link import LinkDownError, LinkLost, LinkSettings, LinkUp
from drivers.labvolt5250.model import JointPosition
from fake_robot.server import FakeRobotServer
from tests.conftest import wait_for
from tests.fixtures_fake_robot import (
    FAST_DRIVER,
    POSE,
    PtyPeer,
    close_to,
    drain_events,
    fake_robot_driver,
    started_driver,
    wait_event,
)

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions


@pytest.fixture
def session(tmp_path: Path) -> Iterator[tuple[FakeRobotServer, Driver]]:
    """A homed driver on a fake robot at baud 0."""
    with fake_robot_driver(tmp_path) as (server, driver):
        driver.remote()
        driver.hardhome()
        yield server, driver


# ---------------------------------------------------------------- whole session


@pytest.mark.parametrize("ending", ["CR", "CRLF"])
def test_whole_session(tmp_path: Path, ending: Literal["CR", "CRLF"]) -> None:
    with fake_robot_driver(tmp_path, line_ending=ending) as (server, drv):
        drv.remote()
        steps: list[str] = []
        drv.hardhome(progress=steps.append)
        assert steps == [str(i) for i in range(1, server.controller.assumed.hardhome_steps + 1)]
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
        # (on a loaded machine a RUN can end before the next one arrives, with a >END of its
        # own: the first >END need not be the last target's)
        wait_for(
            lambda: abs(drv.read_position().joints.base - 25.0) < 0.01 and not drv.moving,
            5,
            "the last target reached",
        )

        drv.jog(5, 1, 10)
        drv.stop()
        status = drv.read_status()
        assert status.counts == tuple(server.state()["counts"])
        drv.free()
        drv.torque()
        drv.shutdown()


# ---------------------------------------------------------------- timing at 9600 baud


@pytest.mark.wire_timing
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


def test_stuck_axis_is_following_error_in_a_waited_run(
    session: tuple[FakeRobotServer, Driver],
) -> None:
    server, drv = session
    drv.read_position()
    server.inject("stuck:base")
    time.sleep(0.05)
    t0 = time.monotonic()
    with pytest.raises(FollowingError) as info:  # nothing arrives: the waiting caller fires
        drv.run(POSE, 99, timeout=0.3)  # the deadline, the session asks where the arm is
    assert info.value.axis == "base"
    assert info.value.error == pytest.approx(20.0, abs=0.1)
    assert 0.3 <= time.monotonic() - t0 < 3.0


@pytest.mark.wire_timing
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


# ---------------------------------------------------------------- matching rules, scripted line


@pytest.fixture
def scripted(tmp_path: Path) -> Iterator[tuple[PtyPeer, Driver]]:
    """A driver whose far end is a bare pty the test answers by hand."""
    peer = PtyPeer(tmp_path / "tty")
    link = LinkSettings(port=str(peer.path), presence_check_s=0.05)
    settings = FAST_DRIVER.model_copy(update={"require_home": False})
    try:
        with started_driver(link, settings) as drv:
            yield peer, drv
    finally:
        peer.close()


def in_thread(fn: Callable[[], object]) -> Future[object]:
    pool = ThreadPoolExecutor(1)
    fut = pool.submit(fn)
    pool.shutdown(wait=False)
    return fut


def test_a_tick_gives_up_at_its_budget_on_a_silent_line(scripted: tuple[PtyPeer, Driver]) -> None:
    peer, drv = scripted
    t0 = time.monotonic()
    with pytest.raises(Timeout):
        drv.stream(None, 50).result(0.1)  # a tick's budget: nothing answers
    assert time.monotonic() - t0 < 0.3
    with pytest.raises(Busy):  # resynchronising: a tick never waits for the quiet line
        drv.stream(None, 50)
    assert peer.read(8) == b"GET POS\r"
    fut = in_thread(drv.read_position)  # a blocking call waits for the quiet line instead
    assert peer.read(8, timeout=1.0) == b"GET POS\r"
    peer.write(b"P 7 7 7 7 7 7 0 0\r\n")
    reading = fut.result(1.0)
    assert isinstance(reading, PositionReading) and reading.counts == (7,) * 6


def test_an_estop_from_another_thread_wins_against_runs_on_their_way(
    scripted: tuple[PtyPeer, Driver],
) -> None:
    peer, drv = scripted
    go = threading.Event()

    def keep_running() -> int:
        sent = 0
        go.set()
        while True:
            try:
                drv.run(POSE, 50, wait=False)  # no reply awaited: as fast as the line takes
            except EstopActive:
                return sent
            sent += 1
            time.sleep(0.002)

    fut = in_thread(keep_running)
    assert go.wait(1.0)
    time.sleep(0.05)
    drv.latch_estop()
    n_sent = fut.result(1.0)
    assert isinstance(n_sent, int) and n_sent > 0
    with pytest.raises(EstopActive):
        drv.run(POSE, 50, wait=False)
    wire = b""
    while chunk := peer.read(4096, timeout=0.2):
        wire += chunk
    lines = wire.split(b"\r")
    stop = lines.index(b"STOP")
    assert all(line.startswith(b"RUN ") for line in lines[:stop])
    assert lines[stop + 1 :] == [b""]  # after the STOP: nothing, and no RUN ever again


def test_a_stop_that_cannot_leave_still_ends_the_homing_at_once(
    scripted: tuple[PtyPeer, Driver], monkeypatch: pytest.MonkeyPatch
) -> None:
    peer, drv = scripted
    homing = in_thread(drv.hardhome)
    assert peer.read(9) == b"HARDHOME\r"

    def dead(commands: object) -> int:
        raise LinkDownError("the adapter is gone")

    monkeypatch.setattr(drv.link, "send", dead)  # unplugged, its LinkLost not yet read
    with pytest.raises(LinkDown):
        drv.send_stop()
    with pytest.raises(HomingAborted):
        homing.result(0.5)  # now, not at the homing's timeout
    assert not drv.homed

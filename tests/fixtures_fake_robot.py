"""Shared set-up: a fake robot on a real pty and a Driver connected to it through pyserial."""

from __future__ import annotations

import contextlib
import os
import queue
import select
import time
import tty
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Literal

from drivers.labvolt5250.assumptions import ControllerAssumptions
from drivers.labvolt5250.driver import Driver, DriverEvent, DriverSettings, ReplyTimeouts
from drivers.labvolt5250.link import LinkSettings
from drivers.labvolt5250.model import JointPosition
from fake_robot.controller import FakeRobotSettings
from fake_robot.server import FakeRobotServer

POSE = JointPosition(base=20.0, shoulder=100.0, elbow=-10.0, wrist_pitch=-60.0, wrist_roll=5.0)
"""A pose well inside every limit, every joint away from zero."""


def close_to(a: JointPosition, b: JointPosition, tol: float = 0.01) -> bool:
    """Every joint (and the gripper) of `a` within `tol` of `b`'s."""
    return all(abs(getattr(a, n) - getattr(b, n)) <= tol for n in a.__dataclass_fields__)


FAST_AXES = ControllerAssumptions(max_joint_speed_deg_s=200.0, max_gripper_speed_mm_s=200.0)
"""Fast axes, assumed by the driver and emulated by the fake robot alike."""

FAST_CONTROLLER = FakeRobotSettings(controller=FAST_AXES, hardhome_duration_s=0.2)
"""Quick homing and fast axes so whole sessions take well under a second."""

FAST_DRIVER = DriverSettings(
    controller=FAST_AXES,
    timeouts=ReplyTimeouts(ack_s=0.5, position_s=0.3, hardhome_s=5.0, gripper_close_s=3.0),
    resync_quiet_s=0.1,
)


@contextmanager
def fake_robot_driver(
    tmp_path: Path,
    *,
    baud: int = 0,
    controller: FakeRobotSettings = FAST_CONTROLLER,
    settings: DriverSettings = FAST_DRIVER,
    line_ending: Literal["CR", "CRLF"] = "CR",
    faults: str = "",
) -> Iterator[tuple[FakeRobotServer, Driver]]:
    """A started server and a connected driver; both stopped (and checked) on exit."""
    path = tmp_path / "lv5250"
    link = LinkSettings(
        port=str(path), line_ending=line_ending, reconnect_initial_s=0.05, reconnect_max_s=0.2
    )
    with (
        FakeRobotServer(path, baud=baud, settings=controller, faults=faults) as server,
        started_driver(link, settings) as driver,
    ):
        yield server, driver
    assert server.error is None, server.error
    assert not path.exists()


@contextmanager
def started_driver(link: LinkSettings, settings: DriverSettings) -> Iterator[Driver]:
    """A driver on `link`, connected within two seconds; closed on exit."""
    driver = Driver(link, settings=settings)
    try:
        driver.start(wait_s=2.0)
        yield driver
    finally:
        driver.close()


def wait_event(
    driver: Driver, match: Callable[[DriverEvent], bool], timeout: float = 2.0
) -> DriverEvent:
    """The first queued event that matches (others are dropped); AssertionError on timeout."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError("expected driver event did not arrive")
        try:
            event, _t = driver.events.get(timeout=left)
        except queue.Empty:
            continue
        if match(event):
            return event


def drain_events(driver: Driver) -> list[DriverEvent]:
    out: list[DriverEvent] = []
    while True:
        try:
            out.append(driver.events.get_nowait()[0])
        except queue.Empty:
            return out


class PtyPeer:
    """The device end of a pty behind a symlink at `path`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tmp = path.with_name(path.name + ".tmp")
        os.symlink(os.ttyname(self.slave), tmp)
        os.replace(tmp, path)

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def read(self, n: int, timeout: float = 1.0) -> bytes:
        out = b""
        deadline = time.monotonic() + timeout
        while len(out) < n and time.monotonic() < deadline:
            ready, _, _ = select.select([self.master], [], [], deadline - time.monotonic())
            if ready:
                out += os.read(self.master, n - len(out))
        return out

    def close(self) -> None:
        if self.path.is_symlink():
            self.path.unlink()
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)

"""The streaming loop: its pure parts (setpoints, RUN speed, statistics), and the executor
on a fake robot over a real pty: the driver alone guards the limits."""

from __future__ import annotations

import json
import queue
import time
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest

from daemon.config import load_config
from daemon.executor import Executor
from daemon.loop_events import (
    Connected,
    Fault,
    Homed,
    LoopEvent,
    MotionStarted,
    StartMotion,
)
from daemon.streaming import (
    LoopStats,
    MotionStream,
    next_deadline,
)
from drivers.labvolt5250.model import JointPosition
from fake_robot.server import FakeRobotServer
from planner.timing import Trajectory
from tests.fixtures_fake_robot import FAST_CONTROLLER

E = TypeVar("E")


def line(a: np.ndarray, b: np.ndarray, duration_s: float) -> Trajectory:
    """A straight joint-space trajectory (stands in for a plan's)."""
    return Trajectory(np.array([0.0, duration_s]), np.vstack([a, b]), np.zeros((2, 3)))


def test_motion_stream_ends_exactly_at_the_goal() -> None:
    a = JointPosition(0, 90, 0, -90, wrist_roll=0, gripper_mm=10)
    b = JointPosition(30, 60, -10, -90, wrist_roll=20, gripper_mm=0)
    m = MotionStream("m", line(a.as_array(), b.as_array() + 1e-7, 2.0), a, b)
    mid = m.setpoint_at(1.0)
    assert mid.wrist_roll == pytest.approx(10) and mid.gripper_mm == pytest.approx(5)
    assert m.setpoint_at(5.0) == b
    assert m.progress(0.5) == pytest.approx(0.25) and m.progress(9) == 1.0


def test_deadlines_do_not_drift_and_overruns_skip() -> None:
    d, over = next_deadline(10.0, 10.05, 0.1)
    assert d == pytest.approx(10.1) and not over
    d, over = next_deadline(10.0, 10.35, 0.1)
    assert d == pytest.approx(10.4) and over
    t = 0.0
    for _ in range(1000):
        t, _ = next_deadline(t, t, 0.1)
    assert t == pytest.approx(100.0, abs=1e-9)


def test_loop_stats() -> None:
    s = LoopStats(0.1, 9600)
    lateness = [0.0005] * 98 + [0.003, 0.010]
    for k, late in enumerate(lateness):
        s.tick(k * 0.1, k * 0.1 + late, 60, overran=late > 0.05)
    r = s.report()
    assert r.ticks == 100 and r.overruns == 0
    assert r.jitter_p50_ms == pytest.approx(0.5)
    assert 0.5 < r.jitter_p99_ms <= 10.0 and r.jitter_max_ms == pytest.approx(10.0)
    assert r.rate_hz == pytest.approx(10.0, rel=0.01)
    assert r.tx_utilization == pytest.approx(60 * 10 / 9600 * 10, rel=0.01)


@pytest.mark.process  # starts a process
def test_the_driver_refuses_an_out_of_limit_setpoint_before_the_wire(tmp_path: Path) -> None:
    """The executor has no limit check of its own: the driver's stops a plan that leaves them."""
    link, record = tmp_path / "lv5250", tmp_path / "record.jsonl"
    cfg = load_config(journal=str(tmp_path / "j.jsonl"))
    arm = cfg.arm
    events: queue.Queue[LoopEvent] = queue.Queue()

    def wait(kind: type[E], timeout: float = 5.0) -> E:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                ev = events.get(timeout=0.05)
            except queue.Empty:
                continue
            if isinstance(ev, kind):
                return ev
        raise AssertionError(f"no {kind.__name__} event")

    with FakeRobotServer(link, baud=0, settings=FAST_CONTROLLER, record=record) as server:
        ex = Executor(cfg, str(link), events.put, lambda s: None)
        ex.start()
        try:
            wait(Connected)
            assert ex.home() is None
            wait(Homed)
            a = ex.position
            assert a is not None
            b = JointPosition(a.base, 150.0, a.elbow, a.wrist_pitch)  # shoulder limit: 120
            stream = MotionStream("m", line(a.as_array(), b.as_array(), 4.0), a, b)
            assert ex.reserve(1) is None
            ex.start_motion(1, StartMotion(stream, 1, time.monotonic() + 1.0, 0.5))
            wait(MotionStarted)
            fault = wait(Fault, 8.0)
            assert fault.kind == "joint_limit" and "shoulder" in fault.message
            time.sleep(0.2)
        finally:
            ex.close()
        assert server.state()["counts"][4] <= arm.to_counts(JointPosition(0, 120.0, 0, 0))[4]
    sent = [r["rx"] for r in map(json.loads, record.read_text().splitlines()) if "rx" in r]
    run_counts = [[int(v) for v in line.split()[3:9]] for line in sent if line.startswith("RUN")]
    assert len(run_counts) >= 3  # it streamed up to the limit ...
    for counts in run_counts:  # ... and nothing beyond it reached the wire
        arm.check_limits(arm.from_counts(counts))

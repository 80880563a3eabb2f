"""The loop at rest: a tick every rest period, and the full rate back at the first sign of
anything to do. Pure, in simulated time against the emulated controller (tests/fixtures_loop.py;
its settings: rest_period_s 0.5 after rest_after_s 0.3 of quiet)."""

from __future__ import annotations

import dataclasses

from daemon.loop_core import (
    HomeRequest,
    ReadingIn,
    Release,
    Reserve,
    Start,
    Stop,
    Tick,
    stirs,
)
from daemon.loop_events import Homed, MotionDone, StartMotion
from tests.fixtures_loop import PERIOD_S, SETTINGS, SimLoop, linear_stream

REST_S = SETTINGS.rest_period_s
QUIET_TICKS = round(SETTINGS.rest_after_s / PERIOD_S) + 1


def _homed() -> SimLoop:
    sim = SimLoop()
    sim.until(lambda: sim.core.connected, 50)
    assert sim.answer(HomeRequest()) is None
    sim.until(lambda: bool(sim.seen(Homed)))
    return sim


def _rests(sim: SimLoop) -> bool:
    return sim.core.period_s(sim.now) == REST_S


def test_the_loop_rests_only_after_a_quiet_while_and_a_request_ends_it_at_once() -> None:
    sim = SimLoop()
    assert sim.core.period_s(sim.now) == PERIOD_S  # not yet connected: never at rest
    sim.until(lambda: sim.core.connected, 50)
    assert sim.answer(HomeRequest()) is None
    for _ in range(200):  # homing: a job under way, however long it takes
        if sim.seen(Homed):
            break
        assert not _rests(sim)
        sim.tick()
    sim.ticks(QUIET_TICKS)
    assert _rests(sim)
    assert sim.answer(Reserve(1)) is None
    assert not _rests(sim)  # the slot is held: the full rate, before anything is planned
    sim.step(Release(1))
    assert not _rests(sim)  # a request a moment ago
    sim.ticks(QUIET_TICKS)
    assert _rests(sim)
    sim.step(Stop(controller_moving=False))
    assert not _rests(sim)


def test_a_motion_runs_at_the_full_rate_from_its_reservation_to_its_end() -> None:
    sim = _homed()
    sim.ticks(QUIET_TICKS)
    assert _rests(sim)
    assert sim.answer(Reserve(7)) is None
    pose = sim.core.measured[1] if sim.core.measured else None
    assert pose is not None
    goal = dataclasses.replace(pose, base=pose.base + 6.0)
    stream = linear_stream("m7", pose, goal, 30.0)
    sim.step(Start(7, StartMotion(stream, 1, sim.now + 1.0, 0.5)))
    while not sim.seen(MotionDone):
        assert not _rests(sim)
        sim.tick()
    assert sim.runs and not sim.runs_at_rest
    sim.ticks(QUIET_TICKS)
    assert _rests(sim)  # at the goal and quiet again


def test_a_reading_that_shows_the_arm_moved_brings_the_full_rate_back() -> None:
    sim = _homed()
    sim.ticks(QUIET_TICKS)
    assert sim.core.measured is not None
    counts, pose, _t = sim.core.measured
    assert _rests(sim)
    sim.step(ReadingIn(counts, pose, sim.now, sim.now))  # the same counts: still at rest
    assert _rests(sim)
    pushed = (counts[0], counts[1], counts[2], counts[3], counts[4], counts[5] + 40)
    sim.step(ReadingIn(pushed, pose, sim.now, sim.now))  # someone pushed the base
    assert not _rests(sim)


def test_only_the_loop_s_own_ticks_writes_and_readings_leave_it_at_rest() -> None:
    assert not stirs(Tick(0.0, True))
    assert stirs(Reserve(1)) and stirs(Stop()) and stirs(HomeRequest())

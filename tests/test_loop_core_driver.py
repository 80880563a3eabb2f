"""What the driver says, as the loop's core takes it: its events as they are, its refusals of a
tick's write, a tick's reading answered or not, the outcomes of the blocking jobs. These were
the shell's decisions (daemon/executor.py); the core makes them, so both shells (the
executor and tests/fixtures_loop.py's SimLoop) only hand the driver's words over."""

from __future__ import annotations

import pytest

from daemon.loop_core import (
    NOT_SENT,
    Emit,
    HomeDone,
    NotSent,
    NotSentWhy,
    ReadingFailed,
    ReadingIn,
    ReadingLost,
    ResetJobDone,
    SendStop,
    heeds,
    home_done,
    not_sent,
    reading_of,
    reset_done,
)
from daemon.loop_events import EstopSeen, Fault
from drivers.labvolt5250 import errors
from drivers.labvolt5250 import events as driver
from drivers.labvolt5250.protocol import Ok, ProtocolError
from tests.fixtures_loop import SimLoop

COUNTS = (10, 20, 30, 40, 50, 60)


def _reading() -> driver.PositionReading:
    sim = SimLoop()
    return driver.PositionReading(COUNTS, (0, 0), sim.line.session.arm.from_counts(COUNTS), 4.5)


@pytest.mark.parametrize(
    ("error", "why"),
    [
        (errors.SetpointRejected("beyond the base's limit"), "rejected"),
        (errors.EstopActive("latched"), "estop"),
        (errors.NotHomed("home first"), "unhomed"),
        (errors.Busy("a request is open"), "busy"),
        (errors.Resyncing("resynchronising"), "busy"),
        (errors.LinkDown("no port"), "busy"),
    ],
)
def test_each_refusal_of_a_tick_s_write_is_named(
    error: errors.DriverError, why: NotSentWhy
) -> None:
    assert isinstance(error, NOT_SENT)  # what the shells catch
    assert not_sent(error) == NotSent(why, str(error))


def test_a_tick_s_reading_answered_late_lost_or_failed() -> None:
    r = _reading()
    assert reading_of(r, 4.4) == ReadingIn(r.counts, r.joints, 4.5, 4.4)
    behind = errors.FollowingError("base: 2.1 deg behind", "base", 2.1, r)
    assert reading_of(behind, 4.4) == ReadingIn(r.counts, r.joints, 4.5, 4.4, str(behind))
    assert reading_of(errors.Timeout("no P line"), 4.4) == ReadingLost()
    assert reading_of(errors.EstopActive("latched"), 4.4) == ReadingFailed()


def test_a_homing_ended_on_purpose_is_stopped_not_failed() -> None:
    assert home_done(None) == HomeDone()
    assert home_done(errors.HomingAborted("STOP")) == HomeDone("STOP", stopped=True)
    assert home_done(errors.EstopActive("latched")) == HomeDone("latched", stopped=True)
    assert home_done(errors.Timeout("no >END")) == HomeDone("no >END", stopped=False)


def test_a_reset_refused_by_the_controller_is_told_from_one_unanswered() -> None:
    assert reset_done(None, False) == ResetJobDone(None, refused=False, still_latched=False)
    refused = reset_done(errors.ControllerError(">ERR"), True)
    assert refused == ResetJobDone(">ERR", refused=True, still_latched=True)
    lost = reset_done(errors.Timeout("no >OK"), True)
    assert lost == ResetJobDone("no >OK", refused=False, still_latched=True)


@pytest.mark.parametrize(
    ("event", "heeded"),
    [
        (driver.LinkUp("/dev/pty1"), True),
        (driver.LinkLost("gone"), True),
        (driver.EstopPressed(), True),
        (driver.LimitHit("2"), True),
        (driver.UnmatchedErr("RUN"), True),
        (driver.BadLine(ProtocolError("not a reply", b"?x")), True),
        (driver.MoveDone(), False),  # arrival is judged from positions
        (driver.HomingStep("1"), False),  # its progress comes with the HARDHOME request
        (driver.Stray(Ok()), False),
    ],
)
def test_the_core_says_which_driver_events_it_acts_on(
    event: driver.DriverEvent, heeded: bool
) -> None:
    assert heeds(event) is heeded
    if not heeded:  # one that reaches the core anyway changes nothing
        assert SimLoop().core.step(event, 0.0) == []


def test_the_driver_s_events_go_to_the_core_as_they_are() -> None:
    core = SimLoop().core
    assert core.step(driver.LimitHit("2"), 1.0) == [
        SendStop(),
        Emit(Fault("limit", "a limit switch tripped (>LIMIT 2)")),
    ]
    assert core.step(driver.EstopPressed(), 1.0) == [Emit(EstopSeen("controller"))]
    assert core.estop_latched
    bad = driver.BadLine(ProtocolError("not a reply", b"?x"))
    assert core.step(bad, 1.0) == []  # with nothing moving, a bad line stops nothing

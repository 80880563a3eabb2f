"""The mode machine: the paths of the modes contract and the safety rules."""

from __future__ import annotations

import pytest

from daemon.supervisor import Supervisor
from daemon.wire.schema import FaultKind, Mode


def idle() -> Supervisor:
    s = Supervisor()
    s.on_connected(homing_kept=False)
    s.on_synced()
    s.on_home_started()
    s.on_home_done()
    s.on_synced()
    assert mode(s) == "idle"
    return s


def moving() -> Supervisor:
    s = idle()
    s.on_motion_started()
    assert mode(s) == "moving"
    return s


def mode(s: Supervisor) -> Mode:
    """The mode now (a call, so mypy does not keep a narrowed `s.mode` across events)."""
    return s.mode


def code(refusal: object) -> str:
    assert refusal is not None
    return str(refusal.code)  # type: ignore[attr-defined]


def test_start_up_path() -> None:
    s = Supervisor()
    assert mode(s) == "disconnected"
    assert code(s.refuse_motion()) == "link_down"
    assert code(s.refuse_home()) == "link_down"
    t = s.on_connected(homing_kept=False)
    assert t is not None and (t.old, t.new) == ("disconnected", "unhomed")
    s.on_synced()
    assert code(s.refuse_motion()) == "not_homed"
    assert s.refuse_home() is None
    s.on_home_started()
    assert mode(s) == "homing"
    assert code(s.refuse_home()) == "busy"
    s.on_home_done()
    assert mode(s) == "idle"
    assert code(s.refuse_motion()) == "busy"  # counts zeroed: re-read before moving
    s.on_synced()
    assert s.refuse_motion() is None


def test_homing_refuses_motion_as_busy_with_its_progress() -> None:
    s = Supervisor()
    s.on_connected(homing_kept=False)
    s.on_synced()
    s.on_home_started()
    s.on_home_progress(2, 6)
    r = s.refuse_motion()
    assert r is not None and r.code == "busy" and "homing in progress (2 of 6" in r.message


def test_nothing_else_while_moving() -> None:
    """(The one motion slot, from acceptance to the end, is the loop core's: see
    tests/test_loop_core.py.)"""
    s = moving()
    assert code(s.refuse_motion()) == "busy"
    assert code(s.refuse_home()) == "busy"
    assert code(s.refuse_scene_change()) == "busy"
    s.on_motion_finished()
    assert mode(s) == "idle" and s.refuse_motion() is None and s.refuse_scene_change() is None


def test_replace_is_accepted_only_while_moving() -> None:
    s = moving()
    assert s.refuse_replace() is None
    s.on_stop_requested()
    assert mode(s) == "stopping"
    assert code(s.refuse_replace()) == "busy"
    s.on_motion_finished()
    assert mode(s) == "idle" and s.refuse_motion() is None


def test_reset_is_refused_while_moving_and_needs_something_to_clear() -> None:
    s = moving()
    assert code(s.refuse_reset()) == "busy"
    assert not s.needs_reset()
    s.on_estop("cmd/estop")
    assert s.refuse_reset() is None and s.needs_reset()


@pytest.mark.parametrize("mode_setup", ["unhomed", "idle", "moving", "homing", "fault"])
def test_estop_from_anywhere_latches_until_reset(mode_setup: str) -> None:
    s = idle() if mode_setup not in ("unhomed", "moving") else Supervisor()
    if mode_setup == "unhomed":
        s.on_connected(homing_kept=False)
    elif mode_setup == "moving":
        s = moving()
    elif mode_setup == "homing":
        s.on_home_started()
    elif mode_setup == "fault":
        s.on_fault("protocol", "garbage")
    s.on_estop("cmd/estop")
    assert mode(s) == "estop"
    for refusal in (s.refuse_motion(), s.refuse_home(), s.refuse_replace()):
        assert code(refusal) == "estop_active"
    s.on_fault("limit", "tripped")  # a fault during e-stop does not unlatch it
    assert mode(s) == "estop"
    s.on_reset()
    assert mode(s) in ("idle", "unhomed")
    assert s.refuse_motion() is not None  # position must be re-read after a reset
    s.on_synced()
    if mode_setup in ("unhomed", "homing"):  # an interrupted homing leaves the arm unhomed
        assert mode(s) == "unhomed" and code(s.refuse_motion()) == "not_homed"


def test_stopping_a_homing_leaves_the_arm_unhomed_even_if_it_was_homed() -> None:
    s = idle()
    s.on_home_started()  # homing again: the old homing ends here
    t = s.on_home_ended("homing ended unhomed: stopped")
    assert t is not None and t.new == "unhomed"
    s.on_synced()
    assert code(s.refuse_motion()) == "not_homed"


def test_link_loss_resyncs_before_motion_and_keeps_home_only_when_proven() -> None:
    s = moving()
    s.on_link_down("device vanished")
    assert mode(s) == "fault" and s.fault is not None and s.fault.kind == "link_down"
    assert code(s.refuse_motion()) == "link_down"
    s.on_connected(homing_kept=True)
    assert mode(s) == "fault"  # the link is back; the fault stays until reset
    assert code(s.refuse_motion()) == "fault" and s.refuse_reset() is None
    s.on_synced()
    assert code(s.refuse_motion()) == "fault"
    s.on_reset()
    assert mode(s) == "idle"
    assert code(s.refuse_motion()) == "busy"  # re-reading the position after the reset
    s.on_synced()
    assert s.refuse_motion() is None


def test_link_loss_needs_home_when_the_counts_do_not_prove_it() -> None:
    s = idle()
    s.on_link_down("device vanished")
    s.on_connected(homing_kept=False)
    s.on_synced()
    assert mode(s) == "fault"
    s.on_reset()
    s.on_synced()
    assert mode(s) == "unhomed"
    assert code(s.refuse_motion()) == "not_homed"


@pytest.mark.parametrize("kind", ["limit", "following_error"])
def test_limit_and_following_error_need_home_again(kind: FaultKind) -> None:
    s = moving()
    s.on_fault(kind, "axis blocked")
    assert mode(s) == "fault"
    assert code(s.refuse_motion()) == "fault"
    s.on_reset()
    s.on_synced()
    assert mode(s) == "unhomed"
    assert code(s.refuse_motion()) == "not_homed"
    s.on_home_started()
    s.on_home_done()
    s.on_synced()
    assert s.refuse_motion() is None


@pytest.mark.parametrize("kind", ["protocol", "overrun", "controller"])
def test_other_faults_need_reset_not_home(kind: FaultKind) -> None:
    s = idle()
    s.on_fault(kind, "bad P line")
    assert code(s.refuse_home()) == "fault"
    s.on_reset()
    s.on_synced()
    assert mode(s) == "idle" and s.refuse_motion() is None


def test_limit_fault_can_be_cleared_by_homing() -> None:
    s = idle()
    s.on_fault("limit", "shoulder switch")
    assert s.refuse_home() is None
    s.on_home_started()
    s.on_home_done()
    s.on_synced()
    assert mode(s) == "idle" and s.fault is None and s.refuse_motion() is None


def test_nothing_moves_while_the_journal_cannot_record_it() -> None:
    s = moving()
    t = s.on_journal_failed("disk full")
    assert t is not None and (t.old, t.new) == ("moving", "fault")
    assert s.fault is not None and s.fault.kind == "journal"
    for refusal in (s.refuse_motion(), s.refuse_replace(), s.refuse_home(), s.refuse_reset()):
        assert code(refusal) == "journal_unavailable" and "disk full" in refusal.message  # type: ignore[union-attr]
    s.on_motion_finished()
    # writing again: the fault stays latched until reset, like every fault
    s.on_journal_recovered()
    assert mode(s) == "fault" and code(s.refuse_motion()) == "fault"
    assert code(s.refuse_home()) == "fault"  # homing does not clear it
    assert s.refuse_reset() is None and s.needs_reset()
    s.on_reset()
    s.on_synced()
    assert mode(s) == "idle" and s.refuse_motion() is None


def test_a_journal_failure_under_an_estop_keeps_the_estop_and_refuses_its_reset() -> None:
    s = idle()
    s.on_estop("cmd/estop")
    assert s.on_journal_failed("I/O error") is None  # the e-stop dominates
    assert mode(s) == "estop" and code(s.refuse_reset()) == "journal_unavailable"
    assert code(s.refuse_motion()) == "journal_unavailable"
    s.on_journal_recovered()
    assert s.refuse_reset() is None
    s.on_reset()
    s.on_synced()
    assert s.refuse_motion() is None

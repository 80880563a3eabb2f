"""The mode machine: the paths of DESIGN.md and the safety rules."""

from __future__ import annotations

import pytest

from daemon.supervisor import Supervisor


def idle() -> Supervisor:
    s = Supervisor()
    s.on_connected()
    s.on_synced()
    s.on_home_started()
    s.on_home_done()
    s.on_synced()
    assert s.mode == "idle"
    return s


def test_start_up_path() -> None:
    s = Supervisor()
    assert s.mode == "disconnected"
    assert s.refuse_motion().code == "link_down"  # type: ignore[union-attr]
    assert s.refuse_home().code == "link_down"  # type: ignore[union-attr]
    t = s.on_connected()
    assert t is not None and (t.old, t.new) == ("disconnected", "unhomed")
    s.on_synced()
    assert s.refuse_motion().code == "not_homed"  # type: ignore[union-attr]
    assert s.refuse_home() is None
    s.on_home_started()
    assert s.mode == "homing"
    assert s.refuse_home().code == "busy"  # type: ignore[union-attr]
    s.on_home_done()
    assert s.mode == "idle"
    assert s.refuse_motion().code == "busy"  # counts zeroed: re-read before moving
    s.on_synced()
    assert s.refuse_motion() is None


def test_motion_cycle_busy_and_replace() -> None:
    s = idle()
    s.on_motion_started()
    assert s.mode == "moving"
    assert s.refuse_motion().code == "busy"  # type: ignore[union-attr]
    assert s.refuse_replace() is None
    assert s.on_motion_started(replace=True) is None  # stays moving
    s.on_stop_requested()
    assert s.mode == "stopping"
    assert s.refuse_replace().code == "busy"  # type: ignore[union-attr]
    s.on_motion_finished()
    assert s.mode == "idle" and s.refuse_motion() is None


def test_motion_against_the_rules_is_an_error() -> None:
    s = Supervisor()
    with pytest.raises(AssertionError):
        s.on_motion_started()


@pytest.mark.parametrize("mode_setup", ["unhomed", "idle", "moving", "homing", "fault"])
def test_estop_from_anywhere_latches_until_reset(mode_setup: str) -> None:
    s = idle() if mode_setup != "unhomed" else Supervisor()
    if mode_setup == "unhomed":
        s.on_connected()
    elif mode_setup == "moving":
        s.on_motion_started()
    elif mode_setup == "homing":
        s.on_home_started()
    elif mode_setup == "fault":
        s.on_fault("protocol", "garbage")
    s.on_estop("cmd/estop")
    assert s.mode == "estop"
    for refusal in (s.refuse_motion(), s.refuse_home(), s.refuse_replace()):
        assert refusal is not None and refusal.code == "estop_active"
    s.on_fault("limit", "tripped")  # a fault during e-stop does not unlatch it
    assert s.mode == "estop"
    s.on_reset()
    assert s.mode in ("idle", "unhomed")
    assert s.refuse_motion() is not None  # position must be re-read after a reset
    s.on_synced()
    if mode_setup in ("unhomed", "homing"):
        assert s.mode == "unhomed" or s.refuse_motion().code == "not_homed"  # type: ignore[union-attr]


def test_link_loss_resyncs_before_motion_and_keeps_home() -> None:
    s = idle()
    s.on_motion_started()
    s.on_link_down("device vanished")
    assert s.mode == "fault" and s.fault is not None and s.fault.kind == "link_down"
    assert s.refuse_motion().code == "link_down"  # type: ignore[union-attr]
    s.on_connected()
    assert s.mode == "idle"
    assert s.refuse_motion().code == "busy"  # type: ignore[union-attr]
    s.on_synced()
    assert s.refuse_motion() is None


def test_link_loss_needs_home_when_the_counts_are_assumed_lost() -> None:
    s = Supervisor(keep_home_after_link_loss=False)
    s.on_connected()
    s.on_home_started()
    s.on_home_done()
    s.on_synced()
    assert s.refuse_motion() is None
    s.on_link_down("device vanished")
    s.on_connected()
    s.on_synced()
    assert s.mode == "unhomed"
    assert s.refuse_motion().code == "not_homed"  # type: ignore[union-attr]


@pytest.mark.parametrize("kind", ["limit", "following_error"])
def test_limit_and_following_error_need_home_again(kind: str) -> None:
    s = idle()
    s.on_motion_started()
    s.on_fault(kind, "axis blocked")
    assert s.mode == "fault"
    assert s.refuse_motion().code == "fault"  # type: ignore[union-attr]
    s.on_reset()
    s.on_synced()
    assert s.mode == "unhomed"
    assert s.refuse_motion().code == "not_homed"  # type: ignore[union-attr]
    s.on_home_started()
    s.on_home_done()
    s.on_synced()
    assert s.refuse_motion() is None


def test_protocol_fault_needs_reset_not_home() -> None:
    s = idle()
    s.on_fault("protocol", "bad P line")
    assert s.refuse_home().code == "fault"  # type: ignore[union-attr]
    s.on_reset()
    s.on_synced()
    assert s.mode == "idle" and s.refuse_motion() is None


def test_limit_fault_can_be_cleared_by_homing() -> None:
    s = idle()
    s.on_fault("limit", "shoulder switch")
    assert s.refuse_home() is None
    s.on_home_started()
    s.on_home_done()
    s.on_synced()
    assert s.mode == "idle" and s.fault is None and s.refuse_motion() is None

"""The lab view without a daemon: the rows folded from every arm's messages and alive tokens,
the inbox that coalesces them between two redraws, and the screen's keys over a recorded feed
that refuses every request (and counts them). tests/test_tui_lab.py drives the screen against
four real daemons."""

from __future__ import annotations

import threading

from textual.widgets import Static
from textual.widgets._footer import FooterKey

from daemon.wire.keys import every_robot, robot_of
from daemon.wire.lab import StopResult
from daemon.wire.schema import FaultInfo, MotionInfo, Reply
from tests.test_tui_units import event, state
from tui.app import LabvoltApp
from tui.feed import RecordedFeed
from tui.lab import LabScreen, cells, column, stop_cell
from tui.lab_inbox import LabInbox
from tui.lab_model import GONE_KEEP_S, LabModel, natural_key, stop_summary


def lab_of(*robots: str, now_s: float = 0.0) -> LabModel:
    lab = LabModel()
    lab.set_robots(robots, now_s)
    return lab


def test_rows_come_with_the_alive_tokens_in_natural_order_and_go_after_a_while() -> None:
    lab = lab_of("arm10", "arm2", "arm1")
    assert [r.robot for r in lab.rows(0.0)] == ["arm1", "arm2", "arm10"]
    assert sorted(["arm10", "arm9", "lab-b", "arm1"], key=natural_key) == [
        "arm1", "arm9", "arm10", "lab-b"
    ]  # fmt: skip
    lab.apply_state("arm3", state("idle"), 0.1)  # no token yet: no row
    assert "arm3" not in lab.robots()
    lab.set_robots(["arm1", "arm10"], 5.0)  # arm2's token vanished
    arm2 = {r.robot: r for r in lab.rows(7.5)}["arm2"]
    assert arm2.gone_s == 2 and arm2.mode == "no daemon" and arm2.link.silent_s is None
    assert lab.alive() == ["arm1", "arm10"]
    lab.set_robots(["arm1", "arm10"], 5.0 + GONE_KEEP_S + 1)
    assert lab.robots() == ["arm1", "arm10"]
    lab.set_robots(["arm1", "arm2", "arm10"], 60.0)  # back: a row again, alive
    assert {r.robot: r.gone_s for r in lab.rows(60.0)}["arm2"] is None


def test_a_row_says_mode_progress_fault_and_link_as_the_main_view_folds_them() -> None:
    lab = lab_of("arm1", "arm2")
    lab.apply_state("arm1", state("unhomed"), 0.1)
    lab.apply_state("arm2", state("homing"), 0.1)
    lab.apply_event("arm2", event("homing_progress", step="3", index=3, total=6))
    rows = {r.robot: r for r in lab.rows(0.2, followed="arm2")}
    assert rows["arm1"].mode == "unhomed" and rows["arm1"].progress == ""
    assert rows["arm2"].progress == "homing 3/6" and rows["arm2"].followed
    assert rows["arm1"].link.rate_hz == 10.0 and rows["arm1"].link.errors == 0
    moving = state("moving", seq=2, motion=MotionInfo(id="m1", progress=0.426))
    lab.apply_state("arm1", moving, 0.3)
    fault = FaultInfo(code="following_error", message="axis 3 lags its setpoint by 400 counts")
    lab.apply_state("arm2", state("fault", seq=2, fault=fault), 0.3)
    rows = {r.robot: r for r in lab.rows(0.4)}
    assert rows["arm1"].mode == "moving" and rows["arm1"].progress == "43%"
    assert rows["arm2"].fault.startswith("following_error: axis 3")
    assert rows["arm2"].fault.endswith("…") and len(rows["arm2"].fault) == 28
    assert rows["arm2"].progress == ""


def test_no_state_for_over_a_second_is_stale() -> None:
    lab = lab_of("arm1", now_s=10.0)
    assert lab.rows(10.5)[0].link.silent_s is None  # just appeared
    assert lab.rows(12.2)[0].link.silent_s == 2  # and never a state since
    lab.apply_state("arm1", state("idle"), 12.3)
    assert lab.rows(13.2)[0].link.silent_s is None
    assert lab.rows(14.0)[0].link.silent_s == 1
    assert column(cells(lab.rows(14.0)[0]), "link").plain == "stale 1s"


def test_estop_latches_from_the_event_or_the_reply_and_only_that_arm() -> None:
    lab = lab_of("arm1", "arm2")
    for r in ("arm1", "arm2"):
        lab.apply_state(r, state("moving"), 0.1)
    lab.apply_reply("arm2", "e-stop", Reply(ok=True), 1001.0)
    rows = {r.robot: r for r in lab.rows(0.2)}
    assert rows["arm2"].estop and rows["arm2"].mode == "estop"
    assert not rows["arm1"].estop and rows["arm1"].mode == "moving"
    assert column(cells(rows["arm2"]), "estop").plain == "LATCHED"
    lab.apply_event("arm2", event("reset"))
    lab.apply_state("arm2", state("idle", seq=5), 0.5)
    assert not {r.robot: r for r in lab.rows(0.6)}["arm2"].estop
    lab.apply_event("arm1", event("estop", source="controller"))
    assert {r.robot: r for r in lab.rows(0.7)}["arm1"].mode == "estop"


def test_stop_all_shows_per_arm_what_happened() -> None:
    lab = lab_of("arm1", "arm2", "arm3", "arm4")
    lab.stopping(lab.alive())
    assert {stop_cell(r.stop).plain for r in lab.rows(0.0)} == {"stopping…"}
    results = (
        StopResult("arm1", "stopped", elapsed_s=0.012),
        StopResult("arm2", "refused", "link_down", "the controller's link is down"),
        StopResult("arm3", "no_reply", message="no reply from the daemon on labvolt/arm3/..."),
    )
    lab.apply_stop(results)
    shown = {r.robot: stop_cell(r.stop).plain for r in lab.rows(0.0)}
    assert shown == {
        "arm1": "stopped 12 ms",
        "arm2": "refused (link_down)",
        "arm3": "not yours (no reply)",
        "arm4": "stopping…",
    }
    assert stop_summary(results) == "stop all: 1 stopped, 1 refused, 1 no reply"
    assert stop_summary(()) == "stop all: no arm on the network"
    assert [r.ok for r in results] == [True, False, False]


def test_equal_messages_give_equal_rows_so_nothing_to_redraw() -> None:
    lab = lab_of("arm1")
    lab.apply_state("arm1", state("idle"), 0.1)
    first = lab.rows(0.2)
    lab.apply_state("arm1", state("idle", seq=2), 0.2)
    assert lab.rows(0.3) == first and cells(lab.rows(0.3)[0]) == cells(first[0])


def test_the_inbox_keeps_the_latest_state_of_each_arm_and_every_event() -> None:
    inbox = LabInbox()

    def arm(robot: str) -> None:
        for seq in range(1, 101):
            inbox.put_state(robot, state("moving", seq=seq))
        inbox.put_event(robot, event("reset"))

    threads = [threading.Thread(target=arm, args=(f"arm{k}",)) for k in range(1, 5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    mail = inbox.take()
    assert {r: s.seq for r, (s, _) in mail.states.items()} == {f"arm{k}": 100 for k in range(1, 5)}
    assert sorted(r for r, _ in mail.events) == ["arm1", "arm2", "arm3", "arm4"]
    again = inbox.take()
    assert again.states == {} and again.events == ()


def test_every_robots_keys() -> None:
    assert every_robot("state") == "labvolt/*/state"
    assert robot_of("labvolt/arm7/state", "state") == "arm7"
    assert robot_of("labvolt/arm7/events", "state") is None
    assert robot_of("labvolt/arm7/cmd/stop", "cmd/stop") == "arm7"
    assert robot_of("labvolt//state", "state") is None


def test_labvolt_tui_lab_starts_in_the_lab_view() -> None:
    from cli.main import build_parser

    assert build_parser().parse_args(["tui", "--lab"]).lab is True
    assert build_parser().parse_args(["tui"]).lab is False


async def test_the_lab_views_keys_and_only_those() -> None:
    """Started in the lab view: its keys in the footer and the palette, the single-arm view's
    off; e-stop goes to the selected arm, S to every arm (each refused here: a recording),
    enter follows the selected arm, l goes back and forth."""
    feed = RecordedFeed([], paced=False)
    app = LabvoltApp(feed, live=False, start_in_lab=True)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        assert isinstance(app.screen, LabScreen)
        app.model.robots |= {"arm1", "arm2", "arm10"}
        await pilot.pause(0.4)
        lab = app.screen
        assert lab.robots() == ["arm1", "arm2", "arm10"] and lab.selected() == "arm1"
        shown = {k.key_display for k in app.query(FooterKey)} | {
            k.key_display for k in app.screen.query(FooterKey)
        }
        assert {"space/e", "↑↓", "⏎", "S", "l", "q"} <= shown, shown
        titles = {c.title for c in app.get_system_commands(app.screen_stack[-1])}
        assert {"E-stop", "Follow", "Stop all", "Single-arm view", "Next arm"} <= titles
        assert not {"Home", "Run", "Jog +", "Lab view"} & titles
        await pilot.press("h", "p", "g", "o", "d")  # the single-arm view's: off here
        assert feed.requests == [] and isinstance(app.screen, LabScreen)
        await pilot.press("down")
        assert app.screen.selected() == "arm2"
        await pilot.press("e")
        await pilot.pause(0.3)
        assert feed.requests == ["cmd/estop"]
        assert "E-STOP arm2 refused (link_down" in str(
            app.screen.query_one("#lab-said", Static).render()
        )
        await pilot.press("S")
        await pilot.pause(0.4)
        assert feed.requests.count("cmd/stop") == 3
        assert {lab.cell(r, "stop") for r in ("arm1", "arm2", "arm10")} == {"refused (link_down)"}
        await pilot.press("enter")
        await pilot.pause(0.3)
        assert not isinstance(app.screen, LabScreen) and app.model.robot == "arm2"
        await pilot.press("l")
        await pilot.pause(0.3)
        assert isinstance(app.screen, LabScreen) and app.screen.selected() == "arm2"
        await pilot.press("escape")
        await pilot.pause(0.3)
        assert not isinstance(app.screen, LabScreen) and app.model.robot == "arm2"

"""Keys and dialogs of `labvolt tui`, without a daemon (a recorded feed that refuses every
request, and counts them): e-stop from every screen and dialog and from focused inputs, every
key in the footer and the command palette, the scene form's validation on its fields."""

from __future__ import annotations

import time
from typing import Any

import pytest
from textual.command import CommandPalette
from textual.widgets import Input, OptionList, Static
from textual.widgets._footer import FooterKey

from daemon.wire.events import ResetEvent, parse_event
from daemon.wire.schema import Reply, State
from tests.conftest import REPO
from tui.app import LabvoltApp
from tui.feed import RecordedFeed, read_items
from tui.footer import KeysFooter
from tui.model import Task
from tui.screens import DaemonsScreen, SceneScreen

CASE2 = REPO / "scenes" / "paper_case2.toml"


def make() -> tuple[LabvoltApp, RecordedFeed]:
    feed = RecordedFeed([], paced=False)
    return LabvoltApp(feed, Task.load(CASE2), live=False, scene_dirs=[REPO / "scenes"]), feed


def row_error(app: LabvoltApp, row: str) -> str:
    return str(app.screen.query_one(f"#{row} .err", Static).render())


@pytest.mark.slow
async def test_estop_keys_work_on_every_screen_and_in_every_input() -> None:
    app, feed = make()
    async with app.run_test(size=(120, 40)) as pilot:

        async def estops(where: str) -> None:
            before = feed.requests.count("cmd/estop")
            await pilot.press("e")
            await pilot.press("space")
            await pilot.pause()
            assert feed.requests.count("cmd/estop") == before + 2, where

        await estops("main screen")
        await pilot.press("o")
        assert isinstance(app.screen, SceneScreen)
        await estops("scene dialog")
        field = app.screen.query_one("#goal-y", Input)
        field.focus()
        value = field.value
        await estops("a focused number field")
        assert field.value == value
        await pilot.press("escape", "d")
        assert isinstance(app.screen, DaemonsScreen)
        await estops("daemons dialog")
        await pilot.press("escape", "ctrl+p")
        assert isinstance(app.screen, CommandPalette)
        assert isinstance(app.focused, Input)  # the palette's search field
        await estops("command palette")
        # the refusal of an e-stop is shown like any other (here: there is no daemon)
        assert any("e-stop refused (link_down)" in line.plain for line in app.model.log)


@pytest.mark.parametrize("size", [(80, 24), (120, 40)], ids=["80x24", "120x40"])
async def test_every_key_is_in_the_footer_and_the_palette(size: tuple[int, int]) -> None:
    """Bound, and on the screen: every key's label inside the footer (two rows at 80
    columns), not scrolled out of sight."""
    app, _ = make()
    async with app.run_test(size=size) as pilot:
        await pilot.pause()
        keys = set(app.screen.active_bindings)
        wanted = {"h", "p", "enter", "s", "space", "e", "r", "g", "up", "down", "left", "right",
                  "left_square_bracket", "right_square_bracket", "o", "d", "q"}  # fmt: skip
        assert wanted <= keys, wanted - keys
        footer = app.query_one(KeysFooter).region
        shown = {k.key_display: k.region for k in app.query(FooterKey)}
        assert set(shown) >= {"space/e", "h", "p", "⏎", "s", "r", "g", "↑↓", "←→[ ]", "o",
                              "d", "q"}, shown  # fmt: skip
        for label, region in shown.items():
            assert footer.contains_region(region), (label, region, footer)
        titles = {c.title for c in app.get_system_commands(app.screen)}
        assert {"E-stop", "Home", "Plan", "Run", "Stop", "Reset", "Gripper", "Jog +", "Jog -",
                "Next joint", "Previous joint", "Scene", "Daemons", "Quit"} <= titles  # fmt: skip


async def test_the_palettes_commands_run_the_keys_actions() -> None:
    """As the palette runs them: called later on the app's loop."""
    app, feed = make()
    async with app.run_test(size=(120, 40)) as pilot:
        commands = {c.title: c.callback for c in app.get_system_commands(app.screen)}
        for title, key in (("E-stop", "cmd/estop"), ("Home", "cmd/home"), ("Stop", "cmd/stop"),
                           ("Reset", "cmd/reset"), ("Gripper", "cmd/gripper")):  # fmt: skip
            app.call_later(commands[title])
            await pilot.pause()
            assert feed.requests[-1] == key, title
        app.call_later(commands["Next joint"])
        await pilot.pause()
        assert app.selected == 1
        app.call_later(commands["Jog +"])
        await pilot.pause()
        assert feed.requests[-1] == "cmd/jog"


@pytest.mark.slow
async def test_scene_form_shows_each_error_on_its_field_then_applies() -> None:
    app, _ = make()
    async with app.run_test(size=(120, 40)) as pilot:
        await pilot.press("o")
        screen = app.screen
        assert isinstance(screen, SceneScreen)
        # typed: a lone minus sign is no number
        x = screen.query_one("#start-x", Input)
        x.focus()
        x.value = ""
        await pilot.press("minus")
        assert x.value == "-"
        await pilot.press("ctrl+s")
        assert isinstance(app.screen, SceneScreen)
        assert "x: a number, in cm" in row_error(app, "start")
        # the scene rules: a start inside obstacle 1, named on the start row
        x.value, screen.query_one("#start-y", Input).value = "38.955", "6.63"
        screen.query_one("#start-z", Input).value = "22.956"
        await pilot.press("ctrl+s")
        assert "inside obstacle 1" in row_error(app, "start") and row_error(app, "goal") == ""
        # a bad diameter on the obstacle's own row; a pitch out of range on the goal's
        x.value = "45.087"
        screen.query_one("#start-y", Input).value = "16.498"
        screen.query_one("#start-z", Input).value = "25.399"
        obstacle = screen.query_one("#obs2-d", Input)
        obstacle.value = "0"
        screen.query_one("#goal-pitch", Input).value = "-200"
        await pilot.press("ctrl+s")
        assert "diameter: a number > 0 cm" in row_error(app, "obs2")
        assert "pitch: empty, or degrees in [-180, 180]" in row_error(app, "goal")
        obstacle.value = "5.5"
        screen.query_one("#goal-pitch", Input).value = "-90"
        screen.query_one("#goal-z", Input).value = "22"
        await pilot.press("ctrl+s")
        assert not isinstance(app.screen, SceneScreen)
        task = app.model.task
        assert task is not None and task.name == "paper_case2 (edited)"
        assert task.goal_cm == (21.62, -27.067, 22.0) and task.goal_pitch_deg == -90.0
        # edited: the unoptimised curve is the paper's rule again (start, centres, goal)
        assert task.initial_cm is not None and len(task.initial_cm) == 2 + len(task.obstacles)
        assert any("scene paper_case2 (edited) loaded" in line.plain for line in app.model.log)


@pytest.mark.slow
async def test_a_scene_file_is_chosen_from_the_list() -> None:
    app, _ = make()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("o")
        files = app.screen.query_one("#files", OptionList)
        names = [str(files.get_option_at_index(i).prompt) for i in range(files.option_count)]
        assert "paper_case1.toml" in names
        files.focus()
        files.highlighted = names.index("paper_case1.toml")
        await pilot.press("enter")
        assert app.model.task is not None and app.model.task.name == "paper_case1"
        assert "scene paper_case1" in str(app.query_one("#topbar", Static).render())


async def test_messages_that_arrive_while_the_app_shuts_down_are_dropped() -> None:
    """Textual removes the widgets before the app's Unmount, where the feed's session is
    closed: states and events still arriving then must not crash the app (seen in the bench:
    NoMatches '#banner' from a state delivered during the Pilot's shutdown)."""
    items = read_items(REPO / "tests" / "data" / "tui_case2.jsonl")
    state = next(State.model_validate(i.data) for i in items if i.kind == "state")
    event = next(parse_event(i.data) for i in items if i.kind == "event")
    app, _ = make()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
    app.feed_state(state)
    app.feed_event(event)
    app._check_stale()


def _alive(app: LabvoltApp, mode: str) -> None:
    app.feed_alive("arm1", True, 1000.0)
    app.feed_state(
        State.model_validate(
            {"seq": 1, "stamp": 1001.0, "mode": mode, "joints_deg": None, "gripper_mm": None,
             "counts": None, "tcp_cm": None, "setpoint_deg": None, "motion": None,
             "fault": None, "link": {"rate_hz": 10.0, "period_jitter_p99_ms": 0.1,
                                     "tx_utilization": 0.2, "errors": 0}}
        )
    )  # fmt: skip


async def test_the_first_steps_say_h_homes_until_the_arm_is_homed() -> None:
    """Not "p plans, enter runs" to an arm that would refuse both."""
    app, _ = make()
    async with app.run_test(size=(120, 40)) as pilot:
        _alive(app, "unhomed")
        await pilot.pause()
        said = str(app.query_one("#plan", Static).render())
        assert "h homes first" in said and said.startswith("no plan yet"), said
        app.feed_state(app.model.state.model_copy(update={"seq": 2, "mode": "idle"}))  # type: ignore[union-attr]
        await pilot.pause()
        assert str(app.query_one("#plan", Static).render()) == "no plan yet: p plans, enter runs"


@pytest.mark.parametrize("size", [(80, 24), (120, 40)], ids=["80x24", "120x40"])
async def test_a_notification_covers_neither_the_log_nor_the_banner(size: tuple[int, int]) -> None:
    """A refusal's toast sits over the top view: the event log's lines stay whole, and the
    banner, the left panel and the footer stay in sight."""
    from textual.widgets._toast import Toast

    app, _ = make()  # no daemon: the banner is up, and every request is refused
    async with app.run_test(size=size, notifications=True) as pilot:
        await pilot.press("h")
        await until(pilot, lambda: len(app.screen.query(Toast)) > 0, "the refusal's toast")
        toast = app.screen.query(Toast).first().region
        for wid in ("#log", "#banner", "#left", "KeysFooter"):
            other = app.query_one(wid).region
            assert not toast.overlaps(other), (wid, toast, other)


async def test_an_estop_refusals_toast_goes_with_the_reset() -> None:
    """The badge reads IDLE after `r`: the estop_active toast must not say otherwise."""
    from textual.widgets._toast import Toast

    app, _ = make()
    async with app.run_test(size=(120, 40), notifications=True) as pilot:
        _alive(app, "estop")
        refused = Reply.refuse("estop_active", "emergency stop is latched; send reset first")
        app.feed_reply("move to start", refused, 1002.0)
        await until(pilot, lambda: len(app.screen.query(Toast)) > 0, "the refusal's toast")
        said = str(app.screen.query(Toast).first().render())
        assert "press r to reset first" in said and "send reset" not in said, said
        app.feed_event(ResetEvent(seq=2, stamp=1003.0))
        app.feed_state(app.model.state.model_copy(update={"seq": 3, "mode": "idle"}))  # type: ignore[union-attr]
        await until(pilot, lambda: len(app.screen.query(Toast)) == 0, "the toast gone")
        assert app.model.refusal is None and app.model.mode == "idle"


async def test_the_scene_form_has_column_headers_and_judges_each_field_as_typed() -> None:
    """Headers over the columns; a letter is kept and said on its field, at once; a start the
    arm cannot reach is said on the start row as it is typed, and Apply refuses it."""
    app, _ = make()
    async with app.run_test(size=(120, 40)) as pilot:
        await pilot.press("o")
        screen = app.screen
        assert isinstance(screen, SceneScreen)
        for head, names in (("pose-head", "pitch °"), ("obstacle-head", "diameter cm")):
            labels = [str(w.render()) for w in screen.query(f"#{head} Label")]
            assert labels[1:] == ["x cm", "y cm", "z cm", names], labels
        y = screen.query_one("#goal-y", Input)
        y.focus()
        await pilot.press("end", "a")
        await pilot.pause()
        assert y.value.endswith("a") and y.has_class("-invalid")  # kept, and marked
        assert "y: a number, in cm (not '-27.067a')" in row_error(app, "goal")  # before ctrl+s
        await pilot.press("backspace")
        await pilot.pause()
        assert row_error(app, "goal") == "" and not y.has_class("-invalid")
        x = screen.query_one("#start-x", Input)
        x.focus()
        x.value = ""
        await pilot.press("9", "0", "0")
        await pilot.pause()
        said = row_error(app, "start")
        assert said.startswith("start: out of the arm's reach at every tool pitch"), said
        await pilot.press("ctrl+s")
        assert isinstance(app.screen, SceneScreen)  # not applied
        x.value = "45.087"
        await pilot.pause()
        assert row_error(app, "start") == ""
        await pilot.press("ctrl+s")
        assert not isinstance(app.screen, SceneScreen)


async def until(pilot: Any, ok: Any, what: str, timeout: float = 5.0) -> None:
    end = time.monotonic() + timeout
    while not ok():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        await pilot.pause(0.05)

"""The lab view: every arm on the network on one screen, one row an arm (tui/lab_model.py).

It follows every daemon's `state` and `events` through one wildcard subscription each (the
feed's, into a LabInbox) and redraws at most REFRESH_S apart, and then only the rows whose
text changed (a row is one line of text, as the main view's panels: no table re-rendering
every cell for one that changed): sixteen arms at 10 Hz cost a few row redraws a second,
not 160. Rows come and go with the daemons' `alive` tokens (the app's model keeps those).
`enter` follows the selected arm in the single-arm view (the app's own switch), space/e
e-stop it (the app catches those keys before any widget and hands them here), `S` stops
every arm at once (daemon/wire/lab.py).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import ClassVar, assert_never

from rich.text import Text
from textual import events
from textual.app import ComposeResult
from textual.binding import BindingType
from textual.containers import VerticalScroll
from textual.message import Message
from textual.screen import Screen
from textual.widgets import Footer

from daemon.wire.client import NoDaemon
from daemon.wire.lab import STOP_DEADLINE_S
from tui.feed import Feed
from tui.keys import LAB_KEYS, bindings
from tui.lab_inbox import LabInbox
from tui.lab_model import LabModel, Row, StopShown, stop_summary
from tui.model import MODE_STYLE, Model
from tui.panels import Panel

REFRESH_S = 0.25  # the rows at most this often: messages between two redraws are folded
# the table's columns: key, header, width; at 80 columns the first six show whole
COLUMNS: tuple[tuple[str, str, int], ...] = (
    ("arm", "arm", 8),
    ("mode", "mode", 14),
    ("estop", "e-stop", 7),
    ("progress", "progress", 10),
    ("stop", "stop all", 20),
    ("link", "link", 14),
    ("daemon", "daemon", 8),
    ("fault", "fault", 28),
)
COLUMN_KEYS = tuple(key for key, _, _ in COLUMNS)


def cells(row: Row) -> tuple[Text, ...]:
    """A row's cells, in COLUMNS' order."""
    link = row.link
    if link.silent_s is not None:
        link_cell = Text(f"stale {link.silent_s}s", style="bold black on yellow")
    elif link.rate_hz is None:
        link_cell = Text("–", style="grey50")
    else:
        link_cell = Text(f"{link.rate_hz:.1f} Hz ")
        link_cell.append(f"err {link.errors}", style="bold red" if link.errors else "")
    return (
        Text(row.robot + (" ◀" if row.followed else ""), style="bold"),
        Text(f" {row.mode.upper()} ", style=MODE_STYLE.get(row.mode, "bold")),
        Text("LATCHED", style="bold white on red") if row.estop else Text(""),
        Text(row.progress),
        stop_cell(row.stop),
        link_cell,
        Text("alive", style="green") if row.gone_s is None else Text(f"gone {row.gone_s}s"),
        Text(row.fault, style="bold red"),
    )


def column(row_cells: tuple[Text, ...], key: str) -> Text:
    """The cell of `row_cells` in the column `key`."""
    return row_cells[COLUMN_KEYS.index(key)]


def line(cells: tuple[Text, ...]) -> Text:
    """Cells side by side, each cut or padded to its column's width."""
    out = Text(" ")
    for (_, _, width), cell in zip(COLUMNS, cells, strict=True):
        cell = cell.copy()
        cell.truncate(width, overflow="ellipsis", pad=True)
        out.append_text(cell)
        out.append(" ")
    return out


HEADER = line(tuple(Text(label, style="bold grey70") for _, label, _ in COLUMNS))


class ArmLine(Panel):
    """One arm's row; a click selects it."""

    DEFAULT_CSS = """
    ArmLine { height: 1; text-wrap: nowrap; text-overflow: ellipsis; }
    ArmLine.-selected { background: $accent 40%; }
    """

    class Clicked(Message):
        def __init__(self, robot: str) -> None:
            super().__init__()
            self.robot = robot

    def __init__(self, robot: str) -> None:
        super().__init__()
        self.robot = robot

    def on_click(self, event: events.Click) -> None:
        self.post_message(self.Clicked(self.robot))


def stop_cell(stop: StopShown) -> Text:
    """What the last stop of all did to the arm."""
    if stop is None:
        return Text("")
    if stop == "sending":
        return Text("stopping…", style="yellow")
    match stop.kind:
        case "stopped":
            return Text(f"stopped {1e3 * stop.elapsed_s:.0f} ms", style="green")
        case "refused":
            return Text(f"refused ({stop.code})", style="bold red")
        case "no_reply":
            return Text("not yours (no reply)", style="yellow")
        case _:
            assert_never(stop.kind)


class LabScreen(Screen[str | None]):
    """Dismissed with the robot to follow, or None to go back to the one followed."""

    DEFAULT_CSS = """
    LabScreen #lab-head { height: 1; background: $panel; }
    LabScreen #lab-columns { height: 1; text-wrap: nowrap; text-overflow: ellipsis; }
    LabScreen #lab-rows { height: 1fr; }
    LabScreen #lab-said { height: 1; }
    """
    BINDINGS: ClassVar[list[BindingType]] = bindings(LAB_KEYS)

    def __init__(self, feed: Feed, model: Callable[[], Model]) -> None:
        """`model`: the app's model of the moment (the robot followed, the daemons alive)."""
        super().__init__()
        self.feed = feed
        self.model = model
        self.lab = LabModel()
        self.inbox = LabInbox()
        self._shown: dict[str, tuple[Text, ...]] = {}  # what the rows show, by robot
        self._lines: dict[str, ArmLine] = {}
        self._selected: str | None = None

    def compose(self) -> ComposeResult:
        yield Panel(id="lab-head")
        yield Panel(id="lab-columns")
        yield VerticalScroll(id="lab-rows", can_focus=False)
        yield Panel(id="lab-said")
        yield Footer(compact=True)

    def on_mount(self) -> None:
        self.query_one("#lab-columns", Panel).put(HEADER)
        self.app.run_worker(self.feed.follow_lab(self.inbox), group="lab")
        self.set_interval(REFRESH_S, self.refresh_rows)
        self.refresh_rows()

    # ---- the table ----------------------------------------------------------------

    def refresh_rows(self) -> None:
        """Everything that came since the last time, folded, and the rows that changed."""
        mail = self.inbox.take()
        now = time.monotonic()
        m = self.model()
        self.lab.set_robots(m.robots, now)
        for robot, event in mail.events:
            self.lab.apply_event(robot, event)
        for robot, (state, at) in mail.states.items():
            self.lab.apply_state(robot, state, at)
        rows = {r.robot: cells(r) for r in self.lab.rows(now, m.robot)}
        self._head(m, len(rows))
        if list(rows) != list(self._lines):  # arms came or went: the rows anew, in order
            box = self.query_one("#lab-rows", VerticalScroll)
            box.remove_children()
            self._lines = {robot: ArmLine(robot) for robot in rows}
            box.mount_all(self._lines.values())
        for robot, row in rows.items():
            if row != self._shown.get(robot):
                self._lines[robot].put(line(row))
        self._shown = rows
        robots = list(rows)
        if self._selected not in rows:  # at first the arm followed; the next one if it went
            self.select(m.robot if m.robot in rows else robots[0] if robots else None)

    def _head(self, m: Model, n: int) -> None:
        t = Text(" labvolt lab ", style="bold")
        if n:
            t.append(f" {n} arm{'s' if n != 1 else ''} @ {m.where}  following {m.robot}",
                     style="grey70")  # fmt: skip
        else:
            t.append(f" waiting for labvolt/*/alive on {m.where}: no daemon yet", style="grey70")
        self.query_one("#lab-head", Panel).put(t)

    def robots(self) -> list[str]:
        """The arms with a row, top to bottom."""
        return list(self._shown)

    def selected(self) -> str | None:
        return self._selected

    def select(self, robot: str | None) -> None:
        self._selected = robot
        for r, arm_line in self._lines.items():
            arm_line.set_class(r == robot, "-selected")
        if robot in self._lines:
            self._lines[robot].scroll_visible(animate=False)

    def cell(self, robot: str, key: str) -> str:
        """What `robot`'s row shows in the column `key`, as plain text; "" if no row."""
        row = self._shown.get(robot)
        return "" if row is None else column(row, key).plain

    def say(self, text: str, style: str = "") -> None:
        self.query_one("#lab-said", Panel).put(Text(text, style=style))

    # ---- keys ---------------------------------------------------------------------

    def action_cursor(self, step: int) -> None:
        robots = list(self._lines)
        if robots:
            at = robots.index(self._selected) if self._selected in robots else -step
            self.select(robots[(at + step) % len(robots)])

    def action_follow(self) -> None:
        self._leave(self.selected())

    def on_arm_line_clicked(self, event: ArmLine.Clicked) -> None:
        """A click selects a row; a click on the selected one follows it, as enter does."""
        if event.robot == self._selected:
            self._leave(event.robot)
        else:
            self.select(event.robot)

    def action_main(self) -> None:
        self._leave(None)

    def _leave(self, robot: str | None) -> None:
        self.app.run_worker(self.feed.leave_lab(self.inbox), group="lab")
        self.dismiss(robot)

    def estop_selected(self) -> None:
        """The e-stop keys, handed here by the app: cmd/estop to the selected arm, on the
        feed's e-stop thread."""
        robot = self.selected()
        if robot is None:
            self.notify("E-STOP: no arm selected (none on the network)", severity="error")
            return
        self.say(f"E-STOP sent to {robot}", "bold red")
        self.app.run_worker(self._estop(robot), group="estop")

    async def _estop(self, robot: str) -> None:
        try:
            reply = await self.feed.estop(robot)
        except NoDaemon as exc:
            if self.is_current:
                self.say(f"E-STOP {robot} NOT DELIVERED: {exc}", "bold red")
            self.app.notify(f"E-STOP {robot} NOT DELIVERED: no daemon answered", severity="error",
                        timeout=10)  # fmt: skip
            return
        self.lab.apply_reply(robot, "e-stop", reply, time.time())
        if not self.is_current:
            return
        if reply.ok:
            self.say(f"E-STOP {robot}: latched", "bold red")
        else:
            err = reply.error
            said = f"{err.code}: {err.message}" if err is not None else "refused"
            self.say(f"E-STOP {robot} refused ({said})", "bold red")
            self.app.notify(said, title=f"e-stop {robot}", severity="error")
        self.refresh_rows()

    def action_stop_all(self) -> None:
        robots = self.lab.alive()
        if not robots:
            self.notify("stop all: no arm on the network", severity="warning")
            return
        self.lab.stopping(robots)
        self.say(f"stop all: cmd/stop sent to {len(robots)} arm(s)", "bold")
        self.refresh_rows()
        self.app.run_worker(self._stop_all(robots), group="stop-all")

    async def _stop_all(self, robots: list[str]) -> None:
        results = await self.feed.stop_all(robots, STOP_DEADLINE_S)
        self.lab.apply_stop(results)
        summary = stop_summary(results)
        stopped = all(r.ok for r in results)
        self.app.notify(summary, severity="information" if stopped else "warning")
        if self.is_current:
            self.say(summary, "bold")
            self.refresh_rows()

"""The lab view: every arm on the network on one screen, one row an arm (tui/lab_model.py).

It follows every daemon's `state` and `events` through one wildcard subscription each (the
feed's, into a LabInbox) and redraws the table at most REFRESH_S apart, only the cells that
changed: sixteen arms at 10 Hz cost a few redraws a second, not 160. Rows come and go with the
daemons' `alive` tokens (the app's model keeps those). `enter` follows the selected arm in the
single-arm view (the app's own switch), space/e e-stop it (the app catches those keys before
any widget and hands them here), `S` stops every arm at once (daemon/wire/lab.py).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import ClassVar, assert_never

from rich.text import Text
from textual.app import ComposeResult
from textual.binding import BindingType
from textual.screen import Screen
from textual.widgets import DataTable, Footer, Static

from daemon.wire.client import NoDaemon
from daemon.wire.lab import STOP_DEADLINE_S
from tui.feed import Feed
from tui.keys import LAB_KEYS, bindings
from tui.lab_inbox import LabInbox
from tui.lab_model import LabModel, Row, StopShown, stop_summary
from tui.model import MODE_STYLE, Model

REFRESH_S = 0.25  # the table at most this often: messages between two redraws are folded
# the table's columns: key, header, width (fixed: a changed cell is redrawn, never laid out)
COLUMNS: tuple[tuple[str, str, int], ...] = (
    ("arm", "arm", 8),
    ("mode", "mode", 14),
    ("estop", "e-stop", 7),
    ("progress", "progress", 10),
    ("link", "link", 14),
    ("daemon", "daemon", 8),
    ("stop", "stop all", 20),
    ("fault", "fault", 28),
)


def cells(row: Row) -> tuple[Text, ...]:
    """A row's cells, in COLUMNS' order (Text: a DataTable would read a str as markup)."""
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
        link_cell,
        Text("alive", style="green") if row.gone_s is None else Text(f"gone {row.gone_s}s"),
        stop_cell(row.stop),
        Text(row.fault, style="bold red"),
    )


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
    LabScreen #lab-table { height: 1fr; }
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
        self._shown: dict[str, tuple[Text, ...]] = {}  # what the table shows, by robot

    def compose(self) -> ComposeResult:
        yield Static(id="lab-head")
        table: DataTable[Text] = DataTable(id="lab-table", cursor_type="row", zebra_stripes=True)
        table.can_focus = False  # the screen's keys move its cursor: nothing takes them first
        yield table
        yield Static(id="lab-said")
        yield Footer(compact=True)

    def on_mount(self) -> None:
        table = self.query_one(DataTable)
        for key, label, width in COLUMNS:
            table.add_column(Text(label), width=width, key=key)
        self.app.run_worker(self.feed.follow_lab(self.inbox), group="lab")
        self.set_interval(REFRESH_S, self.refresh_rows)
        self.refresh_rows()

    # ---- the table ----------------------------------------------------------------

    def refresh_rows(self) -> None:
        """Everything that came since the last time, folded, and the cells that changed."""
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
        table = self.query_one(DataTable)
        if list(rows) != list(self._shown):  # arms came or went: the rows anew, in order
            selected = self.selected() or m.robot  # at first, the arm followed
            table.clear()
            for robot, row in rows.items():
                table.add_row(*row, key=robot)
            if selected in rows:
                table.move_cursor(row=list(rows).index(selected))
        else:
            for robot, row in rows.items():
                for (key, _, _), old, new in zip(COLUMNS, self._shown[robot], row, strict=True):
                    if old != new:
                        table.update_cell(robot, key, new)
        self._shown = rows

    def _head(self, m: Model, n: int) -> None:
        t = Text(" labvolt lab ", style="bold")
        if n:
            t.append(f" {n} arm{'s' if n != 1 else ''} @ {m.where}  following {m.robot}",
                     style="grey70")  # fmt: skip
        else:
            t.append(f" waiting for labvolt/*/alive on {m.where}: no daemon yet", style="grey70")
        self.query_one("#lab-head", Static).update(t)

    def selected(self) -> str | None:
        table = self.query_one(DataTable)
        robots = list(self._shown)
        row = table.cursor_row
        return robots[row] if 0 <= row < len(robots) else None

    def say(self, text: str, style: str = "") -> None:
        self.query_one("#lab-said", Static).update(Text(text, style=style))

    # ---- keys ---------------------------------------------------------------------

    def action_cursor(self, step: int) -> None:
        table = self.query_one(DataTable)
        if table.row_count:
            table.move_cursor(row=(table.cursor_row + step) % table.row_count)

    def action_follow(self) -> None:
        self._leave(self.selected())

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        """A click on the selected row follows it, as enter does."""
        self._leave(None if event.row_key.value is None else str(event.row_key.value))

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

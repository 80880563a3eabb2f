"""Dialogs: the scene (a file, or start, goal and obstacles edited in a form) and the daemons.

Every field is numeric, under its column's header (x, y, z in cm; the pitch in degrees or
the diameter in cm). Each is validated as it is typed, on that field: a character that is
no number is kept and the field marked, its row naming the field and why, and a start or
goal the arm cannot reach within its joint limits is said on its row as soon as its three
numbers are typed. Apply (ctrl+s) then judges the whole task by the scene file rules
(planner.scene), whose one-line reason is shown on the row it names. E-stop keys never reach
these inputs (tui.app).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import ClassVar

from textual import on
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.screen import ModalScreen
from textual.validation import ValidationResult, Validator
from textual.widgets import Button, Input, Label, OptionList, Static
from textual.widgets.option_list import Option

from daemon.wire.schema import Obstacle
from drivers.labvolt5250.model import ArmModel
from planner.scene import SceneError, parse_scene
from tui.model import Task, reach_problem

MAX_OBSTACLES = 12
AXES = ("x", "y", "z")


def _number(value: str) -> float | None:
    try:
        return float(value)
    except ValueError:
        return None


def _said(value: str) -> str:
    return f" (not {value!r})" if value.strip() else ""


class _Finite(Validator):
    def validate(self, value: str) -> ValidationResult:
        v = _number(value)
        if v is None or v != v or v in (float("inf"), float("-inf")):
            return self.failure(f"a number, in cm{_said(value)}")
        return self.success()


class _Pitch(Validator):
    def validate(self, value: str) -> ValidationResult:
        if not value.strip():
            return self.success()  # empty: the daemon chooses
        v = _number(value)
        if v is None or not -180.0 <= v <= 180.0:
            return self.failure(f"pitch: empty, or degrees in [-180, 180]{_said(value)}")
        return self.success()


class _Diameter(Validator):
    def validate(self, value: str) -> ValidationResult:
        v = _number(value)
        if v is None or not (1e-3 <= v < float("inf")):
            return self.failure(f"diameter: a number > 0 cm{_said(value)}")
        return self.success()


Reach = Callable[[tuple[float, float, float], float | None], str | None]
"""Why the arm cannot reach a tool point (at a pitch, or at any), or None."""


class Head(Horizontal):
    """The columns' names above a group of rows."""

    DEFAULT_CSS = """
    Head { height: 1; margin-top: 1; }
    Head Label { width: 12; padding: 0 0 0 1; color: $text-muted; text-style: bold; }
    Head Label.name { width: 10; padding: 0; }
    """

    def __init__(self, names: Iterable[str], *, id: str) -> None:
        super().__init__(id=id)
        self.names = list(names)

    def compose(self) -> ComposeResult:
        yield Label("", classes="name")
        for name in self.names:
            yield Label(name)


def _fmt(v: float | None) -> str:
    return "" if v is None else f"{v:g}"


class Row(Horizontal):
    """One pose (x, y, z, pitch) or one obstacle (x, y, z, diameter), and its error line."""

    DEFAULT_CSS = """
    Row { height: auto; }
    Row Label.name { width: 10; padding: 1 0 0 0; }
    Row Input { width: 12; }
    Row .err { width: 1fr; color: $error; padding: 1 0 0 1; }
    """

    def __init__(
        self,
        name: str,
        values: Iterable[float | None],
        last: str,
        *,
        id: str,
        reach: Reach | None = None,
    ) -> None:
        super().__init__(id=id)
        self.row_name = name
        self.values = list(values)
        self.last = last
        self.reach = reach  # a start or a goal: the arm must reach it

    def compose(self) -> ComposeResult:
        # plain text fields: a letter typed is kept and said, never dropped without a word
        yield Label(self.row_name, classes="name")
        for axis, v in zip(AXES, self.values[:3], strict=True):
            yield Input(_fmt(v), placeholder=axis, validators=[_Finite()], id=f"{self.id}-{axis}")
        if self.last == "pitch":
            yield Input(
                _fmt(self.values[3]), placeholder="pitch°", validators=[_Pitch()],
                id=f"{self.id}-pitch",
            )  # fmt: skip
        else:
            yield Input(
                _fmt(self.values[3]), placeholder="diam.", validators=[_Diameter()],
                id=f"{self.id}-d",
            )  # fmt: skip
        if self.last == "d":
            yield Button("−", id=f"{self.id}-del", classes="del")
        yield Static("", classes="err")

    def error(self, message: str) -> None:
        self.query_one(".err", Static).update(message)

    def error_text(self) -> str:
        return str(self.query_one(".err", Static).render())

    @on(Input.Changed)
    def _typed(self, event: Input.Changed) -> None:
        """As it is typed: the row says what is wrong with it now (or nothing)."""
        event.stop()
        _, _, err = self.read()
        self.error(err or "")

    def read(self) -> tuple[tuple[float, float, float] | None, float | None, str | None]:
        """(xyz, last value, the first field's error, or why the arm cannot reach it)."""
        inputs = list(self.query(Input))
        for inp in inputs:
            res = inp.validate(inp.value)
            if res is not None and not res.is_valid:
                return None, None, f"{inp.placeholder}: {res.failure_descriptions[0]}"
        x, y, z = (float(i.value) for i in inputs[:3])
        last_text = inputs[3].value.strip()
        last = float(last_text) if last_text else None
        if self.reach is not None:
            problem = self.reach((x, y, z), last)
            if problem is not None:
                return None, None, f"{self.row_name}: {problem}"
        return (x, y, z), last, None


class SceneScreen(ModalScreen[Task | None]):
    """Choose a scene file, or edit the task; Apply gives back a validated Task."""

    DEFAULT_CSS = """
    SceneScreen { align: center middle; }
    #dialog {
        width: 96%; max-width: 110; height: 94%;
        border: round $accent; padding: 0 1; background: $surface;
    }
    #files { height: 4; }
    #rows { height: 1fr; }
    #general { color: $error; height: auto; }
    #buttons { height: 3; }
    #buttons Button { margin: 0 1 0 0; }
    """
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("escape", "cancel", "Cancel"),
        Binding("ctrl+s", "apply", "Apply"),
    ]

    def __init__(
        self, task: Task | None, scene_dirs: Iterable[Path], arm: ArmModel | None = None
    ) -> None:
        super().__init__()
        self.initial = task
        model = arm or ArmModel()
        self.reach: Reach = lambda xyz, pitch: reach_problem(model, xyz, pitch)
        self.files = sorted(
            {p.resolve() for d in scene_dirs if d.is_dir() for p in d.glob("*.toml")}
        )
        self._n = 0  # obstacle rows made so far (ids stay unique)

    def compose(self) -> ComposeResult:
        t = self.initial
        with Vertical(id="dialog"):
            yield Label("[b]Scene[/b]: a file (enter loads it), or edit and Apply (ctrl+s)")
            yield OptionList(*[Option(p.name, id=str(p)) for p in self.files], id="files")
            with VerticalScroll(id="rows"):
                s = t.start_cm if t and t.start_cm else (None, None, None)
                g = t.goal_cm if t and t.goal_cm else (None, None, None)
                yield Head(("x cm", "y cm", "z cm", "pitch °"), id="pose-head")
                yield Row(
                    "start", [*s, t.start_pitch_deg if t else None], "pitch", id="start",
                    reach=self.reach,
                )  # fmt: skip
                yield Row(
                    "goal", [*g, t.goal_pitch_deg if t else None], "pitch", id="goal",
                    reach=self.reach,
                )  # fmt: skip
                yield Head(("x cm", "y cm", "z cm", "diameter cm"), id="obstacle-head")
                for o in t.obstacles if t else ():
                    yield self._obstacle_row(o.center_cm, o.diameter_cm)
            yield Static("", id="general")
            with Horizontal(id="buttons"):
                yield Button("Apply", variant="primary", id="apply")
                yield Button("+ obstacle", id="add")
                yield Button("Cancel", id="cancel")

    def _obstacle_row(
        self, c: tuple[float, float, float] | tuple[None, None, None], d: float | None
    ) -> Row:
        self._n += 1
        return Row("obstacle", [*c, d], "d", id=f"obs{self._n}")

    def _obstacle_rows(self) -> list[Row]:
        return [r for r in self.query(Row) if r.last == "d"]

    # ---- actions ---------------------------------------------------------------

    @on(OptionList.OptionSelected, "#files")
    def _load(self, event: OptionList.OptionSelected) -> None:
        path = Path(str(event.option.id))
        try:
            self.dismiss(Task.load(path))
        except SceneError as exc:
            self.query_one("#general", Static).update(str(exc))

    @on(Button.Pressed, "#apply")
    def action_apply(self) -> None:
        task = self.read()
        if task is not None:
            self.dismiss(task)

    @on(Button.Pressed, "#cancel")
    def action_cancel(self) -> None:
        self.dismiss(None)

    @on(Button.Pressed, "#add")
    def _add(self) -> None:
        if len(self._obstacle_rows()) >= MAX_OBSTACLES:
            self.query_one("#general", Static).update(f"at most {MAX_OBSTACLES} obstacles here")
            return
        row = self._obstacle_row((None, None, None), None)
        self.query_one("#rows", VerticalScroll).mount(row)

    @on(Button.Pressed, ".del")
    def _delete(self, event: Button.Pressed) -> None:
        row = event.button.parent
        if isinstance(row, Row):
            row.remove()

    def read(self) -> Task | None:
        """The form as a Task, or None with every error shown on its row."""
        rows = list(self.query(Row))
        for r in rows:
            r.error("")
        general = self.query_one("#general", Static)
        general.update("")
        values = {}
        bad = False
        for r in rows:
            xyz, last, err = r.read()
            if err is not None:
                r.error(err)
                bad = True
            values[r.id] = (xyz, last)
        if bad:
            return None
        start, start_pitch = values["start"]
        goal, goal_pitch = values["goal"]
        obstacles = tuple(
            Obstacle(center_cm=values[r.id][0], diameter_cm=values[r.id][1])  # type: ignore[arg-type]
            for r in self._obstacle_rows()
        )
        t = self.initial
        same = (
            t is not None
            and t.start_cm == start
            and t.goal_cm == goal
            and t.obstacles == obstacles
            and t.start_pitch_deg == start_pitch
            and t.goal_pitch_deg == goal_pitch
        )
        task = Task(
            name=t.name if same and t is not None else (f"{t.name} (edited)" if t else "edited"),
            start_cm=start,
            goal_cm=goal,
            start_pitch_deg=start_pitch,
            goal_pitch_deg=goal_pitch,
            obstacles=obstacles,
            table_z_cm=t.table_z_cm if t else 0.0,
            preset=t.preset if t else "default",
            # the file's unoptimised curve only while nothing changed; else the paper's rule
            initial_cm=t.initial_cm if same and t is not None else None,
        )
        try:
            scene = parse_scene(task.scene_dict())
        except SceneError as exc:
            self._place(str(exc), rows)
            return None
        if task.initial_cm is None:
            task = Task.from_scene(scene, task.name)
        return task

    def _place(self, message: str, rows: list[Row]) -> None:
        """Show a scene rule's reason on the row it names (start, goal, obstacle N)."""
        m = re.match(r"(start|goal)\b", message)
        if m:
            self.query_one(f"#{m.group(1)}", Row).error(message)
            return
        m = re.search(r"obstacles\.(\d+)|obstacle (\d+)", message)
        if m:
            idx = int(m.group(1)) if m.group(1) is not None else int(m.group(2)) - 1
            obs = self._obstacle_rows()
            if 0 <= idx < len(obs):
                obs[idx].error(message)
                return
        self.query_one("#general", Static).update(message)


class DaemonsScreen(ModalScreen[str | None]):
    """The daemons whose `alive` token is on the network: pick the robot to follow."""

    DEFAULT_CSS = """
    DaemonsScreen { align: center middle; }
    #dialog {
        width: 60; height: auto; max-height: 80%;
        border: round $accent; padding: 0 1; background: $surface;
    }
    """
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape", "cancel", "Cancel")]

    def __init__(self, robots: list[str], current: str) -> None:
        super().__init__()
        self.robots = robots
        self.current = current

    def compose(self) -> ComposeResult:
        with Vertical(id="dialog"):
            yield Label("[b]Daemons[/b] on this Zenoh network (enter follows one, escape stays)")
            if not self.robots:
                yield Label("none alive right now")
            yield OptionList(
                *[
                    Option(f"{r}{'  (current)' if r == self.current else ''}", id=r)
                    for r in self.robots
                ],
                id="robots",
            )

    @on(OptionList.OptionSelected, "#robots")
    def _chosen(self, event: OptionList.OptionSelected) -> None:
        self.dismiss(str(event.option.id))

    def action_cancel(self) -> None:
        self.dismiss(None)


class TeachScreen(ModalScreen[str | None]):
    """The name to teach the arm's pose under: judged as it is typed (a point's name)."""

    DEFAULT_CSS = """
    TeachScreen { align: center middle; }
    #dialog {
        width: 60; height: auto;
        border: round $accent; padding: 0 1; background: $surface;
    }
    """
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape", "cancel", "Cancel")]

    def compose(self) -> ComposeResult:
        with Vertical(id="dialog"):
            yield Label("[b]Teach[/b] the arm's pose as it is now (enter stores, escape not)")
            yield Input(placeholder="a name: pick, place_1 …", id="name")
            yield Label("", id="why")

    @on(Input.Submitted, "#name")
    def _named(self, event: Input.Submitted) -> None:
        from pydantic import ValidationError

        from daemon.wire.points import TeachRequest
        from daemon.wire.schema import POINT_NAME_RULE

        try:
            TeachRequest(name=event.value.strip())
        except ValidationError:
            self.query_one("#why", Label).update(f"[red]not a name:[/red] {POINT_NAME_RULE}")
            return
        self.dismiss(event.value.strip())

    def action_cancel(self) -> None:
        self.dismiss(None)

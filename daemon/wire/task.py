"""A task: named points and a sequence of steps (home, move, gripper, wait, repeat) in a
scene, as `cmd/task` carries it (JSON) and task files write it (TOML: daemon/task_file.py,
docs/tasks.md).

One shape for both: a step is an object with exactly one action key (`{"move": "pick",
"approach_cm": 5}`, `{"gripper": "close"}`, `{"wait_s": 0.5}`, `{"home": true}`, `{"repeat":
3, "steps": [...]}`), so a file's task goes on the wire as it reads. A file's `scene =
"file.toml"` is resolved by the loader: the wire carries the obstacles inline. Each step
carries its line in the file (None from a program that sent JSON), and its number, given by
its position when the task is validated: (3, 2) is the second step of the repeat that is
step 3, shown `step 3.2`. Messages name a step so (`Step.where`).

A task is bounded where it is validated, before anything expands it: its repeats may not
make it more than MAX_TASK_STEPS steps (`repeat = 1000000000` is refused at once).

Like schema.py, it imports nothing beyond pydantic, the schema and the workspace bound:
any program can build and send a task.
"""

from __future__ import annotations

import difflib
from collections.abc import Collection, Iterable, Iterator
from typing import Annotated, Any, ClassVar, Literal

from pydantic import ConfigDict, Discriminator, Field, PrivateAttr, Tag, model_validator

from daemon.wire.schema import Obstacle, PointName, Strict, Target
from planner.workspace import WORKSPACE_CM, CoordinateCm

MAX_TASK_STEPS = 10_000
"""Steps a task may run, its repeats expanded (a move with an approach runs as three legs)."""
MAX_WAIT_S = 3600.0  # a longer wait in a task is a typing mistake, not a plan

StepNumber = tuple[int, ...]
"""A step's place, 1-based, outermost first: (3, 2) is step 2 of the repeat at step 3."""


def step_text(number: StepNumber) -> str:
    """`3.2`: a step's number as operators write nested steps (and `task_step` gives it)."""
    return ".".join(str(n) for n in number)


def step_where(number: StepNumber, line: int | None) -> str:
    """`step 3.2 (line 14)`, or `step 3.2` for a step that came without a file: how every
    message names a step."""
    at = f" (line {line})" if line is not None else ""
    return f"step {step_text(number)}{at}"


def did_you_mean(word: str, known: Iterable[str]) -> str:
    """` (did you mean 'x'?)` with the known word closest to a misspelt one, else ''."""
    guess = difflib.get_close_matches(word, list(known), n=1, cutoff=0.6)
    return f" (did you mean '{guess[0]}'?)" if guess else ""


class _Step(Strict):
    """What every step has: its line in the task file and its number (set by the Task)."""

    # a step instance placed twice in a task is copied, so that each copy has its own number
    model_config = ConfigDict(revalidate_instances="always")
    action: ClassVar[str]

    line: Annotated[int, Field(ge=1)] | None = None
    _number: StepNumber = PrivateAttr(default=())

    @property
    def number(self) -> StepNumber:
        return self._number

    @property
    def where(self) -> str:
        return step_where(self._number, self.line)


class HomeStep(_Step):
    """Home the arm, as `cmd/home` does."""

    action: ClassVar[str] = "home"
    home: Literal[True]


def _move_kind(v: Any) -> str | None:
    if isinstance(v, str):
        return "point"
    return "target" if isinstance(v, dict | Target) else None


MoveTarget = Annotated[
    Annotated[PointName, Tag("point")] | Annotated[Target, Tag("target")],
    Discriminator(
        _move_kind,
        custom_error_type="move_target",
        custom_error_message="move takes a point's name, {xyz_cm, pitch_deg} or {joints_deg}",
    ),
]
"""A point's name (the task's own, else a taught one), or a target as `cmd/move` takes it."""


class MoveStep(_Step):
    """A planned move among the obstacles; with `approach_cm`, to the point that far back
    along the tool axis at the target, then straight in along it, and straight back out
    before the next move (or at the end of the task)."""

    action: ClassVar[str] = "move"
    move: MoveTarget
    approach_cm: Annotated[float, Field(gt=0.0, le=WORKSPACE_CM, allow_inf_nan=False)] | None = None


def _gripper_kind(v: Any) -> str | None:
    if isinstance(v, bool):
        return None
    if isinstance(v, str):
        return "action"
    return "mm" if isinstance(v, int | float) else None


GripperSetting = Annotated[
    Annotated[Literal["open", "close"], Tag("action")]
    | Annotated[Annotated[float, Field(ge=0.0, allow_inf_nan=False)], Tag("mm")],
    Discriminator(
        _gripper_kind,
        custom_error_type="gripper_setting",
        custom_error_message="gripper is 'open', 'close' or an opening in mm",
    ),
]


class GripperStep(_Step):
    """Open, close, or open to a width (mm), as `cmd/gripper` does."""

    action: ClassVar[str] = "gripper"
    gripper: GripperSetting


class WaitStep(_Step):
    action: ClassVar[str] = "wait_s"
    wait_s: Annotated[float, Field(ge=0.0, le=MAX_WAIT_S, allow_inf_nan=False)]


class RepeatStep(_Step):
    """Its steps, `repeat` times over."""

    action: ClassVar[str] = "repeat"
    repeat: Annotated[int, Field(ge=1)]
    steps: Annotated[tuple[Step, ...], Field(min_length=1)]


STEP_KINDS: tuple[type[_Step], ...] = (HomeStep, MoveStep, GripperStep, WaitStep, RepeatStep)
ACTIONS: tuple[str, ...] = tuple(kind.action for kind in STEP_KINDS)


def _step_kind(v: Any) -> str | None:
    if isinstance(v, _Step):
        return v.action
    if isinstance(v, dict):
        present = [a for a in ACTIONS if a in v]
        return present[0] if len(present) == 1 else None
    return None


Step = Annotated[
    Annotated[HomeStep, Tag("home")]
    | Annotated[MoveStep, Tag("move")]
    | Annotated[GripperStep, Tag("gripper")]
    | Annotated[WaitStep, Tag("wait_s")]
    | Annotated[RepeatStep, Tag("repeat")],
    Discriminator(
        _step_kind,
        custom_error_type="step_action",
        custom_error_message=f"a step takes exactly one action: {', '.join(ACTIONS)}",
    ),
]
RepeatStep.model_rebuild()


class TaskTable(Strict):
    """The table plane, as a scene file's `[table]`."""

    z_cm: CoordinateCm = 0.0


class Task(Strict):
    """A task as `cmd/task` carries it. `table` None: the daemon's own."""

    name: Annotated[str, Field(min_length=1, max_length=200)]
    obstacles: tuple[Obstacle, ...] = ()
    table: TaskTable | None = None
    points: dict[PointName, Target] = Field(default_factory=dict)
    steps: Annotated[tuple[Step, ...], Field(min_length=1)]

    @model_validator(mode="after")
    def _numbered_and_bounded(self) -> Task:
        _number(self.steps, ())
        total = expanded_steps(self.steps)
        if total > MAX_TASK_STEPS:
            running = 0
            for step in self.steps:  # the step that takes the task past the bound
                running += expanded_steps((step,))
                if running > MAX_TASK_STEPS:
                    how = f"repeat = {step.repeat} " if isinstance(step, RepeatStep) else ""
                    raise ValueError(
                        f"{step.where}: {how}takes the task to {total} steps; a task runs at "
                        f"most {MAX_TASK_STEPS}"
                    )
        return self

    def walk(self) -> Iterator[Step]:
        """Every step once, in file order (a repeat before its steps), not expanded."""
        return _walk(self.steps)

    def unknown_point(self, name: str, taught: Collection[str]) -> str | None:
        """Why `name` names no point (neither the task's nor a taught one), else None. The
        task's own points come first: a taught point of the same name is not used."""
        if name in self.points or name in taught:
            return None
        known = sorted({*self.points, *taught})
        hint = did_you_mean(name, known) or (
            f" (known: {', '.join(known)})" if known else " (the task has no points)"
        )
        return f"no point '{name}'{hint}: neither one of the task's points nor a taught one"


def expanded_steps(steps: Iterable[Step]) -> int:
    """How many steps run, repeats expanded: counted, never expanded (exact, any size)."""
    return sum(
        s.repeat * expanded_steps(s.steps) if isinstance(s, RepeatStep) else 1 for s in steps
    )


def _number(steps: tuple[Step, ...], outer: StepNumber) -> None:
    for k, step in enumerate(steps, 1):
        step._number = (*outer, k)
        if isinstance(step, RepeatStep):
            _number(step.steps, step._number)


def _walk(steps: tuple[Step, ...]) -> Iterator[Step]:
    for step in steps:
        yield step
        if isinstance(step, RepeatStep):
            yield from _walk(step.steps)

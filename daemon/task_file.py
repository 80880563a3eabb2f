"""Task files: TOML text -> a Task (daemon/wire/task.py), every error one line naming the
step by number and by its line in the file (docs/tasks.md).

tomllib gives no line numbers, so the lines are found by scanning the text for the steps'
table headers, `[[steps]]` and `[[steps.steps]]` (nested as deep as repeats go): steps must
be written so, not as inline arrays (`steps = [{...}]`), which are refused for having no
line to name. A `scene = "file.toml"` is read with the scene loader (planner/scene.py),
relative to the task file, and its obstacles join the task's own `[[obstacles]]`.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Collection
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from daemon.wire.schema import describe
from daemon.wire.task import (
    ACTIONS,
    STEP_KINDS,
    MoveStep,
    StepNumber,
    Task,
    did_you_mean,
    step_where,
)
from planner.scene import SceneError, load_scene

# a step's table header at the start of a line: `[[steps]]`, `[[steps.steps]]`, ...
_STEP_HEADER = re.compile(
    r"^[ \t]*\[\[[ \t]*(steps(?:[ \t]*\.[ \t]*steps)*)[ \t]*\]\]", re.MULTILINE
)
_TOP_KEYS = (*Task.model_fields, "scene")
_STEP_KEYS = {k for kind in STEP_KINDS for k in kind.model_fields if k != "line"}


class TaskFileError(ValueError):
    """A task file that cannot be run; the message is one line for a person."""


def load_task(path: str | Path, taught: Collection[str] = ()) -> Task:
    """Read and validate a task file. A move may name a point of the task or one of
    `taught` (the daemon's taught points); any other name is refused."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        why = err.strerror if isinstance(err, OSError) else "not UTF-8 text"
        raise TaskFileError(f"cannot read task file {p}: {why or err}") from None
    try:
        return parse_task(text, p.parent, taught)
    except TaskFileError as err:
        raise TaskFileError(f"{p}: {err}") from None


def parse_task(text: str, base_dir: Path, taught: Collection[str] = ()) -> Task:
    """A task from TOML text; `scene = "..."` is relative to `base_dir`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise TaskFileError(f"not valid TOML: {err}") from None
    for key in data:
        if key not in _TOP_KEYS:
            raise TaskFileError(f"unknown key '{key}'{did_you_mean(key, _TOP_KEYS)}")
    raw_steps = data.get("steps")
    if raw_steps is None or raw_steps == []:
        raise TaskFileError("the task has no steps: add a [[steps]] table")
    lines = step_lines(text)
    steps = _steps(raw_steps, (), "", lines)
    fields = {k: _tuples(v) for k, v in data.items() if k not in ("steps", "scene")}
    if "scene" in data:
        fields.update(_scene(data["scene"], base_dir, fields))
    try:
        task = Task.model_validate({**fields, "steps": steps})
    except ValidationError as err:
        raise TaskFileError(describe(err)) from None
    for step in task.walk():
        if isinstance(step, MoveStep) and isinstance(step.move, str):
            problem = task.unknown_point(step.move, taught)
            if problem is not None:
                raise TaskFileError(f"{step.where}: {problem}")
    return task


def step_lines(text: str) -> dict[StepNumber, int]:
    """The line (1-based) of each step's `[[steps]]` header, by step number, as TOML nests
    them: a `[[steps.steps]]` is the next step of the repeat begun last above it."""
    out: dict[StepNumber, int] = {}
    at: list[int] = []
    for m in _STEP_HEADER.finditer(text):
        depth = m.group(1).count("steps")
        if depth > len(at) + 1:  # no step above to nest in: TOML refuses it, or keys differ
            continue
        at = [*at[:depth]] if depth <= len(at) else [*at, 0]
        at[-1] += 1
        out[tuple(at)] = text.count("\n", 0, m.start()) + 1
    return out


def _steps(
    raw: Any, outer: StepNumber, where: str, lines: dict[StepNumber, int]
) -> tuple[BaseModel, ...]:
    """Each raw step checked and validated on its own, so that its error names it."""
    if not isinstance(raw, list):
        raise TaskFileError(f"{where}steps must be [[steps]] tables, got {raw!r}")
    return tuple(_step(item, (*outer, k), lines) for k, item in enumerate(raw, 1))


def _step(raw: Any, number: StepNumber, lines: dict[StepNumber, int]) -> BaseModel:
    line = lines.get(number)
    where = step_where(number, line)
    if line is None:
        raise TaskFileError(
            f"{where}: write each step as a [[steps]] table ([[steps.steps]] in a repeat), not "
            "an inline array: errors name a step by its table's line"
        )
    if not isinstance(raw, dict):
        raise TaskFileError(f"{where}: a step is a table, got {raw!r}")
    for key in raw:
        if key not in _STEP_KEYS:
            raise TaskFileError(f"{where}: unknown key '{key}'{did_you_mean(key, _STEP_KEYS)}")
    actions = [a for a in ACTIONS if a in raw]
    if not actions:
        raise TaskFileError(f"{where}: no action: give one of {', '.join(ACTIONS)}")
    if len(actions) > 1:
        raise TaskFileError(
            f"{where}: {len(actions)} actions ({', '.join(actions)}): a step does one thing; "
            "write a [[steps]] table for each"
        )
    kind = next(k for k in STEP_KINDS if k.action == actions[0])
    for key in raw:
        if key not in kind.model_fields:
            owners = [k.action for k in STEP_KINDS if key in k.model_fields]
            raise TaskFileError(
                f"{where}: '{key}' goes with {' or '.join(owners)}, not with {kind.action}"
            )
    data = {k: _tuples(v) for k, v in raw.items()}
    if "steps" in raw:
        data["steps"] = _steps(raw["steps"], number, f"{where}: ", lines)
    try:
        return kind.model_validate({**data, "line": line})
    except ValidationError as err:
        raise TaskFileError(f"{where}: {describe(err)}") from None


def _scene(raw: Any, base_dir: Path, fields: dict[str, Any]) -> dict[str, Any]:
    """The scene file's obstacles after the task's own, and its table unless the task
    gives one."""
    if not isinstance(raw, str):
        raise TaskFileError(f"scene must be a scene file's path, got {raw!r}")
    try:
        scene = load_scene(base_dir / raw)
    except SceneError as err:
        raise TaskFileError(f"scene = '{raw}': {err}") from None
    own = fields.get("obstacles", ())
    if not isinstance(own, tuple):
        return {}  # the task's own obstacles are wrong: validating them says how
    centers, diameters = scene.obstacles.centers_cm, scene.obstacles.diameters_cm
    from_scene = tuple(
        {"center_cm": tuple(float(v) for v in c), "diameter_cm": float(d)}
        for c, d in zip(centers, diameters, strict=True)
    )
    out: dict[str, Any] = {"obstacles": (*own, *from_scene)}
    if "table" not in fields:
        out["table"] = {"z_cm": scene.table_z_cm}
    return out


def _tuples(v: Any) -> Any:
    """TOML arrays as tuples, which the strict wire models take (JSON's arrays too)."""
    if isinstance(v, list):
        return tuple(_tuples(x) for x in v)
    if isinstance(v, dict):
        return {k: _tuples(x) for k, x in v.items()}
    return v

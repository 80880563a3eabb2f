"""A journal's motions as typed records: each motion's plan, the scene it was planned in, its
start, its control ticks and its outcome, and the task runs' steps; from the records alone,
so a report needs no daemon.

Scene versions start at 1 again with every daemon start (which journals its scene as version
1), so a plan's scene is the one of its version last recorded before it. Records of
the kinds read here that are not what the daemon writes fail loudly (`JournalFormatError`):
a report from half its records would read as a report of all of them. Fields the daemon
adds later are ignored.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from daemon.wire.schema import Finite, PlanSummary
from planner.input_errors import first_problem
from planner.scene import Obstacles

Counts = tuple[int, int, int, int, int, int]  # controller order (drivers/labvolt5250/joints.py)
Outcome = Literal["done", "aborted", "interrupted"]
NO_OBSTACLES_CM = 1e9  # the plan record's min_clearance_cm when there is no obstacle


class JournalFormatError(ValueError):
    """A record of a kind the report reads is not as the daemon writes it (one line)."""


class _Entry(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True, allow_inf_nan=False)

    t: Finite


class PlanEntry(PlanSummary):
    """A motion's `plan` record: the reply's plan and what the daemon adds to it."""

    t: Finite
    motion_id: str
    scene_version: int
    goal_counts: Counts | None = None

    @property
    def start_cm(self) -> tuple[float, float, float]:
        return self.control_points_cm[0]

    @property
    def goal_cm(self) -> tuple[float, float, float]:
        return self.control_points_cm[-1]


class _ObstacleEntry(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True, allow_inf_nan=False)

    center_cm: tuple[Finite, Finite, Finite]
    diameter_cm: Annotated[float, Field(gt=0, allow_inf_nan=False)]


class _SceneEntry(_Entry):
    version: int
    obstacles: tuple[_ObstacleEntry, ...] = ()
    table_z_cm: Finite | None = None


class _MotionEntry(_Entry):
    motion_id: str


class _DoneEntry(_MotionEntry):
    counts: Counts


class _AbortedEntry(_MotionEntry):
    reason: str | None = None


class _TickEntry(_MotionEntry):
    sent: Counts
    measured: Counts


class _TaskStepEntry(_Entry):
    run_id: str
    index: int
    action: str
    outcome: str | None = None
    motion_id: str | None = None


@dataclass(frozen=True)
class JournalScene:
    """The scene a plan was made in, as its `scene` record says."""

    version: int
    obstacles: Obstacles
    table_z_cm: float | None  # None: a daemon that did not journal it


@dataclass(frozen=True)
class Tick:
    """One control tick of a streaming motion: the setpoint sent and the position read."""

    t_s: float  # Unix s of the position reading
    sent: Counts
    measured: Counts


@dataclass(frozen=True)
class MotionOutcome:
    kind: Outcome
    t_s: float  # when it was journalled (an interruption: at the next daemon start)
    counts: Counts | None  # where a finished motion came to rest
    reason: str | None


@dataclass(frozen=True)
class Motion:
    plan: PlanEntry
    scene: JournalScene | None  # None: no `scene` record of its version
    started_t_s: float | None  # None: refused at its start, nothing moved
    ticks: tuple[Tick, ...]
    outcome: MotionOutcome | None  # None: still running when the journal was read

    @property
    def motion_id(self) -> str:
        return self.plan.motion_id


@dataclass(frozen=True)
class TaskStep:
    run_id: str
    index: int
    action: str
    outcome: str | None
    motion_id: str | None


@dataclass(frozen=True)
class JournalMotions:
    motions: tuple[Motion, ...]  # in the order of their plans
    task_steps: tuple[TaskStep, ...]

    def by_id(self, motion_id: str) -> Motion | None:
        return next((m for m in self.motions if m.motion_id == motion_id), None)

    def last_started(self) -> Motion | None:
        return next((m for m in reversed(self.motions) if m.started_t_s is not None), None)

    def run_ids(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(s.run_id for s in self.task_steps))

    def of_run(self, run_id: str) -> tuple[Motion, ...]:
        """The motions a task run's steps name, in the order of the steps."""
        steps = sorted((s for s in self.task_steps if s.run_id == run_id), key=lambda s: s.index)
        ids = dict.fromkeys(s.motion_id for s in steps if s.motion_id is not None)
        return tuple(m for mid in ids if (m := self.by_id(mid)) is not None)


@dataclass
class _Building:
    plan: PlanEntry
    scene: JournalScene | None
    started_t_s: float | None = None
    ticks: list[Tick] = field(default_factory=list)
    outcome: MotionOutcome | None = None

    def done(self) -> Motion:
        return Motion(self.plan, self.scene, self.started_t_s, tuple(self.ticks), self.outcome)


E = TypeVar("E", bound=BaseModel)


def _parse(model: type[E], rec: Mapping[str, Any]) -> E:
    try:
        return model.model_validate(rec)
    except ValidationError as exc:
        problem = first_problem(exc)
        raise JournalFormatError(
            f"the journal's {rec.get('kind')!r} record at t={rec.get('t')} is not as the daemon "
            f"writes it: {problem.path or 'the record'}: {problem.message}"
        ) from None


def motions_of(records: Iterable[Mapping[str, Any]]) -> JournalMotions:
    """Every motion with a plan record (a `cmd/plan` answer moves nothing: it has no
    motion_id), and every task step, in journal order."""
    scenes: dict[int, JournalScene] = {}
    building: dict[str, _Building] = {}
    steps: list[TaskStep] = []
    for rec in records:
        kind = rec.get("kind")
        if kind == "plan" and "motion_id" not in rec:
            continue
        match kind:
            case "scene":
                s = _parse(_SceneEntry, rec)
                centers = [o.center_cm for o in s.obstacles]
                obstacles = (
                    Obstacles.of_diameters(centers, [o.diameter_cm for o in s.obstacles])
                    if centers
                    else Obstacles.none()
                )
                scenes[s.version] = JournalScene(s.version, obstacles, s.table_z_cm)
            case "plan":
                p = _parse(PlanEntry, rec)
                building[p.motion_id] = _Building(p, scenes.get(p.scene_version))
            case "motion_started":
                m = _parse(_MotionEntry, rec)
                if (b := building.get(m.motion_id)) is not None:
                    b.started_t_s = m.t
            case "motion_tick":
                tick = _parse(_TickEntry, rec)
                if (b := building.get(tick.motion_id)) is not None:
                    b.ticks.append(Tick(tick.t, tick.sent, tick.measured))
            case "motion_done":
                d = _parse(_DoneEntry, rec)
                if (b := building.get(d.motion_id)) is not None:
                    b.outcome = MotionOutcome("done", d.t, d.counts, None)
            case "motion_aborted" | "motion_interrupted":
                a = _parse(_AbortedEntry, rec)
                if (b := building.get(a.motion_id)) is not None:
                    what: Outcome = "aborted" if kind == "motion_aborted" else "interrupted"
                    b.outcome = MotionOutcome(what, a.t, None, a.reason)
            case "task_step":
                st = _parse(_TaskStepEntry, rec)
                steps.append(TaskStep(st.run_id, st.index, st.action, st.outcome, st.motion_id))
            case _:
                pass  # every other kind says nothing about a motion's path
    return JournalMotions(tuple(b.done() for b in building.values()), tuple(steps))

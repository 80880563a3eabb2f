"""A checked task expanded into the flat list of legs its runner executes, in order.

A move is one planned leg; with an approach it is three: planned to the approach point,
straight in along the tool axis to the target, and (before the next move or homing, or at
the end of the task) straight back out to the approach point. Repeats are expanded here,
within the bound the task was validated under (at most 3 * MAX_TASK_STEPS legs). Every leg
names the step it comes from, its line, and the rounds of the repeats around it.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import ClassVar, TypedDict, assert_never

from daemon.task_check import CheckedTask
from daemon.wire.events import TaskAction
from daemon.wire.schema import GripperRequest, Target
from daemon.wire.task import (
    GripperStep,
    HomeStep,
    MoveStep,
    RepeatStep,
    Step,
    StepNumber,
    WaitStep,
    step_where,
)


@dataclass(frozen=True, kw_only=True)
class _Leg:
    step: StepNumber
    line: int | None
    rounds: tuple[int, ...] = ()  # the round (1-based) of each repeat around it, outermost first

    @property
    def where(self) -> str:
        """`step 3.2 (line 14), round 2`: for progress and refusals."""
        rounds = f", round {'.'.join(str(r) for r in self.rounds)}" if self.rounds else ""
        return f"{step_where(self.step, self.line)}{rounds}"


@dataclass(frozen=True, kw_only=True)
class Home(_Leg):
    """Home the arm, as `cmd/home`."""

    action: ClassVar[TaskAction] = "home"


@dataclass(frozen=True, kw_only=True)
class Move(_Leg):
    """To `target`: planned among the obstacles, or (`straight`) along the straight tool-axis
    segment from where the arm is (an approach's way in and out). `point`: the name the step
    moved to, if it named one."""

    action: ClassVar[TaskAction] = "move"
    target: Target
    straight: bool
    point: str | None = None


@dataclass(frozen=True, kw_only=True)
class Gripper(_Leg):
    action: ClassVar[TaskAction] = "gripper"
    command: GripperRequest


@dataclass(frozen=True, kw_only=True)
class Wait(_Leg):
    action: ClassVar[TaskAction] = "wait"
    wait_s: float


Leg = Home | Move | Gripper | Wait


class _At(TypedDict):
    step: StepNumber
    line: int | None
    rounds: tuple[int, ...]


def task_legs(checked: CheckedTask) -> tuple[Leg, ...]:
    """The legs of a checked task, in the order they run."""
    legs: list[Leg] = []
    retreat: list[Move] = []  # the way out of the last approach, until the next move
    for leg in _expand(checked, checked.task.steps, ()):
        if isinstance(leg, Home | Move) and not (isinstance(leg, Move) and leg.straight):
            legs += retreat
            retreat = []
        legs.append(leg)
        if isinstance(leg, Move) and leg.straight:  # in to the target: out again later
            move = checked.moves[leg.step]
            assert move.approach is not None
            out = Move(target=move.approach, straight=True, point=leg.point, **_at_of(leg))
            retreat = [out]
    return (*legs, *retreat)


def _at_of(leg: Leg) -> _At:
    return _At(step=leg.step, line=leg.line, rounds=leg.rounds)


def _expand(
    checked: CheckedTask, steps: tuple[Step, ...], rounds: tuple[int, ...]
) -> Iterator[Leg]:
    for step in steps:
        at = _At(step=step.number, line=step.line, rounds=rounds)
        match step:
            case HomeStep():
                yield Home(**at)
            case MoveStep():
                move = checked.moves[step.number]
                point = step.move if isinstance(step.move, str) else None
                if move.approach is None:
                    yield Move(target=move.target, straight=False, point=point, **at)
                else:
                    yield Move(target=move.approach, straight=False, point=point, **at)
                    yield Move(target=move.target, straight=True, point=point, **at)
            case GripperStep():
                g = step.gripper
                command = GripperRequest(mm=g) if isinstance(g, float) else GripperRequest(action=g)
                yield Gripper(command=command, **at)
            case WaitStep():
                yield Wait(wait_s=step.wait_s, **at)
            case RepeatStep():
                for k in range(1, step.repeat + 1):
                    yield from _expand(checked, step.steps, (*rounds, k))
            case _:
                assert_never(step)

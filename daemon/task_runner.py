"""Tasks run in the daemon (`cmd/task`), never in a client: a client that goes away, or a
network that drops, leaves a task that still ends cleanly.

A task is judged whole before anything moves (daemon/task_check.py: every target's reach,
joint limits and clearance), then takes the motion slot for all of its legs at once (the
loop's core keeps it across the legs' ends), so nobody's move, homing or scene change slips
in between two of its steps. Its scene becomes the daemon's, under that claim. Each leg is
then planned from the arm's measured pose when it starts, like any move. A stop or an
e-stop revokes the claim: the running leg is stopped by the loop at once, and the task ends
`aborted` at that leg, as it does when a leg is refused or fails. Every leg is told on
`events` (`task_step`) and the end (`task_ended`), and journalled.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
import uuid
from dataclasses import dataclass, field
from typing import Literal, assert_never

import numpy as np

from daemon.api import RequestContext, Requester
from daemon.executor import Measured
from daemon.motions import Motions, Slot, goal_of, gripper_width_mm
from daemon.points import PointsFile
from daemon.rooms import Room
from daemon.task_check import TaskProblems, check_task, task_obstacles
from daemon.task_legs import Gripper, Home, Leg, Move, Wait, task_legs
from daemon.wire.events import TaskEndedDetails, TaskStepDetails
from daemon.wire.schema import MoveOptions, MoveRequest, Reply, Target
from daemon.wire.task import HomeStep, Task, step_text
from drivers.labvolt5250.model import JointPosition

AT_TARGET_CM = 0.01  # a move leg's target this close to the tool point: already there
WAIT_POLL_S = 0.05  # a wait leg looks this often whether its task was stopped
MAX_PROBLEMS_SAID = 5  # a refusal lists this many of a task's problems, then counts the rest


@dataclass(eq=False)
class TaskRunner(Room):
    """At most one task at a time, on the daemon's loop."""

    motions: Motions
    points: PointsFile
    _running: asyncio.Task[None] | None = field(init=False, default=None)
    _homing: asyncio.Future[str | None] | None = field(init=False, default=None)

    async def start(self, task: Task, ctx: RequestContext) -> Reply:
        """Judge the task, take the slot for it, and answer `ok` with its run's id once its
        first leg may go (the legs then run on their own)."""
        if self._running is not None and not self._running.done():
            return self.refused(ctx, "busy", "a task is running: stop it first")
        homes_first = isinstance(task.steps[0], HomeStep)  # then it may start unhomed
        refusal = self.sup.refuse_home() if homes_first else self.sup.refuse_motion()
        if refusal is not None:  # before the judging: asked again when the slot is taken
            return self.refused(ctx, refusal.code, refusal.message)
        limit = self.cfg.api.max_obstacles
        if len(task.obstacles) > limit:
            why = f"the task's scene has {len(task.obstacles)} obstacles; at most {limit}"
            return self.refused(ctx, "invalid_request", why + " (api.max_obstacles)")
        table_z = self.cfg.arm.table_z_cm
        if task.table is not None and task.table.z_cm != table_z:
            why = (
                f"the task's table is at z = {task.table.z_cm:g} cm, the daemon's at "
                f"{table_z:g} cm ([arm] table_z_cm): the table is part of the installation"
            )
            return self.refused(ctx, "invalid_request", why)
        taught = {p.name: _pose(p.joints_deg.model_dump(), p.gripper_mm) for p in self.points.all()}
        obstacles = task_obstacles(task)
        # off the daemon's loop: judging a long task takes a while, and a stop must not wait
        checked = await asyncio.to_thread(
            check_task, task, self.cfg.arm, obstacles, self.cfg.planner.margin_cm, taught
        )
        if isinstance(checked, TaskProblems):
            said = "; ".join(str(p) for p in checked.problems[:MAX_PROBLEMS_SAID])
            more = len(checked.problems) - MAX_PROBLEMS_SAID
            said += f" (and {more} more)" if more > 0 else ""
            return self.refused(ctx, checked.problems[0].code, f"task {task.name!r}: {said}")
        legs = task_legs(checked)
        slot = await self.motions.reserve(ctx, keep=True, homes_first=homes_first)
        if isinstance(slot, Reply):
            return slot
        taken = self.motions.set_scene(slot.executor, obstacles, ctx.requester, slot.ticket)
        if taken is not None:
            self.motions.release(slot)
            return self.refused(ctx, taken.code, taken.message)
        version = self.motions.scene.version
        run_id = uuid.uuid4().hex[:12]
        self.journal.safety(
            "task_started", run_id=run_id, name=task.name, legs=len(legs),
            requester=ctx.requester.record(), scene_version=version,
        )  # fmt: skip
        self._running = asyncio.create_task(self._run(run_id, task.name, legs, slot, ctx))
        return Reply(ok=True, run_id=run_id)

    def on_homing_ended(self, why: str | None) -> None:
        """The loop's word on a homing: done (None) or why not."""
        fut, self._homing = self._homing, None
        if fut is not None and not fut.done():
            fut.set_result(why)

    async def close(self) -> None:
        """The daemon stops: a running task ends (the loop has stopped the arm)."""
        if self._running is not None:
            self._running.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._running

    # ------------------------------------------------------------ the legs

    async def _run(
        self, run_id: str, name: str, legs: tuple[Leg, ...], slot: Slot, ctx: RequestContext
    ) -> None:
        done, why, at = 0, "the daemon stopped", legs[0] if legs else None
        try:
            for index, leg in enumerate(legs, start=1):
                at = leg
                self._step(run_id, index, len(legs), leg, "started")
                failure, motion_id = await self._leg(leg, slot, ctx.requester)
                if failure is not None:
                    why = failure
                    self._step(run_id, index, len(legs), leg, "aborted", motion_id, failure)
                    break
                self._step(run_id, index, len(legs), leg, "done", motion_id)
                done = index
        finally:
            self.motions.release(slot)
            outcome: Literal["done", "aborted"] = "done" if done == len(legs) else "aborted"
            step = None if outcome == "done" or at is None else step_text(at.step)
            reason = None if outcome == "done" else why
            details = TaskEndedDetails(
                run_id=run_id, name=name, outcome=outcome, legs_done=done, of=len(legs),
                step=step, reason=reason,
            )  # fmt: skip
            self.journal.safety("task_ended", **details.model_dump())
            self.sink.event(details)

    async def _leg(
        self, leg: Leg, slot: Slot, requester: Requester
    ) -> tuple[str | None, str | None]:
        """Run one leg to its end: (None, motion id) when it arrived, else (why, motion id)."""
        ex = slot.executor
        if not ex.holds(slot.ticket):
            return "stopped before this step (a stop, an e-stop or a fault)", None
        ctx = self._leg_context(requester)
        match leg:
            case Home():
                taken = ex.home(slot.ticket)
                if taken is not None:
                    return taken.message, None
                self._homing = asyncio.get_running_loop().create_future()
                self.sink.mode(self.sup.on_home_started())
                return await self._homing, None
            case Move(target=target, straight=straight):
                if self._already_at(target, ex.measured):  # a program that starts where it ends
                    return None, None
                goal = goal_of(MoveRequest(target=target))
                reply = await self.motions.plan_and_start(
                    ctx, slot, MoveOptions(), goal, straight=straight
                )
                return await self._arrival(reply)
            case Gripper(command=command):
                mm = gripper_width_mm(self.cfg, command)
                reply = await self.motions.start_tool_fixed(ctx, slot, gripper_mm=mm)
                return await self._arrival(reply)
            case Wait(wait_s=wait_s):
                end = time.monotonic() + wait_s
                while (left := end - time.monotonic()) > 0:
                    await asyncio.sleep(min(WAIT_POLL_S, left))
                    if not ex.holds(slot.ticket):
                        return "stopped during the wait (a stop, an e-stop or a fault)", None
                return None, None
            case _:
                assert_never(leg)

    def _already_at(self, target: Target, measured: Measured | None) -> bool:
        """Whether the arm is at `target` already (a move there would be refused as no move)."""
        if measured is None:
            return False
        pose, tol = measured.position, self.cfg.control.position_tolerance_deg
        if target.joints_deg is not None:
            want = target.joints_deg.model_dump()
            return all(abs(getattr(pose, n) - v) <= tol for n, v in want.items())
        if target.xyz_cm is None:
            return False
        off_cm = float(np.linalg.norm(self.cfg.arm.fk(pose) - np.asarray(target.xyz_cm)))
        pitch_ok = target.pitch_deg is None or abs(pose.wrist_pitch - target.pitch_deg) <= tol
        return off_cm < AT_TARGET_CM and pitch_ok

    async def _arrival(self, reply: Reply) -> tuple[str | None, str | None]:
        if not reply.ok or reply.motion_id is None:
            return (reply.error.message if reply.error else "not started"), None
        return await self.motions.ended(reply.motion_id), reply.motion_id

    def _leg_context(self, requester: Requester) -> RequestContext:
        """A leg's own deadline: as long as a move request may wait for its plan and start."""
        now = time.monotonic()
        c, p = self.cfg.control, self.cfg.planner
        budget_s = p.budget_s(p.preset) + c.start_timeout_s + 5.0  # its legs plan p.preset
        return RequestContext("cmd/task", requester, now, now + budget_s)

    def _step(
        self,
        run_id: str,
        index: int,
        of: int,
        leg: Leg,
        outcome: Literal["started", "done", "aborted"],
        motion_id: str | None = None,
        reason: str | None = None,
    ) -> None:
        details = TaskStepDetails(
            run_id=run_id, index=index, of=of, step=step_text(leg.step), line=leg.line,
            action=leg.action, outcome=outcome, motion_id=motion_id, reason=reason,
        )  # fmt: skip
        self.journal.safety("task_step", **details.model_dump())
        self.sink.event(details)


def _pose(joints_deg: dict[str, float], gripper_mm: float) -> JointPosition:
    return JointPosition(**joints_deg, gripper_mm=gripper_mm)

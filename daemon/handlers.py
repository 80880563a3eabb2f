"""The daemon's request handlers: each parses its request, asks the supervisor, hands the work
to the motions (daemon/motions.py) or the control loop, and replies.

No request is accepted that the journal cannot record, and every refusal is journalled with
who asked (daemon/rooms.py). A request answered with an error never moves the arm.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar

from pydantic import BaseModel

from daemon.api import Handler, RequestContext
from daemon.loop_events import EstopSeen, LoopEvent, ResetDone, ResetFailed
from daemon.motions import Motions, goal_of, gripper_width_mm, obstacles_of
from daemon.planning import Goal
from daemon.points import PointsFile, PointsFileError
from daemon.rooms import Room
from daemon.state_publisher import joints_deg, xyz_cm
from daemon.task_runner import TaskRunner
from daemon.wire import api_table
from daemon.wire.points import ForgetRequest, PointsReply, TaughtPoint, TeachRequest
from daemon.wire.schema import (
    EmptyRequest,
    ErrorCode,
    GripperRequest,
    JogRequest,
    MoveOptions,
    MoveRequest,
    Reply,
    RequestError,
    SceneMessage,
    Target,
    parse_request,
)
from daemon.wire.task import Task, did_you_mean
from drivers.labvolt5250.model import JointPosition

M = TypeVar("M", bound=BaseModel)


@dataclass(eq=False)
class Handlers(Room):
    """One handler per command of daemon/wire/api_table.py, served on the daemon's loop."""

    motions: Motions
    on_loop_event: Callable[[LoopEvent], None]
    points: PointsFile
    tasks: TaskRunner
    _reset: asyncio.Future[ResetDone | ResetFailed] | None = field(init=False, default=None)
    # one change of the points file at a time (PointsFile is not thread-safe; reads see the
    # points before a change or after it, never half of one)
    _points_written: asyncio.Lock = field(init=False, default_factory=asyncio.Lock)

    # ------------------------------------------------------------ the table

    def table(self) -> dict[api_table.Query[Any], Handler]:
        """Every command of daemon/wire/api_table.py, its request parsed by the model the
        table gives it (mypy holds each handler's request type to the table's)."""
        return {
            api_table.MOVE: self._parsed(api_table.MOVE, self.on_move),
            api_table.PLAN: self._parsed(api_table.PLAN, self.on_plan),
            api_table.HOME: self._parsed(api_table.HOME, self.on_home),
            api_table.STOP: self._parsed(api_table.STOP, self.on_stop, stop=True),
            # the e-stop's payload is never parsed: an e-stop is never refused
            api_table.ESTOP: self.on_estop,
            api_table.RESET: self._parsed(api_table.RESET, self.on_reset),
            api_table.GRIPPER: self._parsed(api_table.GRIPPER, self.on_gripper),
            api_table.JOG: self._parsed(api_table.JOG, self.on_jog),
            api_table.SET_SCENE: self._parsed(api_table.SET_SCENE, self.on_scene_set),
            api_table.TEACH: self._parsed(api_table.TEACH, self.on_teach),
            api_table.POINTS: self._parsed(api_table.POINTS, self.on_points),
            api_table.FORGET: self._parsed(api_table.FORGET, self.on_forget),
            api_table.TASK: self._parsed(api_table.TASK, self.on_task),
        }

    def _parsed(
        self,
        q: api_table.Query[M],
        handle: Callable[[M, RequestContext], Awaitable[Reply]],
        *,
        stop: bool = False,
    ) -> Handler:
        """A handler of raw payloads: journalled and parsed (`_accept`), then `handle`d."""

        async def serve(payload: bytes | None, ctx: RequestContext) -> Reply:
            req = self._accept(ctx, q.request, payload, stop=stop)
            return req if isinstance(req, Reply) else await handle(req, ctx)

        return serve

    def _accept(
        self, ctx: RequestContext, model: type[M], payload: bytes | None, *, stop: bool = False
    ) -> M | Reply:
        """Journal the request and parse it: the request, or the refusal to send back.

        No request is accepted that the journal cannot record: when its writer falls behind,
        requests are refused `busy` (back-pressure) instead of queueing records without end.
        A `stop` is never refused for that: it moves nothing, and it must always work.
        """
        if not stop and not self.journal.accepting():
            return Reply.refuse("busy", "the journal is behind; try again")
        text = payload.decode("utf-8", "replace")[:2000] if payload else ""
        self.journal.routine("request", key=ctx.key, requester=ctx.requester.record(), payload=text)
        try:
            return parse_request(model, payload)
        except RequestError as exc:
            return self.refused(ctx, "invalid_request", str(exc))

    # ------------------------------------------------------------ motions

    async def on_move(self, req: MoveRequest, ctx: RequestContext) -> Reply:
        resolved = self._taught_target(req, ctx)
        if isinstance(resolved, Reply):
            return resolved
        reply = await self.motions.move(
            ctx, req.options, goal_of(resolved), replace=req.options.replace
        )
        return _naming_the_point(req, reply)

    async def on_plan(self, req: MoveRequest, ctx: RequestContext) -> Reply:
        resolved = self._taught_target(req, ctx)
        if isinstance(resolved, Reply):
            return resolved
        return _naming_the_point(
            req, await self.motions.what_if(ctx, req.options, goal_of(resolved))
        )

    def _taught_target(self, req: MoveRequest, ctx: RequestContext) -> MoveRequest | Reply:
        """A move to a taught point is a move to its joints (the gripper stays as it is)."""
        name = req.target.point
        if name is None:
            return req
        point = self.points.get(name)
        if point is None:
            known = [p.name for p in self.points.all()]
            hint = did_you_mean(name, known) or (
                f" (taught: {', '.join(known)})" if known else " (none is taught yet)"
            )
            return self.refused(ctx, "invalid_request", f"no taught point '{name}'{hint}")
        return req.model_copy(update={"target": Target(joints_deg=point.joints_deg)})

    async def on_gripper(self, req: GripperRequest, ctx: RequestContext) -> Reply:
        return await self.motions.tool_fixed(ctx, gripper_mm=gripper_width_mm(self.cfg, req))

    async def on_jog(self, req: JogRequest, ctx: RequestContext) -> Reply:
        limit = self.cfg.control.jog_max_deg
        if abs(req.delta_deg) > limit:
            why = f"delta_deg {req.delta_deg:g} deg exceeds control.jog_max_deg = {limit:g} deg"
            return self.refused(ctx, "invalid_request", why)
        if req.joint == "wrist_roll":
            return await self.motions.tool_fixed(ctx, roll_delta_deg=req.delta_deg)
        joint, delta = req.joint, req.delta_deg

        def goal(start: JointPosition) -> Goal:
            return replace(start, **{joint: getattr(start, joint) + delta})

        return await self.motions.move(ctx, MoveOptions(), goal)

    # ------------------------------------------------------------ the loop's own commands

    async def on_home(self, _req: EmptyRequest, ctx: RequestContext) -> Reply:
        ex = self.loop_for(ctx, self.sup.refuse_home())
        if isinstance(ex, Reply):
            return ex
        taken = ex.home()  # refused while the motion slot is held: homing clears trajectories
        if taken is not None:
            return self.refused(ctx, taken.code, taken.message)
        self.sink.mode(self.sup.on_home_started())
        return Reply(ok=True)

    async def on_stop(self, _req: EmptyRequest, ctx: RequestContext) -> Reply:
        ex = self.loop_for(ctx)
        if isinstance(ex, Reply):
            return ex
        ex.stop()  # settled here: nothing accepted before this reply moves after it
        self.sink.mode(self.sup.on_stop_requested())
        return Reply(ok=True)

    async def on_estop(self, payload: bytes | None, ctx: RequestContext) -> Reply:
        # the api already latched the e-stop in the executor, on Zenoh's thread; an e-stop
        # is never refused for its payload: stop first, complain never
        text = payload[:800].decode("utf-8", "replace")[:200] if payload else ""
        self.journal.safety("request", key=ctx.key, requester=ctx.requester.record(), payload=text)
        self.on_loop_event(EstopSeen("cmd/estop"))
        return Reply(ok=True)

    async def on_reset(self, _req: EmptyRequest, ctx: RequestContext) -> Reply:
        refusal = self.sup.refuse_reset()
        if refusal is not None:
            return self.refused(ctx, refusal.code, refusal.message)
        if not self.sup.needs_reset():
            return Reply(ok=True, cleared=False)  # nothing latched: no command for the controller
        fut = self._reset
        if fut is None:  # resets coalesce: one SET ESTOP 0 answers them all
            ex = self.loop_for(ctx)
            if isinstance(ex, Reply):
                return ex
            fut = self._reset = asyncio.get_running_loop().create_future()
            ex.reset()
        timeout = self.cfg.serial.reply_timeout_s * 2 + self.cfg.period_s * 4
        try:
            done = await asyncio.wait_for(asyncio.shield(fut), timeout)
        except TimeoutError:
            return self.refused(ctx, "link_down", "the controller did not answer SET ESTOP 0")
        if isinstance(done, ResetFailed):
            code: ErrorCode = "estop_active" if done.refused else "link_down"
            return self.refused(ctx, code, done.message)
        return Reply(ok=True, cleared=True)

    def on_reset_answered(self, done: ResetDone | ResetFailed) -> None:
        """The loop's answer to SET ESTOP 0: every reset waiting for it gets it."""
        waiter, self._reset = self._reset, None
        if waiter is not None and not waiter.done():
            waiter.set_result(done)

    # ------------------------------------------------------------ taught points and tasks

    async def on_teach(self, req: TeachRequest, ctx: RequestContext) -> Reply:
        ex = self.loop_for(ctx, self.sup.refuse_motion())  # homed, still, nothing latched
        if isinstance(ex, Reply):
            return ex
        measured = ex.measured
        if measured is None:
            return self.refused(ctx, "link_down", "no measured position of the arm yet")
        pose = measured.position
        joints = joints_deg(pose)
        assert joints is not None
        point = TaughtPoint(
            name=req.name,
            joints_deg=joints,
            gripper_mm=pose.gripper_mm,
            xyz_cm=xyz_cm(self.cfg.arm.fk(pose)),
            pitch_deg=pose.wrist_pitch,
            taught_at=time.time(),
        )
        try:
            async with self._points_written:  # the file's fsyncs off the daemon's loop
                await asyncio.to_thread(self.points.teach, point)
        except PointsFileError as exc:
            return self.refused(ctx, "invalid_request", str(exc))
        self.journal.safety("point_taught", requester=ctx.requester.record(), **point.model_dump())
        return PointsReply(ok=True, point=point)

    async def on_points(self, _req: EmptyRequest, ctx: RequestContext) -> Reply:
        return PointsReply(ok=True, points=self.points.all())

    async def on_forget(self, req: ForgetRequest, ctx: RequestContext) -> Reply:
        try:
            async with self._points_written:
                point = await asyncio.to_thread(self.points.forget, req.name)
        except PointsFileError as exc:
            return self.refused(ctx, "invalid_request", str(exc))
        if point is None:
            return self.refused(ctx, "invalid_request", f"no taught point '{req.name}'")
        self.journal.safety("point_forgotten", requester=ctx.requester.record(), name=req.name)
        return PointsReply(ok=True, point=point)

    async def on_task(self, task: Task, ctx: RequestContext) -> Reply:
        return await self.tasks.start(task, ctx)

    async def on_scene_set(self, scene: SceneMessage, ctx: RequestContext) -> Reply:
        limit, n = self.cfg.api.max_obstacles, len(scene.obstacles)
        if n > limit:
            why = f"the scene has {n} obstacles; at most {limit} (api.max_obstacles)"
            return self.refused(ctx, "invalid_request", why)
        ex = self.loop_for(ctx, self.sup.refuse_scene_change())
        if isinstance(ex, Reply):
            return ex
        taken = self.motions.set_scene(ex, obstacles_of(scene), ctx.requester)
        if taken is not None:
            return self.refused(ctx, taken.code, taken.message)
        return Reply(ok=True, scene=scene, scene_version=self.motions.scene.version)


def _naming_the_point(req: MoveRequest, reply: Reply) -> Reply:
    """A refused move to a taught point says which point (its pose may no longer be
    reachable or free in the scene as it is now)."""
    name = req.target.point
    if name is None or reply.ok or reply.error is None:
        return reply
    return Reply.refuse(reply.error.code, f"point '{name}': {reply.error.message}")

"""The daemon's motions: one at a time, each under a ticket that holds the control loop's slot.

A motion is accepted atomically. It takes the one motion slot first (`reserve`: the slot is
the loop's core, daemon/loop_core.py; nothing else can move the arm, home it or change the
scene meanwhile); the planner reads the measured pose and the scene when it starts the job,
not when the request arrived (`plan_and_start`); the plan goes to the loop with its ticket,
start pose, scene version and a start deadline, and the loop checks all of them at the tick
its first RUN would leave. The caller is answered `ok` only once that first RUN has left, and
refused (nothing moved) otherwise. A stop revokes the ticket of a motion still being
planned, so it never starts.

The steps take a `Slot` already held (`plan_and_start`, `start_tool_fixed`), and `move` and
`tool_fixed` are the one-step jobs a request runs: reserve, one step, release. A job of
several motions calls the steps under one reservation; for it to hold the slot between them,
the loop's core must keep the slot for the ticket when a step's motion ends (today that end
frees it, so the next step finds its ticket revoked and is refused, nothing moved).
"""

from __future__ import annotations

import asyncio
import itertools
import math
import time
import uuid
from asyncio import Future
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

from daemon.api import RequestContext, Requester
from daemon.config import DaemonConfig
from daemon.executor import Executor
from daemon.loop_core import Refusal, Replaced, Ticket
from daemon.loop_events import StartMotion
from daemon.planning import Goal, PlanJob, Planner
from daemon.rooms import Room
from daemon.state_publisher import xyz_cm
from daemon.streaming import MotionStream
from daemon.supervisor import Refused
from daemon.wire.events import MotionStartedDetails
from daemon.wire.schema import (
    ErrorCode,
    GripperRequest,
    MoveOptions,
    MoveRequest,
    PlanSummary,
    Reply,
    SceneMessage,
)
from drivers.labvolt5250.model import JointLimitViolation, JointPosition
from planner.results import Plan
from planner.scene import Obstacles

GoalOf = Callable[[JointPosition], Goal]
"""A motion's goal, given the pose its plan starts from."""


@dataclass(frozen=True)
class SceneState:
    """The obstacles the daemon plans in, one immutable version at a time."""

    version: int
    obstacles: Obstacles
    message: SceneMessage  # the same obstacles as the wire and the journal give them
    reply: bytes  # the `scene` query's answer, serialised once per version

    @classmethod
    def of_message(cls, version: int, msg: SceneMessage) -> SceneState:
        return cls.of(version, obstacles_of(msg))

    @classmethod
    def of(cls, version: int, obstacles: Obstacles) -> SceneState:
        msg = SceneMessage.of_arrays(obstacles.centers_cm, obstacles.diameters_cm)
        reply = Reply(ok=True, scene=msg, scene_version=version).to_json()
        return cls(version, obstacles, msg, reply)


@dataclass(frozen=True)
class Slot:
    """The motion slot, held by `ticket` in `executor`'s loop until released or its motion
    ends."""

    executor: Executor
    ticket: Ticket


def obstacles_of(msg: SceneMessage) -> Obstacles:
    """The wire's obstacles as the planner's (the one place the two forms meet)."""
    return Obstacles.of_diameters(*msg.arrays())


def goal_of(req: MoveRequest) -> GoalOf:
    """The request's goal, given the pose the plan starts from."""
    t = req.target
    if t.joints_deg is not None:
        j = t.joints_deg
        return lambda start: JointPosition(
            j.base, j.shoulder, j.elbow, j.wrist_pitch, j.wrist_roll, start.gripper_mm
        )
    xyz = t.xyz_cm
    assert xyz is not None
    return lambda start: (xyz, t.pitch_deg)


@dataclass(eq=False)
class Motions(Room):
    """Reserve, plan, start and replace motions; the scene they are planned in."""

    planner: Planner
    scene: SceneState  # replaced whole by cmd/set_scene
    # what the gripper holds, by the width it stopped at when it closed (None: nothing);
    # kept clear of the obstacles and the table by every plan while held
    held_mm: float | None = field(init=False, default=None)
    # one ticket per motion request: its claim on the slot
    _tickets: Iterator[Ticket] = field(init=False, default_factory=lambda: itertools.count(1))
    _starting: dict[str, Future[str | None]] = field(init=False, default_factory=dict)
    _stopped: list[Future[None]] = field(init=False, default_factory=list)  # awaiting rest
    # how a motion ends (None: it arrived; else why not): for who waits, and the last few
    # ends nobody waited for yet
    _ends: dict[str, Future[str | None]] = field(init=False, default_factory=dict)
    _outcomes: dict[str, str | None] = field(init=False, default_factory=dict)

    # ------------------------------------------------------------ one-step jobs

    async def move(
        self, ctx: RequestContext, options: MoveOptions, goal: GoalOf, *, replace: bool = False
    ) -> Reply:
        """Reserve, plan from the pose measured when planning starts, start."""
        slot = await self.reserve(ctx, replace=replace)
        if isinstance(slot, Reply):
            return slot
        try:
            return await self.plan_and_start(ctx, slot, options, goal)
        finally:
            self.release(slot)

    async def tool_fixed(
        self, ctx: RequestContext, *, gripper_mm: float | None = None, roll_delta_deg: float = 0
    ) -> Reply:
        """Reserve and run a roll or gripper motion (see start_tool_fixed)."""
        slot = await self.reserve(ctx)
        if isinstance(slot, Reply):
            return slot
        try:
            return await self.start_tool_fixed(
                ctx, slot, gripper_mm=gripper_mm, roll_delta_deg=roll_delta_deg
            )
        finally:
            self.release(slot)

    async def what_if(self, ctx: RequestContext, options: MoveOptions, goal: GoalOf) -> Reply:
        """Plan from the pose measured now without moving (`cmd/plan`): no slot, not urgent."""
        try:
            plan = await self.planner.plan(
                lambda: self._job(options, goal, self.scene)[0],
                urgent=False,
                deadline=ctx.deadline,
            )
        except Refused as r:
            return self.refused(ctx, r.code, r.message)
        summary = _summary(plan)
        self.journal.routine("plan", key=ctx.key, **summary.model_dump())
        return Reply(ok=True, plan=summary)

    # ------------------------------------------------------------ the slot

    async def reserve(
        self,
        ctx: RequestContext,
        *,
        replace: bool = False,
        keep: bool = False,
        homes_first: bool = False,
    ) -> Slot | Reply:
        """Take the slot with a new ticket, or the refusal. `replace`: take it over from the
        running motion, which is stopped, and wait for the arm to come to rest. `keep`: held
        across its motions' ends until released (a task's); `homes_first`: its first step
        homes the arm, so an unhomed arm may be reserved (as `cmd/home` may)."""
        replace = replace and self.sup.mode == "moving"
        if replace:
            refusal = self.sup.refuse_replace()
        else:
            refusal = self.sup.refuse_home() if homes_first else self.sup.refuse_motion()
        ex = self.loop_for(ctx, refusal)
        if isinstance(ex, Reply):
            return ex
        slot = Slot(ex, next(self._tickets))
        taken = ex.reserve(slot.ticket, replace=replace, keep=keep)
        if isinstance(taken, Refusal):
            return self.refused(ctx, taken.code, taken.message)
        if isinstance(taken, Replaced):
            self.sink.mode(self.sup.on_stop_requested())
            at_rest = False
            try:
                at_rest = await self._came_to_rest()
            finally:
                if not at_rest:  # (cancelled too: the slot is never left held)
                    self.release(slot)
            if not at_rest:
                return self.refused(
                    ctx, "busy", "the running motion did not come to rest to be replaced"
                )
        return slot

    def set_scene(
        self,
        ex: Executor,
        obstacles: Obstacles,
        requester: Requester,
        ticket: Ticket | None = None,
    ) -> Refusal | None:
        """A new scene version, with the loop's consent (refused while something moves or
        the slot is held, but by its holder `ticket`), and on record."""
        version = self.scene.version + 1
        taken = ex.change_scene(version, ticket)
        if taken is not None:
            return taken
        self.scene = SceneState.of(version, obstacles)
        self.record_scene(requester)
        return None

    def record_scene(self, requester: Requester | None = None) -> None:
        """The scene as the journal keeps it (`labvolt report` reads a plan in its scene)."""
        self.journal.safety(
            "scene", version=self.scene.version, table_z_cm=self.cfg.arm.table_z_cm,
            obstacles=[o.model_dump() for o in self.scene.message.obstacles],
            **({"requester": requester.record()} if requester is not None else {}),
        )  # fmt: skip

    def release(self, slot: Slot) -> None:
        """Give the slot back: a no-op once its motion has started (its end frees the slot)."""
        slot.executor.release(slot.ticket)

    async def _came_to_rest(self) -> bool:
        """Wait until the stopped motion is at rest (False: not within settle_timeout_s)."""
        fut: Future[None] = asyncio.get_running_loop().create_future()
        self._stopped.append(fut)
        try:
            await asyncio.wait_for(fut, self.cfg.control.settle_timeout_s)
        except TimeoutError:
            return False
        return True

    # ------------------------------------------------------------ steps under a held slot

    async def plan_and_start(
        self,
        ctx: RequestContext,
        slot: Slot,
        options: MoveOptions,
        goal: GoalOf,
        *,
        straight: bool = False,
    ) -> Reply:
        """Plan from the pose measured when the planner takes the job, then start (`ok` once
        its first RUN has left). `straight`: along the straight segment, unsearched."""
        ex = slot.executor
        scene = self.scene
        start_pose: list[JointPosition] = []

        def build() -> PlanJob | Refused:
            if not ex.holds(slot.ticket):
                return Refused("busy", "a stop or an e-stop came before it was planned")
            problem = self.sup.refuse_motion()
            if problem is not None:
                return Refused(problem.code, problem.message)
            job, start = self._job(options, goal, scene, straight=straight)
            if start is not None:
                start_pose.append(start)
            return job

        try:
            plan = await self.planner.plan(build, urgent=True, deadline=ctx.deadline)
        except Refused as r:
            return self.refused(ctx, r.code, r.message)
        start = start_pose[0]
        end = plan.trajectory.joints_at(plan.trajectory.duration_s)
        target = goal(start)
        roll = target.wrist_roll if isinstance(target, JointPosition) else start.wrist_roll
        goal_pose = JointPosition.from_array(end, roll, start.gripper_mm)
        summary = _summary(plan)
        stream = MotionStream(uuid.uuid4().hex[:12], plan.trajectory, start, goal_pose)
        self.journal.safety(
            "plan", motion_id=stream.motion_id, requester=ctx.requester.record(),
            scene_version=scene.version, **summary.model_dump(),
            goal_counts=list(self.cfg.arm.to_counts(goal_pose)),
        )  # fmt: skip
        return await self._start(ctx, slot, stream, scene.version, summary)

    async def start_tool_fixed(
        self,
        ctx: RequestContext,
        slot: Slot,
        *,
        gripper_mm: float | None = None,
        roll_delta_deg: float = 0,
    ) -> Reply:
        """Roll or gripper only, from the measured pose: the tool point stays put, so no new
        collision is possible and nothing is planned."""
        ex = slot.executor
        measured = ex.measured
        if measured is None:
            return self.refused(ctx, "link_down", "no measured position of the arm yet")
        arm = self.cfg.arm
        try:  # the measured start within its limits to the counts' resolution
            a = arm.measured_start(measured.position)
        except JointLimitViolation as exc:
            return self.refused(
                ctx, "joint_limit", f"the start pose (the arm's measured pose): {exc}"
            )
        b = replace(
            a,
            wrist_roll=a.wrist_roll + roll_delta_deg,
            gripper_mm=a.gripper_mm if gripper_mm is None else gripper_mm,
        )
        try:
            arm.check_limits(b)
        except JointLimitViolation as exc:
            return self.refused(ctx, "joint_limit", str(exc))
        # the target as it lands: on a count within the limits (a full open is the last
        # count at or below the gripper's limit, not the nearest one beyond it)
        landed = arm.on_counts(b)
        b = replace(b, wrist_roll=landed.wrist_roll, gripper_mm=landed.gripper_mm)
        ctl = self.cfg.controller
        dur = max(
            abs(roll_delta_deg) / self.cfg.planner.joint_speed_deg_s,
            abs(b.gripper_mm - a.gripper_mm) / (ctl.max_gripper_speed_mm_s / 2),
            self.cfg.period_s,
        )
        stream = MotionStream.straight(uuid.uuid4().hex[:12], a, b, dur)
        closing = b.gripper_mm < a.gripper_mm
        if b.gripper_mm > a.gripper_mm:
            self.held_mm = None  # the fingers open: whatever they held is let go
        return await self._start(ctx, slot, stream, self.scene.version, None, grip=closing)

    def _job(
        self, options: MoveOptions, goal: GoalOf, scene: SceneState, *, straight: bool = False
    ) -> tuple[PlanJob | Refused, JointPosition | None]:
        """The plan job from the pose measured now (called when the planner takes it)."""
        ex = self.loop_ready()
        measured = ex.measured if isinstance(ex, Executor) else None
        if measured is None:
            return Refused("link_down", "no measured position of the arm yet"), None
        try:  # within its limits to the counts' resolution, and planned from within them
            start = self.cfg.arm.measured_start(measured.position)
        except JointLimitViolation as exc:
            return Refused("joint_limit", f"the start pose (the arm's measured pose): {exc}"), None
        p = self.cfg.planner
        preset = options.preset or p.preset
        job = PlanJob(
            start=start,
            goal=goal(start),
            obstacles=scene.obstacles,
            arm=self.cfg.arm,
            preset=preset,
            margin_cm=p.margin_cm,
            limits=p.timing_limits(),
            speed_scale=options.speed_scale,
            time_budget_s=p.budget_s(preset),
            straight=straight,
            optimise=options.optimise,
            held_radius_cm=0.0 if self.held_mm is None else held_radius_cm(self.held_mm),
        )
        return job, start

    async def _start(
        self,
        ctx: RequestContext,
        slot: Slot,
        stream: MotionStream,
        scene_version: int,
        summary: PlanSummary | None,
        *,
        grip: bool = False,
    ) -> Reply:
        """Hand a planned motion to the loop and answer once its first RUN has left: `ok` only
        if it moves, an error only if it never will."""
        ex, motion_id = slot.executor, stream.motion_id
        if ctx.left_s() <= 0:
            return self.refused(
                ctx, "busy", "the request's deadline passed before the motion could start"
            )
        refusal = self.sup.refuse_motion()
        if refusal is not None:
            return self.refused(ctx, refusal.code, refusal.message)
        c = self.cfg.control
        if stream.duration_s > c.max_motion_s:
            return self.refused(
                ctx,
                "invalid_request",
                f"the motion would take {stream.duration_s:.0f} s, longer than "
                f"control.max_motion_s = {c.max_motion_s:g} s; raise speed_scale",
            )
        fut: Future[str | None] = asyncio.get_running_loop().create_future()
        self._starting[motion_id] = fut
        ex.start_motion(
            slot.ticket,
            StartMotion(stream, scene_version, time.monotonic() + c.start_timeout_s,
                        c.start_tolerance_deg, grip),
        )  # fmt: skip
        try:
            refusal_text = await asyncio.wait_for(asyncio.shield(fut), c.start_timeout_s + 1.0)
        except TimeoutError:
            # settle it with the loop: either it has started (then it is ours: ok) or, once
            # released, it never will
            started = ex.release(slot.ticket) == motion_id
            refusal_text = None if started else "the loop did not take it"
        finally:
            self._starting.pop(motion_id, None)
        if refusal_text is not None:  # a journal failure stopped it: say that, not busy
            code: ErrorCode = "busy" if self.sup.journal_ok else "journal_unavailable"
            return self.refused(ctx, code, f"not started: {refusal_text}")
        self.sink.event(
            MotionStartedDetails(motion_id=motion_id, duration_s=stream.duration_s, key=ctx.key)
        )
        return Reply(ok=True, motion_id=motion_id, plan=summary)

    # ------------------------------------------------------------ the loop's word

    def on_start_settled(self, motion_id: str, refusal: str | None) -> None:
        """The loop started the motion (refusal None) or refused it: tell its waiting caller."""
        fut = self._starting.pop(motion_id, None)
        if fut is not None and not fut.done():
            fut.set_result(refusal)

    def ended(self, motion_id: str) -> Future[str | None]:
        """How the motion `motion_id` ends: None when it arrived, else why it did not (it
        may have ended already: the last few ends nobody asked for are kept)."""
        fut: Future[str | None] = asyncio.get_running_loop().create_future()
        if motion_id in self._outcomes:
            fut.set_result(self._outcomes.pop(motion_id))
        else:
            self._ends[motion_id] = fut
        return fut

    def on_motion_ended(self, motion_id: str, why: str | None) -> None:
        """The loop's word that a motion arrived (None) or was aborted (why)."""
        fut = self._ends.pop(motion_id, None)
        if fut is not None:
            if not fut.done():
                fut.set_result(why)
            return
        self._outcomes[motion_id] = why
        while len(self._outcomes) > 32:
            del self._outcomes[next(iter(self._outcomes))]

    def on_at_rest(self) -> None:
        """A requested stop came to rest: wake every replacement waiting for it."""
        for fut in self._stopped:
            if not fut.done():
                fut.set_result(None)
        self._stopped.clear()


def _summary(plan: Plan) -> PlanSummary:
    return PlanSummary(
        control_points_cm=[xyz_cm(p) for p in plan.control_points_cm],
        piece_degree=plan.piece_degree,
        length_cm=float(plan.length_cm),
        duration_s=float(plan.duration_s),
        min_clearance_cm=float(plan.min_clearance_cm) if plan.min_clearance_cm is not None else 1e9,
        arm_clearance_cm=None if plan.arm_clearance_cm is None else float(plan.arm_clearance_cm),
        plan_time_s=float(plan.plan_time_s),
    )


def gripper_width_mm(cfg: DaemonConfig, req: GripperRequest) -> float:
    """The width a gripper request asks for: its `mm`, or open / close as far as the
    gripper's limits go."""
    if req.mm is not None:
        return req.mm
    lim = cfg.arm.limits.gripper_mm
    return lim.high if req.action == "open" else lim.low


def held_radius_cm(width_mm: float) -> float:
    """The sphere about the tool point that holds a cube gripped at `width_mm` (its edge):
    its half-diagonal. ASSUMED: what the gripper holds is a cube centred between the fingers."""
    return width_mm / 10.0 * math.sqrt(3.0) / 2.0

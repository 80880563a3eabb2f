"""The daemon process: wires config, journal, supervisor, planner, executor and Zenoh API, and
answers the requests. Its rooms: the state publisher (daemon/state_publisher.py), the event
sink (daemon/event_sink.py: the journal, `events` and the log), the control loop
(daemon/executor.py around daemon/loop_core.py).

Everything that decides runs on one asyncio loop (the supervisor is only touched there);
the executor thread and Zenoh's threads hand their events in with call_soon_threadsafe.
Plans run in a worker process (daemon/planning.py) and journal records are written by one
writer thread (daemon/journal.py), so the loop never blocks on planning, fsync, Zenoh or the
serial line.

A motion is accepted atomically. Its request takes the one motion slot first, with a ticket
of its own (the slot is the control loop's core: daemon/loop_core.py; nothing else can move
the arm, home it or change the scene meanwhile); the planner reads the measured pose and the
scene when it starts the job, not when the request arrived; the plan goes to the loop with its
ticket, start pose, scene version and a start deadline, and the loop checks all of them at the
tick its first RUN would leave. The request is answered `ok` only once that first RUN has
left, and refused (nothing moved) otherwise: a request answered with an error never moves the
arm. A stop revokes the ticket of a motion still being planned, so it never starts. A request
whose client has stopped waiting (its deadline) is dropped, not run late.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import itertools
import time
import uuid
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar, assert_never

import structlog
import zenoh
from pydantic import BaseModel

from daemon.api import DaemonApi, Handler, RequestContext, Requester
from daemon.config import DaemonConfig
from daemon.event_sink import EventSink
from daemon.executor import Executor
from daemon.journal import (
    Journal,
    JournalEvent,
    JournalFailed,
    JournalRecovered,
    JournalWriter,
    RecordUnwritable,
)
from daemon.loop_core import Refusal, Replaced, Ticket
from daemon.loop_events import (
    Connected,
    EstopSeen,
    Fault,
    Homed,
    HomingEnded,
    HomingProgress,
    LinkUnavailable,
    LoopEvent,
    MotionAborted,
    MotionDone,
    MotionRefused,
    MotionStarted,
    ResetDone,
    ResetFailed,
    StartMotion,
    Stopped,
    Synced,
)
from daemon.planning import Goal, PlanJob, Planner, PlannerDown, PlannerHealth
from daemon.state_publisher import StatePublisher, xyz_cm
from daemon.streaming import MotionStream
from daemon.supervisor import Refused, Supervisor
from daemon.wire.api_table import (
    ESTOP,
    GRIPPER,
    HOME,
    JOG,
    MOVE,
    PLAN,
    RESET,
    SET_SCENE,
    STOP,
    Query,
)
from daemon.wire.events import (
    ConnectedDetails,
    DisconnectedDetails,
    EstopDetails,
    HomedDetails,
    HomingProgressDetails,
    HomingStoppedDetails,
    MotionAbortedDetails,
    MotionDoneDetails,
    MotionStartedDetails,
    ResetDetails,
)
from daemon.wire.keys import make_zenoh_config
from daemon.wire.schema import (
    EmptyRequest,
    ErrorCode,
    GripperRequest,
    JogRequest,
    MoveOptions,
    MoveRequest,
    PlanSummary,
    Reply,
    RequestError,
    SceneMessage,
    parse_request,
)
from drivers.labvolt5250.model import JointLimitViolation, JointPosition
from planner.results import Plan
from planner.scene import Obstacles

log = structlog.get_logger("daemon")
M = TypeVar("M", bound=BaseModel)


@dataclasses.dataclass(frozen=True)
class SceneState:
    """The obstacles the daemon plans in, one immutable version at a time."""

    version: int
    obstacles: Obstacles
    reply: bytes  # the `scene` query's answer, serialised once per version

    @classmethod
    def of_message(cls, version: int, msg: SceneMessage) -> SceneState:
        """The wire's obstacles as the planner's (the one place the two forms meet)."""
        return cls.of(version, Obstacles.of_diameters(*msg.arrays()))

    @classmethod
    def of(cls, version: int, obstacles: Obstacles) -> SceneState:
        msg = SceneMessage.of_arrays(obstacles.centers_cm, obstacles.diameters_cm)
        return cls(version, obstacles, Reply(ok=True, scene=msg, scene_version=version).to_json())


class Daemon:
    def __init__(
        self,
        cfg: DaemonConfig,
        port: str,
        obstacles: Obstacles | None = None,
        session: zenoh.Session | None = None,
    ) -> None:
        self.cfg = cfg
        self.port = port
        self.scene = SceneState.of(1, obstacles or Obstacles.none())
        self.sup = Supervisor()
        journal = Journal(cfg.journal_path)
        self.recovered = journal.recovered
        self.journal = JournalWriter(journal, cfg.api.journal_backlog, self._from_journal)
        p = cfg.planner
        self.planner = Planner(
            p.queue_size, p.kill_grace_s, p.worker_nice, move_nice=cfg.control.process_nice,
            restart=p.restart_settings(), on_health=self._planner_health,
        )  # fmt: skip
        self._session = session
        self._own_session = session is None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.api: DaemonApi | None = None
        self.executor: Executor | None = None
        self.publisher = StatePublisher(cfg, self.sup, lambda: self.api)
        self.sink = EventSink(self.journal, lambda: self.api)
        self._starting: dict[str, asyncio.Future[str | None]] = {}  # motion id -> refusal
        self._motion_id: str | None = None  # the motion streaming now
        self._tickets = itertools.count(1)  # one per motion request: its claim on the slot
        self._stopped: list[asyncio.Future[None]] = []
        self._reset: asyncio.Future[ResetDone | ResetFailed] | None = None

    # ------------------------------------------------------------ life cycle

    async def run(self, stop: asyncio.Event) -> None:
        self._loop = asyncio.get_running_loop()
        failure = self.journal.failure  # a failure said before there was a loop to tell
        if failure is not None:
            self._on_journal_health(failure)
        z = self.cfg.zenoh
        await self.planner.start()
        try:
            if self._session is None:
                conf = make_zenoh_config(
                    z.mode, z.listen, z.connect, z.config_file, z.multicast_scouting
                )
                self._session = await asyncio.to_thread(zenoh.open, conf)
            for mid in self.recovered:
                log.warning("motion_interrupted", motion_id=mid)
            self.executor = Executor(self.cfg, self.port, self._from_executor, self.publisher.offer)
            self.executor.core.scene_version = self.scene.version
            self.publisher.start()
            self.executor.start()
            self.api = DaemonApi(
                self._session, self.cfg.robot, self._handlers(), self._loop, self.cfg.api,
                estop_now=self.executor.estop, scene_reply=lambda: self.scene.reply,
                record_refusal=self._refused_on_zenoh_thread,
            )  # fmt: skip
            self.journal.safety("daemon_started", port=self.port, robot=self.cfg.robot)
            log.info("daemon_started", port=self.port, robot=self.cfg.robot)
            await stop.wait()
        finally:
            await self.close()

    async def close(self) -> None:
        loop_report: dict[str, Any] | None = None
        api, self.api = self.api, None  # no more state from the loop from here on
        if api is not None:
            api.close()
        if self.executor is not None:
            ex, self.executor = self.executor, None
            await asyncio.to_thread(ex.close)
            loop_report = dataclasses.asdict(ex.stats.report())  # the loop's own measurement
        await asyncio.to_thread(self.publisher.close)
        await self.planner.close()
        if self._own_session and self._session is not None:
            await asyncio.to_thread(self._session.close)
        self.journal.safety(
            "daemon_stopped",
            loop=loop_report,
            journal=dataclasses.asdict(self.journal.stats()),
            refused_busy=api.refused_busy if api else 0,
            planner={"plans": self.planner.plans, "killed": self.planner.kills},
        )
        self.journal.close()
        self.journal.journal.close()
        lost = self.journal.stats().held
        if lost:
            log.error("journal_records_lost", records=lost, reason=str(self.journal.failure))

    # ------------------------------------------------------------ journal -> loop

    def _from_journal(self, event: JournalEvent) -> None:
        """On the journal's writer thread: hand its health over to the loop."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self._on_journal_health, event)
                return
        log.warning("journal_event_without_loop", journal_event=repr(event))

    def _on_journal_health(self, event: JournalEvent) -> None:
        """Nothing moves while the journal cannot record it: on its failure a `journal`
        fault, a running motion or homing stopped; once it writes again motion waits only
        for `reset` (the fault stays latched, like every fault)."""
        sup = self.sup
        match event:
            case JournalFailed(reason=reason):
                if not sup.journal_ok:
                    return  # said already
                log.error("journal_failed", reason=reason)
                if self.executor is not None:  # revokes a motion being planned, too
                    self.executor.stop()
                self.sink.mode(sup.on_journal_failed(reason))
                self.sink.fault("journal", reason)
            case JournalRecovered(gap=gap):
                sup.on_journal_recovered()
                log.warning("journal_recovered", **dataclasses.asdict(gap))
            case RecordUnwritable(kind=kind, error=error):
                log.error("journal_record_unwritable", kind=kind, error=error)
            case _:
                assert_never(event)

    def _planner_health(self, health: PlannerHealth) -> None:
        """The planner's word on its worker (daemon/planning.py). Down is a daemon fault, a
        `fault` event and a journal record, but not the arm's mode: the planner refuses plans
        itself meanwhile, and stop, e-stop, home and the gripper still work. Back up is said
        in the journal and the log."""
        if isinstance(health, PlannerDown):
            log.error("planner_down", reason=health.reason)
            self.sink.fault("planner", health.reason)
        else:
            log.info("planner_up", down_s=round(health.down_s, 3))
            self.journal.safety("planner_up", down_s=round(health.down_s, 3))

    # ------------------------------------------------------------ executor -> loop

    def _from_executor(self, event: LoopEvent) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._on_loop_event, event)

    def _on_loop_event(self, ev: LoopEvent) -> None:
        sup, safety = self.sup, self.journal.safety
        match ev:
            case Connected(homing_kept=kept, why=why):
                if self.executor is not None and self.sink.events_sent == 0:  # once: how it runs
                    log.info("realtime", threads=self.executor.realtime)
                self.sink.mode(sup.on_connected(kept))
                self.sink.event(ConnectedDetails(port=self.port, homing_kept=kept, why=why))
            case Synced():
                sup.on_synced()
            case LinkUnavailable(message=msg):
                t = sup.on_link_down(msg)
                self.sink.mode(t)
                self.sink.event(DisconnectedDetails(message=msg))
                if t is not None and t.new == "fault":  # a typed fault, like every other
                    self.sink.fault("link_down", msg)
            case HomingProgress(step=step, index=i, total=total):
                sup.on_home_progress(i, total)
                self.sink.event(HomingProgressDetails(step=step, index=i, total=total))
            case Homed():
                self.sink.mode(sup.on_home_done())
                self.sink.event(HomedDetails())
            case HomingEnded(message=msg, stopped=stopped):
                ended = sup.on_home_ended(msg)  # None: a fault or e-stop already said why
                self.sink.mode(ended)
                safety("homing_stopped", message=msg)
                self.sink.event(HomingStoppedDetails(message=msg, stopped=stopped))
                if ended is not None and not stopped:
                    self.sink.mode(sup.on_fault("home_failed", msg))
                    self.sink.fault("home_failed", msg)
            case MotionStarted(motion_id=mid):
                self._motion_id = mid
                self.sink.mode(sup.on_motion_started())
                safety("motion_started", motion_id=mid)
                self._resolve_start(mid, None)
            case MotionRefused(motion_id=mid, message=msg):
                self._resolve_start(mid, msg)
            case MotionDone(motion_id=mid, counts=counts):
                self._end_motion(mid)
                self.sink.mode(sup.on_motion_finished())
                safety("motion_done", motion_id=mid, counts=list(counts))
                self.sink.event(MotionDoneDetails(motion_id=mid, counts=counts))
            case MotionAborted(motion_id=mid, reason=reason, outcome=outcome):
                self._end_motion(mid)
                safety("motion_aborted", motion_id=mid, reason=reason, outcome=outcome)
                self.sink.event(MotionAbortedDetails(motion_id=mid, reason=reason, outcome=outcome))
            case Stopped(counts=counts):
                self.sink.mode(sup.on_motion_finished())
                for fut in self._stopped:
                    if not fut.done():
                        fut.set_result(None)
                self._stopped.clear()
            case EstopSeen(source=source):
                self.sink.mode(sup.on_estop(source))
                safety("estop", source=source)
                self.sink.event(EstopDetails(source=source))
            case Fault(kind=kind, message=msg):
                self.sink.mode(sup.on_fault(kind, msg))
                self.sink.fault(kind, msg)
            case ResetDone() | ResetFailed():
                if isinstance(ev, ResetDone):
                    self.sink.mode(sup.on_reset())
                    self.sink.event(ResetDetails())
                waiter, self._reset = self._reset, None
                if waiter is not None and not waiter.done():
                    waiter.set_result(ev)
            case _:
                assert_never(ev)

    def _resolve_start(self, motion_id: str, refusal: str | None) -> None:
        """Tell the request waiting for its motion how the start went."""
        fut = self._starting.pop(motion_id, None)
        if fut is not None and not fut.done():
            fut.set_result(refusal)

    def _end_motion(self, motion_id: str) -> None:
        """(The slot is the loop's: it was freed with the motion's end, if it was this one's.)"""
        if motion_id == self._motion_id:
            self._motion_id = None

    # ------------------------------------------------------------ the loop

    def _loop_ready(self) -> Executor | str:
        """The control loop, or why there is none."""
        ex = self.executor
        return "the control loop is not running" if ex is None else ex

    # ------------------------------------------------------------ handlers

    def _handlers(self) -> dict[Query[Any], Handler]:
        """Every command of daemon/wire/api_table.py, its request parsed by the model the
        table gives it (mypy holds each handler's request type to the table's)."""
        return {
            MOVE: self._parsed(MOVE, self.on_move),
            PLAN: self._parsed(PLAN, self.on_plan),
            HOME: self._parsed(HOME, self.on_home),
            STOP: self._parsed(STOP, self.on_stop, stop=True),
            ESTOP: self.on_estop,  # its payload is never parsed: an e-stop is never refused
            RESET: self._parsed(RESET, self.on_reset),
            GRIPPER: self._parsed(GRIPPER, self.on_gripper),
            JOG: self._parsed(JOG, self.on_jog),
            SET_SCENE: self._parsed(SET_SCENE, self.on_scene_set),
        }

    def _parsed(
        self,
        q: Query[M],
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
            return self._refused(ctx, "invalid_request", str(exc))

    def _refused_on_zenoh_thread(
        self, key: str, requester: Requester, code: str, message: str
    ) -> None:
        """A refusal the api decided on Zenoh's thread (wildcard, oversize, busy for load)."""
        self.journal.routine(
            "refused", key=key, requester=requester.record(), code=code, message=message
        )

    def _refused(self, ctx: RequestContext, code: ErrorCode, message: str) -> Reply:
        self.journal.routine(
            "refused", key=ctx.key, requester=ctx.requester.record(), code=code, message=message
        )
        return Reply.refuse(code, message)

    async def on_move(self, req: MoveRequest, ctx: RequestContext) -> Reply:
        return await self._motion(ctx, req.options, self._target(req), replace=req.options.replace)

    async def on_plan(self, req: MoveRequest, ctx: RequestContext) -> Reply:
        target = self._target(req)
        try:
            plan = await self.planner.plan(
                lambda: self._job(req.options, target, self.scene)[0],
                urgent=False,
                deadline=ctx.deadline,
            )
        except Refused as r:
            return self._refused(ctx, r.code, r.message)
        summary = _summary(plan)
        self.journal.routine("plan", key=ctx.key, **summary.model_dump())
        return Reply(ok=True, plan=summary)

    def _target(self, req: MoveRequest) -> Callable[[JointPosition], Goal]:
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

    def _job(
        self, options: MoveOptions, target: Callable[[JointPosition], Goal], scene: SceneState
    ) -> tuple[PlanJob | Refused, JointPosition | None]:
        """The plan job from the pose measured now (called when the planner takes it)."""
        ex = self.executor
        measured = ex.measured if ex is not None else None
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
            goal=target(start),
            obstacles=scene.obstacles,
            arm=self.cfg.arm,
            preset=preset,
            margin_cm=p.margin_cm,
            limits=p.timing_limits(),
            speed_scale=options.speed_scale,
            time_budget_s=p.budget_s(preset),
        )
        return job, start

    async def _motion(
        self,
        ctx: RequestContext,
        options: MoveOptions,
        target: Callable[[JointPosition], Goal],
        *,
        replace: bool = False,
    ) -> Reply:
        """Reserve, plan from the pose measured when planning starts, start (see module doc)."""
        replace = replace and self.sup.mode == "moving"
        refusal = self.sup.refuse_replace() if replace else self.sup.refuse_motion()
        if refusal is not None:
            return self._refused(ctx, refusal.code, refusal.message)
        ex = self._loop_ready()
        if isinstance(ex, str):
            return self._refused(ctx, "fault", ex)
        ticket = next(self._tickets)
        taken = ex.reserve(ticket, replace=replace)
        if taken is not None and not isinstance(taken, Replaced):
            return self._refused(ctx, taken.code, taken.message)
        try:
            if isinstance(taken, Replaced):
                self.sink.mode(self.sup.on_stop_requested())
                if not await self._came_to_rest():
                    return self._refused(
                        ctx, "busy", "the running motion did not come to rest to be replaced"
                    )
            scene = self.scene
            start_pose: list[JointPosition] = []

            def build() -> PlanJob | Refused:
                if not ex.holds(ticket):
                    return Refused("busy", "a stop or an e-stop came before it was planned")
                problem = self.sup.refuse_motion()
                if problem is not None:
                    return Refused(problem.code, problem.message)
                job, start = self._job(options, target, scene)
                if start is not None:
                    start_pose.append(start)
                return job

            try:
                plan = await self.planner.plan(build, urgent=True, deadline=ctx.deadline)
            except Refused as r:
                return self._refused(ctx, r.code, r.message)
            start = start_pose[0]
            end = plan.trajectory.joints_at(plan.trajectory.duration_s)
            goal = target(start)
            roll = goal.wrist_roll if isinstance(goal, JointPosition) else start.wrist_roll
            goal_pose = JointPosition.from_array(end, roll, start.gripper_mm)
            summary = _summary(plan)
            stream = MotionStream(uuid.uuid4().hex[:12], plan.trajectory, start, goal_pose)
            self.journal.safety(
                "plan", motion_id=stream.motion_id, requester=ctx.requester.record(),
                scene_version=scene.version, **summary.model_dump(),
                goal_counts=list(self.cfg.arm.to_counts(goal_pose)),
            )  # fmt: skip
            return await self._start(ctx, ex, ticket, stream, scene.version, summary)
        finally:
            ex.release(ticket)  # a no-op once its motion has started (its end frees the slot)

    async def _came_to_rest(self) -> bool:
        """Wait until the stopped motion is at rest (False: not within settle_timeout_s)."""
        assert self._loop is not None
        fut: asyncio.Future[None] = self._loop.create_future()
        self._stopped.append(fut)
        try:
            await asyncio.wait_for(fut, self.cfg.control.settle_timeout_s)
        except TimeoutError:
            return False
        return True

    async def _start(
        self,
        ctx: RequestContext,
        ex: Executor,
        ticket: Ticket,
        stream: MotionStream,
        scene_version: int,
        summary: PlanSummary | None,
    ) -> Reply:
        """Hand a planned motion to the loop and answer once its first RUN has left: `ok` only
        if it moves, an error only if it never will."""
        motion_id = stream.motion_id
        if ctx.left_s() <= 0:
            return self._refused(
                ctx, "busy", "the request's deadline passed before the motion could start"
            )
        refusal = self.sup.refuse_motion()
        if refusal is not None:
            return self._refused(ctx, refusal.code, refusal.message)
        if stream.duration_s > self.cfg.control.max_motion_s:
            return self._refused(
                ctx,
                "invalid_request",
                f"the motion would take {stream.duration_s:.0f} s, longer than "
                f"control.max_motion_s = {self.cfg.control.max_motion_s:g} s; raise speed_scale",
            )
        assert self._loop is not None
        fut: asyncio.Future[str | None] = self._loop.create_future()
        self._starting[motion_id] = fut
        c = self.cfg.control
        ex.start_motion(
            ticket,
            StartMotion(stream, scene_version, time.monotonic() + c.start_timeout_s,
                        c.start_tolerance_deg),
        )  # fmt: skip
        try:
            refused = await asyncio.wait_for(asyncio.shield(fut), c.start_timeout_s + 1.0)
        except TimeoutError:
            # settle it with the loop: either it has started (then it is ours: ok) or, once
            # released, it never will
            refused = None if ex.release(ticket) == motion_id else "the loop did not take it"
        finally:
            self._starting.pop(motion_id, None)
        if refused is not None:  # a journal failure stopped it: say that, not busy
            code: ErrorCode = "busy" if self.sup.journal_ok else "journal_unavailable"
            return self._refused(ctx, code, f"not started: {refused}")
        self.sink.event(
            MotionStartedDetails(motion_id=motion_id, duration_s=stream.duration_s, key=ctx.key)
        )
        return Reply(ok=True, motion_id=motion_id, plan=summary)

    async def on_home(self, _req: EmptyRequest, ctx: RequestContext) -> Reply:
        refusal = self.sup.refuse_home()
        if refusal is not None:
            return self._refused(ctx, refusal.code, refusal.message)
        ex = self._loop_ready()
        if isinstance(ex, str):
            return self._refused(ctx, "fault", ex)
        taken = ex.home()  # refused while the motion slot is held: homing clears trajectories
        if taken is not None:
            return self._refused(ctx, taken.code, taken.message)
        self.sink.mode(self.sup.on_home_started())
        return Reply(ok=True)

    async def on_stop(self, _req: EmptyRequest, ctx: RequestContext) -> Reply:
        ex = self._loop_ready()
        if isinstance(ex, str):
            return self._refused(ctx, "fault", ex)
        ex.stop()  # settled here: nothing accepted before this reply moves after it
        self.sink.mode(self.sup.on_stop_requested())
        return Reply(ok=True)

    async def on_estop(self, payload: bytes | None, ctx: RequestContext) -> Reply:
        # the api already latched the e-stop in the executor, on Zenoh's thread; an e-stop
        # is never refused for its payload: stop first, complain never
        text = payload[:800].decode("utf-8", "replace")[:200] if payload else ""
        self.journal.safety("request", key=ctx.key, requester=ctx.requester.record(), payload=text)
        self._on_loop_event(EstopSeen("cmd/estop"))
        return Reply(ok=True)

    async def on_reset(self, _req: EmptyRequest, ctx: RequestContext) -> Reply:
        refusal = self.sup.refuse_reset()
        if refusal is not None:
            return self._refused(ctx, refusal.code, refusal.message)
        if not self.sup.needs_reset():
            return Reply(ok=True, cleared=False)  # nothing latched: no command for the controller
        assert self._loop is not None
        fut = self._reset
        if fut is None:  # resets coalesce: one SET ESTOP 0 answers them all
            ex = self._loop_ready()
            if isinstance(ex, str):
                return self._refused(ctx, "fault", ex)
            fut = self._reset = self._loop.create_future()
            ex.reset()
        timeout = self.cfg.serial.reply_timeout_s * 2 + self.cfg.period_s * 4
        try:
            done = await asyncio.wait_for(asyncio.shield(fut), timeout)
        except TimeoutError:
            return self._refused(ctx, "link_down", "the controller did not answer SET ESTOP 0")
        if isinstance(done, ResetFailed):
            code: ErrorCode = "estop_active" if done.refused else "link_down"
            return self._refused(ctx, code, done.message)
        return Reply(ok=True, cleared=True)

    async def on_gripper(self, req: GripperRequest, ctx: RequestContext) -> Reply:
        lim = self.cfg.arm.limits.gripper_mm
        mm = req.mm if req.mm is not None else (lim.high if req.action == "open" else lim.low)
        return await self._straight(ctx, gripper_mm=mm)

    async def on_jog(self, req: JogRequest, ctx: RequestContext) -> Reply:
        limit = self.cfg.control.jog_max_deg
        if abs(req.delta_deg) > limit:
            return self._refused(
                ctx,
                "invalid_request",
                f"delta_deg {req.delta_deg:g} deg exceeds control.jog_max_deg = {limit:g} deg",
            )
        if req.joint == "wrist_roll":
            return await self._straight(ctx, roll_delta=req.delta_deg)
        joint, delta = req.joint, req.delta_deg

        def target(start: JointPosition) -> Goal:
            return dataclasses.replace(start, **{joint: getattr(start, joint) + delta})

        return await self._motion(ctx, MoveOptions(), target)

    async def _straight(
        self, ctx: RequestContext, gripper_mm: float | None = None, roll_delta: float = 0
    ) -> Reply:
        """Roll or gripper only: the tool point stays, so no new collision is possible."""
        refusal = self.sup.refuse_motion()
        if refusal is not None:
            return self._refused(ctx, refusal.code, refusal.message)
        ex = self._loop_ready()
        if isinstance(ex, str):
            return self._refused(ctx, "fault", ex)
        ticket = next(self._tickets)
        taken = ex.reserve(ticket)  # (never Replaced: no replace asked)
        if isinstance(taken, Refusal):
            return self._refused(ctx, taken.code, taken.message)
        try:
            measured = ex.measured
            if measured is None:
                return self._refused(ctx, "link_down", "no measured position of the arm yet")
            arm = self.cfg.arm
            try:  # the measured start within its limits to the counts' resolution
                a = arm.measured_start(measured.position)
            except JointLimitViolation as exc:
                return self._refused(
                    ctx, "joint_limit", f"the start pose (the arm's measured pose): {exc}"
                )
            b = dataclasses.replace(
                a,
                wrist_roll=a.wrist_roll + roll_delta,
                gripper_mm=a.gripper_mm if gripper_mm is None else gripper_mm,
            )
            try:
                arm.check_limits(b)
            except JointLimitViolation as exc:
                return self._refused(ctx, "joint_limit", str(exc))
            # the target as it lands: on a count within the limits (a full open is the last
            # count at or below the gripper's limit, not the nearest one beyond it)
            landed = arm.on_counts(b)
            b = dataclasses.replace(b, wrist_roll=landed.wrist_roll, gripper_mm=landed.gripper_mm)
            ctl = self.cfg.controller
            dur = max(
                abs(roll_delta) / self.cfg.planner.joint_speed_deg_s,
                abs(b.gripper_mm - a.gripper_mm) / (ctl.max_gripper_speed_mm_s / 2),
                self.cfg.period_s,
            )
            stream = MotionStream.straight(uuid.uuid4().hex[:12], a, b, dur)
            return await self._start(ctx, ex, ticket, stream, self.scene.version, None)
        finally:
            ex.release(ticket)  # a no-op once its motion has started (its end frees the slot)

    async def on_scene_set(self, scene: SceneMessage, ctx: RequestContext) -> Reply:
        limit = self.cfg.api.max_obstacles
        if len(scene.obstacles) > limit:
            return self._refused(
                ctx,
                "invalid_request",
                f"the scene has {len(scene.obstacles)} obstacles; at most {limit} "
                "(api.max_obstacles)",
            )
        refusal = self.sup.refuse_scene_change()
        if refusal is not None:
            return self._refused(ctx, refusal.code, refusal.message)
        ex = self._loop_ready()
        if isinstance(ex, str):
            return self._refused(ctx, "fault", ex)
        taken = ex.change_scene(self.scene.version + 1)  # refused while the slot is held
        if taken is not None:
            return self._refused(ctx, taken.code, taken.message)
        self.scene = SceneState.of_message(self.scene.version + 1, scene)
        self.journal.safety(
            "scene", requester=ctx.requester.record(), version=self.scene.version,
            obstacles=[o.model_dump() for o in scene.obstacles],
        )  # fmt: skip
        return Reply(ok=True, scene=scene, scene_version=self.scene.version)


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

"""The daemon process: wires config, journal, supervisor, planner, executor and Zenoh API.

Everything that decides runs on one asyncio loop (the supervisor is only touched there);
the executor thread and Zenoh's threads hand their events in with call_soon_threadsafe.
Planning runs in a worker thread (asyncio.to_thread) and journal writes in a single
writer thread, so the loop never blocks on planning, fsync, Zenoh or the serial line.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import importlib
import json
import time
import uuid
from typing import Any, TypeVar

import numpy as np
import structlog
import zenoh
from pydantic import BaseModel

from daemon.api import DaemonApi, make_zenoh_config
from daemon.config import DaemonConfig
from daemon.executor import Executor, Snapshot
from daemon.journal import Journal
from daemon.schema import (
    EmptyRequest,
    ErrorInfo,
    Event,
    GripperRequest,
    JogRequest,
    LinkStats,
    MotionInfo,
    MoveRequest,
    PlanSummary,
    Reply,
    RequestError,
    SceneMessage,
    State,
    StateJoints,
    parse_request,
)
from daemon.streaming import MotionStream
from daemon.supervisor import Supervisor, Transition
from drivers.labvolt5250.model import IKError, JointLimitViolation, JointPosition, Unreachable
from planner.clearance import curve_sphere_clearance
from planner.scene import Sphere

log = structlog.get_logger("daemon")
M = TypeVar("M", bound=BaseModel)


def goal_collision(xyz: Any, obstacles: tuple[Sphere, ...], margin_cm: float) -> str | None:
    """Which obstacle (with the margin) holds the goal's tool point, in words; None if none.

    A goal there is the request's own problem (`collision`), not the obstacles' blocking
    every path (`no_path`), so it is told apart before planning. The clearance is the
    planner's exact one (a point is a Bezier curve of degree 0).
    """
    if not obstacles:
        return None
    p = np.asarray(xyz, dtype=float).reshape(3)
    centers = np.array([o.center_cm for o in obstacles])
    radii = np.array([o.radius_cm for o in obstacles])
    gaps = curve_sphere_clearance(p[None], centers, radii)[0]
    i = int(np.argmin(gaps))
    gap = float(gaps[i])
    if gap >= margin_cm:
        return None
    where = "inside" if gap < 0 else f"{gap:.2f} cm from (margin {margin_cm:g} cm)"
    c = obstacles[i].center_cm
    return (
        f"the goal ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) cm is {where} obstacle {i + 1} "
        f"(centre ({c[0]:g}, {c[1]:g}, {c[2]:g}) cm, diameter {2 * obstacles[i].radius_cm:g} cm)"
    )


class _Trajectory:
    """A straight joint-space line (roll/gripper-only moves, which the planner rejects)."""

    def __init__(self, a: JointPosition, b: JointPosition, duration: float) -> None:
        self.a, self.b = a.as_array(), b.as_array()
        self.duration_s = duration

    def joints_at(self, t: float) -> np.ndarray:
        f = min(max(t / self.duration_s, 0.0), 1.0) if self.duration_s > 0 else 1.0
        return self.a + (self.b - self.a) * f


class Daemon:
    def __init__(
        self,
        cfg: DaemonConfig,
        port: str,
        obstacles: tuple[Sphere, ...] = (),
        session: zenoh.Session | None = None,
    ) -> None:
        self.cfg = cfg
        self.port = port
        self.obstacles = obstacles
        self.sup = Supervisor(cfg.controller.keep_home_after_link_loss)
        self.journal = Journal(cfg.journal)
        self._jpool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="journal")
        self._session = session
        self._own_session = session is None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.api: DaemonApi | None = None
        self.executor: Executor | None = None
        self._state_seq = 0
        self._event_seq = 0
        self._waiters: dict[str, list[asyncio.Future[dict[str, Any]]]] = {}
        self._motion_id: str | None = None
        self.request_times: dict[str, float] = {}  # motion id -> monotonic time accepted

    # ------------------------------------------------------------ life cycle

    async def run(self, stop: asyncio.Event) -> None:
        self._loop = asyncio.get_running_loop()
        z = self.cfg.zenoh
        if self._session is None:
            conf = make_zenoh_config(
                z.mode, z.listen, z.connect, z.config_file, z.multicast_scouting
            )
            self._session = await asyncio.to_thread(zenoh.open, conf)
        # import the planner (numpy/scipy) now, not inside the first cmd/move's time budget
        await asyncio.to_thread(importlib.import_module, "planner.plan")
        for mid in self.journal.recovered:
            log.warning("motion_interrupted", motion_id=mid)
        self.api = DaemonApi(self._session, self.cfg.robot, self._handlers(), self._loop)
        self.executor = Executor(self.cfg, self.port, self._from_executor, self._publish_state)
        self.executor.start()
        self._journal("daemon_started", port=self.port, robot=self.cfg.robot)
        log.info("daemon_started", port=self.port, robot=self.cfg.robot)
        try:
            await stop.wait()
        finally:
            await self.close()

    async def close(self) -> None:
        loop_report: dict[str, Any] | None = None
        if self.executor is not None:
            ex, self.executor = self.executor, None
            await asyncio.to_thread(ex.close)
            loop_report = dataclasses.asdict(ex.stats.report())  # the loop's own measurement
        if self.api is not None:
            self.api.close()
            self.api = None
        if self._own_session and self._session is not None:
            await asyncio.to_thread(self._session.close)
        self._journal("daemon_stopped", loop=loop_report)
        self._jpool.shutdown(wait=True)
        self.journal.close()

    # ------------------------------------------------------------ executor -> loop

    def _from_executor(self, kind: str, details: dict[str, Any]) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._on_exec_event, kind, details)

    def _on_exec_event(self, kind: str, d: dict[str, Any]) -> None:
        sup = self.sup
        if kind == "connected":
            self._mode(sup.on_connected())
            self._event("connected", port=self.port)
        elif kind == "synced":
            sup.on_synced()
        elif kind == "link_down":
            self._mode(sup.on_link_down(d.get("message", "")))
            self._event("disconnected", message=d.get("message", ""))
        elif kind == "homed":
            self._mode(sup.on_home_done())
            self._event("homed")
        elif kind == "motion_done":
            self._motion_id = None
            self._mode(sup.on_motion_finished())
            self._journal("motion_done", motion_id=d["motion_id"], counts=d.get("counts"))
            self._event("motion_done", **d)
        elif kind == "motion_aborted":
            if d.get("motion_id") == self._motion_id:
                self._motion_id = None
            self._journal("motion_aborted", **d)
            self._event("motion_aborted", **d)
        elif kind == "stopped":
            self._mode(sup.on_motion_finished())
        elif kind == "estop":
            self._mode(sup.on_estop(d.get("source", "controller")))
            self._journal("estop", **d)
            self._event("estop", **d)
        elif kind == "fault":
            self._mode(sup.on_fault(d["kind"], d["message"]))
            self._journal("fault", fault=d["kind"], message=d["message"])
            self._event("fault", **d)
        elif kind == "reset_done":
            self._mode(sup.on_reset())
            self._event("reset")
        for fut in self._waiters.pop(kind, []):
            if not fut.done():
                fut.set_result(d)

    async def _wait_for(self, kind: str, timeout: float) -> dict[str, Any] | None:
        assert self._loop is not None
        fut: asyncio.Future[dict[str, Any]] = self._loop.create_future()
        self._waiters.setdefault(kind, []).append(fut)
        try:
            return await asyncio.wait_for(fut, timeout)
        except TimeoutError:
            return None

    # ------------------------------------------------------------ state and events

    def _publish_state(self, snap: Snapshot) -> None:
        """Called by the executor thread every tick."""
        api = self.api
        if api is None:
            return
        self._state_seq += 1
        fault = self.sup.fault
        pos = snap.position
        r = snap.report
        state = State(
            seq=self._state_seq,
            stamp=snap.stamp,
            mode=self.sup.mode,
            joints_deg=_joints(pos),
            gripper_mm=pos.gripper_mm if pos else None,
            counts=tuple(snap.counts) if snap.counts else None,
            tcp_cm=tuple(float(v) for v in self.cfg.arm.fk(pos)) if pos else None,
            setpoint_deg=_joints(snap.setpoint),
            motion=MotionInfo(id=snap.motion_id, progress=snap.progress or 0.0)
            if snap.motion_id
            else None,
            fault=ErrorInfo(code="fault", message=f"{fault.kind}: {fault.message}")
            if fault
            else None,
            link=LinkStats(
                rate_hz=r.rate_hz,
                period_jitter_p99_ms=r.jitter_p99_ms,
                tx_utilization=r.tx_utilization,
                errors=r.errors,
            ),
        )
        api.publish_state(state)

    def _event(self, kind: str, /, **details: Any) -> None:
        self._event_seq += 1
        ev = Event(seq=self._event_seq, stamp=time.time(), kind=kind, details=details)
        if self.api is not None:
            self.api.publish_event(ev)
        log.info("event", event_kind=kind, **details)

    def _mode(self, t: Transition | None) -> None:
        if t is not None:
            self._journal("mode", old=t.old, new=t.new, reason=t.reason)
            log.info("mode", old=t.old, new=t.new, reason=t.reason)

    def _journal(self, kind: str, /, **fields: Any) -> None:
        self._jpool.submit(self._journal_write, kind, fields)

    def _journal_write(self, kind: str, fields: dict[str, Any]) -> None:
        try:
            self.journal.append(kind, **fields)
        except (OSError, ValueError, TypeError) as exc:
            log.error("journal_failed", kind=kind, error=str(exc))

    # ------------------------------------------------------------ handlers

    def _handlers(self) -> dict[str, Any]:
        return {
            "cmd/move": self.on_move,
            "cmd/plan": self.on_plan,
            "cmd/home": self.on_home,
            "cmd/stop": self.on_stop,
            "cmd/estop": self.on_estop,
            "cmd/reset": self.on_reset,
            "cmd/gripper": self.on_gripper,
            "cmd/jog": self.on_jog,
            "cmd/scene": self.on_scene_set,
            "scene": self.on_scene_get,
        }

    def _request(self, key: str, payload: bytes | None, requester: str | None) -> None:
        text = payload.decode("utf-8", "replace") if payload else ""
        self._journal("request", key=key, requester=requester, payload=text[:2000])

    def _accept(
        self, key: str, model: type[M], payload: bytes | None, requester: str | None
    ) -> M | Reply:
        """Journal the request and parse it: the request, or the refusal to send back."""
        self._request(key, payload, requester)
        try:
            return parse_request(model, payload)
        except RequestError as exc:
            return self._refused(key, Reply.refuse("invalid_request", str(exc)))

    def _refused(self, key: str, reply: Reply) -> Reply:
        if reply.error is not None:
            self._journal("refused", key=key, code=reply.error.code, message=reply.error.message)
        return reply

    async def on_move(self, payload: bytes | None, requester: str | None) -> Reply:
        return await self._move("cmd/move", payload, requester, execute=True)

    async def on_plan(self, payload: bytes | None, requester: str | None) -> Reply:
        return await self._move("cmd/plan", payload, requester, execute=False)

    async def _move(
        self, key: str, payload: bytes | None, requester: str | None, *, execute: bool
    ) -> Reply:
        t_req = time.monotonic()
        req = self._accept(key, MoveRequest, payload, requester)
        if isinstance(req, Reply):
            return req
        replace = req.options.replace and self.sup.mode == "moving"
        if execute:
            refusal = self.sup.refuse_replace() if replace else self.sup.refuse_motion()
            if refusal is not None:
                return self._refused(key, Reply.refuse(refusal.code, refusal.message))
        ex = self.executor
        if ex is None or ex.position is None:
            return self._refused(key, Reply.refuse("link_down", "no measured position yet"))
        if execute and replace:
            self.sup.on_stop_requested()
            ex.stop()
            await self._wait_for("stopped", self.cfg.control.settle_timeout_s)
        start = ex.position
        goal: Any
        if req.target.joints_deg is not None:
            j = req.target.joints_deg
            goal = JointPosition(
                j.base, j.shoulder, j.elbow, j.wrist_pitch, j.wrist_roll, start.gripper_mm
            )
        else:
            goal = (np.asarray(req.target.xyz_cm, dtype=float), req.target.pitch_deg)
        try:
            plan = await asyncio.to_thread(self._plan, start, goal, req)
        except _Refusal as r:
            return self._refused(key, Reply.refuse(r.code, r.message))  # type: ignore[arg-type]
        summary = _summary(plan)
        if not execute:
            return Reply(ok=True, plan=summary)
        refusal = self.sup.refuse_motion()  # things may have changed while planning
        if refusal is not None:
            return self._refused(key, Reply.refuse(refusal.code, refusal.message))
        motion_id = uuid.uuid4().hex[:12]
        end = plan.trajectory.joints_at(plan.trajectory.duration_s)
        roll = goal.wrist_roll if isinstance(goal, JointPosition) else start.wrist_roll
        goal_pose = JointPosition.from_array(end, roll, start.gripper_mm)
        stream = MotionStream(motion_id, plan.trajectory, start, goal_pose)
        self._journal(
            "plan", motion_id=motion_id, requester=requester, **summary.model_dump(),
            goal_counts=list(self.cfg.arm.to_counts(goal_pose)),
        )  # fmt: skip
        self._mode(self.sup.on_motion_started())
        self._motion_id = motion_id
        self.request_times[motion_id] = t_req
        ex.run_motion(stream)
        self._journal("motion_started", motion_id=motion_id)
        self._event("motion_started", motion_id=motion_id, duration_s=plan.duration_s)
        return Reply(ok=True, motion_id=motion_id, plan=summary)

    def _plan(self, start: JointPosition, goal: Any, req: MoveRequest) -> Any:
        """Plan, or raise _Refusal with DESIGN.md's code.

        A goal's own problems are refused as such, naming the goal: out of reach or beyond a
        joint limit (`unreachable`, `joint_limit`), inside an obstacle's margin (`collision`).
        When the goal is fine but no collision-free curve is found, and the same goal plans
        without the obstacles, the obstacles block every path: `no_path`.
        """
        from planner.plan import PlanError, plan_motion

        p = self.cfg.planner
        limits = p.timing_limits()
        deadline = time.monotonic() + p.time_budget_s  # one budget for the whole request

        def attempt(obstacles: tuple[Sphere, ...]) -> Any:
            left = deadline - time.monotonic()
            if left <= 0:
                raise _Refusal(
                    "no_path", f"no plan found within planner.time_budget_s={p.time_budget_s:g} s"
                )
            try:
                return plan_motion(
                    start, goal, obstacles, self.cfg.arm,
                    preset=req.options.preset or p.preset, margin_cm=p.margin_cm,
                    limits=limits, speed_scale=req.options.speed_scale, time_budget_s=left,
                )  # fmt: skip
            except PlanError as exc:
                raise _Refusal(exc.code, exc.message) from None
            except JointLimitViolation as exc:
                raise _Refusal("joint_limit", str(exc)) from None
            except IKError as exc:
                raise _Refusal("unreachable", str(exc)) from None

        if isinstance(goal, JointPosition):
            goal_xyz = self.cfg.arm.fk(goal)
        else:
            goal_xyz, pitch = goal
            if pitch is not None:  # the arm model says at once whether the pose exists
                problem = self._goal_pose_problem(goal_xyz, pitch)
                if problem is not None:
                    raise problem
        inside = goal_collision(goal_xyz, self.obstacles, p.margin_cm)
        if inside is not None:
            raise _Refusal("collision", inside)
        try:
            try:
                return attempt(self.obstacles)
            except _Refusal as blocked:
                if blocked.code == "no_path" or not self.obstacles:
                    raise
                attempt(())  # the goal's own problem (reach, limits) is refused as such
                raise _Refusal(
                    "no_path", f"no collision-free path to the goal: {blocked.message}"
                ) from None
        except _Refusal as refused:
            # out of reach or limits along every path, or no answer within the budget: the
            # goal itself may be the problem, and a person should hear so
            about_goal = refused.code in ("unreachable", "joint_limit") or (
                refused.code == "no_path" and time.monotonic() >= deadline
            )
            if isinstance(goal, JointPosition) or not about_goal:
                raise
            raise self._unreachable_goal(goal_xyz, refused) from None

    def _goal_pose_problem(self, xyz: Any, pitch: float) -> _Refusal | None:
        """Why the tool point cannot be at `xyz` at this pitch, naming the goal; None if it can."""
        why = self._pose_problem(xyz, pitch)
        if why is None:
            return None
        return _Refusal(why[0], f"the goal {_cm(xyz)} cm is out of reach: {why[1]}")

    def _pose_problem(self, xyz: Any, pitch: float) -> tuple[str, str] | None:
        try:
            self.cfg.arm.ik(xyz, pitch)
        except Unreachable:
            return "unreachable", f"too far for the arm with the tool pitched at {pitch:g} deg"
        except JointLimitViolation as exc:
            return "joint_limit", f"with the tool pitched at {pitch:g} deg, {exc}"
        return None

    def _unreachable_goal(self, xyz: Any, refused: _Refusal) -> _Refusal:
        """The planner found no path inside the reach or the limits: say what is wrong with
        the goal itself, seen with the tool pointing down (the planner's preferred pitch)."""
        from planner.plan import PREFERRED_PITCH_DEG

        why = self._pose_problem(xyz, PREFERRED_PITCH_DEG)
        if why is None:
            return _Refusal(refused.code, f"no plan to the goal {_cm(xyz)} cm: {refused.message}")
        return _Refusal(
            refused.code,
            f"the goal {_cm(xyz)} cm is out of reach: {why[1]}; no path from the arm's pose "
            f"reaches it with another pitch either ({refused.message})",
        )

    async def on_home(self, payload: bytes | None, requester: str | None) -> Reply:
        req = self._accept("cmd/home", EmptyRequest, payload, requester)
        if isinstance(req, Reply):
            return req
        refusal = self.sup.refuse_home()
        if refusal is not None:
            return self._refused("cmd/home", Reply.refuse(refusal.code, refusal.message))
        self._mode(self.sup.on_home_started())
        assert self.executor is not None
        self.executor.home()
        return Reply(ok=True)

    async def on_stop(self, payload: bytes | None, requester: str | None) -> Reply:
        req = self._accept("cmd/stop", EmptyRequest, payload, requester)
        if isinstance(req, Reply):
            return req
        if self.executor is not None:
            self._mode(self.sup.on_stop_requested())
            self.executor.stop()
        return Reply(ok=True)

    async def on_estop(self, payload: bytes | None, requester: str | None) -> Reply:
        self._request("cmd/estop", payload, requester)
        # an e-stop is never refused for its payload: stop first, complain never
        if self.executor is not None:
            self.executor.estop()
        self._mode(self.sup.on_estop("cmd/estop"))
        self._journal("estop", source="cmd/estop", requester=requester)
        self._event("estop", source="cmd/estop")
        return Reply(ok=True)

    async def on_reset(self, payload: bytes | None, requester: str | None) -> Reply:
        req = self._accept("cmd/reset", EmptyRequest, payload, requester)
        if isinstance(req, Reply):
            return req
        refusal = self.sup.refuse_reset()
        if refusal is not None:
            return self._refused("cmd/reset", Reply.refuse(refusal.code, refusal.message))
        assert self.executor is not None
        self.executor.reset()
        done = await self._wait_for("reset_done", self.cfg.serial.reply_timeout_s * 2)
        if done is None:
            return self._refused(
                "cmd/reset", Reply.refuse("link_down", "the controller did not answer SET ESTOP 0")
            )
        return Reply(ok=True)

    async def on_gripper(self, payload: bytes | None, requester: str | None) -> Reply:
        req = self._accept("cmd/gripper", GripperRequest, payload, requester)
        if isinstance(req, Reply):
            return req
        lim = self.cfg.arm.limits.gripper_mm
        mm = req.mm if req.mm is not None else (lim.high if req.action == "open" else lim.low)
        return await self._straight("cmd/gripper", gripper_mm=mm)

    async def on_jog(self, payload: bytes | None, requester: str | None) -> Reply:
        req = self._accept("cmd/jog", JogRequest, payload, requester)
        if isinstance(req, Reply):
            return req
        if abs(req.delta_deg) > self.cfg.control.jog_max_deg:
            return self._refused(
                "cmd/jog",
                Reply.refuse(
                    "invalid_request",
                    f"delta_deg {req.delta_deg:g} exceeds jog_max_deg "
                    f"{self.cfg.control.jog_max_deg:g}",
                ),
            )
        if req.joint != "wrist_roll":
            ex = self.executor
            if ex is None or ex.position is None:
                return Reply.refuse("link_down", "no measured position yet")
            j = ex.position.as_dict()
            j[req.joint] += req.delta_deg
            body = {"target": {"joints_deg": j}}
            return await self._move("cmd/jog", json.dumps(body).encode(), None, execute=True)
        return await self._straight("cmd/jog", roll_delta=req.delta_deg)

    async def _straight(
        self, key: str, gripper_mm: float | None = None, roll_delta: float = 0
    ) -> Reply:
        """Roll or gripper only: the tool point stays, so no new collision is possible."""
        refusal = self.sup.refuse_motion()
        if refusal is not None:
            return self._refused(key, Reply.refuse(refusal.code, refusal.message))
        ex = self.executor
        assert ex is not None and ex.position is not None
        a = ex.position
        b = JointPosition(
            a.base, a.shoulder, a.elbow, a.wrist_pitch, a.wrist_roll + roll_delta,
            a.gripper_mm if gripper_mm is None else gripper_mm,
        )  # fmt: skip
        try:
            self.cfg.arm.check_limits(b)
        except JointLimitViolation as exc:
            return self._refused(key, Reply.refuse("joint_limit", str(exc)))
        ctl = self.cfg.controller
        dur = max(
            abs(roll_delta) / self.cfg.planner.joint_speed_deg_s,
            abs(b.gripper_mm - a.gripper_mm) / (ctl.max_gripper_speed_mm_s / 2),
            self.cfg.period_s,
        )
        motion_id = uuid.uuid4().hex[:12]
        stream = MotionStream(motion_id, _Trajectory(a, b, dur), a, b)
        self._mode(self.sup.on_motion_started())
        self._motion_id = motion_id
        ex.run_motion(stream)
        self._journal("motion_started", motion_id=motion_id, key=key)
        self._event("motion_started", motion_id=motion_id, duration_s=dur)
        return Reply(ok=True, motion_id=motion_id)

    async def on_scene_get(self, payload: bytes | None, requester: str | None) -> Reply:
        return Reply(ok=True, scene=SceneMessage.of(self.obstacles))

    async def on_scene_set(self, payload: bytes | None, requester: str | None) -> Reply:
        scene = self._accept("cmd/scene", SceneMessage, payload, requester)
        if isinstance(scene, Reply):
            return scene
        if self.sup.mode in ("moving", "stopping"):
            return self._refused(
                "cmd/scene", Reply.refuse("busy", "cannot change the scene while moving")
            )
        self.obstacles = scene.spheres()
        self._journal("scene", obstacles=[o.model_dump() for o in scene.obstacles])
        return Reply(ok=True, scene=scene)


class _Refusal(Exception):
    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code, self.message = code, message


def _cm(xyz: Any) -> str:
    x, y, z = (float(v) for v in np.asarray(xyz, dtype=float).reshape(3))
    return f"({x:g}, {y:g}, {z:g})"


def _joints(p: JointPosition | None) -> StateJoints | None:
    if p is None:
        return None
    return StateJoints(
        base=p.base, shoulder=p.shoulder, elbow=p.elbow, wrist_pitch=p.wrist_pitch,
        wrist_roll=p.wrist_roll,
    )  # fmt: skip


def _summary(plan: Any) -> PlanSummary:
    return PlanSummary(
        control_points_cm=[tuple(map(float, p)) for p in plan.control_points_cm],
        length_cm=float(plan.length_cm),
        duration_s=float(plan.duration_s),
        min_clearance_cm=float(plan.min_clearance_cm) if plan.min_clearance_cm is not None else 1e9,
        arm_clearance_cm=None if plan.arm_clearance_cm is None else float(plan.arm_clearance_cm),
        plan_time_s=float(plan.plan_time_s),
    )

"""Planning outside the daemon's process: one worker process behind a bounded queue.

Why a process and not a thread: a plan is seconds of numpy/scipy under the GIL in the worst
case, and the control loop shares that GIL; in a process of its own the planner cannot delay
a tick, its memory is its own, and a plan that overruns its time budget by `kill_grace_s` is
ended by killing the process, whatever the scene's size. The worker is spawned again at once.
On a loaded machine a move's plan runs at the daemon's own niceness, a what-if plan at the
worker's (`planner.worker_nice`), so an operator's move wins the CPU from queries.

Admission is bounded and ordered: moves go before what-if plans (`cmd/plan`), at most
`queue_size` plans wait, and a job whose requester's deadline has passed (or leaves no time
to plan) is refused instead of run late. A move's inputs (the measured pose, the scene) are
read by its `build` callback at the moment the worker takes it, never when it was queued.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import heapq
import itertools
import multiprocessing
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from daemon.supervisor import Refused
from drivers.labvolt5250.model import (
    ArmModel,
    IKError,
    JointLimitViolation,
    JointPosition,
    Unreachable,
)
from planner.clearance import curve_sphere_clearance
from planner.plan import PREFERRED_PITCH_DEG, Plan, PlanError, plan_motion
from planner.scene import Sphere
from planner.timing import TimingLimits

Goal = JointPosition | tuple[tuple[float, float, float], float | None]
"""A pose, or a tool point with an optional pitch (deg)."""

MIN_PLAN_S = 0.1  # a job with less time than this to plan before its deadline is not started
REPLY_MARGIN_S = 0.15  # a plan ends this long before its deadline, so its answer arrives in time


@dataclass(frozen=True)
class PlanJob:
    """Everything one plan needs: plain values, picklable for the worker process."""

    start: JointPosition
    goal: Goal
    obstacles: tuple[Sphere, ...]
    arm: ArmModel
    preset: str
    margin_cm: float
    limits: TimingLimits
    speed_scale: float
    time_budget_s: float


# ---------------------------------------------------------------- the judgement (worker side)


def judge_and_plan(job: PlanJob) -> Plan:
    """Plan, or raise PlanError with the API's code.

    A goal's own problems are refused as such, naming the goal: out of reach or beyond a
    joint limit (`unreachable`, `joint_limit`), inside an obstacle's margin (`collision`).
    When the goal is fine but no collision-free curve is found, and the same goal plans
    without the obstacles, the obstacles block every path: `no_path`.
    """
    deadline = time.monotonic() + job.time_budget_s  # one budget for the whole job

    def attempt(obstacles: tuple[Sphere, ...]) -> Plan:
        left = deadline - time.monotonic()
        if left <= 0:
            budget = job.time_budget_s
            raise PlanError("no_path", f"no plan found within its time budget {budget:g} s")
        try:
            return plan_motion(
                job.start, job.goal, obstacles, job.arm, preset=job.preset,
                margin_cm=job.margin_cm, limits=job.limits, speed_scale=job.speed_scale,
                time_budget_s=left,
            )  # fmt: skip
        except JointLimitViolation as exc:
            raise PlanError("joint_limit", str(exc)) from None
        except IKError as exc:
            raise PlanError("unreachable", str(exc)) from None

    arm = job.arm
    if isinstance(job.goal, JointPosition):
        goal_xyz = arm.fk(job.goal)
    else:
        goal_xyz = np.asarray(job.goal[0], dtype=float)
        pitch = job.goal[1]
        if pitch is not None:  # the arm model says at once whether the pose exists
            why = _pose_problem(arm, goal_xyz, pitch)
            if why is not None:
                raise PlanError(why[0], f"the goal {_cm(goal_xyz)} cm is out of reach: {why[1]}")
    inside = goal_collision(goal_xyz, job.obstacles, job.margin_cm)
    if inside is not None:
        raise PlanError("collision", inside)
    try:
        try:
            return attempt(job.obstacles)
        except PlanError as blocked:
            if blocked.code == "no_path" or not job.obstacles:
                raise
            attempt(())  # the goal's own problem (reach, limits) is refused as such
            raise PlanError(
                "no_path", f"no collision-free path to the goal: {blocked.message}"
            ) from None
    except PlanError as refused:
        # out of reach or limits along every path, or no answer within the budget: the
        # goal itself may be the problem, and a person should hear so
        about_goal = refused.code in ("unreachable", "joint_limit") or (
            refused.code == "no_path" and time.monotonic() >= deadline
        )
        if isinstance(job.goal, JointPosition) or not about_goal:
            raise
        raise _unreachable_goal(arm, goal_xyz, refused) from None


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


def _pose_problem(arm: ArmModel, xyz: Any, pitch: float) -> tuple[str, str] | None:
    try:
        arm.ik(xyz, pitch)
    except Unreachable:
        return "unreachable", f"too far for the arm with the tool pitched at {pitch:g} deg"
    except JointLimitViolation as exc:
        return "joint_limit", f"with the tool pitched at {pitch:g} deg, {exc}"
    return None


def _unreachable_goal(arm: ArmModel, xyz: Any, refused: PlanError) -> PlanError:
    """The planner found no path inside the reach or the limits: say what is wrong with
    the goal itself, seen with the tool pointing down (the planner's preferred pitch)."""
    why = _pose_problem(arm, xyz, PREFERRED_PITCH_DEG)
    if why is None:
        return PlanError(refused.code, f"no plan to the goal {_cm(xyz)} cm: {refused.message}")
    return PlanError(
        refused.code,
        f"the goal {_cm(xyz)} cm is out of reach: {why[1]}; no path from the arm's pose "
        f"reaches it with another pitch either ({refused.message})",
    )


def _cm(xyz: Any) -> str:
    x, y, z = (float(v) for v in np.asarray(xyz, dtype=float).reshape(3))
    return f"({x:g}, {y:g}, {z:g})"


def _worker_main(conn: Connection) -> None:
    """The worker process: jobs in, Plans or Refused out, until the pipe closes."""
    conn.send("ready")
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        result: Plan | Refused
        try:
            result = judge_and_plan(job)
        except PlanError as exc:
            result = Refused(exc.code, exc.message)  # type: ignore[arg-type]
        except Exception as exc:  # a planner bug is a refusal with its name, never silence
            result = Refused("fault", f"planner error: {exc!r}")
        conn.send(result)


# ---------------------------------------------------------------- the pool (daemon side)


@dataclass(order=True)
class _Queued:
    urgent_last: int  # 0: a move (first), 1: a what-if plan
    seq: int
    build: Callable[[], PlanJob | Refused] = field(compare=False)
    deadline: float = field(compare=False)  # monotonic
    future: asyncio.Future[Plan] = field(compare=False)


class Planner:
    """The worker process and its queue; `plan()` is the only way in."""

    def __init__(
        self, queue_size: int, kill_grace_s: float, nice: int, move_nice: int | None = None
    ) -> None:
        self.queue_size = queue_size
        self.kill_grace_s = kill_grace_s
        self.nice = nice
        self.move_nice = move_nice  # None: moves at `nice` too
        self._ctx = multiprocessing.get_context("spawn")  # never fork a threaded process
        self._proc: Any = None
        self._conn: Connection | None = None
        self._heap: list[_Queued] = []
        self._seq = itertools.count()
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None
        self.kills = 0
        self.plans = 0

    async def start(self) -> None:
        await asyncio.to_thread(self._spawn)
        self._wake = asyncio.Event()
        self._task = asyncio.create_task(self._serve(), name="planner-dispatch")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        for q in self._heap:
            if not q.future.done():
                q.future.set_exception(Refused("busy", "the daemon is stopping"))
        self._heap.clear()
        await asyncio.to_thread(self._stop_worker)

    def waiting(self) -> int:
        return len(self._heap)

    async def plan(
        self, build: Callable[[], PlanJob | Refused], *, urgent: bool, deadline: float
    ) -> Plan:
        """Queue a job and wait for its plan; Refused for any refusal (`busy` at once if the
        queue is full).

        `build` runs on the event loop when the worker is free for this job; it returns the
        job (reading the measured pose then) or a Refused.
        """
        if not urgent and sum(q.urgent_last for q in self._heap) >= self.queue_size:
            raise Refused("busy", f"the planner is busy ({self.queue_size} plans already waiting)")
        assert self._wake is not None, "Planner.start() first"
        fut: asyncio.Future[Plan] = asyncio.get_running_loop().create_future()
        item = _Queued(0 if urgent else 1, next(self._seq), build, deadline, fut)
        heapq.heappush(self._heap, item)
        self._wake.set()
        return await fut

    async def _serve(self) -> None:
        assert self._wake is not None
        while True:
            if not self._heap:
                self._wake.clear()
                await self._wake.wait()
                continue
            item = heapq.heappop(self._heap)
            if item.future.done():
                continue
            try:
                plan = await self._run(item)
            except Refused as exc:
                if not item.future.done():
                    item.future.set_exception(exc)
            else:
                if not item.future.done():
                    item.future.set_result(plan)
            if self._conn is None:  # killed or died: a new worker before the next job
                await asyncio.sleep(0)  # let the refusal go out first
                await asyncio.to_thread(self._spawn)

    async def _run(self, item: _Queued) -> Plan:
        # the answer must reach the requester before its deadline, even from a killed plan
        left = item.deadline - time.monotonic() - REPLY_MARGIN_S - self.kill_grace_s
        if left < MIN_PLAN_S:
            raise Refused("busy", "the request's deadline passed while it waited for the planner")
        job = item.build()
        if isinstance(job, Refused):
            raise job
        budget = min(job.time_budget_s, left)
        job = dataclasses.replace(job, time_budget_s=budget)
        urgent = item.urgent_last == 0
        nice = self.move_nice if urgent and self.move_nice is not None else self.nice
        result = await asyncio.to_thread(self._call, job, budget + self.kill_grace_s, nice)
        if isinstance(result, Refused):
            raise result
        self.plans += 1
        return result

    # ---- worker process (called in a thread) ----------------------------------------------

    def _call(self, job: PlanJob, timeout_s: float, nice: int) -> Plan | Refused:
        conn = self._conn
        if conn is None:
            self._spawn()
            conn = self._conn
        assert conn is not None
        with contextlib.suppress(OSError):  # below the daemon's own needs CAP_SYS_NICE
            os.setpriority(os.PRIO_PROCESS, self._proc.pid, nice)
        try:
            conn.send(job)
            if conn.poll(timeout_s):
                result: Plan | Refused = conn.recv()
                return result
        except (EOFError, OSError, BrokenPipeError) as exc:
            self._stop_worker()
            return Refused("fault", f"the planner process died ({exc!r}); it was restarted")
        self.kills += 1
        self._stop_worker()  # _serve spawns the next one once this refusal is out
        return Refused(
            "no_path",
            f"no plan within its time budget {job.time_budget_s:.2f} s: the planner was "
            f"stopped {timeout_s:.2f} s after it started",
        )

    def _spawn(self) -> None:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(
            target=_worker_main, args=(child,), name="labvolt-planner", daemon=True
        )
        # small matrices: one BLAS thread each (more only contend for the same two cores)
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
        proc.start()
        child.close()
        if not parent.poll(60.0) or parent.recv() != "ready":
            proc.kill()
            raise RuntimeError("the planner process did not start")
        self._proc, self._conn = proc, parent

    def _stop_worker(self) -> None:
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if conn is not None:
            conn.close()
        if proc is not None:
            proc.kill()
            proc.join(5.0)

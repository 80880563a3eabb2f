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

from daemon.supervisor import Refused
from drivers.labvolt5250.model import ArmModel, IKError, JointLimitViolation, JointPosition
from planner.plan import Plan, PlanError, plan_motion
from planner.scene import Obstacles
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
    obstacles: Obstacles
    arm: ArmModel
    preset: str
    margin_cm: float
    limits: TimingLimits
    speed_scale: float
    time_budget_s: float


# ---------------------------------------------------------------- the plan (worker side)


def plan_job(job: PlanJob) -> Plan:
    """The planner's one entry point does the whole judgement (reach, joint limits, table,
    obstacles, then the search within the budget) and names what is wrong; the daemon wires."""
    try:
        return plan_motion(
            job.start, job.goal, job.obstacles, job.arm, preset=job.preset,
            margin_cm=job.margin_cm, limits=job.limits, speed_scale=job.speed_scale,
            time_budget_s=job.time_budget_s,
        )  # fmt: skip
    except JointLimitViolation as exc:  # the model's own refusals, should one slip through
        raise PlanError("joint_limit", str(exc)) from None
    except IKError as exc:
        raise PlanError("unreachable", str(exc)) from None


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
            result = plan_job(job)
        except PlanError as exc:
            result = Refused(exc.code, exc.message)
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

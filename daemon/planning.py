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

The planner cannot die for good. A worker that dies (at idle, mid-plan, while it starts) or
cannot be started is a failure: the plan it was running is answered `fault` with the reason,
and a new worker is started, at once the first time and then after a growing delay
(`RestartPolicy`, pure: the settings and the clock in, the delay and the verdict out). Past
`max_restarts` failures within `window_s` the planner is down: `on_health(PlannerDown)`, the
daemon's fault, and every plan is refused `fault` at once, naming why, while a new worker is
tried every `backoff_max_s`; the first that starts is `on_health(PlannerUp)`. The dispatch
task is itself supervised (a bug in it refuses what waits and starts it again), and whatever
happens, a request is answered before its deadline: `plan()` stops waiting itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import heapq
import itertools
import multiprocessing
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Protocol, TypeVar, assert_never

import structlog

from daemon.plan_worker import Goal as Goal  # the daemon's names for them: service.py, tests
from daemon.plan_worker import PlanJob as PlanJob
from daemon.plan_worker import WorkerRefusal, worker_main
from daemon.planner_host import (
    BLAS_THREADS,
    HostedWorker,
    HostUnavailable,
    exit_words,
    fork_worker,
)
from daemon.supervisor import Refused
from planner.results import Plan

log = structlog.get_logger("daemon.planning")
T = TypeVar("T")

MIN_PLAN_S = 0.1  # a job with less time than this to plan before its deadline is not started
REPLY_MARGIN_S = 0.15  # a plan ends this long before its deadline, so its answer arrives in time
# whatever the worker does, a request stops waiting this long before its deadline (a plan's
# own answer, even from a killed plan, comes REPLY_MARGIN_S before it)
GUARD_MARGIN_S = REPLY_MARGIN_S / 2


# ---------------------------------------------------------------- restarts (pure)


@dataclass(frozen=True)
class RestartSettings:
    """How the planner restarts its worker (the config's `[planner]` section says why)."""

    backoff_s: float = 0.1  # the delay before the second restart in a row; doubles each time
    backoff_max_s: float = 5.0  # ... up to this; a down planner tries a new worker this often
    max_restarts: int = 5  # failures allowed within window_s; one more and the planner is down
    window_s: float = 60.0
    spawn_timeout_s: float = 60.0  # a worker not ready this long after its start has failed


@dataclass(frozen=True)
class PlannerDown:
    """The planner could not be kept running: plans are refused `fault` until PlannerUp."""

    reason: str


@dataclass(frozen=True)
class PlannerUp:
    """A worker started again after PlannerDown, `down_s` seconds later."""

    down_s: float


PlannerHealth = PlannerDown | PlannerUp


class RestartPolicy:
    """When to start a new worker, and when the planner is down: pure (no clock, no I/O).

    The recent failures decide both: the first within the window restarts at once, the n-th
    after `backoff_s * 2**(n-2)` (at most `backoff_max_s`), and more than `max_restarts`
    within `window_s` is down, until a worker starts again. A failure after that, while the
    window still holds the earlier ones, is down again at once: a worker that keeps dying
    costs one attempt every `backoff_max_s`, never a tight loop.
    """

    def __init__(self, settings: RestartSettings) -> None:
        self.settings = settings
        self._failures: deque[float] = deque(maxlen=settings.max_restarts + 1)
        self.last_failure: str | None = None
        self.down_since: float | None = None

    def failed(self, now: float, reason: str) -> tuple[float, PlannerDown | None]:
        """A worker died or could not be started: the delay before the next start, and
        PlannerDown if this failure is the one that takes the planner down."""
        s = self.settings
        self._failures.append(now)
        self.last_failure = reason
        recent = sum(1 for t in self._failures if now - t < s.window_s)
        if recent > s.max_restarts:
            if self.down_since is not None:
                return s.backoff_max_s, None
            self.down_since = now
            return s.backoff_max_s, PlannerDown(self.down_words())
        delay = 0.0 if recent <= 1 else min(s.backoff_s * 2 ** (recent - 2), s.backoff_max_s)
        return delay, None

    def started(self, now: float) -> PlannerUp | None:
        """A worker is ready: PlannerUp if the planner was down."""
        if self.down_since is None:
            return None
        up = PlannerUp(now - self.down_since)
        self.down_since = None
        return up

    @property
    def down(self) -> bool:
        return self.down_since is not None

    def down_words(self) -> str:
        s = self.settings
        return (
            f"the planner is down: its worker process failed {s.max_restarts + 1} times within "
            f"{s.window_s:g} s (last: {self.last_failure}); a new one is tried every "
            f"{s.backoff_max_s:g} s"
        )


# ---------------------------------------------------------------- the worker (daemon side)


class SpawnFailed(Exception):
    """A worker process did not start, or died before it was ready; the message says why."""


@dataclass(frozen=True)
class _Died:
    words: str  # what became of the process


@dataclass(frozen=True)
class _Overran:
    pass


class WorkerProcess(Protocol):
    """A worker's process as the planner watches it: spawned by the daemon, or forked for it
    by the planner host (daemon/planner_host.py)."""

    @property
    def pid(self) -> int: ...

    @property
    def sentinel(self) -> int:
        """Readable once the process has ended."""
        ...

    def kill(self) -> None:
        """SIGKILL, at once; nothing if it has ended."""
        ...

    def join(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` for it to end; True once it has."""
        ...

    def exit_words(self) -> str: ...

    def close(self) -> None: ...


class _Spawned:
    """A multiprocessing spawn-context Process as a WorkerProcess."""

    def __init__(self, proc: Any) -> None:
        self.proc = proc

    @property
    def pid(self) -> int:
        pid: int = self.proc.pid
        return pid

    @property
    def sentinel(self) -> int:
        fd: int = self.proc.sentinel
        return fd

    def kill(self) -> None:
        with contextlib.suppress(OSError):
            self.proc.kill()

    def join(self, timeout_s: float) -> bool:
        self.proc.join(timeout_s)
        return self.proc.exitcode is not None

    def exit_words(self) -> str:
        return exit_words(self.proc.exitcode)

    def close(self) -> None:
        with contextlib.suppress(ValueError):  # still running after SIGKILL: leave it be
            self.proc.close()


@dataclass
class _Worker:
    """One started worker process and the daemon's end of its pipe. Its blocking methods run
    in the planner's thread, one at a time; `kill` may come from the event loop meanwhile.

    Only the planner's thread waits for the process (reaps it), and only after saying so
    under the lock: a kill never reaches a pid that a reaped process left free for another."""

    proc: WorkerProcess
    conn: Connection
    lost: bool = False  # done with (Planner._lose): not used, and retired once
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _reaping: bool = False

    @property
    def pid(self) -> int:
        return self.proc.pid

    def call(self, job: PlanJob, timeout_s: float, nice: int) -> Plan | Refused | _Died | _Overran:
        with contextlib.suppress(OSError):  # below the daemon's own needs CAP_SYS_NICE
            os.setpriority(os.PRIO_PROCESS, self.pid, nice)
        try:
            self.conn.send(job)
            if not self.conn.poll(timeout_s):
                return _Overran()
            result: Plan | WorkerRefusal = self.conn.recv()
            if isinstance(result, WorkerRefusal):
                return Refused(result.code, result.message)
            return result
        except (EOFError, OSError):  # the process is gone (BrokenPipeError is an OSError)
            self._wait(1.0)
            return _Died(self.proc.exit_words())
        except Exception as exc:  # an answer that cannot be read: the pipe is out of step
            return _Died(f"its answer could not be read: {exc!r}")

    def kill(self) -> None:
        """At once, from any thread (a signal, never a wait)."""
        with self._lock:
            if not self._reaping:
                self.proc.kill()

    def reap(self) -> str:
        """Wait for the process to end (killing it if it still runs after a moment) and free
        its pipe and handles; what became of it."""
        if not self._wait(1.0):
            self.proc.kill()
            self.proc.join(5.0)
        words = self.proc.exit_words()
        self.conn.close()
        self.proc.close()
        return words

    def _wait(self, timeout_s: float) -> bool:
        with self._lock:
            self._reaping = True
        return self.proc.join(timeout_s)


# ---------------------------------------------------------------- the pool (daemon side)


@dataclass(order=True)
class _Queued:
    urgent_last: int  # 0: a move (first), 1: a what-if plan
    seq: int
    build: Callable[[], PlanJob | Refused] = field(compare=False)
    deadline: float = field(compare=False)  # monotonic
    future: asyncio.Future[Plan] = field(compare=False)


class Planner:
    """The worker process and its queue; `plan()` is the only way in.

    `on_health` hears PlannerDown and PlannerUp (on the event loop); `spawned` is called
    with each new worker's pid, in the planner's thread, as soon as it has started (a seam
    for tests that kill it there). `host_socket`: a planner host's (daemon/planner_host.py),
    which forks the workers; where it cannot, the daemon spawns its own."""

    def __init__(
        self,
        queue_size: int,
        kill_grace_s: float,
        nice: int,
        move_nice: int | None = None,
        *,
        restart: RestartSettings | None = None,
        on_health: Callable[[PlannerHealth], None] | None = None,
        spawned: Callable[[int], None] | None = None,
        host_socket: Path | None = None,
    ) -> None:
        self.queue_size = queue_size
        self.host_socket = host_socket
        self.kill_grace_s = kill_grace_s
        self.nice = nice
        self.move_nice = move_nice  # None: moves at `nice` too
        self.restart = restart or RestartSettings()
        self._policy = RestartPolicy(self.restart)
        self._on_health = on_health
        self._spawned = spawned
        self._ctx = multiprocessing.get_context("spawn")  # never fork a threaded process
        # every blocking step (start, plan, reap) runs here, one at a time, so close() can
        # wait for the one under way
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="labvolt-planner")
        self._worker: _Worker | None = None
        self._retired: list[tuple[_Worker, bool]] = []  # ended, not reaped yet; True: failed
        self._lock = threading.Lock()  # the process being started, and closing, between threads
        self._starting: _Worker | None = None
        self._closing = False
        self._heap: list[_Queued] = []
        self._current: _Queued | None = None  # taken from the heap, being planned
        self._seq = itertools.count()
        self._wake: asyncio.Event | None = None
        self._tried: asyncio.Event | None = None  # the first start has succeeded or failed
        self._task: asyncio.Task[None] | None = None
        self.kills = 0  # plans stopped for overrunning their budget
        self.failures = 0  # workers that died or could not be started
        self.plans = 0

    async def start(self) -> None:
        """Start the dispatch task; back once the first worker is ready, or failed to start
        (then it is retried like any other: the planner is not needed to run the daemon)."""
        self._wake, self._tried = asyncio.Event(), asyncio.Event()
        self._task = asyncio.create_task(self._supervise(), name="planner-dispatch")
        tried = asyncio.ensure_future(self._tried.wait())
        await asyncio.wait((tried, self._task), return_when=asyncio.FIRST_COMPLETED)
        tried.cancel()

    async def close(self) -> None:
        """Stop in whatever state it is in: answer what waits, end the worker (and one being
        started), wait for the planner's thread, reap every process."""
        with self._lock:
            self._closing = True
            if self._starting is not None:
                self._starting.kill()  # its start returns at once, and says it is stopping
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            except Exception:  # cannot happen (_supervise catches all): still stop cleanly
                log.exception("planner_dispatch_ended")
        self._refuse_waiting(Refused("busy", "the daemon is stopping"))
        if self._worker is not None:
            self._lose(self._worker, failed=False)
        await asyncio.to_thread(self._pool.shutdown, wait=True)
        retired, self._retired = self._retired, []
        for worker, _ in retired:
            await asyncio.to_thread(worker.reap)

    def waiting(self) -> int:
        return len(self._heap)

    @property
    def worker_pid(self) -> int | None:
        """The running worker's pid (None: none is running now)."""
        return self._worker.pid if self._worker is not None else None

    @property
    def down(self) -> bool:
        return self._policy.down

    async def plan(
        self, build: Callable[[], PlanJob | Refused], *, urgent: bool, deadline: float
    ) -> Plan:
        """Queue a job and wait for its plan; Refused for any refusal (`busy` at once if the
        queue is full, `fault` at once if the planner is down), always before `deadline`.

        `build` runs on the event loop when the worker is free for this job; it returns the
        job (reading the measured pose then) or a Refused.
        """
        assert self._wake is not None and self._task is not None, "Planner.start() first"
        if self._closing:
            raise Refused("busy", "the daemon is stopping")
        if self._policy.down:
            raise Refused("fault", self._policy.down_words())
        if self._task.done():  # cannot happen (it is supervised); never wait for nobody
            raise Refused("fault", "the planner's dispatch task has ended")
        if not urgent and sum(q.urgent_last for q in self._heap) >= self.queue_size:
            raise Refused("busy", f"the planner is busy ({self.queue_size} plans already waiting)")
        fut: asyncio.Future[Plan] = asyncio.get_running_loop().create_future()
        item = _Queued(0 if urgent else 1, next(self._seq), build, deadline, fut)
        heapq.heappush(self._heap, item)
        self._wake.set()
        try:
            return await asyncio.wait_for(
                asyncio.shield(fut), deadline - time.monotonic() - GUARD_MARGIN_S
            )
        except TimeoutError:
            if fut.done():  # answered at the last moment
                return fut.result()
            fut.cancel()  # the dispatch skips it, or drops the plan it was making for it
            raise self._late() from None

    def _late(self) -> Refused:
        if self._worker is None and self._policy.last_failure is not None:
            return Refused(
                "fault",
                f"the planner is restarting ({self._policy.last_failure}): no plan before "
                "the request's deadline",
            )
        return Refused("busy", "the request's deadline passed before the planner answered")

    # ---- the dispatch task ------------------------------------------------------------------

    async def _supervise(self) -> None:
        """The dispatch, started again if it fails (a bug): what waits is refused `fault`, and
        the failure counts like a worker's, so a dispatch that keeps failing is a fault too."""
        while True:
            try:
                await self._serve()
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.exception("planner_dispatch_failed")
                self._refuse_waiting(Refused("fault", f"planner error: {exc!r}"))
                if self._worker is not None:
                    self._lose(self._worker, failed=False)
                await self._failed(f"the planner's dispatch failed: {exc!r}")

    async def _serve(self) -> None:
        assert self._wake is not None
        while True:
            if self._worker is None:
                await self._respawn()
                continue
            if not self._heap:
                self._wake.clear()
                await self._wake.wait()
                continue
            item = heapq.heappop(self._heap)
            if item.future.done():
                continue
            self._current = item
            try:
                plan = await self._run(item)
            except Refused as exc:
                _settle(item.future, exc)
            except Exception as exc:  # a bug in a job's build: that request's fault alone
                log.exception("planner_job_failed")
                _settle(item.future, Refused("fault", f"planner error: {exc!r}"))
            else:
                _settle(item.future, plan)
            self._current = None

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
        worker = self._worker
        assert worker is not None
        result = await self._in_thread(partial(worker.call, job, budget + self.kill_grace_s, nice))
        match result:
            case _Died(words=words):
                self._lose(worker, failed=True)
                raise Refused(
                    "fault",
                    f"the planner process died during this plan ({words}); it is restarted",
                )
            case _Overran():
                self.kills += 1
                self._lose(worker, failed=False)  # the next one starts once this refusal is out
                raise Refused(
                    "no_path",
                    f"no plan within its time budget {job.time_budget_s:.2f} s: the planner was "
                    f"stopped {budget + self.kill_grace_s:.2f} s after it started",
                )
            case Refused():
                raise result
            case Plan():
                self.plans += 1
                return result
            case _:
                assert_never(result)

    async def _respawn(self) -> None:
        """Reap the workers that ended, count the failures among them, and start a new one,
        as often and as late as the restart policy says, until one is ready."""
        retired, self._retired = self._retired, []
        for worker, failed in retired:
            words = await self._in_thread(worker.reap)
            if failed:
                await self._failed(f"the planner process died ({words})")
        while self._worker is None:
            try:
                worker = await self._in_thread(self._start_worker)
            except Exception as exc:
                assert self._tried is not None
                self._tried.set()  # start() is back, before the policy's delay
                why = str(exc) if isinstance(exc, SpawnFailed) else repr(exc)
                await self._failed(f"the planner process could not be started: {why}")
                continue
            assert self._tried is not None
            self._tried.set()
            self._worker = worker
            self._watch(worker)
            up = self._policy.started(time.monotonic())
            if up is not None:
                log.info(
                    "planner_worker_started", pid=worker.pid, down_s=round(up.down_s, 3),
                    forked_by_host=isinstance(worker.proc, HostedWorker),
                )  # fmt: skip
                self._health(up)

    async def _failed(self, reason: str) -> None:
        """One failure: the policy's delay waited, and if it is down, the daemon told and
        everything waiting refused."""
        self.failures += 1
        delay, down = self._policy.failed(time.monotonic(), reason)
        log.warning("planner_worker_failed", reason=reason, restart_in_s=delay)
        if down is not None:
            self._refuse_waiting(Refused("fault", down.reason))
            self._health(down)
        if delay > 0:
            await asyncio.sleep(delay)

    def _health(self, health: PlannerHealth) -> None:
        if self._on_health is None:
            return
        try:
            self._on_health(health)
        except Exception:  # the listener's bug must not stop the planner
            log.exception("planner_health_listener_failed")

    def _refuse_waiting(self, refusal: Refused) -> None:
        """Every request waiting, and the one being planned (if any) too."""
        heap, self._heap = self._heap, []
        if self._current is not None:
            heap.append(self._current)
            self._current = None
        for q in heap:
            _settle(q.future, refusal)

    # ---- the worker's life ------------------------------------------------------------------

    def _watch(self, worker: _Worker) -> None:
        """Hear at once when the worker ends, even at idle (its sentinel becomes readable)."""
        with contextlib.suppress(NotImplementedError):  # loops without add_reader: next job
            asyncio.get_running_loop().add_reader(worker.proc.sentinel, self._ended, worker)

    def _ended(self, worker: _Worker) -> None:
        if worker is self._worker:
            self._lose(worker, failed=True)
            assert self._wake is not None
            self._wake.set()

    def _lose(self, worker: _Worker, *, failed: bool) -> None:
        """The worker is done with: no longer watched, killed, reaped by the next respawn
        (once, however many ways its end was heard: its sentinel, its pipe, a kill)."""
        if worker.lost:
            return
        worker.lost = True
        with contextlib.suppress(NotImplementedError, ValueError, OSError):
            asyncio.get_running_loop().remove_reader(worker.proc.sentinel)
        worker.kill()
        if worker is self._worker:
            self._worker = None
        self._retired.append((worker, failed))

    async def _in_thread(self, fn: Callable[[], T]) -> T:
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn)

    def _start_worker(self) -> _Worker:
        """In the planner's thread: a new worker process, once it says it is ready."""
        parent, child = self._ctx.Pipe()
        worker: _Worker | None = None
        try:
            with self._lock:  # close() kills the process being started under this lock
                if self._closing:
                    raise SpawnFailed("the daemon is stopping")
                worker = _Worker(self._hosted(child) or self._spawn(child), parent)
                self._starting = worker
        finally:
            child.close()
            if worker is None:  # never started
                parent.close()
        why = ""
        try:
            if self._spawned is not None:
                self._spawned(worker.pid)
            if not parent.poll(self.restart.spawn_timeout_s):
                why = f"it was not ready within {self.restart.spawn_timeout_s:g} s"
            elif parent.recv() != "ready":
                why = "it said something other than ready"
        except (EOFError, OSError):
            why = "it died before it was ready"
        except Exception as exc:  # whatever it was, the process started is reaped below
            why = f"its start failed: {exc!r}"
        finally:
            with self._lock:
                self._starting = None
                closing = self._closing
        if why or closing:
            words = worker.reap()
            raise SpawnFailed("the daemon is stopping" if closing else f"{why} ({words})")
        return worker

    def _hosted(self, child: Connection) -> HostedWorker | None:
        """A worker forked by the planner host; None where none is configured or it could
        not fork one (logged: the daemon then spawns its own)."""
        if self.host_socket is None:
            return None
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        try:
            return fork_worker(self.host_socket, child.fileno(), nice)
        except HostUnavailable as exc:
            log.warning("planner_host_unavailable", socket=str(self.host_socket), why=str(exc))
            return None

    def _spawn(self, child: Connection) -> _Spawned:
        """A worker spawned by the daemon itself (a fresh interpreter: never fork a threaded
        process)."""
        proc = self._ctx.Process(
            target=worker_main, args=(child,), name="labvolt-planner", daemon=True
        )
        # small matrices: one BLAS thread each (more only contend for the same two cores)
        for var in BLAS_THREADS:
            os.environ.setdefault(var, "1")
        proc.start()
        return _Spawned(proc)


def _settle(future: asyncio.Future[Plan], outcome: Plan | Refused) -> None:
    """Answer a request once: a later outcome for a request already answered is dropped."""
    if future.done():
        return
    if isinstance(outcome, Refused):
        future.set_exception(outcome)
    else:
        future.set_result(outcome)

"""The planner's worker process and its queue: bounded, ordered, deadlines kept, and a plan
that overruns its budget ended by killing the worker, whatever the scene's size. The worker
killed at every stage (idle, mid-plan, as it starts, again and again): every request is
answered before its deadline, the worker is restarted with backoff, a planner that cannot
be kept running is down (and says so) until one starts, and close() is clean in every state."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
import random
import signal
import time
from collections.abc import AsyncIterator
from functools import partial
from typing import Any

import numpy as np
import pytest

from bench.harness import planner_workers
from daemon.config import load_config
from daemon.planner_host import exit_words
from daemon.planning import (
    PlanJob,
    Planner,
    PlannerDown,
    PlannerHealth,
    PlannerUp,
    RestartPolicy,
    RestartSettings,
)
from daemon.supervisor import Refused
from planner.presets import Preset
from planner.results import Plan
from planner.scene import Obstacles

pytestmark = pytest.mark.process  # the planner's worker is a process

CFG = load_config()
ARM = CFG.arm
HOME = ARM.home()
GOAL = ((35.0, 20.0, 35.0), None)


def job(
    obstacles: Obstacles | None = None, budget: float = 2.0, preset: Preset = "default"
) -> PlanJob:
    return PlanJob(
        start=HOME, goal=GOAL, obstacles=obstacles or Obstacles.none(), arm=ARM, preset=preset,
        margin_cm=1.0, limits=CFG.planner.timing_limits(), speed_scale=1.0, time_budget_s=budget,
    )  # fmt: skip


def shell_of_spheres() -> Obstacles:
    """10^5 small spheres 6-7 cm around the tool's straight path to GOAL: a plan the worker
    must be killed to stop within its budget (test_the_budget_holds_for_any_scene_size)."""
    rng = np.random.default_rng(0)
    a, b = np.asarray(ARM.fk(HOME)), np.array(GOAL[0])
    axis = (b - a) / np.linalg.norm(b - a)
    side = rng.normal(size=(100_000, 3))
    side -= (side @ axis)[:, None] * axis
    side /= np.linalg.norm(side, axis=1)[:, None]
    along = rng.uniform(0.0, 1.0, (100_000, 1)) * (b - a)
    centers = a + along + rng.uniform(6.0, 7.0, (100_000, 1)) * side
    return Obstacles(centers, np.full(len(centers), 0.01))


@pytest.fixture
async def planner() -> AsyncIterator[Planner]:
    p = Planner(queue_size=2, kill_grace_s=0.3, nice=0)
    await p.start()
    try:
        yield p
    finally:
        await p.close()


async def test_a_plan_comes_back_from_the_worker(planner: Planner) -> None:
    plan = await planner.plan(lambda: job(), urgent=True, deadline=time.monotonic() + 10)
    assert plan.length_cm > 0 and plan.trajectory.duration_s > 0
    assert np.allclose(plan.control_points_cm[-1], GOAL[0])


async def test_the_budget_holds_for_any_scene_size(planner: Planner) -> None:
    """10^5 small spheres in a shell 6-7 cm around the tool's straight path: the planner's
    own checks are not enough (its first exact clearances, where no certain bound can rule a
    sphere out, take ~1.4 s here), the kill is. Spheres out of reach would not do (the
    planner drops them), nor far from the path (the bounds skip them: it stops in time)."""
    many = shell_of_spheres()
    t0 = time.monotonic()
    with pytest.raises(Refused) as err:
        await planner.plan(lambda: job(many, 0.3), urgent=True, deadline=time.monotonic() + 10)
    took = time.monotonic() - t0
    assert err.value.code == "no_path" and "the planner was stopped" in err.value.message
    assert planner.kills == 1  # the budget held by force, not by the planner's own checks
    assert took < 3.0, took  # budget 0.3 + grace 0.3 + the pipe and the kill; it runs ~5 s
    # and the worker is back for the next job
    plan = await planner.plan(lambda: job(), urgent=True, deadline=time.monotonic() + 10)
    assert plan.length_cm > 0


async def test_a_full_queue_is_busy_at_once_and_moves_go_first(planner: Planner) -> None:
    order: list[str] = []

    def build(name: str, j: PlanJob) -> PlanJob:
        order.append(name)
        return j

    deadline = time.monotonic() + 20
    slow = job(budget=1.0, preset="paper")
    hold = asyncio.ensure_future(planner.plan(lambda: build("hold", slow), urgent=False,
                                              deadline=deadline))  # fmt: skip
    await asyncio.sleep(0.2)  # the worker has it
    waiting = [
        asyncio.ensure_future(
            planner.plan(partial(build, f"plan{i}", job()), urgent=False, deadline=deadline)
        )
        for i in range(2)
    ]
    await asyncio.sleep(0)
    t0 = time.monotonic()
    with pytest.raises(Refused) as err:
        await planner.plan(lambda: job(), urgent=False, deadline=deadline)
    assert err.value.code == "busy" and time.monotonic() - t0 < 0.05
    move = asyncio.ensure_future(planner.plan(lambda: build("move", job()), urgent=True,
                                              deadline=deadline))  # fmt: skip
    await asyncio.gather(hold, *waiting, move, return_exceptions=True)
    assert order == ["hold", "move", "plan0", "plan1"]


async def test_work_past_its_deadline_is_dropped_not_run(planner: Planner) -> None:
    built: list[int] = []
    slow = job(budget=1.0, preset="paper")
    hold = asyncio.ensure_future(
        planner.plan(lambda: slow, urgent=False, deadline=time.monotonic() + 20)
    )
    await asyncio.sleep(0.2)
    with pytest.raises(Refused) as err:

        def build() -> PlanJob:
            built.append(1)
            return job()

        await planner.plan(build, urgent=False, deadline=time.monotonic() + 0.3)
    assert err.value.code == "busy" and "deadline passed" in err.value.message
    assert built == []  # its inputs were never even read
    await asyncio.gather(hold, return_exceptions=True)


# ---------------------------------------------------------------- restarts: the pure policy

SETTINGS = RestartSettings(
    backoff_s=0.1, backoff_max_s=2.0, max_restarts=3, window_s=10.0, spawn_timeout_s=30.0
)


def test_restarts_back_off_then_the_planner_is_down_until_a_worker_starts() -> None:
    policy = RestartPolicy(SETTINGS)
    delays = [policy.failed(t, f"died {t}") for t in (0.0, 1.0, 2.0)]
    assert delays == [(0.0, None), (0.1, None), (0.2, None)]  # at once, then doubling
    assert not policy.down
    delay, down = policy.failed(3.0, "killed by SIGKILL")  # the 4th within 10 s: down
    assert delay == 2.0 and down is not None and policy.down
    assert "failed 4 times within 10 s" in down.reason and "killed by SIGKILL" in down.reason
    assert policy.failed(4.0, "again") == (2.0, None)  # down already: said once
    assert policy.started(5.5) == PlannerUp(2.5)
    assert policy.started(6.0) is None and not policy.down
    # the window still holds the failures: the next one is down again at once
    delay, down = policy.failed(7.0, "again")
    assert delay == 2.0 and down is not None


def test_failures_older_than_the_window_are_forgotten() -> None:
    policy = RestartPolicy(SETTINGS)
    for t in (0.0, 1.0, 2.0):
        policy.failed(t, "died")
    assert policy.failed(20.0, "died") == (0.0, None)  # alone in its window: at once
    assert policy.failed(21.0, "died") == (0.1, None)


def test_no_restarts_allowed_is_down_at_the_first_failure() -> None:
    policy = RestartPolicy(dataclasses.replace(SETTINGS, max_restarts=0))
    delay, down = policy.failed(0.0, "died")
    assert delay == 2.0 and down is not None


def test_exit_words() -> None:
    assert exit_words(-signal.SIGKILL) == "killed by SIGKILL"
    assert exit_words(3) == "exited with status 3"
    assert exit_words(None) == "still running"


# ---------------------------------------------------------------- restarts: the worker killed

FAST = RestartSettings(
    backoff_s=0.05, backoff_max_s=0.3, max_restarts=5, window_s=30.0, spawn_timeout_s=60.0
)


def kill(pid: int | None) -> None:
    assert pid is not None
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGKILL)


class KillAsItStarts:
    """The `spawned` hook: kills the next `n` workers the moment they have started."""

    def __init__(self, n: int = 0) -> None:
        self.n = n
        self.killed: list[int] = []

    def __call__(self, pid: int) -> None:
        if self.n > 0:
            self.n -= 1
            kill(pid)
            self.killed.append(pid)


async def new_worker(planner: Planner, old: int | None, timeout: float = 60.0) -> int:
    end = time.monotonic() + timeout
    while (pid := planner.worker_pid) in (None, old):
        assert time.monotonic() < end, "no new worker"
        await asyncio.sleep(0.02)
    assert pid is not None
    return pid


async def answer(planner: Planner, j: PlanJob, deadline_s: float, urgent: bool = True) -> Any:
    """The plan or the Refused, and that it came before the deadline."""
    deadline = time.monotonic() + deadline_s
    try:
        out: Any = await planner.plan(lambda: j, urgent=urgent, deadline=deadline)
    except Refused as exc:
        out = exc
    assert time.monotonic() < deadline, f"answered {time.monotonic() - deadline:.3f} s late"
    return out


def workers_of_this_process() -> set[int]:
    return planner_workers(os.getpid())


async def test_killed_at_idle_and_mid_plan_every_plan_is_answered(planner: Planner) -> None:
    first = planner.worker_pid
    kill(first)
    out = await answer(planner, job(), 30)  # planned by the new worker, or told it died
    assert isinstance(out, Plan) or (out.code == "fault" and "SIGKILL" in out.message), out
    second = await new_worker(planner, first)
    slow = asyncio.ensure_future(answer(planner, job(budget=5.0, preset="paper"), 30))
    await asyncio.sleep(0.5)  # the worker is planning it
    t0 = time.monotonic()
    kill(second)
    out = await slow
    assert isinstance(out, Refused) and out.code == "fault", out
    assert "died during this plan (killed by SIGKILL)" in out.message
    assert time.monotonic() - t0 < 1.0  # at once, not at the end of its budget
    assert isinstance(await answer(planner, job(), 30), Plan)
    assert planner.failures == 2 and not planner.down


async def test_killed_again_and_again_as_it_restarts_then_it_plans() -> None:
    """A worker killed at idle, then its next two killed as they start: a plan waiting all
    along is planned by the fourth; three failures, backed off, not down."""
    hook = KillAsItStarts()
    p = Planner(queue_size=2, kill_grace_s=0.3, nice=0, restart=FAST, spawned=hook)
    await p.start()
    try:
        first = p.worker_pid
        hook.n = 2
        kill(first)
        out = await answer(p, job(), 40)
        if isinstance(out, Refused):  # it reached the killed worker before its end was heard
            assert out.code == "fault" and "died during this plan" in out.message, out
            out = await answer(p, job(), 40)
        assert isinstance(out, Plan), out
        assert len(hook.killed) == 2 and p.failures == 3 and not p.down
        assert workers_of_this_process() == {p.worker_pid}  # the dead ones are reaped
    finally:
        await p.close()
    assert workers_of_this_process() == set()


async def test_a_planner_that_cannot_start_is_down_then_comes_back() -> None:
    """Every start fails (each worker killed as it starts): start() still returns, past
    max_restarts the planner is down (on_health), plans are refused `fault` at once naming
    why; the first worker that starts is PlannerUp and plans again."""
    hook = KillAsItStarts(3)
    health: list[PlannerHealth] = []
    settings = dataclasses.replace(FAST, max_restarts=1)
    p = Planner(
        queue_size=2, kill_grace_s=0.3, nice=0, restart=settings, spawned=hook,
        on_health=health.append,
    )  # fmt: skip
    await p.start()  # back after the first failed start
    try:
        waiting = asyncio.ensure_future(answer(p, job(), 30))
        while not p.down:
            await asyncio.sleep(0.01)
        out = await waiting  # refused when it went down, not left to its deadline
        assert isinstance(out, Refused) and out.code == "fault" and "down" in out.message
        t0 = time.monotonic()
        out = await answer(p, job(), 30)
        assert isinstance(out, Refused) and out.code == "fault", out
        assert "the planner is down" in out.message and "SIGKILL" in out.message
        assert time.monotonic() - t0 < 0.05
        assert isinstance(health[0], PlannerDown) and len(health) == 1
        await new_worker(p, None)
        assert isinstance(health[-1], PlannerUp) and not p.down
        assert isinstance(await answer(p, job(), 30), Plan)
    finally:
        await p.close()


async def test_a_failing_dispatch_is_restarted(planner: Planner, monkeypatch: Any) -> None:
    """A bug in the dispatch itself (here: its respawn raises once): the plan waiting is
    refused `fault`, the dispatch starts again and the next plan is planned."""
    real = planner._respawn
    calls: list[int] = []

    async def buggy() -> None:
        calls.append(1)
        if len(calls) == 1:
            await asyncio.sleep(0.5)  # a plan is waiting meanwhile
            raise RuntimeError("a bug")
        await real()

    monkeypatch.setattr(planner, "_respawn", buggy)
    kill(planner.worker_pid)
    while planner.worker_pid is not None:  # its end heard
        await asyncio.sleep(0.01)
    out = await answer(planner, job(), 30)
    assert isinstance(out, Refused) and out.code == "fault" and "a bug" in out.message, out
    assert isinstance(await answer(planner, job(), 30), Plan)

    def bad() -> PlanJob:
        raise ValueError("a bad build")

    with pytest.raises(Refused) as err:  # a bug in a job's build: that request's fault alone
        await planner.plan(bad, urgent=True, deadline=time.monotonic() + 10)
    assert err.value.code == "fault" and "a bad build" in err.value.message
    assert isinstance(await answer(planner, job(), 30), Plan)


async def test_close_in_every_state_is_prompt_and_leaves_no_process() -> None:
    """Closed while a worker starts, while it plans, and while the planner is down."""
    started = asyncio.Event()
    loop = asyncio.get_running_loop()

    def spawned(_pid: int) -> None:
        loop.call_soon_threadsafe(started.set)

    p = Planner(queue_size=2, kill_grace_s=0.3, nice=0, restart=FAST, spawned=spawned)
    start = asyncio.ensure_future(p.start())
    await started.wait()  # the first worker is importing the planner
    t0 = time.monotonic()
    await p.close()
    assert time.monotonic() - t0 < 2.0 and workers_of_this_process() == set()
    start.cancel()

    p = Planner(queue_size=2, kill_grace_s=0.3, nice=0, restart=FAST)
    await p.start()
    slow = asyncio.ensure_future(answer(p, job(budget=20.0, preset="paper"), 60))
    queued = asyncio.ensure_future(answer(p, job(), 60, urgent=False))
    await asyncio.sleep(0.5)
    t0 = time.monotonic()
    await p.close()
    assert time.monotonic() - t0 < 2.0 and workers_of_this_process() == set()
    for fut in (slow, queued):  # both answered by close(), not left to their deadlines
        out = await fut
        assert isinstance(out, Refused) and out.code == "busy" and "stopping" in out.message

    p = Planner(queue_size=2, kill_grace_s=0.3, nice=0, spawned=KillAsItStarts(99),
                restart=dataclasses.replace(FAST, max_restarts=0, backoff_max_s=30))  # fmt: skip
    await p.start()
    assert p.down
    t0 = time.monotonic()
    await p.close()  # in its 30 s wait before the next try
    assert time.monotonic() - t0 < 2.0 and workers_of_this_process() == set()


async def test_repeated_kills_for_a_while_every_request_answered_in_time() -> None:
    """For 6 s the worker is killed every 0.2-1 s, whatever it is doing (idle, planning,
    starting), and one in three new workers as it starts; two clients keep asking (moves and
    what-if plans, 2 s deadlines). Every request is answered before its deadline; after it,
    the planner plans again."""
    rng = random.Random(7)
    hook = KillAsItStarts()
    p = Planner(queue_size=2, kill_grace_s=0.3, nice=0, spawned=hook,
                restart=dataclasses.replace(FAST, max_restarts=1000))  # fmt: skip
    await p.start()
    outcomes: list[str] = []
    end = time.monotonic() + 6.0

    async def client(urgent: bool) -> None:
        while time.monotonic() < end:
            out = await answer(p, job(), 2.0, urgent=urgent)  # asserts: in time
            outcomes.append("ok" if isinstance(out, Plan) else out.code)
            await asyncio.sleep(rng.uniform(0.0, 0.2))

    killed: set[int] = set()

    async def killer() -> None:
        while time.monotonic() < end:
            await asyncio.sleep(rng.uniform(0.2, 1.0))
            pid = p.worker_pid
            if pid is None:  # being started: the next try
                continue
            if rng.random() < 1 / 3:
                hook.n = 1  # and its successor as it starts
            kill(pid)
            killed.add(pid)

    try:
        await asyncio.gather(client(True), client(False), killer())
        assert len(outcomes) >= 4 and set(outcomes) <= {"ok", "fault", "busy"}, outcomes
        # each worker killed is one failure, heard once (the killer may hit a worker the
        # hook has just killed: one worker, one failure); the last kill can land as the
        # clients end, and is heard a moment later
        heard_by = time.monotonic() + 5.0
        while p.failures < len(killed | set(hook.killed)) and time.monotonic() < heard_by:
            await asyncio.sleep(0.05)
        assert killed and p.failures == len(killed | set(hook.killed)), (p.failures, killed)
        out = await answer(p, job(), 60)
        assert isinstance(out, Plan), out
    finally:
        await p.close()
    assert workers_of_this_process() == set()

"""The planner's worker process and its queue: bounded, ordered, deadlines kept, and a plan
that overruns its budget ended by killing the worker, whatever the scene's size."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from functools import partial

import numpy as np
import pytest

from daemon.config import load_config
from daemon.planning import PlanJob, Planner
from daemon.supervisor import Refused
from planner.scene import Obstacles

pytestmark = pytest.mark.process  # the planner's worker is a process

CFG = load_config()
ARM = CFG.arm
HOME = ARM.home()
GOAL = ((35.0, 20.0, 35.0), None)


def job(
    obstacles: Obstacles | None = None, budget: float = 2.0, preset: str = "default"
) -> PlanJob:
    return PlanJob(
        start=HOME, goal=GOAL, obstacles=obstacles or Obstacles.none(), arm=ARM, preset=preset,
        margin_cm=1.0, limits=CFG.planner.timing_limits(), speed_scale=1.0, time_budget_s=budget,
    )  # fmt: skip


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
    rng = np.random.default_rng(0)
    a, b = np.asarray(ARM.fk(HOME)), np.array(GOAL[0])
    axis = (b - a) / np.linalg.norm(b - a)
    side = rng.normal(size=(100_000, 3))
    side -= (side @ axis)[:, None] * axis
    side /= np.linalg.norm(side, axis=1)[:, None]
    along = rng.uniform(0.0, 1.0, (100_000, 1)) * (b - a)
    centers = a + along + rng.uniform(6.0, 7.0, (100_000, 1)) * side
    many = Obstacles(centers, np.full(len(centers), 0.01))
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

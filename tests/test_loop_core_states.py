"""Every rule of the loop's core, proven in memory by a stateful test.

A hypothesis state machine interleaves what the daemon asks of the loop (moves, replacements,
stops, e-stops, resets, homing, jogs, gripper moves, scene changes) with what happens to it
(planner results that come, come late, never come or break a limit; the link lost and back;
the controller paused with bytes still in the line) and with ticks, all in simulated time
against the emulated controller (tests/fixtures_loop.py). After every step it checks:

- no RUN without the slot: every RUN leaves for the motion whose ticket holds the slot;
- no RUN after an acknowledged stop, a replacement or a latched e-stop, for anything
  accepted before it;
- `moving` published with every RUN, and only for a motion started and not yet ended;
- every motion that moved was started (journalled as `motion_started`) before its first RUN,
  and a motion refused never moved;
- no setpoint on the wire beyond a joint limit, none faster than the plan's joint speed;
- the driver's e-stop latch is never held while the loop thinks it clear (nothing published
  `idle` under a latch);
- no RUN at a tick the loop had slowed to at rest: setpoints flow only at the full rate.

The findings of a hostile test of the daemon are kept below as shrunk examples.
(The journal and the planner worker are the daemon's, not the loop's: their failures are
tested against the real daemon, in tests/test_journal_faults.py and tests/test_planning.py.)
"""

from __future__ import annotations

import dataclasses
import itertools

import hypothesis.strategies as st
import pytest
from hypothesis import settings
from hypothesis.stateful import (
    Bundle,
    RuleBasedStateMachine,
    consumes,
    initialize,
    invariant,
    rule,
)

from daemon.loop_core import (
    AlreadyStarted,
    HomeRequest,
    Refusal,
    Release,
    Replaced,
    Reserve,
    ResetRequest,
    SceneChange,
    Start,
    Stop,
)
from daemon.loop_events import (
    Homed,
    MotionAborted,
    MotionDone,
    MotionRefused,
    MotionStarted,
    StartMotion,
    Synced,
)
from daemon.streaming import MotionStream
from drivers.labvolt5250.model import TOOL_JOINTS, JointLimitViolation, JointPosition
from tests.fixtures_loop import JOINT_SPEED_DEG_S, PERIOD_S, SimLoop, linear_stream

START_TIMEOUT_S = 1.0
START_TOLERANCE = 0.5


class LoopMachine(RuleBasedStateMachine):
    tickets = Bundle("tickets")
    plans = Bundle("plans")  # (ticket, stream): planned from a pose the ticket held the slot at

    def __init__(self) -> None:
        super().__init__()
        self.sim = SimLoop()
        self.step_no = 0
        self._numbers = itertools.count(1)
        self.accepted_at: dict[str, int] = {}  # motion id -> step its Start was given
        self.cut_at: list[int] = []  # steps of stops, e-stops and replacements
        self.released_started: set[str] = set()

    # ------------------------------------------------------------ set-up

    @initialize()
    def connect_and_home(self) -> None:
        sim = self.sim
        sim.until(lambda: sim.core.connected, 50)
        sim.tick()
        assert sim.answer(HomeRequest()) is None
        sim.until(lambda: bool(sim.seen(Homed)), 100)

    def _next(self) -> None:
        self.step_no += 1

    # ------------------------------------------------------------ the daemon's requests

    @rule(target=tickets, replace=st.booleans())
    def reserve(self, replace: bool) -> int:
        return self.take_slot(replace)

    def take_slot(self, replace: bool) -> int:
        self._next()
        ticket = next(self._numbers)
        answer = self.sim.answer(Reserve(ticket, replace))
        if isinstance(answer, Replaced):
            self.cut_at.append(self.step_no)
        return ticket

    @rule(
        target=plans,
        ticket=consumes(tickets),
        joint=st.sampled_from([*TOOL_JOINTS, "wrist_roll", "gripper_mm"]),
        delta=st.floats(-25, 25),
    )
    def plan_begins(self, ticket: int, joint: str, delta: float) -> tuple[int, MotionStream]:
        return self.begin_plan(ticket, joint, delta)

    def begin_plan(self, ticket: int, joint: str, delta: float) -> tuple[int, MotionStream]:
        """The planner takes the job: as the daemon's, only if the ticket still holds the slot,
        from the pose measured now (the motion is handed over later, in plan_arrives)."""
        sim, mid = self.sim, f"m{ticket}"
        start = self._planned_from(ticket)
        if start is None:
            return ticket, _nothing(mid)
        goal = dataclasses.replace(start, **{joint: getattr(start, joint) + delta})
        try:
            sim.line.session.arm.check_limits(goal)
        except JointLimitViolation:
            return ticket, _nothing(mid)  # the planner refuses it
        if joint == "gripper_mm":
            return ticket, MotionStream.straight(mid, start, goal, max(abs(delta) / 10, PERIOD_S))
        return ticket, linear_stream(mid, start, goal, JOINT_SPEED_DEG_S)

    @rule(
        target=plans,
        replace=st.booleans(),
        joint=st.sampled_from(TOOL_JOINTS),
        delta=st.floats(-20, 20),
    )
    def request_move(self, replace: bool, joint: str, delta: float) -> tuple[int, MotionStream]:
        """A move or jog request as the daemon takes it: the slot, then the planner's job."""
        return self.begin_plan(self.take_slot(replace), joint, delta)

    @rule(target=plans, ticket=consumes(tickets), overshoot=st.floats(1, 40))
    def plan_beyond_a_limit(self, ticket: int, overshoot: float) -> tuple[int, MotionStream]:
        """A plan that ends beyond the shoulder's limit: the driver must stop it there."""
        sim, mid = self.sim, f"m{ticket}"
        start = self._planned_from(ticket)
        if start is None:
            return ticket, _nothing(mid)
        high = sim.line.session.arm.limits.shoulder_deg.high
        goal = dataclasses.replace(start, shoulder=high + overshoot)
        return ticket, linear_stream(mid, start, goal, JOINT_SPEED_DEG_S)

    def _planned_from(self, ticket: int) -> JointPosition | None:
        """The pose a plan starts from, if the ticket holds the slot when the planner takes it
        (None: the job is refused, as the daemon's build refuses it)."""
        self._next()
        core = self.sim.core
        return core.measured[1] if core.holds(ticket) and core.measured is not None else None

    @rule(plan=consumes(plans), late=st.booleans())
    def plan_arrives(self, plan: tuple[int, MotionStream], late: bool) -> None:
        """The plan comes back (or comes back after its start deadline): the daemon hands it
        to the loop with its ticket, whatever happened meanwhile (the loop judges)."""
        self._next()
        ticket, stream = plan
        if stream.duration_s <= 0:  # refused by the planner: the request releases
            self.sim.step(Release(ticket))
            return
        sim = self.sim
        not_after = sim.now + (-0.05 if late else START_TIMEOUT_S)
        self.accepted_at[stream.motion_id] = self.step_no
        start = StartMotion(stream, sim.core.scene_version, not_after, START_TOLERANCE)
        sim.step(Start(ticket, start))

    @rule(plan=consumes(plans))
    def plan_never_comes(self, plan: tuple[int, MotionStream]) -> None:
        """The planner died mid-plan or the request's deadline passed: the holder releases."""
        self.plan_lost(plan[0])

    @rule(ticket=consumes(tickets))
    def plan_lost(self, ticket: int) -> None:
        """The request ended before planning (its deadline, a refusal): the holder releases."""
        self._next()
        answer = self.sim.answer(Release(ticket))
        if isinstance(answer, AlreadyStarted):
            self.released_started.add(answer.motion_id)

    @rule()
    def stop(self) -> None:
        self._next()
        self.sim.step(Stop(controller_moving=self.sim.line.session.moving))
        self.cut_at.append(self.step_no)

    @rule()
    def estop(self) -> None:
        self._next()
        self.sim.estop()
        self.cut_at.append(self.step_no)

    @rule()
    def reset(self) -> None:
        self._next()
        self.sim.step(ResetRequest())

    @rule()
    def home(self) -> None:
        self._next()
        self.sim.answer(HomeRequest())

    @rule()
    def change_scene(self) -> None:
        self._next()
        self.sim.answer(SceneChange(self.sim.core.scene_version + 1))

    # ------------------------------------------------------------ what happens to the loop

    @rule(n=st.integers(1, 15))
    def ticks(self, n: int) -> None:
        for _ in range(n):
            self._next()
            self.sim.tick()
            self._check_runs()

    @rule(down_s=st.floats(0.05, 0.6))
    def link_lost(self, down_s: float) -> None:
        self._next()
        line = self.sim.line
        if line.link_up:
            line.unplug()
            line.at(down_s, line.plug)

    @rule(pause_s=st.floats(0.1, 1.0))
    def controller_paused(self, pause_s: float) -> None:
        self._next()
        self.sim.line.pause(pause_s)

    # ------------------------------------------------------------ invariants

    def _check_runs(self) -> None:
        sim = self.sim
        for run in sim.runs[self._checked_runs :]:
            assert run.holder is not None and run.holder == run.streaming_ticket, run
            assert run.mode == "moving", run
            assert run.motion_id is not None
            accepted = self.accepted_at[run.motion_id]
            # (RUNs leave only at ticks, so this one left at this step, after every cut so far)
            cut = [s for s in self.cut_at if accepted < s]
            assert not cut, f"a RUN of {run.motion_id} after a stop, e-stop or replacement"
            sim.line.session.arm.check_limits(run.target)
        self._checked_runs = len(sim.runs)

    _checked_runs = 0

    @invariant()
    def no_setpoint_at_a_tick_the_loop_rested_to(self) -> None:
        assert not self.sim.runs_at_rest, self.sim.runs_at_rest

    @invariant()
    def the_streaming_motion_holds_the_slot(self) -> None:
        core = self.sim.core
        if core.streaming_ticket is not None:
            assert core.holder == core.streaming_ticket

    @invariant()
    def no_latch_the_loop_does_not_know(self) -> None:
        if self.sim.line.session.estop_latched:
            assert self.sim.core.estop_latched

    @invariant()
    def moving_only_for_a_started_motion(self) -> None:
        core = self.sim.core
        if core.activity == "moving":
            mid = core.motion_id
            assert mid is not None
            assert any(isinstance(e, MotionStarted) and e.motion_id == mid for _, e in
                       self.sim.events)  # fmt: skip
            ended = (MotionDone, MotionAborted)
            assert not any(isinstance(e, ended) and e.motion_id == mid for _, e in self.sim.events)

    @invariant()
    def replies_match_the_record(self) -> None:
        sim = self.sim
        moved = {r.motion_id for r in sim.runs}
        started = {e.motion_id for _, e in sim.events if isinstance(e, MotionStarted)}
        refused = {e.motion_id for _, e in sim.events if isinstance(e, MotionRefused)}
        assert moved == started, "a motion moved unjournalled, or was journalled unmoved"
        assert not (refused & moved), "a refused motion moved"
        assert self.released_started <= moved

    @invariant()
    def wire_setpoints_in_limits_and_speed(self) -> None:
        sim = self.sim
        arm = sim.line.session.arm
        for _, run in sim.runs_received()[self._checked_wire :]:
            arm.check_limits(arm.from_counts(run.counts))
        self._checked_wire = len(sim.runs_received())
        by_motion: dict[str | None, list[JointPosition]] = {}
        for r in sim.runs[self._checked_speed :]:
            by_motion.setdefault(r.motion_id, []).append(r.target)
        step = JOINT_SPEED_DEG_S * PERIOD_S * 1.001 + 1e-9
        for targets in by_motion.values():
            for a, b in itertools.pairwise(targets):
                assert max(abs(getattr(a, n) - getattr(b, n)) for n in TOOL_JOINTS) <= step

    _checked_wire = 0
    _checked_speed = 0


# 50 runs of 60 steps under the deterministic CI profile (3000 steps, about 15 s here); the
# explore profile (`make fuzz`) runs as many as it asks for (500).
_PROFILE = settings.get_profile(settings.get_current_profile_name())
EXAMPLES = 50 if _PROFILE.max_examples <= 100 else _PROFILE.max_examples
LoopMachine.TestCase.settings = settings(
    max_examples=EXAMPLES, stateful_step_count=60, deadline=None, database=None
)
test_loop_core_states = LoopMachine.TestCase


def _nothing(motion_id: str) -> MotionStream:
    """No plan (the planner refused): a motion of no duration that is never started."""
    p = JointPosition(0, 0, 0, 0)
    return MotionStream.straight(motion_id, p, p, 0.0)


# ---------------------------------------------------------------- the findings, shrunk


def plan(m: LoopMachine, ticket: int, joint: str, delta: float, *, late: bool = False) -> None:
    m.plan_arrives(m.begin_plan(ticket, joint, delta), late)


def homed() -> LoopMachine:
    m = LoopMachine()
    m.connect_and_home()
    return m


def test_a_replacement_takes_the_slot_over_and_the_old_motion_frees_nothing() -> None:
    """A replace while moving: the old motion's end used to free the slot the replacement
    held, so it started unreserved, unpublished and unjournalled, and the slot leaked."""
    m = homed()
    first = m.take_slot(replace=False)
    plan(m, first, "base", 20.0)
    m.ticks(3)
    assert m.sim.core.activity == "moving"
    second = m.take_slot(replace=True)
    assert m.sim.core.holder == second and m.sim.core.streaming_ticket is None
    m.ticks(4)  # the old one comes to rest: its end must not free the replacement's slot
    assert m.sim.core.holder == second
    assert isinstance(m.sim.answer(Reserve(999)), Refusal)  # the slot is taken
    plan(m, second, "base", -10.0)
    m.ticks(8)
    m.replies_match_the_record()
    assert m.sim.seen(MotionStarted)[-1] == MotionStarted(f"m{second}")
    m.ticks(20)
    assert m.sim.core.holder is None  # freed by the replacement's own end: nothing leaks
    assert m.sim.answer(Reserve(1000)) is None


def test_home_during_a_motion_is_refused_and_homing_clears_every_trajectory() -> None:
    """Homing accepted during a motion used to resume the old trajectory from home: a jump."""
    m = homed()
    t = m.take_slot(replace=False)
    plan(m, t, "base", 25.0)
    m.ticks(2)
    refusal = m.sim.answer(HomeRequest())
    assert isinstance(refusal, Refusal) and refusal.code == "busy"
    m.stop()
    m.ticks(5)
    assert m.sim.answer(HomeRequest()) is None
    m.sim.until(lambda: len(m.sim.seen(Homed)) == 2)
    runs = len(m.sim.runs)
    m.ticks(10)
    assert len(m.sim.runs) == runs  # nothing of the old trajectory after homing


def test_a_stop_during_a_replacement_s_plan_revokes_it() -> None:
    """A stop while the replacement was being planned used to be lost: it ran anyway."""
    m = homed()
    first = m.take_slot(replace=False)
    plan(m, first, "base", 20.0)
    m.ticks(2)
    second = m.take_slot(replace=True)
    m.ticks(4)  # the old motion comes to rest; the replacement is planned from there
    planned = m.begin_plan(second, "base", -10.0)
    m.stop()  # answered: nothing accepted before it may move after it
    m.plan_arrives(planned, late=False)
    m.ticks(10)
    m.replies_match_the_record()
    assert MotionStarted(f"m{second}") not in m.sim.seen(MotionStarted)
    assert m.sim.core.holder is None


def test_a_stop_between_start_and_first_tick_is_final() -> None:
    m = homed()
    t = m.take_slot(replace=False)
    plan(m, t, "elbow", 15.0)
    m.stop()
    m.ticks(5)
    assert m.sim.runs == [] and m.sim.seen(MotionRefused)


def test_a_reset_overtaken_by_an_e_stop_leaves_the_latch() -> None:
    """An e-stop during a reset's SET ESTOP 0 used to be cleared by the reset's answer: idle
    was published while the driver still held its latch, and a move then faulted."""
    m = homed()
    m.estop()
    m.ticks(1)
    m.reset()  # SET ESTOP 0 on its way ...
    m.estop()  # ... and another e-stop before its >OK
    m.ticks(3)
    assert m.sim.core.estop_latched and m.sim.line.session.estop_latched
    refusal = m.sim.answer(Reserve(77))
    assert isinstance(refusal, Refusal) and refusal.code == "estop_active"
    m.reset()
    m.ticks(3)
    assert not m.sim.core.estop_latched and not m.sim.line.session.estop_latched
    assert m.sim.seen(Synced)


def test_a_controller_that_falls_silent_gets_a_stop_behind_the_bytes_it_holds() -> None:
    """When the controller stalled, the RUNs already sent ran when it woke, and no STOP
    followed them: now STOP is queued behind them the moment the link is given up."""
    m = homed()
    t = m.take_slot(replace=False)
    plan(m, t, "base", 25.0)
    m.ticks(3)
    m.controller_paused(1.5)
    m.ticks(25)
    received = [type(c).__name__ for _, c in m.sim.line.received]
    last_run = max(i for i, name in enumerate(received) if name == "Run")
    assert "Stop" in received[last_run:], received[-12:]
    assert any(isinstance(e, MotionAborted) for _, e in m.sim.events)


def test_a_request_answered_with_an_error_never_moves() -> None:
    """A late planner answer is refused at the tick, and nothing of it moves."""
    m = homed()
    t = m.take_slot(replace=False)
    plan(m, t, "base", 10.0, late=True)
    m.ticks(4)
    assert m.sim.runs == [] and m.sim.seen(MotionRefused)
    assert m.sim.core.holder == t  # still the holder's until it releases
    m.plan_lost(t)
    assert m.sim.core.holder is None


@pytest.mark.parametrize("replace", [False, True])
def test_one_motion_at_a_time_from_acceptance_to_its_end(replace: bool) -> None:
    m = homed()
    t = m.take_slot(replace=False)
    assert m.sim.core.holder == t
    for refused in (Reserve(500, replace), HomeRequest(), SceneChange(9)):
        r = m.sim.answer(refused)
        assert isinstance(r, Refusal) and r.code == "busy", r  # being planned: taken
    plan(m, t, "shoulder", -10.0)
    m.ticks(1)
    assert m.sim.answer(SceneChange(9)) is not None
    m.sim.until(lambda: bool(m.sim.seen(MotionDone)))
    assert m.sim.core.holder is None and m.sim.answer(SceneChange(9)) is None


def test_a_task_keeps_the_slot_from_its_first_motion_to_its_last() -> None:
    """A kept ticket's motions end without freeing the slot: nobody's move, home or scene
    change slips in between its steps; its own home and scene change are allowed; a
    replacement is refused; a stop revokes it; its Release frees it."""
    m = homed()
    task = 700
    assert m.sim.answer(Reserve(task, keep=True)) is None
    plan(m, task, "base", 10.0)
    m.sim.until(lambda: bool(m.sim.seen(MotionDone)))
    assert m.sim.core.holder == task  # the motion ended: still the task's
    for other in (Reserve(701), Reserve(702, replace=True), HomeRequest(), SceneChange(9)):
        r = m.sim.answer(other)
        assert isinstance(r, Refusal) and r.code == "busy", (other, r)
    assert m.sim.answer(SceneChange(9, task)) is None and m.sim.core.scene_version == 9
    plan(m, task, "base", -10.0)  # the next step, under the same claim
    m.ticks(2)
    r = m.sim.answer(Reserve(703, replace=True))
    assert isinstance(r, Refusal) and "task" in r.message  # never replaced under a task
    m.sim.until(lambda: len(m.sim.seen(MotionDone)) == 2)
    assert m.sim.answer(HomeRequest(task)) is None  # its own homing step
    m.sim.until(lambda: m.sim.core.activity is None and "home" not in m.sim.core.jobs)
    assert m.sim.core.holder == task
    m.sim.answer(Release(task))
    assert m.sim.core.holder is None
    m.sim.until(lambda: m.sim.answer(Reserve(704)) is None)  # once re-synced after homing


def test_a_stop_ends_a_task_s_claim() -> None:
    m = homed()
    assert m.sim.answer(Reserve(800, keep=True)) is None
    plan(m, 800, "shoulder", -10.0)
    m.ticks(3)
    m.sim.step(Stop())
    assert m.sim.core.holder is None
    m.sim.until(lambda: m.sim.core.activity is None)
    assert not m.sim.core.holds(800)  # the task's next step finds its claim gone
    assert m.sim.answer(Reserve(801)) is None  # and the slot is anyone's

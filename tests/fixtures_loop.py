"""The control loop's core against the emulated controller, in memory and simulated time.

`SimLoop` plays the executor shell's part (daemon/executor.py) for the pure core
(daemon/loop_core.py): it steps the core, carries out its outputs on a `SimLine` (the real
Session, the real protocol and the fake robot's Controller at 9600 baud, tests/fixtures_session)
and feeds back what the line says: readings, the STOP's answer, driver events, the outcome of
the blocking jobs (run here as generators over the line's requests, so they interleave with
ticks as the worker thread's do). It also keeps the record the invariants are judged on: every
RUN that reached the controller, with the motion it belonged to, the slot's holder at that
moment, and the mode `state` would have shown.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import assert_never

import numpy as np

from daemon.loop_core import (
    NOT_SENT,
    AlreadyStarted,
    ConnectDone,
    CoreInput,
    CoreOutput,
    CoreSettings,
    Emit,
    Estop,
    ForgetMotion,
    HomeStep,
    JobKind,
    LoopCore,
    Refusal,
    Replaced,
    RunJob,
    SendSetpoint,
    SendStop,
    Sent,
    SetHomed,
    StopAnswered,
    Tick,
    heeds,
    home_done,
    not_sent,
    published_mode,
    reading_of,
    reset_done,
)
from daemon.loop_events import LoopEvent
from daemon.streaming import MotionStream
from drivers.labvolt5250 import errors
from drivers.labvolt5250.assumptions import ControllerAssumptions
from drivers.labvolt5250.events import PositionReading
from drivers.labvolt5250.model import JointPosition
from drivers.labvolt5250.protocol import ClearEstop, GetPos, Remote, Run
from drivers.labvolt5250.session import Completed, Failed, RequestId, Write
from planner.timing import Trajectory
from tests.fixtures_session import SimLine

PERIOD_S = 0.1
SETTINGS = CoreSettings(
    period_s=PERIOD_S,
    max_missed_replies=2,
    max_late_periods=1.0,
    settle_timeout_s=3.0,
    position_tolerance_deg=0.05,
    reply_timeout_s=0.5,
    controller=ControllerAssumptions(
        min_speed_pct=1,
        max_speed_pct=99,
        err_before_remote=True,
        homing_after_link_loss="if_counts_match",
        homing_counts_tolerance=50,
    ),
    # the core may say "rest"; the simulated shell ticks every PERIOD_S all the same (a tick
    # earlier than asked is always allowed) and notes each RUN of a tick the core called rest
    rest_period_s=0.5,
    rest_after_s=0.3,
)
JOINT_SPEED_DEG_S = 30.0  # the test's plans: never faster than this on any joint


@dataclass(frozen=True)
class RunOnWire:
    """One RUN the session wrote, and what the loop believed when it left."""

    t: float
    motion_id: str | None
    holder: int | None
    streaming_ticket: int | None
    target: JointPosition
    mode: str | None


Job = Generator[Callable[[float], Write], Completed | Failed, CoreInput]


@dataclass
class SimLoop:
    line: SimLine = field(default_factory=SimLine)
    core: LoopCore = field(init=False)
    events: list[tuple[float, LoopEvent]] = field(default_factory=list)
    runs: list[RunOnWire] = field(default_factory=list)
    _ticks: list[tuple[RequestId, float, float]] = field(default_factory=list)
    _stop: tuple[RequestId, float] | None = None
    _jobs: list[tuple[JobKind, Job, Callable[[float], Write] | None, RequestId | None]] = field(
        default_factory=list
    )
    _seen_events: int = 0
    _seen_progress: int = 0
    _done: list[CoreInput] = field(default_factory=list)
    runs_at_rest: list[RunOnWire] = field(default_factory=list)  # must stay empty

    def __post_init__(self) -> None:
        s = self.line.session
        self.core = LoopCore(SETTINGS, s.arm, s.speed_law)

    @property
    def now(self) -> float:
        return self.line.now

    # ------------------------------------------------------------ stepping

    def step(self, inp: CoreInput) -> list[CoreOutput]:
        outs = self.core.step(inp, self.now)
        for out in outs:
            self._perform(out)
        return outs

    def answer(self, inp: CoreInput) -> Refusal | Replaced | AlreadyStarted | None:
        """Step, and the answer a caller would get."""
        for out in self.step(inp):
            if isinstance(out, Refusal | Replaced | AlreadyStarted):
                return out
        return None

    def estop(self) -> None:
        """cmd/estop as the shell does it: the driver's latch first, then the core."""
        if self.line.session.latch_estop(self.now):
            self._send_stop(answer=False)
        self.step(Estop("cmd/estop"))

    def tick(self, late_s: float = 0.0) -> None:
        """One tick of the loop, then one period of the line."""
        resting = self.core.period_s(self.now) > PERIOD_S  # as the shell slept to this tick
        first_run = len(self.runs)
        for inp in self._collect():
            self.step(inp)
        self._advance_jobs()
        for inp in self._heard():
            self.step(inp)
        while self._done:
            self.step(self._done.pop(0))
        before = len(self.runs)
        self.step(Tick(late_s, self.line.link_up))
        # the tick's snapshot, as `state` publishes it: taken after the tick's write
        mode = published_mode("idle", self.core.activity)
        self.runs[before:] = [dataclasses.replace(r, mode=mode) for r in self.runs[before:]]
        if resting:
            self.runs_at_rest += self.runs[first_run:]
        self.line.run_until(self.now + PERIOD_S)

    def ticks(self, n: int) -> None:
        for _ in range(n):
            self.tick()

    def until(self, what: Callable[[], bool], max_ticks: int = 200) -> None:
        for _ in range(max_ticks):
            if what():
                return
            self.tick()
        raise AssertionError("the loop never got there")

    # ------------------------------------------------------------ the shell's part

    def _perform(self, out: CoreOutput) -> None:
        match out:
            case SendSetpoint(target=target, speed=speed):
                self.step(self._stream(target, speed))
            case SendStop(answer=answer):
                self._send_stop(answer=answer)
            case ForgetMotion():
                self._ticks.clear()
                self.line.session.forget_motion()
            case RunJob(kind=kind):
                self._start_job(kind)
            case SetHomed(homed=homed):
                self.line.session.homed = homed
            case Emit(event=event):
                self.events.append((self.now, event))
            case Refusal() | Replaced() | AlreadyStarted():
                pass
            case _:
                assert_never(out)

    def _stream(self, target: JointPosition | None, speed: int) -> CoreInput:
        try:
            rid = self.line.stream(target, speed, timeout=SETTINGS.reply_budget_s)
        except NOT_SENT as exc:
            return not_sent(exc)
        self._ticks.append((rid, self.now, self.now + SETTINGS.reply_budget_s))
        if target is not None:
            self.runs.append(
                RunOnWire(
                    self.now, self._starting_id(), self.core.holder, self.core.streaming_ticket,
                    target, None,
                )
            )  # fmt: skip
        return Sent()

    def _starting_id(self) -> str | None:
        m = self.core._motion  # the motion whose first RUN this is
        return None if m is None else m.stream.motion_id

    def _send_stop(self, *, answer: bool) -> None:
        try:
            rid = self.line.open(lambda now: self.line.session.stop(now), blocking=False)
        except errors.DriverError as exc:
            if answer:
                self.step(StopAnswered(self.now, str(exc)))
            return
        if not answer:
            return
        if rid is None:
            self.step(StopAnswered(self.now))
        else:
            self._stop = (rid, self.now)

    def _collect(self) -> list[CoreInput]:
        out: list[CoreInput] = []
        keep = []
        line = self.line
        for rid, sent_at, deadline in self._ticks:
            if rid not in line.outcomes:
                if self.now < deadline:
                    keep.append((rid, sent_at, deadline))
                    continue
                line.session.abandon(rid, self.now)
                line._settle()
            outcome = line.outcomes[rid]
            if isinstance(outcome, Completed):
                assert isinstance(outcome.value, PositionReading)
                out.append(reading_of(outcome.value, sent_at))
            else:
                out.append(reading_of(outcome.error, sent_at))
        self._ticks = keep
        if self._stop is not None:
            rid, sent_at = self._stop
            answered = line.outcomes.get(rid)
            if answered is not None:
                self._stop = None
                err = answered.error if isinstance(answered, Failed) else None
                out.append(StopAnswered(sent_at, None if err is None else str(err)))
        return out

    def _heard(self) -> list[CoreInput]:
        out: list[CoreInput] = [e for _, e in self.line.events[self._seen_events :] if heeds(e)]
        self._seen_events = len(self.line.events)
        for text in self.line.progress[self._seen_progress :]:
            out.append(HomeStep(text))
        self._seen_progress = len(self.line.progress)
        return out

    # ------------------------------------------------------------ jobs

    def _start_job(self, kind: JobKind) -> None:
        job = {"connect": self._connect, "home": self._home, "reset": self._reset}[kind]()
        self._jobs.append((kind, job, None, None))
        self._advance_jobs()

    def _advance_jobs(self) -> None:
        """The worker runs one job at a time, in order, each a sequence of line requests (a
        request the line cannot take now, while it resynchronises, is asked again next tick)."""
        while self._jobs:
            kind, job, build, rid = self._jobs[0]
            try:
                if build is None:
                    if rid is None:
                        build = next(job)
                    else:
                        outcome = self.line.outcomes.get(rid)
                        if outcome is None:
                            return
                        build = job.send(outcome)
                try:
                    new = self.line.open(build, blocking=False)
                except errors.Busy:
                    self._jobs[0] = (kind, job, build, None)
                    return
                except errors.DriverError as exc:  # the link is down: the request never left
                    self._jobs[0] = (kind, job, None, None)
                    build = job.send(Failed(RequestId(-1), exc))
                    self._jobs[0] = (kind, job, build, None)
                    continue
                assert new is not None, "a job's request awaits a reply"
                self._jobs[0] = (kind, job, None, new)
                return
            except StopIteration as stop:
                self._jobs.pop(0)
                self._done.append(stop.value)

    def _connect(self) -> Job:
        s = self.line.session
        kept: bool | None = True
        got = yield lambda now: s.request(GetPos(), now)
        if isinstance(got, Failed):
            if not isinstance(got.error, errors.ControllerError):
                return ConnectDone(None, error=str(got.error))
            kept = False
        got = yield lambda now: s.request(Remote(), now)
        if isinstance(got, Failed):
            return ConnectDone(None, error=str(got.error))
        got = yield lambda now: s.request(GetPos(), now)
        if isinstance(got, Failed):
            return ConnectDone(None, error=str(got.error))
        assert isinstance(got.value, PositionReading)
        return ConnectDone(got.value.counts, kept)

    def _home(self) -> Job:
        s = self.line.session
        if s.moving:
            got = yield lambda now: s.stop(now)
        got = yield lambda now: s.hardhome(now)
        return home_done(got.error if isinstance(got, Failed) else None)

    def _reset(self) -> Job:
        s = self.line.session
        got = yield lambda now: s.request(ClearEstop(), now)
        return reset_done(got.error if isinstance(got, Failed) else None, s.estop_latched)

    # ------------------------------------------------------------ looking

    def seen(self, kind: type[LoopEvent]) -> list[LoopEvent]:
        return [e for _, e in self.events if isinstance(e, kind)]

    def runs_received(self) -> list[tuple[float, Run]]:
        """Every RUN that reached the controller, when."""
        return [(t, c) for t, c in self.line.received if isinstance(c, Run)]


def linear_stream(
    motion_id: str, start: JointPosition, goal: JointPosition, speed_deg_s: float
) -> MotionStream:
    """A straight joint-space motion no joint of which goes faster than `speed_deg_s`."""
    a, b = start.as_array(), goal.as_array()
    span = max(float(np.max(np.abs(b - a))), abs(goal.wrist_roll - start.wrist_roll))
    duration = max(span / speed_deg_s, PERIOD_S)
    traj = Trajectory(np.array([0.0, duration]), np.vstack([a, b]), np.zeros((2, 3)))
    return MotionStream(motion_id, traj, start, goal)

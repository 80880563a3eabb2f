"""The fixed-rate loop: the threaded shell around the loop's pure core (daemon/loop_core.py).

The core decides; this shell keeps time, talks to the driver and runs blocking jobs. Every
step of the core, and the writes it asks for, happen under one lock, whichever thread brings
the input: the loop thread's ticks, the daemon's requests (reserve, start, stop, home, reset,
scene) and the e-stop from Zenoh's thread. So a request's effect is settled when its call
returns: once `stop()` has returned, no RUN of anything accepted before it can leave.

The Driver (drivers/labvolt5250/driver.py) owns the wire: reply matching, limit checks on every
setpoint and the following-error check. Each tick, on absolute deadlines that nothing
re-phases: collect the position readings that have arrived, apply the driver's events and the
jobs' outcomes, then `driver.stream()` the core's setpoint (RUN at the speed that completes the
step within the tick, plus GET POS, in one write that never blocks) and publish a snapshot. At
9600 baud a `P` reply arrives during the next tick, so the loop never waits for it.

Blocking session commands (the reconnection probe and REMOTE, HARDHOME, SET ESTOP 0) run on one
worker thread; their outcomes come back through a queue the tick drains. The driver's events
come through another: the reader thread never takes this shell's lock (the lock order is always
this shell's, then the driver's).
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import assert_never

from daemon import loop_core
from daemon.config import DaemonConfig
from daemon.loop_core import CoreInput, CoreOutput, JobKind, LoopCore, Ticket
from daemon.loop_events import Fault, LoopEvent, StartMotion
from daemon.realtime import promote_current_thread
from daemon.streaming import LoopReport, LoopStats, next_deadline
from drivers.labvolt5250.driver import (
    BadLine,
    ControllerError,
    Driver,
    DriverError,
    DriverEvent,
    PositionReading,
    Request,
)
from drivers.labvolt5250.model import JointPosition
from drivers.labvolt5250.protocol import Counts


@dataclass(frozen=True)
class Measured:
    """The latest position reading, as one value (read by other threads without a lock)."""

    counts: Counts
    position: JointPosition
    t: float  # monotonic time the P line arrived


@dataclass(frozen=True)
class Snapshot:
    """What one tick knows, for `state`."""

    tick: int  # the tick's number: `state.seq`
    stamp: float
    counts: Counts | None
    position: JointPosition | None
    setpoint: JointPosition | None
    motion_id: str | None
    progress: float | None
    activity: loop_core.Activity | None  # what the loop is doing to the arm: the published mode
    report: LoopReport
    link_up: bool


def core_settings(cfg: DaemonConfig) -> loop_core.CoreSettings:
    """The configuration's values the loop's core decides with."""
    c = cfg.control
    return loop_core.CoreSettings(
        period_s=cfg.period_s,
        max_missed_replies=c.max_missed_replies,
        max_late_periods=c.max_late_periods,
        settle_timeout_s=c.settle_timeout_s,
        position_tolerance_deg=c.position_tolerance_deg,
        reply_timeout_s=cfg.serial.reply_timeout_s,
        controller=cfg.controller,
        rest_period_s=cfg.rest_period_s,
        rest_after_s=c.rest_after_s,
    )


class _Worker:
    """One thread running blocking driver calls in order; each outcome goes to `done`."""

    def __init__(self, done: Callable[[CoreInput], None]) -> None:
        self._jobs: queue.Queue[tuple[JobKind, Callable[[], CoreInput]] | None] = queue.Queue(8)
        self._done = done
        self._thread = threading.Thread(target=self._run, name="labvolt-session", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, kind: JobKind, job: Callable[[], CoreInput]) -> None:
        self._jobs.put_nowait((kind, job))  # bounded by the core: one job of a kind at a time

    def close(self) -> None:
        self._jobs.put(None)
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while (item := self._jobs.get()) is not None:
            _kind, job = item
            self._done(job())


class Executor:
    def __init__(
        self,
        cfg: DaemonConfig,
        port: str,
        on_event: Callable[[LoopEvent], None],
        on_tick: Callable[[Snapshot], None],
    ) -> None:
        self.cfg = cfg
        self.arm = cfg.arm
        self.period = cfg.period_s
        self._on_event = on_event
        self._on_tick = on_tick
        self._lock = threading.Lock()
        self._heard_q: queue.Queue[CoreInput] = queue.Queue(cfg.driver_settings().event_queue_size)
        self._jobs_done: queue.Queue[CoreInput] = queue.Queue()  # at most one per job kind
        self.driver = Driver(
            cfg.serial.link(port), cfg.arm, cfg.driver_settings(), self._heard,
            thread_setup=self._promote,
        )  # fmt: skip
        self.core = LoopCore(core_settings(cfg), cfg.arm, self.driver.speed_law)
        self._worker = _Worker(self._jobs_done.put)
        self.stats = LoopStats(self.period, cfg.serial.baud)
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._ticks: list[Request[PositionReading]] = []
        self._stop_req: Request[None] | None = None  # the STOP whose >OK the core awaits
        self._tick_sent = 0
        # at rest the loop sleeps on this until its next tick; a request that stirs the core
        # (under the lock) and every driver event set it, so the full rate is back at once
        self._wake = threading.Event()
        self._resting = False
        self.measured: Measured | None = None
        self.realtime: dict[str, str | None] = {}  # thread -> why not real-time (None: it is)

    def _promote(self) -> None:
        """On the thread that calls it: SCHED_FIFO if allowed (daemon/realtime.py)."""
        why = promote_current_thread(self.cfg.control.realtime_priority)
        self.realtime[threading.current_thread().name] = why

    @property
    def position(self) -> JointPosition | None:
        m = self.measured
        return None if m is None else m.position

    # ------------------------------------------------------------ life cycle

    def start(self) -> None:
        self._running.set()
        self._worker.start()
        self.driver.start()
        self._thread = threading.Thread(target=self._loop, name="labvolt-executor", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.driver.close()
        self._worker.close()

    # ------------------------------------------------------------ the daemon's requests

    def reserve(
        self, ticket: Ticket, *, replace: bool = False, keep: bool = False
    ) -> loop_core.Refusal | loop_core.Replaced | None:
        """Take the motion slot (None), take it over from the running motion (Replaced: it is
        being stopped), or the refusal. `keep`: held across its motions' ends (a task)."""
        for out in self._step(loop_core.Reserve(ticket, replace, keep)):
            if isinstance(out, loop_core.Refusal | loop_core.Replaced):
                return out
        return None

    def holds(self, ticket: Ticket) -> bool:
        with self._lock:
            return self.core.holds(ticket)

    def release(self, ticket: Ticket) -> str | None:
        """Give the slot back; the motion's id if it had already started (it keeps the slot)."""
        for out in self._step(loop_core.Release(ticket)):
            if isinstance(out, loop_core.AlreadyStarted):
                return out.motion_id
        return None

    def start_motion(self, ticket: Ticket, cmd: StartMotion) -> None:
        """Start at the next tick if the ticket still holds the slot (the outcome is an event:
        MotionStarted or MotionRefused)."""
        self._step(loop_core.Start(ticket, cmd))

    def stop(self) -> None:
        """Controlled stop: settled when this returns (see the module docstring)."""
        self._step(loop_core.Stop(controller_moving=self.driver.moving))

    def home(self, ticket: Ticket | None = None) -> loop_core.Refusal | None:
        """HARDHOME; `ticket`: by the slot's holder (a task's step), else only while free."""
        return _refusal(self._step(loop_core.HomeRequest(ticket)))

    def reset(self) -> None:
        self._step(loop_core.ResetRequest())

    def change_scene(self, version: int, ticket: Ticket | None = None) -> loop_core.Refusal | None:
        """The scene `version` (`ticket`: by the slot's holder, while nothing moves)."""
        return _refusal(self._step(loop_core.SceneChange(version, ticket)))

    def estop(self) -> None:
        """Latch now, from any thread: no RUN, MOVE or HARDHOME leaves after this returns, STOP
        is on its way, and every trajectory is dropped. The driver is latched before the lock
        is taken, so an e-stop never waits for a tick."""
        self.driver.latch_estop()
        self._step(loop_core.Estop("cmd/estop"))

    def activity(self) -> str | None:
        with self._lock:
            return self.core.activity

    # ------------------------------------------------------------ other threads' side

    def _heard(self, event: DriverEvent, _t: float) -> None:
        """Driver events arrive on the serial reader thread; the tick applies them (a resting
        loop ticks at once)."""
        if isinstance(event, BadLine):
            self.stats.error()
        if loop_core.heeds(event):
            with contextlib.suppress(queue.Full):  # a flood of events: the tick is behind
                self._heard_q.put_nowait(event)
            self._wake.set()  # read only by a resting loop's sleep

    # ------------------------------------------------------------ the loop

    def _loop(self) -> None:
        self._promote()
        spin = self.realtime.get(threading.current_thread().name) is not None
        deadline = previous = time.monotonic()
        period, resting = self.period, False
        while self._running.is_set():
            if not resting:
                _sleep_until(deadline, spin)
            elif self._wake.wait(max(0.0, deadline - time.monotonic())):
                deadline = time.monotonic()  # stirred at rest: this tick now, the rate full
            woke = time.monotonic()
            # late = the gap since the previous tick beyond its period, whether this one woke
            # late or the previous one ran long: the arm has waited that long for a setpoint
            late, previous = woke - previous - period, woke
            self._tick_sent = 0
            try:
                self._tick(late)
            except Exception as exc:  # a bug must stop motion, not kill the thread silently
                self._bug(exc)
            with self._lock:
                self._wake.clear()
                period = self.core.period_s(time.monotonic())
                if not (self._heard_q.empty() and self._jobs_done.empty()):
                    period = self.period  # something came during the tick: the next is due
                self._resting = resting = period > self.period
            scheduled = deadline
            deadline, overran = next_deadline(deadline, time.monotonic(), period)
            self.stats.tick(scheduled, woke, self._tick_sent, overran)

    def _tick(self, late_s: float) -> None:
        with self._lock:
            for inp in self._collect_readings(time.monotonic()):
                self._step_locked(inp)
            self._check_stop(time.monotonic())
            for q in (self._heard_q, self._jobs_done):
                while True:
                    try:
                        inp = q.get_nowait()
                    except queue.Empty:
                        break
                    self._step_locked(inp)
            self._step_locked(loop_core.Tick(late_s, self.driver.connected))
            snap = self._snapshot()
        self._on_tick(snap)

    def _bug(self, exc: Exception) -> None:
        """A bug in a tick: drop every trajectory, STOP, and report it as a fault."""
        with contextlib.suppress(Exception), self._lock:
            self._step_locked(loop_core.Stop())
        with contextlib.suppress(DriverError):
            self.driver.send_stop()
        self._on_event(Fault("protocol", f"executor error: {exc!r}"))

    # ------------------------------------------------------------ stepping the core

    def _step(self, inp: CoreInput) -> list[CoreOutput]:
        with self._lock:
            outs = self._step_locked(inp)
            if self._resting and loop_core.stirs(inp):
                self._resting = False
                self._wake.set()
            return outs

    def _step_locked(self, inp: CoreInput) -> list[CoreOutput]:
        outs = self.core.step(inp, time.monotonic())
        for out in outs:
            self._perform(out)
        return outs

    def _perform(self, out: CoreOutput) -> None:
        match out:
            case loop_core.SendSetpoint(target=target, speed=speed):
                self._step_locked(self._stream(target, speed))
            case loop_core.SendStop(answer=answer):
                self._send_stop(answer)
            case loop_core.ForgetMotion():
                self._ticks.clear()
                self.driver.forget_motion()
            case loop_core.RunJob(kind=kind):
                self._worker.submit(kind, self._job(kind))
            case loop_core.SetHomed(homed=homed):
                self.driver.homed = homed
            case loop_core.Emit(event=event):
                self._on_event(event)
            case loop_core.Refusal() | loop_core.Replaced() | loop_core.AlreadyStarted():
                pass  # answers for the caller
            case _:
                assert_never(out)

    def _stream(self, target: JointPosition | None, speed: int) -> CoreInput:
        budget = self.core.settings.reply_budget_s
        try:
            req = self.driver.stream(target, speed, timeout=budget)
        except loop_core.NOT_SENT as exc:  # its limit check, its latch, a busy line: not sent
            return loop_core.not_sent(exc)
        self._ticks.append(req)
        self._tick_sent += req.sent_bytes
        return loop_core.Sent()

    def _send_stop(self, answer: bool) -> None:
        try:
            req = self.driver.send_stop()
        except DriverError as exc:
            if answer:
                self._step_locked(loop_core.StopAnswered(time.monotonic(), str(exc)))
            return
        if not answer:
            return
        if req is None:  # sent raw while resynchronising: at rest from now on
            self._step_locked(loop_core.StopAnswered(time.monotonic()))
        else:
            self._stop_req = req

    def _check_stop(self, now: float) -> None:
        req = self._stop_req
        if req is None or not (req.done() or now >= req.deadline):
            return
        self._stop_req = None
        try:
            req.result(0)
        except DriverError as exc:
            self._step_locked(loop_core.StopAnswered(req.sent_at, str(exc)))
            return
        self._step_locked(loop_core.StopAnswered(req.sent_at))

    def _collect_readings(self, now: float) -> list[CoreInput]:
        pending: list[Request[PositionReading]] = []
        out: list[CoreInput] = []
        for req in self._ticks:
            if not req.done() and now < req.deadline:
                pending.append(req)
                continue
            try:
                got: PositionReading | DriverError = req.result(0)  # overdue: a Timeout
            except DriverError as exc:
                got = exc
            inp = loop_core.reading_of(got, req.sent_at)
            if isinstance(inp, loop_core.ReadingIn):
                self.measured = Measured(inp.counts, inp.position, inp.t)
            out.append(inp)
        self._ticks = pending
        return out

    # ------------------------------------------------------------ jobs (worker thread)

    def _job(self, kind: JobKind) -> Callable[[], CoreInput]:
        match kind:
            case "connect":
                return self._reconnect
            case "home":
                return self._home
            case "reset":
                return self._reset
            case _:
                assert_never(kind)

    def _reconnect(self) -> CoreInput:
        """Did the controller keep its session, then REMOTE and read the counts.

        A controller that lost power answers commands before REMOTE with `>ERR` (assumed:
        controller.err_before_remote), so a GET POS before REMOTE tells a power cycle from
        an unplugged cable; the counts after REMOTE tell whether the axes moved meanwhile.
        """
        kept: bool | None = None
        try:
            if self.cfg.controller.err_before_remote:
                try:
                    self.driver.read_position()
                    kept = True
                except ControllerError:
                    kept = False
            self.driver.remote()
            reading = self.driver.read_position()
        except DriverError as exc:
            return loop_core.ConnectDone(None, error=str(exc))
        return loop_core.ConnectDone(reading.counts, kept)

    def _home(self) -> CoreInput:
        try:
            if self.driver.moving:
                self.driver.stop()  # HARDHOME is refused while a RUN is still moving
            self.driver.hardhome(self._home_step)
        except DriverError as exc:
            return loop_core.home_done(exc)
        return loop_core.home_done(None)

    def _home_step(self, text: str) -> None:
        """On the serial reader thread: one `>STEP` line (applied at the next tick)."""
        with contextlib.suppress(queue.Full):
            self._heard_q.put_nowait(loop_core.HomeStep(text))

    def _reset(self) -> CoreInput:
        try:
            self.driver.clear_estop()
        except DriverError as exc:
            return loop_core.reset_done(exc, self.driver.estop_latched)
        return loop_core.reset_done(None, self.driver.estop_latched)

    # ------------------------------------------------------------ output

    def _snapshot(self) -> Snapshot:
        core = self.core
        meas = self.measured
        return Snapshot(
            tick=self.stats.ticks + 1,
            stamp=time.time(),
            counts=meas.counts if meas else None,
            position=meas.position if meas else None,
            setpoint=core.setpoint,
            motion_id=core.motion_id,
            progress=core.progress,
            activity=core.activity,
            report=self.stats.report(),
            link_up=self.driver.connected,
        )


def _refusal(outs: list[CoreOutput]) -> loop_core.Refusal | None:
    return next((o for o in outs if isinstance(o, loop_core.Refusal)), None)


def _sleep_until(deadline: float, spin: bool) -> None:
    """Sleep to the deadline; at normal priority spin its last millisecond for sub-ms
    jitter (a real-time thread wakes on time, and must not hold a CPU spinning)."""
    coarse = deadline - time.monotonic() - (0.001 if spin else 0.0)
    if coarse > 0:
        time.sleep(coarse)
    while spin and time.monotonic() < deadline:
        pass

"""The daemon process: wires config, journal, supervisor, planner, executor and Zenoh API, runs
them and routes what each says to the others. Its rooms: the request handlers
(daemon/handlers.py), the motions (daemon/motions.py: the slot, planning, the start), the
state publisher (daemon/state_publisher.py), the event sink (daemon/event_sink.py: the
journal, `events` and the log), the control loop (daemon/executor.py around
daemon/loop_core.py).

Everything that decides runs on one asyncio loop (the supervisor is only touched there);
the executor thread and Zenoh's threads hand their events in with call_soon_threadsafe.
Plans run in a worker process (daemon/planning.py) and journal records are written by one
writer thread (daemon/journal.py), so the loop never blocks on planning, fsync, Zenoh or the
serial line.

A motion is accepted atomically (daemon/motions.py): its request takes the one motion slot
first, with a ticket of its own (the slot is the control loop's core: daemon/loop_core.py);
the plan starts only at a tick where that ticket, the measured pose and the scene are still
the ones it was planned with, and the request is answered `ok` only once the first RUN has
left: a request answered with an error never moves the arm. A stop revokes the ticket of a
motion still being planned, so it never starts. A request whose client has stopped waiting
(its deadline) is dropped, not run late.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
from typing import Any, assert_never

import structlog
import zenoh

from daemon import loop_events
from daemon.api import DaemonApi
from daemon.config import DaemonConfig
from daemon.event_sink import EventSink
from daemon.executor import Executor
from daemon.handlers import Handlers
from daemon.journal import (
    Journal,
    JournalEvent,
    JournalFailed,
    JournalRecovered,
    JournalWriter,
    RecordUnwritable,
)
from daemon.motions import Motions, SceneState
from daemon.planning import Planner, PlannerDown, PlannerHealth
from daemon.points import PointsFile
from daemon.rooms import record_refusal
from daemon.state_publisher import StatePublisher
from daemon.supervisor import Supervisor
from daemon.task_runner import TaskRunner
from daemon.wire import events as wire
from daemon.wire.keys import make_zenoh_config
from planner.scene import Obstacles

log = structlog.get_logger("daemon")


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
        self.sup = Supervisor()
        journal = Journal(cfg.journal_path)
        self.recovered = journal.recovered
        self.journal = JournalWriter(journal, cfg.api.journal_backlog, self._from_journal)
        p = cfg.planner
        self.planner = Planner(
            p.queue_size, p.kill_grace_s, p.worker_nice, move_nice=cfg.control.process_nice,
            restart=p.restart_settings(), on_health=self._planner_health,
            host_socket=p.host_socket,
        )  # fmt: skip
        self._session = session
        self._own_session = session is None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.api: DaemonApi | None = None
        self.executor: Executor | None = None
        self.publisher = StatePublisher(cfg, self.sup, lambda: self.api, self.journal)
        self.sink = EventSink(self.journal, lambda: self.api)
        scene = SceneState.of(1, obstacles or Obstacles.none())
        room = (cfg, self.sup, self.journal, self.sink, self._loop_ready)
        self.motions = Motions(*room, self.planner, scene)
        points = PointsFile(cfg.points_path)  # PointsFileError: refused at start, file kept
        self.tasks = TaskRunner(*room, self.motions, points)
        self.handlers = Handlers(*room, self.motions, self._on_loop_event, points, self.tasks)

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
            self.executor.core.scene_version = self.motions.scene.version
            self.publisher.start()
            self.executor.start()
            self.api = DaemonApi(
                self._session, self.cfg.robot, self.handlers.table(), self._loop, self.cfg.api,
                estop_now=self.executor.estop, scene_reply=lambda: self.motions.scene.reply,
                record_refusal=functools.partial(record_refusal, self.journal),
            )  # fmt: skip
            self.journal.safety("daemon_started", port=self.port, robot=self.cfg.robot)
            self.motions.record_scene()  # the scene it starts with
            log.info("daemon_started", port=self.port, robot=self.cfg.robot)
            await stop.wait()
        finally:
            await self.close()

    async def close(self) -> None:
        loop_report: dict[str, Any] | None = None
        await self.tasks.close()  # a running task ends, told and journalled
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

    def _from_executor(self, event: loop_events.LoopEvent) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._on_loop_event, event)

    def _on_loop_event(self, event: loop_events.LoopEvent) -> None:
        """What the loop said, to the supervisor, the sink and whoever waits for it."""
        sup, safety, sink = self.sup, self.journal.safety, self.sink
        match event:
            case loop_events.Connected(homing_kept=kept, why=why):
                if self.executor is not None and sink.events_sent == 0:  # once: how it runs
                    log.info("realtime", threads=self.executor.realtime)
                sink.mode(sup.on_connected(kept))
                sink.event(wire.ConnectedDetails(port=self.port, homing_kept=kept, why=why))
            case loop_events.Synced():
                sup.on_synced()
            case loop_events.LinkUnavailable(message=msg):
                t = sup.on_link_down(msg)
                sink.mode(t)
                sink.event(wire.DisconnectedDetails(message=msg))
                if t is not None and t.new == "fault":  # a typed fault, like every other
                    sink.fault("link_down", msg)
            case loop_events.HomingProgress(step=step, index=i, total=total):
                sup.on_home_progress(i, total)
                sink.event(wire.HomingProgressDetails(step=step, index=i, total=total))
            case loop_events.Homed():
                sink.mode(sup.on_home_done())
                sink.event(wire.HomedDetails())
                self.tasks.on_homing_ended(None)
            case loop_events.HomingEnded(message=msg, stopped=stopped):
                ended = sup.on_home_ended(msg)  # None: a fault or e-stop already said why
                sink.mode(ended)
                safety("homing_stopped", message=msg)
                sink.event(wire.HomingStoppedDetails(message=msg, stopped=stopped))
                self.tasks.on_homing_ended(msg)
                if ended is not None and not stopped:
                    sink.mode(sup.on_fault("home_failed", msg))
                    sink.fault("home_failed", msg)
            case loop_events.MotionStarted(motion_id=mid):
                sink.mode(sup.on_motion_started())
                safety("motion_started", motion_id=mid)
                self.motions.on_start_settled(mid, None)
            case loop_events.MotionRefused(motion_id=mid, message=msg):
                self.motions.on_start_settled(mid, msg)
            case loop_events.MotionDone(motion_id=mid, counts=counts):
                # (the slot is the loop's: it was freed with the motion's end)
                sink.mode(sup.on_motion_finished())
                safety("motion_done", motion_id=mid, counts=list(counts))
                sink.event(wire.MotionDoneDetails(motion_id=mid, counts=counts))
                self.motions.on_motion_ended(mid, None)
            case loop_events.Gripped(motion_id=mid, width_mm=width):
                safety("gripped", motion_id=mid, width_mm=round(width, 3))
                self.motions.held_mm = width
            case loop_events.MotionAborted(motion_id=mid, reason=reason, outcome=outcome):
                safety("motion_aborted", motion_id=mid, reason=reason, outcome=outcome)
                sink.event(wire.MotionAbortedDetails(motion_id=mid, reason=reason, outcome=outcome))
                self.motions.on_motion_ended(mid, f"{outcome}: {reason}")
            case loop_events.Stopped():
                sink.mode(sup.on_motion_finished())
                self.motions.on_at_rest()
            case loop_events.EstopSeen(source=source):
                sink.mode(sup.on_estop(source))
                safety("estop", source=source)
                sink.event(wire.EstopDetails(source=source))
            case loop_events.Fault(kind=kind, message=msg):
                sink.mode(sup.on_fault(kind, msg))
                sink.fault(kind, msg)
            case loop_events.ResetDone() | loop_events.ResetFailed():
                if isinstance(event, loop_events.ResetDone):
                    sink.mode(sup.on_reset())
                    sink.event(wire.ResetDetails())
                self.handlers.on_reset_answered(event)
            case _:
                assert_never(event)

    # ------------------------------------------------------------ the loop

    def _loop_ready(self) -> Executor | str:
        """The control loop, or why there is none."""
        ex = self.executor
        return "the control loop is not running" if ex is None else ex

"""`state` at every control tick, published from a thread of its own; and, while a motion
streams, the tick's setpoint and measured counts on record (`motion_tick`: what the arm did,
known after the fact whatever a client saw; `labvolt report` reads them).

The control loop hands each tick's snapshot over and never waits for Zenoh: the box holds 16
and a full one drops the oldest, which a client sees as a gap in `seq`. The thread runs
real-time, just below the loop: on a busy machine a normal thread waits tens of ms for a
CPU, and each state would arrive that late (daemon/realtime.py).
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Callable, Iterable
from typing import SupportsFloat

import structlog

from daemon.api import DaemonApi
from daemon.config import DaemonConfig
from daemon.executor import Snapshot
from daemon.journal import JournalWriter
from daemon.loop_core import published_mode
from daemon.realtime import promote_current_thread
from daemon.supervisor import Supervisor
from daemon.wire.schema import FaultInfo, JointsDeg, LinkStats, MotionInfo, State
from drivers.labvolt5250.model import JointPosition

log = structlog.get_logger("daemon")
BOX_SIZE = 16


class StatePublisher:
    def __init__(
        self,
        cfg: DaemonConfig,
        sup: Supervisor,
        api: Callable[[], DaemonApi | None],
        journal: JournalWriter,
    ) -> None:
        self.cfg = cfg
        self.sup = sup
        self.journal = journal
        self._api = api  # None until the daemon's API is up, and again once it closes
        self._snapshots: queue.Queue[Snapshot | None] = queue.Queue(BOX_SIZE)
        self._thread = threading.Thread(target=self._run, name="labvolt-state", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def offer(self, snap: Snapshot | None) -> None:
        """On the executor thread, every tick: never blocks (a full box drops the oldest);
        None ends the thread."""
        while True:
            try:
                self._snapshots.put_nowait(snap)
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._snapshots.get_nowait()

    def close(self, timeout_s: float = 5.0) -> None:
        if self._thread.is_alive():
            self.offer(None)
            self._thread.join(timeout_s)

    def _run(self) -> None:
        prio = self.cfg.control.realtime_priority
        promote_current_thread(None if prio is None else max(1, prio - 5))
        while (snap := self._snapshots.get()) is not None:
            try:
                self._publish(snap)
            except Exception:  # a bad snapshot must not end the state stream
                log.exception("state_publish_failed")

    def _publish(self, snap: Snapshot) -> None:
        if snap.motion_id is not None and snap.counts is not None and snap.setpoint is not None:
            # the writer's bounded routine queue: never blocks this thread
            self.journal.routine(
                "motion_tick", motion_id=snap.motion_id,
                sent=list(self.cfg.arm.to_counts(snap.setpoint)), measured=list(snap.counts),
            )  # fmt: skip
        api = self._api()
        if api is None:
            return
        fault = self.sup.fault
        pos = snap.position
        r = snap.report
        state = State(
            seq=snap.tick,
            stamp=snap.stamp,
            mode=published_mode(self.sup.mode, snap.activity),
            joints_deg=joints_deg(pos),
            gripper_mm=pos.gripper_mm if pos else None,
            counts=snap.counts,
            tcp_cm=xyz_cm(self.cfg.arm.fk(pos)) if pos else None,
            setpoint_deg=joints_deg(snap.setpoint),
            motion=MotionInfo(id=snap.motion_id, progress=snap.progress or 0.0)
            if snap.motion_id
            else None,
            fault=FaultInfo(code=fault.kind, message=fault.message) if fault else None,
            link=LinkStats(
                rate_hz=r.rate_hz,
                period_jitter_p99_ms=r.jitter_p99_ms,
                tx_utilization=r.tx_utilization,
                errors=r.errors,
            ),
        )
        api.publish_state(state)


def joints_deg(p: JointPosition | None) -> JointsDeg | None:
    if p is None:
        return None
    return JointsDeg(
        base=p.base, shoulder=p.shoulder, elbow=p.elbow, wrist_pitch=p.wrist_pitch,
        wrist_roll=p.wrist_roll,
    )  # fmt: skip


def xyz_cm(v: Iterable[SupportsFloat]) -> tuple[float, float, float]:
    """Three floats from any sequence of three numbers (a numpy array)."""
    x, y, z = (float(c) for c in v)
    return x, y, z

"""The task's legs, planned or run through the daemon: `p` plans the next leg, `enter` runs
them all (to the task's start, then start → goal), each move waiting for its motion's end
event before the next. The daemon plans in its own obstacles, so the task's (drawn) ones
are made the daemon's first."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Coroutine
from typing import Any, Protocol

from pydantic import BaseModel
from rich.text import Text

from daemon.wire.client import NoDaemon
from daemon.wire.events import EstopEvent, FaultEvent, motion_id_of
from daemon.wire.events import Event as WireEvent
from daemon.wire.schema import (
    EVENT_ONLY_FAULTS,
    MoveOptions,
    MoveRequest,
    Reply,
    SceneMessage,
    Target,
)
from tui.feed import Feed
from tui.model import Model, TaskRun

Leg = tuple[str, tuple[float, float, float], float | None]  # name, tool point, pitch


class Host(Protocol):
    """What the runner needs of the app."""

    model: Model
    feed: Feed

    async def ask(
        self, what: str, key: str, body: BaseModel | None = None, timeout: float = 10.0
    ) -> Reply | None: ...

    def write_log(self, line: Text) -> None: ...

    def redraw(self) -> None: ...


class TaskRunner:
    def __init__(self, host: Host) -> None:
        self.host = host
        self._motion_end: dict[str, asyncio.Future[str]] = {}
        self._ended: dict[str, str] = {}

    def _note(self, text: str, style: str) -> None:
        self.host.write_log(self.host.model.note(time.time(), text, style))

    # ---- what the daemon says about the motions ----------------------------------

    def on_event(self, event: WireEvent) -> None:
        """A motion's end wakes the run waiting for it; an e-stop or a fault, every run."""
        mid = motion_id_of(event)
        if event.kind in ("motion_done", "motion_aborted") and mid is not None:
            outcome = "done" if event.kind == "motion_done" else "aborted"
            self._ended[mid] = outcome
            fut = self._motion_end.pop(mid, None)
            if fut is not None and not fut.done():
                fut.set_result(outcome)
        stops = isinstance(event, EstopEvent) or (
            isinstance(event, FaultEvent) and event.details.code not in EVENT_ONLY_FAULTS
        )
        if stops:
            self._end_all(event.kind)

    def daemon_gone(self) -> None:
        """A run waiting for its motion's end: the daemon is gone."""
        self._end_all("gone")

    def _end_all(self, outcome: str) -> None:
        for fut in self._motion_end.values():
            if not fut.done():
                fut.set_result(outcome)

    # ---- the requests -------------------------------------------------------------

    def move_request(self, target: tuple[float, float, float], pitch: float | None) -> MoveRequest:
        task = self.host.model.task
        preset = task.preset if task is not None else "default"
        return MoveRequest(
            target=Target(xyz_cm=target, pitch_deg=pitch),
            options=MoveOptions(preset=preset),
        )

    def legs(self) -> list[Leg] | None:
        """The task's legs from where the arm is, or None (said in the log) without a goal."""
        m = self.host.model
        st = m.state
        legs = m.task.legs(st.tcp_cm if st is not None else None) if m.task is not None else []
        if not legs:
            self._note("no goal: o chooses a scene or edits one", "yellow")
            return None
        return legs

    async def sync_scene(self) -> bool:
        """The daemon plans in its own obstacles: make them the task's (drawn) ones first."""
        task = self.host.model.task
        if task is None:
            return True
        got = await self._quiet("scene")
        if got is None:
            return False
        if got.ok and got.scene is not None and tuple(got.scene.obstacles) == task.obstacles:
            return True
        reply = await self.host.ask("scene", "cmd/scene", SceneMessage(obstacles=task.obstacles))
        return reply is not None and reply.ok

    async def _quiet(self, key: str) -> Reply | None:
        try:
            return await self.host.feed.request(key, None, 5.0)
        except NoDaemon as exc:
            self._note(f"{key}: no daemon answered ({exc})", "bold red")
            return None

    async def plan(self, leg: Leg) -> None:
        if not await self.sync_scene():
            return
        name, target, pitch = leg
        move = self.move_request(target, pitch)
        reply = await self.host.ask(f"plan {name}", "cmd/plan", move, 30.0)
        if reply is not None and reply.ok and name == "to start":
            self._note("at the start, p plans start → goal", "grey62")

    def start(self) -> Coroutine[Any, Any, None] | None:
        """The run of the task's legs, to run as a worker; None (said in the log) if there
        is no goal or a run is already going."""
        legs = self.legs()
        if legs is None:
            return None
        m = self.host.model
        if m.run is not None:
            self._note("a run is already going: s stops it", "yellow")
            return None
        m.run = TaskRun(legs)
        m.executed.clear()
        return self._execute()

    async def _execute(self) -> None:
        run = self.host.model.run
        if run is None:
            return
        try:
            if not await self.sync_scene():
                return
            for i, (name, target, pitch) in enumerate(run.legs):
                if self.host.model.run is not run:
                    return  # e-stop, fault, stop or the daemon went away
                run.index = i
                if i > 0 and not await self._wait_idle(10.0):
                    self._note(f"{name}: the arm never came to rest", "yellow")
                    return
                move = self.move_request(target, pitch)
                reply = await self.host.ask(f"move {name}", "cmd/move", move, 30.0)
                if reply is None or not reply.ok or reply.motion_id is None:
                    return
                run.motion_id = reply.motion_id
                outcome = await self._motion_outcome(reply.motion_id)
                if outcome != "done":
                    return
            task = self.host.model.task
            self._note(f"{task.name if task else 'task'}: done", "bold green")
        finally:
            if self.host.model.run is run:
                self.host.model.run = None
            self.host.redraw()

    async def _motion_outcome(self, motion_id: str) -> str:
        if motion_id in self._ended:
            return self._ended[motion_id]
        fut: asyncio.Future[str] = asyncio.get_running_loop().create_future()
        self._motion_end[motion_id] = fut
        return await fut

    async def _wait_idle(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            st = self.host.model.state
            if st is not None and st.mode == "idle" and st.motion is None:
                return True
            await asyncio.sleep(0.05)
        return False

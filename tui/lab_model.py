"""The lab view's rows, as data: one row an arm on the network, folded from every daemon's
`state` and `events` and its `alive` token, with what the last stop of all did to it.

Pure: no Textual, no Zenoh, no clock (`now_s` is given: the monotonic clock the messages were
received by). Each arm is folded into a tui.model.Model exactly as the single-arm view folds
its one arm (mode, e-stop latch, homing steps), so both views say the same of an arm; a Row is
what the lab's table shows of it, in whole seconds, so that equal rows mean nothing to redraw.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Literal

from daemon.wire.events import Event
from daemon.wire.lab import StopResult
from daemon.wire.schema import Reply, State
from tui.model import Model

STALE_S = 1.0  # no state for longer than this from an arm whose daemon is alive: stale
GONE_KEEP_S = 30.0  # a vanished daemon's row stays this long, marked gone, then goes
FAULT_CHARS = 28  # a fault's "code: message" in the table, at most

Sending = Literal["sending"]
StopShown = StopResult | Sending | None
"""What the last stop of all did to an arm: its result, still waiting for it, or none sent."""


@dataclass(frozen=True)
class Link:
    """The serial link as its daemon reports it, and how long its `state` has been silent."""

    rate_hz: float | None  # the daemon's control rate (state.link), None before a state
    errors: int | None
    silent_s: int | None  # whole seconds without a state, once over STALE_S; None: fresh


@dataclass(frozen=True)
class Row:
    robot: str
    mode: str  # as the main view's badge: tui.model.Model.mode ("no daemon" once gone)
    fault: str  # "code: message", shortened; "" without a fault
    estop: bool  # latched
    progress: str  # "42%" of a motion, "homing 3/6", or ""
    link: Link
    gone_s: int | None  # None: its daemon's token is there; else whole seconds since it went
    stop: StopShown
    followed: bool  # the arm the single-arm view follows


@dataclass
class Arm:
    model: Model
    since_s: float  # when its token appeared
    state_at_s: float | None = None
    gone_at_s: float | None = None
    stop: StopShown = None


def natural_key(robot: str) -> tuple[tuple[int, str], ...]:
    """arm2 before arm10."""
    return tuple((int(p), "") if p.isdigit() else (-1, p) for p in re.split(r"(\d+)", robot) if p)


@dataclass
class LabModel:
    arms: dict[str, Arm] = field(default_factory=dict)

    # ---- inputs -----------------------------------------------------------------

    def set_robots(self, alive: Iterable[str], now_s: float) -> None:
        """The robots whose `alive` token is there now: new ones get a row, vanished ones are
        marked gone (and their row goes GONE_KEEP_S later)."""
        there = set(alive)
        for robot in there:
            arm = self.arms.get(robot)
            if arm is None:
                arm = self.arms[robot] = Arm(Model(robot=robot, where=""), now_s)
            if not arm.model.alive:
                arm.model.set_alive(robot, True, now_s)
                arm.since_s, arm.gone_at_s, arm.state_at_s = now_s, None, None
        for robot, arm in list(self.arms.items()):
            if robot in there:
                continue
            if arm.model.alive:
                arm.model.set_alive(robot, False, now_s)
                arm.gone_at_s = now_s
            elif arm.gone_at_s is not None and now_s - arm.gone_at_s > GONE_KEEP_S:
                del self.arms[robot]

    def apply_state(self, robot: str, state: State, at_s: float) -> None:
        """`robot`'s latest state, received at `at_s` (a robot without a row yet: dropped, its
        row comes with its token)."""
        arm = self.arms.get(robot)
        if arm is not None and arm.model.alive:
            arm.model.apply_state(state)
            arm.state_at_s = at_s

    def apply_event(self, robot: str, event: Event) -> None:
        arm = self.arms.get(robot)
        if arm is not None and arm.model.alive:
            arm.model.apply_event(event)

    def apply_reply(self, robot: str, what: str, reply: Reply, stamp: float) -> None:
        """A reply to this view's own request to `robot` (its e-stop), as the main view folds
        it (`stamp`: the wall clock, as the daemon's `state` stamps)."""
        arm = self.arms.get(robot)
        if arm is not None:
            arm.model.apply_reply(what, reply, stamp)

    def stopping(self, robots: Iterable[str]) -> None:
        for robot in robots:
            if robot in self.arms:
                self.arms[robot].stop = "sending"

    def apply_stop(self, results: Iterable[StopResult]) -> None:
        for r in results:
            if r.robot in self.arms:
                self.arms[r.robot].stop = r

    # ---- what to show -----------------------------------------------------------

    def robots(self) -> list[str]:
        """The robots with a row, in the table's order."""
        return sorted(self.arms, key=natural_key)

    def alive(self) -> list[str]:
        return [r for r in self.robots() if self.arms[r].model.alive]

    def rows(self, now_s: float, followed: str = "") -> tuple[Row, ...]:
        return tuple(row(r, self.arms[r], now_s, r == followed) for r in self.robots())


def row(robot: str, arm: Arm, now_s: float, followed: bool) -> Row:
    m = arm.model
    st = m.state
    return Row(
        robot=robot,
        mode=str(m.mode),
        fault=fault_text(st),
        estop=m.mode == "estop",
        progress=progress_text(m),
        link=link(arm, now_s),
        gone_s=None if arm.gone_at_s is None else int(now_s - arm.gone_at_s),
        stop=arm.stop,
        followed=followed,
    )


def fault_text(st: State | None) -> str:
    f = st.fault if st is not None else None
    if f is None:
        return ""
    text = f"{f.code}: {f.message}"
    return text if len(text) <= FAULT_CHARS else text[: FAULT_CHARS - 1] + "…"


def progress_text(m: Model) -> str:
    """A motion's percent, or the homing's step (from its `homing_progress` events)."""
    st = m.state
    if st is None or not m.alive:
        return ""
    if st.mode == "homing":
        h = m.homing
        if h is None:
            return "homing"
        return f"homing {h.index}/{h.total}" if h.total else f"homing {h.index}"
    if st.motion is not None:
        return f"{100 * st.motion.progress:.0f}%"
    return ""


def link(arm: Arm, now_s: float) -> Link:
    st = arm.model.state
    silent = None
    if arm.model.alive:
        quiet = now_s - (arm.state_at_s if arm.state_at_s is not None else arm.since_s)
        silent = int(quiet) if quiet > STALE_S else None
    if st is None:
        return Link(None, None, silent)
    return Link(st.link.rate_hz, st.link.errors, silent)


def stop_summary(results: Iterable[StopResult]) -> str:
    """`stop all: 3 stopped, 1 refused, 1 no reply` (what the results say, counted)."""
    n = Counter(r.kind for r in results)
    parts = [f"{n[k]} {k.replace('_', ' ')}" for k in ("stopped", "refused", "no_reply") if n[k]]
    return "stop all: " + (", ".join(parts) if parts else "no arm on the network")

"""`labvolt tui`: the operator's terminal UI, a Zenoh client of the daemon like any other.

Everything shown comes from the daemon's public keys (through tui.feed): `state` at the
control rate, `events`, the liveliness token, and the replies to this UI's own requests.
No Zenoh call runs on the event loop. E-stop (`space`, `e`) is caught before any screen,
dialog or focused input sees the key: it cannot be swallowed. In the lab view (tui/lab.py,
`l`) it goes to the arm selected there, and the single-arm view's keys are off.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import os
import signal
import time
from collections.abc import Callable, Iterable
from dataclasses import replace
from pathlib import Path
from typing import ClassVar

from pydantic import BaseModel
from rich.text import Text
from textual import events
from textual.app import App, ComposeResult, SystemCommand
from textual.binding import BindingType
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import RichLog

from daemon.wire.client import NoDaemon
from daemon.wire.events import Event as WireEvent
from daemon.wire.schema import GripperRequest, JogRequest, Reply, State
from drivers.labvolt5250.model import JOINTS, ArmModel
from tui.feed import Feed
from tui.footer import KeysFooter
from tui.keys import JOG_STEP_DEG, KEYS, LAB_KEYS, bindings
from tui.lab import LabScreen
from tui.model import (
    LATCHED_CODES,
    Model,
    Task,
    curve_points,
    in_keys,
    joint_ranges,
    vec3,
)
from tui.panels import (
    Banner,
    Joints,
    LinkLine,
    PlanPanel,
    Progress,
    ProgressLabel,
    Refusal,
    ToolLine,
    TopBar,
)
from tui.task_runner import TaskRunner
from tui.views import Picture, SceneView, arm_points, executed_array

ESTOP_KEYS = frozenset({"space", "e", "E"})
# the single-arm view's actions: off (not in the footer, nor the palette) in the lab view
MAIN_ACTIONS = frozenset(k.action.partition("(")[0] for k in KEYS) - {"estop", "quit"}


class LabvoltApp(App[None]):
    """The live panel, the two views, the event log; keys in the footer and the palette."""

    TITLE = "labvolt"
    CSS_PATH = "app.tcss"
    HORIZONTAL_BREAKPOINTS = [(0, "-narrow"), (100, "-wide")]  # noqa: RUF012 (Textual's)
    VERTICAL_BREAKPOINTS = [(0, "-short"), (36, "-tall")]  # noqa: RUF012
    BINDINGS: ClassVar[list[BindingType]] = bindings()

    def __init__(
        self,
        feed: Feed,
        task: Task | None = None,
        *,
        arm: ArmModel | None = None,
        live: bool = True,
        scene_dirs: Iterable[Path] = (),
        start_in_lab: bool = False,
    ) -> None:
        """`start_in_lab`: the lab view first (every arm on the network), not the arm's."""
        super().__init__()
        self.feed = feed
        self.arm = arm or ArmModel()
        self.ranges = joint_ranges(self.arm)
        self.model = Model(robot=feed.robot, where=feed.where, task=task)
        self.live = live
        self.scene_dirs = list(scene_dirs)
        self.start_in_lab = start_in_lab
        self.selected = 0  # the joint the arrows and [ ] jog
        self.on_hang_up: Callable[[], None] | None = None  # `labvolt demo` stops its daemon
        self._last_state_at: float | None = None
        self._panel_ready = False
        self._view_key: object = None
        self._reset_bounds = True
        self.runner = TaskRunner(self)
        self._latched_toasts: set[str] = set()  # codes of shown refusals a reset clears
        # e-stop timing, for the bench: from the key to ESTOP on the screen (the daemon's
        # event or reply), and to the first `state` in mode estop
        self.estop_pressed_at: float | None = None
        self.estop_shown_from: float | None = None
        self.estop_latencies_s: list[float] = []
        self.estop_state_latencies_s: list[float] = []

    # ---- layout -------------------------------------------------------------------

    def compose(self) -> ComposeResult:
        yield TopBar(id="topbar")
        yield Banner(id="banner")
        with Horizontal(id="body"):
            with Vertical(id="left"):
                yield Joints(self.ranges, id="joints")
                yield ToolLine(id="tool")
                yield LinkLine(id="link")
                yield ProgressLabel(id="progress-label")
                yield Progress(id="progress")
                yield PlanPanel(id="plan")
                yield Refusal(id="refusal")
            with Vertical(id="right"):
                yield SceneView("top", id="top")
                yield SceneView("side", id="side")
        log = RichLog(id="log", max_lines=500, wrap=False, markup=False)
        log.can_focus = False  # the arrows jog; nothing on the main screen takes the keys
        yield log
        yield KeysFooter(compact=True)

    async def on_mount(self) -> None:
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop = asyncio.get_running_loop()
            loop.add_signal_handler(signal.SIGTERM, self.exit)
            loop.add_signal_handler(signal.SIGHUP, self._hang_up)
        self._panel_ready = True
        self.redraw()
        if self.live:
            self.set_interval(0.5, self._check_stale)
        if self.start_in_lab:
            self.action_lab()
        await self.feed.start(self)

    def _hang_up(self) -> None:
        """The terminal is gone (tmux killed, ssh dropped). There is no screen to restore,
        and Textual's orderly exit can block for ever writing to it (seen: its writer queue
        full after the pty closed), so: close the feed, run the owner's clean-up, leave."""
        with contextlib.suppress(Exception):
            self.feed.close()
        if self.on_hang_up is not None:
            with contextlib.suppress(Exception):
                self.on_hang_up()
        os._exit(128 + signal.SIGHUP)

    async def on_unmount(self) -> None:
        await asyncio.to_thread(self.feed.close)  # closing a Zenoh session blocks a moment

    # ---- keys: e-stop first, always ---------------------------------------------

    async def on_event(self, event: events.Event) -> None:
        if isinstance(event, events.Key) and not event.is_forwarded and event.key in ESTOP_KEYS:
            event.stop()
            event.prevent_default()
            self.action_estop()
            return
        await super().on_event(event)

    def get_system_commands(self, screen: Screen[object]) -> Iterable[SystemCommand]:
        lab = self._lab_screen()
        for k in KEYS:
            if k.palette is not None and self.check_action(k.action.partition("(")[0], ()):
                yield SystemCommand(*k.palette, functools.partial(self.run_action, k.action))
        if lab is not None:
            for k in LAB_KEYS:
                if k.palette is not None:
                    run = functools.partial(self.run_action, k.action, lab)
                    yield SystemCommand(*k.palette, run)
        yield from super().get_system_commands(screen)

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        """The single-arm view's keys are off in the lab view (it has keys of its own)."""
        return not (action in MAIN_ACTIONS and self._lab_screen() is not None)

    def _lab_screen(self) -> LabScreen | None:
        """The lab view, when it is the screen shown (under the palette, say, too)."""
        for screen in reversed(self.screen_stack):
            if isinstance(screen, LabScreen):
                return screen
        return None

    # ---- the feed (called on the loop) ------------------------------------------

    def feed_state(self, state: State) -> None:
        was = self.model.mode
        self.model.apply_state(state)
        self._latch_cleared(was)
        self._last_state_at = time.monotonic()
        if state.mode == "estop" and self.estop_pressed_at is not None:
            self.estop_state_latencies_s.append(time.monotonic() - self.estop_pressed_at)
            self.estop_pressed_at = None
        self.redraw()
        self._note_estop_shown()

    def _note_estop_shown(self) -> None:
        if self.model.mode == "estop" and self.estop_shown_from is not None:
            self.estop_latencies_s.append(time.monotonic() - self.estop_shown_from)
            self.estop_shown_from = None

    def feed_event(self, event: WireEvent) -> None:
        was = self.model.mode
        self.write_log(self.model.apply_event(event))
        self._latch_cleared(was)
        self.runner.on_event(event)
        self.redraw()
        self._note_estop_shown()

    def feed_alive(self, robot: str, alive: bool, stamp: float) -> None:
        line = self.model.set_alive(robot, alive, stamp)
        if line is not None:
            self.write_log(line)
            self._last_state_at = time.monotonic()
        if not self.model.alive:
            self.runner.daemon_gone()
        self.redraw()

    def feed_reply(self, what: str, reply: Reply, stamp: float) -> None:
        was = self.model.mode
        self.write_log(self.model.apply_reply(what, reply, stamp))
        if not reply.ok and reply.error is not None:
            code = reply.error.code
            self.notify(in_keys(what, reply.error.message), title=f"{what}: {code}",
                        severity="error")  # fmt: skip
            self._latched_toasts |= {code} & LATCHED_CODES
        elif what == "reset":
            self._drop_latched_toasts()
        self._latch_cleared(was)
        self.redraw()
        self._note_estop_shown()

    def _latch_cleared(self, was: str) -> None:
        """Leaving e-stop or fault: what was refused for them no longer holds."""
        if was in ("estop", "fault") and self.model.mode not in ("estop", "fault"):
            self._drop_latched_toasts()

    def _drop_latched_toasts(self) -> None:
        """The notifications of refusals a reset clears the cause of (estop_active, fault)
        go with it; Textual's notifications are removed together, so all of them go then."""
        if self._latched_toasts:
            self._latched_toasts.clear()
            self.clear_notifications()

    def write_log(self, line: Text) -> None:
        """A line of the model's log on the screen (before compose and after the widgets are
        gone, the model keeps it alone)."""
        if self._drawable():
            self.query_one("#log", RichLog).write(line)

    def _check_stale(self) -> None:
        if self._drawable() and self._lab_screen() is None:
            self._banner()

    def _drawable(self) -> bool:
        """The panel is there to draw on: composed, and not shutting down (Textual removes
        the widgets before the app's Unmount, and the feed delivers until its session is
        closed in on_unmount)."""
        return self._panel_ready and self.is_running

    # ---- drawing ------------------------------------------------------------------

    def redraw(self) -> None:
        """Every panel and view from the model (queries by id: Textual caches those); not
        while the lab view hides them (drawn again when it goes)."""
        if not self._drawable() or self._lab_screen() is not None:
            return
        m = self.model
        self.query_one("#topbar", TopBar).show(m)
        self._banner()
        self.query_one("#joints", Joints).show(m, self.selected)
        self.query_one("#tool", ToolLine).show(m)
        self.query_one("#link", LinkLine).show(m)
        self.query_one("#progress-label", ProgressLabel).show(m)
        self.query_one("#progress", Progress).show(m)
        self.query_one("#plan", PlanPanel).show(m)
        self.query_one("#refusal", Refusal).show(m)
        self._views()

    def _banner(self) -> None:
        live = self.live and self.model.alive
        self.query_one("#banner", Banner).show(self.model, self._last_state_at if live else None)

    def _views(self) -> None:
        m = self.model
        st = m.state
        j = st.joints_deg if st is not None else None
        links = (
            arm_points(self.arm, [j.base, j.shoulder, j.elbow, j.wrist_pitch])
            if j is not None
            else None
        )
        planned = None
        if m.plan is not None:
            summary = m.plan.plan
            ctrl = tuple(vec3(p) for p in summary.control_points_cm)
            planned = curve_points(ctrl, summary.piece_degree)
        key = (
            id(m.task),
            id(m.plan),
            len(m.executed),
            None if j is None else (j.base, j.shoulder, j.elbow, j.wrist_pitch),
        )
        if key == self._view_key:
            return
        self._view_key = key
        pic = Picture(
            m.task, planned, executed_array(m.executed), links, m.task.table_z_cm if m.task else 0.0
        )
        reset = self._reset_bounds
        self._reset_bounds = False
        base = None if j is None else j.base
        self.query_one("#top", SceneView).show(pic, base, reset)
        self.query_one("#side", SceneView).show(pic, base, reset)

    # ---- requests -------------------------------------------------------------------

    async def ask(
        self, what: str, key: str, body: BaseModel | None = None, timeout: float = 10.0
    ) -> Reply | None:
        """One request off the loop; its reply (or no daemon) into the log and the screen."""
        try:
            reply = await self.feed.request(key, body, timeout, what)
        except NoDaemon as exc:
            self.write_log(
                self.model.note(time.time(), f"{what}: no daemon answered ({exc})", "bold red")
            )
            self.notify(f"{what}: no daemon answered", severity="error")
            return None
        self.feed_reply(what, reply, time.time())
        return reply

    def action_estop(self) -> None:
        lab = self._lab_screen()
        if lab is not None:
            lab.estop_selected()
            return
        self.estop_pressed_at = self.estop_shown_from = time.monotonic()
        self.run_worker(self._estop(), group="estop")

    async def _estop(self) -> None:
        self.write_log(self.model.note(time.time(), "E-STOP sent", "bold red"))
        try:
            reply = await self.feed.estop()
        except NoDaemon as exc:
            self.write_log(self.model.note(time.time(), f"E-STOP NOT DELIVERED: {exc}", "bold red"))
            self.notify("E-STOP NOT DELIVERED: no daemon answered", severity="error", timeout=10)
            return
        self.feed_reply("e-stop", reply, time.time())

    def action_home(self) -> None:
        self.run_worker(self.ask("home", "cmd/home"), group="cmd")

    def action_stop(self) -> None:
        self.run_worker(self.ask("stop", "cmd/stop"), group="cmd")

    def action_reset(self) -> None:
        self.run_worker(self.ask("reset", "cmd/reset"), group="cmd")

    def action_gripper(self) -> None:
        st = self.model.state
        g = st.gripper_mm if st is not None else None
        rng = self.ranges["gripper"]
        close = g is not None and g > 0.5 * (rng.low + rng.high)
        request = GripperRequest(action="close" if close else "open")
        self.run_worker(
            self.ask(f"gripper {request.action}", "cmd/gripper", request),
            group="cmd",
        )

    def action_select_joint(self, step: int) -> None:
        self.selected = (self.selected + step) % len(JOINTS)
        self.query_one("#joints", Joints).show(self.model, self.selected)

    def action_jog(self, sign: int) -> None:
        name = JOINTS[self.selected]
        delta = JOG_STEP_DEG * (1 if sign > 0 else -1)
        body = JogRequest(joint=name, delta_deg=delta)  # type: ignore[arg-type]
        self.run_worker(self.ask(f"jog {name} {delta:+g}°", "cmd/jog", body), group="cmd")

    def action_plan(self) -> None:
        legs = self.runner.legs()
        if legs is not None:
            self.run_worker(self.runner.plan(legs[0]), group="cmd")

    def action_execute(self) -> None:
        run = self.runner.start()
        if run is not None:
            self.run_worker(run, group="run", exclusive=True)

    # ---- dialogs ----------------------------------------------------------------------

    def action_teach(self) -> None:
        from tui.screens import TeachScreen

        self.push_screen(TeachScreen(), self._teach_named)

    def _teach_named(self, name: str | None) -> None:
        if name is None:
            return
        from daemon.wire.points import TeachRequest

        self.run_worker(
            self.ask(f"teach {name}", "cmd/teach", TeachRequest(name=name)), group="cmd"
        )

    def action_scene(self) -> None:
        from tui.screens import SceneScreen

        self.push_screen(
            SceneScreen(self.model.task, self.scene_dirs, self.arm), self._scene_chosen
        )

    def _scene_chosen(self, task: Task | None) -> None:
        if task is None:
            return
        self.model.task = task
        self.model.plan = None
        self.model.executed.clear()
        self._reset_bounds = True
        self.write_log(self.model.note(time.time(), f"scene {task.name} loaded", "green"))
        self.redraw()
        if self.model.alive:
            self.run_worker(self.runner.sync_scene(), group="cmd")

    def action_daemons(self) -> None:
        from tui.screens import DaemonsScreen

        self.push_screen(
            DaemonsScreen(sorted(self.model.robots), self.model.robot), self._robot_chosen
        )

    def _robot_chosen(self, robot: str | None) -> None:
        if robot is None or robot == self.model.robot:
            return
        self.run_worker(self._switch(robot), group="cmd")

    def action_lab(self) -> None:
        """The lab view over this one; it goes with the robot to follow, or None."""
        if self._lab_screen() is None:
            self.push_screen(LabScreen(self.feed, lambda: self.model), self._lab_left)

    def _lab_left(self, robot: str | None) -> None:
        self._robot_chosen(robot)
        self.redraw()

    async def _switch(self, robot: str) -> None:
        robots = set(self.model.robots)
        self.model = replace(
            Model(robot=robot, where=self.feed.where, task=self.model.task), robots=robots
        )
        self._view_key = None
        self.write_log(self.model.note(time.time(), f"switching to labvolt/{robot}", "bold"))
        self.redraw()
        await self.feed.switch(robot)

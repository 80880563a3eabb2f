"""`labvolt tui`: the operator's terminal UI, a Zenoh client of the daemon like any other.

Everything shown comes from the daemon's public keys (through tui.feed): `state` at the
control rate, `events`, the liveliness token, and the replies to this UI's own requests.
No Zenoh call runs on the event loop. E-stop (`space`, `e`) is caught before any screen,
dialog or focused input sees the key: it cannot be swallowed.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import time
from collections.abc import Callable, Iterable
from dataclasses import replace
from pathlib import Path
from typing import ClassVar

from rich.text import Text
from textual import events
from textual.app import App, ComposeResult, SystemCommand
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import Footer, ProgressBar, RichLog, Static

from daemon.wire.client import NoDaemon
from daemon.wire.events import EstopEvent, FaultEvent, motion_id_of
from daemon.wire.events import Event as WireEvent
from daemon.wire.schema import (
    EVENT_ONLY_FAULTS,
    GripperRequest,
    JogRequest,
    MoveOptions,
    MoveRequest,
    Reply,
    SceneMessage,
    State,
    Target,
)
from drivers.labvolt5250.model import ArmModel
from tui.feed import Feed
from tui.model import (
    JOINT_NAMES,
    LATCHED_CODES,
    MODE_STYLE,
    Model,
    Run,
    Task,
    bar,
    curve_points,
    in_keys,
    joint_ranges,
    vec3,
)
from tui.views import Picture, SceneView, arm_points, executed_array

ESTOP_KEYS = frozenset({"space", "e", "E"})
JOG_STEP_DEG = 2.0
STALE_S = 1.5  # no state for this long while the daemon is alive: said on the banner


class KeysFooter(Footer):
    """Textual's footer (compact), on two rows when one would not show every key (80 cols):
    a key the operator cannot see is no key. The palette's key (ctrl+p) where it fits."""

    DEFAULT_CSS = """
    KeysFooter.-two-rows { height: 2; layout: grid; grid-columns: auto; grid-gutter: 0 2; }
    KeysFooter.-two-rows FooterKey { margin-right: 0; }
    """
    ONE_ROW_MIN = 101  # the compact footer's width with every key (measured by the tests)

    PALETTE_W = 13  # "^p palette", docked right: where there is room for it

    def _layout(self) -> tuple[bool, bool]:
        """(two rows, the palette key shown) for the app's width now."""
        w = self.app.size.width
        two = w < self.ONE_ROW_MIN
        return two, two or w >= self.ONE_ROW_MIN + self.PALETTE_W

    def compose(self) -> ComposeResult:
        two, palette = self._layout()
        self.set_reactive(Footer.show_command_palette, palette)
        widgets = list(super().compose())
        self.set_class(two, "-two-rows")
        if two:
            keys = [w for w in widgets if not w.has_class("-command-palette")]
            self.styles.grid_size_columns = (len(keys) + 1) // 2
        yield from widgets

    def on_resize(self) -> None:
        if self._layout() != (self.has_class("-two-rows"), self.show_command_palette):
            self.refresh(recompose=True)


def _first_steps(mode: str) -> str:
    """What the plan's place says before there is a plan: what to press next."""
    if mode == "unhomed":
        return "no plan yet: h homes first (then p plans, enter runs)"
    if mode == "homing":
        return "no plan yet: homing (then p plans, enter runs)"
    return "no plan yet: p plans, enter runs"


class LabvoltApp(App[None]):
    """The live panel, the two views, the event log; keys in the footer and the palette."""

    TITLE = "labvolt"
    CSS = """
    Screen { layout: vertical; }
    #topbar { height: 1; background: $panel; }
    #banner { height: 3; display: none; text-style: bold; content-align: center middle; }
    .-short #banner { height: 1; }
    #banner.-shown { display: block; }
    #body { height: 1fr; }
    #left { width: 44; padding: 0 1 0 0; }
    #right { width: 1fr; }
    #left Static { text-wrap: nowrap; text-overflow: ellipsis; }
    #joints { height: 6; }
    #tool, #link { height: 1; }
    #progress-label { height: 1; margin-top: 1; }
    #progress { height: 1; }
    #progress Bar { width: 1fr; }
    #plan { height: 4; margin-top: 1; }
    #refusal { height: 1; color: $error; text-style: bold; }
    #log { height: 5; border-top: solid $panel-lighten-2; scrollbar-size-vertical: 1; }
    .-tall #log { height: 12; }
    .-narrow #left { width: 41; padding: 0; }
    .-short #progress-label, .-short #plan { margin-top: 0; }
    /* notifications over the top view, below the top bar and the banner's place: never over
       the event log (they cut its lines) nor the banner, the left panel or the footer */
    ToastRack { dock: top; align: right top; margin: 4 0 0 0; }
    .-short ToastRack { margin: 2 0 0 0; }
    Toast { max-width: 45%; margin: 0 0 1 0; }
    """
    HORIZONTAL_BREAKPOINTS = [(0, "-narrow"), (100, "-wide")]  # noqa: RUF012 (Textual's)
    VERTICAL_BREAKPOINTS = [(0, "-short"), (36, "-tall")]  # noqa: RUF012
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("space", "estop", "E-STOP", priority=True, key_display="space/e"),
        Binding("e", "estop", "E-STOP", show=False, priority=True),
        Binding("h", "home", "Home"),
        Binding("p", "plan", "Plan"),
        Binding("enter", "execute", "Run"),
        Binding("s", "stop", "Stop"),
        Binding("r", "reset", "Reset"),
        Binding("g", "gripper", "Grip"),
        Binding("up", "select_joint(-1)", "Joint", key_display="↑↓"),
        Binding("down", "select_joint(1)", "Joint", show=False),
        Binding("left", "jog(-1)", "Jog", key_display="←→[ ]"),
        Binding("right", "jog(1)", "Jog+", show=False),
        Binding("left_square_bracket", "jog(-1)", "Jog", show=False),
        Binding("right_square_bracket", "jog(1)", "Jog+", show=False),
        Binding("o", "scene", "Scene"),
        Binding("d", "daemons", "Daemons"),
        Binding("q", "quit", "Quit"),
    ]

    def __init__(
        self,
        feed: Feed,
        task: Task | None = None,
        *,
        arm: ArmModel | None = None,
        live: bool = True,
        scene_dirs: Iterable[Path] = (),
    ) -> None:
        super().__init__()
        self.feed = feed
        self.arm = arm or ArmModel()
        self.ranges = joint_ranges(self.arm)
        self.model = Model(robot=feed.robot, where=feed.where, task=task)
        self.live = live
        self.scene_dirs = list(scene_dirs)
        self.selected = 0  # the joint the arrows and [ ] jog
        self.on_hang_up: Callable[[], None] | None = None  # `labvolt demo` stops its daemon
        self._last_state_at: float | None = None
        self._shown: dict[str, object] = {}
        self._panel_ready = False
        self._view_key: object = None
        self._reset_bounds = True
        self._motion_end: dict[str, asyncio.Future[str]] = {}
        self._latched_toasts: set[str] = set()  # codes of shown refusals a reset clears
        self._ended: dict[str, str] = {}
        # e-stop timing, for the bench: from the key to ESTOP on the screen (the daemon's
        # event or reply), and to the first `state` in mode estop
        self.estop_pressed_at: float | None = None
        self.estop_shown_from: float | None = None
        self.estop_latencies_s: list[float] = []
        self.estop_state_latencies_s: list[float] = []

    # ---- layout -------------------------------------------------------------------

    def compose(self) -> ComposeResult:
        yield Static(id="topbar")
        yield Static(id="banner")
        with Horizontal(id="body"):
            with Vertical(id="left"):
                yield Static(id="joints")
                yield Static(id="tool")
                yield Static(id="link")
                yield Static(id="progress-label")
                yield ProgressBar(total=100, show_eta=False, id="progress")
                yield Static(id="plan")
                yield Static(id="refusal")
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
        self._refresh_all()
        if self.live:
            self.set_interval(0.5, self._check_stale)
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
        yield SystemCommand("E-stop", "Emergency stop (space or e, anywhere)", self.action_estop)
        yield SystemCommand("Home", "HARDHOME the arm (h)", self.action_home)
        yield SystemCommand("Plan", "Plan the task's next leg (p)", self.action_plan)
        yield SystemCommand("Run", "Run the task: to its start, then to its goal (enter)",
                            self.action_execute)  # fmt: skip
        yield SystemCommand("Stop", "Controlled stop of the motion or homing (s)", self.action_stop)
        yield SystemCommand("Reset", "Clear a latched e-stop or a fault (r)", self.action_reset)
        yield SystemCommand("Gripper", "Open or close the gripper (g)", self.action_gripper)
        yield SystemCommand("Jog +", "Jog the selected joint up (] or right)",
                            lambda: self.action_jog(1))  # fmt: skip
        yield SystemCommand("Jog -", "Jog the selected joint down ([ or left)",
                            lambda: self.action_jog(-1))  # fmt: skip
        yield SystemCommand("Next joint", "Select the next joint to jog (down)",
                            lambda: self.action_select_joint(1))  # fmt: skip
        yield SystemCommand("Previous joint", "Select the previous joint to jog (up)",
                            lambda: self.action_select_joint(-1))  # fmt: skip
        yield SystemCommand("Scene", "Choose a scene file or edit start, goal, obstacles (o)",
                            self.action_scene)  # fmt: skip
        yield SystemCommand("Daemons", "List the daemons on the network, switch robot (d)",
                            self.action_daemons)  # fmt: skip
        yield from super().get_system_commands(screen)

    # ---- the feed (called on the loop) ------------------------------------------

    def feed_state(self, state: State) -> None:
        was = self.model.mode
        self.model.apply_state(state)
        self._latch_cleared(was)
        self._last_state_at = time.monotonic()
        if state.mode == "estop" and self.estop_pressed_at is not None:
            self.estop_state_latencies_s.append(time.monotonic() - self.estop_pressed_at)
            self.estop_pressed_at = None
        self._refresh_live()
        self._note_estop_shown()

    def _note_estop_shown(self) -> None:
        if self.model.mode == "estop" and self.estop_shown_from is not None:
            self.estop_latencies_s.append(time.monotonic() - self.estop_shown_from)
            self.estop_shown_from = None

    def feed_event(self, event: WireEvent) -> None:
        was = self.model.mode
        self._write_log(self.model.apply_event(event))
        self._latch_cleared(was)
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
            for fut in self._motion_end.values():
                if not fut.done():
                    fut.set_result(event.kind)
        self._refresh_live()
        self._note_estop_shown()

    def feed_alive(self, robot: str, alive: bool, stamp: float) -> None:
        line = self.model.set_alive(robot, alive, stamp)
        if line is not None:
            self._write_log(line)
            self._last_state_at = time.monotonic()
        if not self.model.alive:  # a run waiting for its motion's end: the daemon is gone
            for fut in self._motion_end.values():
                if not fut.done():
                    fut.set_result("gone")
        self._refresh_all()

    def feed_reply(self, what: str, reply: Reply, stamp: float) -> None:
        was = self.model.mode
        self._write_log(self.model.apply_reply(what, reply, stamp))
        if not reply.ok and reply.error is not None:
            code = reply.error.code
            self.notify(in_keys(what, reply.error.message), title=f"{what}: {code}",
                        severity="error")  # fmt: skip
            self._latched_toasts |= {code} & LATCHED_CODES
        elif what == "reset":
            self._drop_latched_toasts()
        self._latch_cleared(was)
        self._refresh_all()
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

    def _write_log(self, line: Text) -> None:
        with contextlib.suppress(Exception):  # before compose, the model keeps it
            self.query_one("#log", RichLog).write(line)

    def _check_stale(self) -> None:
        if self._drawable():
            self._refresh_banner()

    def _drawable(self) -> bool:
        """The panel is there to draw on: composed, and not shutting down (Textual removes
        the widgets before the app's Unmount, and the feed delivers until its session is
        closed in on_unmount)."""
        return self._panel_ready and self.is_running

    # ---- drawing ------------------------------------------------------------------

    def _set(self, wid: str, content: object) -> None:
        """Update a Static only when its content changed (10 Hz of identical text is free)."""
        key = repr(content) if isinstance(content, Text) else content
        if self._shown.get(wid) != key:
            self._shown[wid] = key
            # fixed heights (CSS): no layout pass, which costs far more than the text itself
            self.query_one(f"#{wid}", Static).update(content, layout=False)  # type: ignore[arg-type]

    def _refresh_all(self) -> None:
        self._refresh_live()

    def _refresh_live(self) -> None:
        if not self._drawable():
            return
        self._refresh_topbar()
        self._refresh_banner()
        self._refresh_joints()
        self._refresh_progress()
        self._refresh_plan()
        self._refresh_views()

    def _refresh_topbar(self) -> None:
        m = self.model
        mode = str(m.mode)
        t = Text(" labvolt ", style="bold")
        t.append(f"labvolt/{m.robot} @ {m.where} ", style="grey70")
        t.append(f" {mode.upper()} ", style=MODE_STYLE.get(mode, "bold"))
        if m.task is not None:
            t.append(f"  scene {m.task.name}", style="grey70")
        others = sorted(m.robots - {m.robot})
        if others:
            t.append(f"  daemons: {', '.join(others)} (d)", style="grey70")
        self._set("topbar", t)

    def _refresh_banner(self) -> None:
        b = self.model.banner()
        if b is None and self.live and self.model.alive and self._last_state_at is not None:
            age = time.monotonic() - self._last_state_at
            if age > STALE_S:
                b = (f"no state from the daemon for {age:.0f} s", "bold black on yellow")
        banner = self.query_one("#banner", Static)
        banner.set_class(b is not None, "-shown")
        if b is not None:
            self._set("banner", Text(b[0], justify="center"))
            banner.styles.background = b[1].split(" on ")[-1]
            banner.styles.color = b[1].split(" on ")[0].split()[-1]

    def _refresh_joints(self) -> None:
        st = self.model.state
        j = st.joints_deg if st is not None else None
        t = Text()
        bar_w = max(self.query_one("#joints").size.width - 23, 5)
        for i, name in enumerate(JOINT_NAMES):
            sel = i == self.selected
            t.append("▶ " if sel else "  ", style="bold cyan")
            t.append(f"{name:<11}", style="bold" if sel else "")
            rng = self.ranges[name]
            if j is None:
                t.append("     –   \n")
                continue
            v = float(getattr(j, name))
            shown = v
            if rng.relative_to is not None:
                v = v - float(getattr(j, rng.relative_to))
            t.append(f"{shown:8.2f}° ")
            t.append_text(bar(v, rng.low, rng.high, bar_w))
            t.append("\n")
        g = st.gripper_mm if st is not None else None
        rng = self.ranges["gripper"]
        t.append(f"  {'gripper':<11}")
        if g is None:
            t.append("     –")
        else:
            t.append(f"{g:7.2f}mm ")
            t.append_text(bar(g, rng.low, rng.high, bar_w))
        self._set("joints", t)
        tool = Text("  tool ", style="grey70")
        tcp = st.tcp_cm if st is not None else None
        tool.append("–" if tcp is None else f"{tcp[0]:.2f} {tcp[1]:.2f} {tcp[2]:.2f} cm")
        if j is not None:
            tool.append(f" pitch {j.wrist_pitch:.1f}°")
        self._set("tool", tool)
        link = Text("  link ", style="grey70")
        if st is not None:
            ls = st.link
            link.append(
                f"{ls.rate_hz:.1f} Hz p99 {ls.period_jitter_p99_ms:.2f} ms "
                f"tx {100 * ls.tx_utilization:.0f}% "
            )
            link.append(f"err {ls.errors}", style="bold red" if ls.errors else "")
        else:
            link.append("–")
        self._set("link", link)

    def _refresh_progress(self) -> None:
        label, frac = self.model.progress()
        self._set("progress-label", Text(label or "no motion", style="" if label else "grey50"))
        pct = 0.0 if frac is None else round(100 * frac, 1)
        if self._shown.get("progress") != pct:
            self._shown["progress"] = pct
            self.query_one("#progress", ProgressBar).update(progress=pct)

    def _refresh_plan(self) -> None:
        m = self.model
        t = Text()
        if m.plan is None:
            t.append(_first_steps(str(m.mode)), style="grey50")
        else:
            p = m.plan.plan
            # the length of the tool point's path, of a plan for the whole arm (or the tool
            # point alone) from the arm's measured pose: not the figures of a scene file's
            # plan from its start (README, "Case 2's length")
            t.append(m.plan.what, style="bold")
            t.append(f"  {p.duration_s:.2f} s  {p.plan_time_s * 1e3:.0f} ms to plan\n")
            t.append(f"  {p.length_cm:.3f} cm {p.planned_for}, from measured pose\n")
            arm = "–" if p.arm_clearance_cm is None else f"{p.arm_clearance_cm:.3f}"
            t.append(f"  clearance tool {p.min_clearance_cm:.3f}  arm {arm} cm\n")
            unopt = m.task.unoptimised_length_cm() if m.task is not None else None
            if m.plan.of_task and unopt is not None:
                gain = 100.0 * (p.length_cm - unopt) / unopt
                t.append("  Table 3 ", style="bold")
                t.append(f"unopt. {unopt:.3f} → {p.length_cm:.3f} cm {gain:+.1f}%")
            elif not m.plan.of_task:
                t.append("  not from the task's start: no Table 3", style="grey50")
        self._set("plan", t)
        self._set("refusal", Text(m.refusal or ""))

    def _refresh_views(self) -> None:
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

    async def _ask(
        self, what: str, key: str, body: object = None, timeout: float = 10.0
    ) -> Reply | None:
        """One request off the loop; its reply (or no daemon) into the log and the screen."""
        try:
            reply = await self.feed.request(key, body, timeout, what)  # type: ignore[arg-type]
        except NoDaemon as exc:
            self._write_log(
                self.model.note(time.time(), f"{what}: no daemon answered ({exc})", "bold red")
            )
            self.notify(f"{what}: no daemon answered", severity="error")
            return None
        self.feed_reply(what, reply, time.time())
        return reply

    def action_estop(self) -> None:
        self.estop_pressed_at = self.estop_shown_from = time.monotonic()
        self.run_worker(self._estop(), group="estop")

    async def _estop(self) -> None:
        self._write_log(self.model.note(time.time(), "E-STOP sent", "bold red"))
        try:
            reply = await self.feed.estop()
        except NoDaemon as exc:
            self._write_log(
                self.model.note(time.time(), f"E-STOP NOT DELIVERED: {exc}", "bold red")
            )
            self.notify("E-STOP NOT DELIVERED: no daemon answered", severity="error", timeout=10)
            return
        self.feed_reply("e-stop", reply, time.time())

    def action_home(self) -> None:
        self.run_worker(self._ask("home", "cmd/home"), group="cmd")

    def action_stop(self) -> None:
        self.run_worker(self._ask("stop", "cmd/stop"), group="cmd")

    def action_reset(self) -> None:
        self.run_worker(self._ask("reset", "cmd/reset"), group="cmd")

    def action_gripper(self) -> None:
        st = self.model.state
        g = st.gripper_mm if st is not None else None
        rng = self.ranges["gripper"]
        close = g is not None and g > 0.5 * (rng.low + rng.high)
        request = GripperRequest(action="close" if close else "open")
        self.run_worker(
            self._ask(f"gripper {request.action}", "cmd/gripper", request),
            group="cmd",
        )

    def action_select_joint(self, step: int) -> None:
        self.selected = (self.selected + step) % len(JOINT_NAMES)
        self._refresh_joints()

    def action_jog(self, sign: int) -> None:
        name = JOINT_NAMES[self.selected]
        delta = JOG_STEP_DEG * (1 if sign > 0 else -1)
        body = JogRequest(joint=name, delta_deg=delta)  # type: ignore[arg-type]
        self.run_worker(self._ask(f"jog {name} {delta:+g}°", "cmd/jog", body), group="cmd")

    def _move(self, target: tuple[float, float, float], pitch: float | None) -> MoveRequest:
        task = self.model.task
        preset = task.preset if task is not None else "default"
        return MoveRequest(
            target=Target(xyz_cm=target, pitch_deg=pitch),
            options=MoveOptions(preset=preset),
        )

    def _legs(self) -> list[tuple[str, tuple[float, float, float], float | None]] | None:
        task = self.model.task
        st = self.model.state
        legs = task.legs(st.tcp_cm if st is not None else None) if task is not None else []
        if not legs:
            self._write_log(
                self.model.note(time.time(), "no goal: o chooses a scene or edits one", "yellow")
            )
            return None
        return legs

    async def _sync_scene(self) -> bool:
        """The daemon plans in its own obstacles: make them the task's (drawn) ones first."""
        task = self.model.task
        if task is None:
            return True
        got = await self._quiet("scene")
        if got is None:
            return False
        if got.ok and got.scene is not None and tuple(got.scene.obstacles) == task.obstacles:
            return True
        reply = await self._ask("scene", "cmd/scene", SceneMessage(obstacles=task.obstacles))
        return reply is not None and reply.ok

    async def _quiet(self, key: str) -> Reply | None:
        try:
            return await self.feed.request(key, None, 5.0)
        except NoDaemon as exc:
            self._write_log(
                self.model.note(time.time(), f"{key}: no daemon answered ({exc})", "bold red")
            )
            return None

    def action_plan(self) -> None:
        legs = self._legs()
        if legs is not None:
            self.run_worker(self._plan(legs[0]), group="cmd")

    async def _plan(self, leg: tuple[str, tuple[float, float, float], float | None]) -> None:
        if not await self._sync_scene():
            return
        name, target, pitch = leg
        reply = await self._ask(f"plan {name}", "cmd/plan", self._move(target, pitch), 30.0)
        if reply is not None and reply.ok and name == "to start":
            self._write_log(
                self.model.note(time.time(), "at the start, p plans start → goal", "grey62")
            )

    def action_execute(self) -> None:
        legs = self._legs()
        if legs is None:
            return
        if self.model.run is not None:
            self._write_log(
                self.model.note(time.time(), "a run is already going: s stops it", "yellow")
            )
            return
        self.model.run = Run(legs)
        self.model.executed.clear()
        self.run_worker(self._execute(), group="run", exclusive=True)

    async def _execute(self) -> None:
        run = self.model.run
        if run is None:
            return
        try:
            if not await self._sync_scene():
                return
            for i, (name, target, pitch) in enumerate(run.legs):
                if self.model.run is not run:
                    return  # e-stop, fault, stop or the daemon went away
                run.index = i
                if i > 0 and not await self._wait_idle(10.0):
                    self._write_log(
                        self.model.note(
                            time.time(), f"{name}: the arm never came to rest", "yellow"
                        )
                    )
                    return
                reply = await self._ask(f"move {name}", "cmd/move", self._move(target, pitch), 30.0)
                if reply is None or not reply.ok or reply.motion_id is None:
                    return
                run.motion_id = reply.motion_id
                outcome = await self._motion_outcome(reply.motion_id)
                if outcome != "done":
                    return
            self._write_log(
                self.model.note(
                    time.time(),
                    f"{self.model.task.name if self.model.task else 'task'}: done",
                    "bold green",
                )
            )
        finally:
            if self.model.run is run:
                self.model.run = None
            self._refresh_live()

    async def _motion_outcome(self, motion_id: str) -> str:
        if motion_id in self._ended:
            return self._ended[motion_id]
        fut: asyncio.Future[str] = asyncio.get_running_loop().create_future()
        self._motion_end[motion_id] = fut
        return await fut

    async def _wait_idle(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            st = self.model.state
            if st is not None and st.mode == "idle" and st.motion is None:
                return True
            await asyncio.sleep(0.05)
        return False

    # ---- dialogs ----------------------------------------------------------------------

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
        self._write_log(self.model.note(time.time(), f"scene {task.name} loaded", "green"))
        self._refresh_all()
        if self.model.alive:
            self.run_worker(self._sync_scene(), group="cmd")

    def action_daemons(self) -> None:
        from tui.screens import DaemonsScreen

        self.push_screen(
            DaemonsScreen(sorted(self.model.robots), self.model.robot), self._robot_chosen
        )

    def _robot_chosen(self, robot: str | None) -> None:
        if robot is None or robot == self.model.robot:
            return
        self.run_worker(self._switch(robot), group="cmd")

    async def _switch(self, robot: str) -> None:
        robots = set(self.model.robots)
        self.model = replace(
            Model(robot=robot, where=self.feed.where, task=self.model.task), robots=robots
        )
        self._view_key = None
        self._write_log(self.model.note(time.time(), f"switching to labvolt/{robot}", "bold"))
        self._refresh_all()
        await self.feed.switch(robot)

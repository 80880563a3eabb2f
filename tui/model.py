"""What the operator sees, as data: the task (a scene: start, goal, obstacles), and everything
the daemon said (state, events, replies) folded into one model the widgets draw from.

Pure: no Textual, no Zenoh, no clock (times come from the messages). The same messages give
the same model, which is how snapshot tests and recorded feeds get identical screens.
"""

from __future__ import annotations

import functools
import math
import re
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, assert_never

import numpy as np
from numpy.typing import NDArray
from rich.text import Text

from daemon.report import path_length_cm, points_clearance_cm
from daemon.wire import events
from daemon.wire.schema import (
    EVENT_ONLY_FAULTS,
    Mode,
    Obstacle,
    PlanSummary,
    Reply,
    SceneMessage,
    State,
)
from drivers.labvolt5250.model import ArmModel, JointLimitViolation, Unreachable
from planner import bezier, spline
from planner.presets import Preset
from planner.scene import Obstacles, Scene, load_scene, parse_scene

Vec3 = tuple[float, float, float]
MOVING_MODES: frozenset[str] = frozenset({"moving", "stopping"})
AT_START_CM = 0.5  # the arm within this of the task's start: the main leg can run from there
# the first control point of a plan this close to the task's start: a plan of the task itself
SAME_START_CM = 1.0
MAX_PATH_POINTS = 5000
# a state this long after the e-stop still not in mode estop: it was reset meanwhile
LATCH_S = 0.5

MODE_STYLE: dict[str, str] = {
    "disconnected": "bold white on grey37",
    "unhomed": "bold black on yellow",
    "homing": "bold black on cyan",
    "idle": "bold black on green",
    "moving": "bold black on dodger_blue1",
    "stopping": "bold black on magenta",
    "estop": "bold white on red",
    "fault": "bold white on dark_red",
    "no daemon": "bold white on grey23",
}


def vec3(v: Sequence[float] | NDArray[np.float64]) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


def fmt_xyz(v: Sequence[float] | None) -> str:
    return "–" if v is None else f"({v[0]:.2f}, {v[1]:.2f}, {v[2]:.2f})"


# ---------------------------------------------------------------- the task


@dataclass(frozen=True)
class Task:
    """A scene as the operator edits it: the main job is `start` -> `goal` among `obstacles`."""

    name: str
    start_cm: Vec3 | None = None
    goal_cm: Vec3 | None = None
    start_pitch_deg: float | None = None
    goal_pitch_deg: float | None = None
    obstacles: tuple[Obstacle, ...] = ()
    table_z_cm: float = 0.0
    preset: Preset = "default"
    initial_cm: tuple[Vec3, ...] | None = None  # the unoptimised curve (the paper's Table 3)

    @classmethod
    def from_scene(cls, scene: Scene, name: str) -> Task:
        initial = scene.initial_curve()
        return cls(
            name=name,
            start_cm=vec3(scene.start_cm),
            goal_cm=vec3(scene.goal_cm),
            start_pitch_deg=scene.start_pitch_deg,
            goal_pitch_deg=scene.goal_pitch_deg,
            obstacles=SceneMessage.of_arrays(
                scene.obstacles.centers_cm, scene.obstacles.diameters_cm
            ).obstacles,
            table_z_cm=scene.table_z_cm,
            preset=scene.planner.preset,
            initial_cm=tuple(vec3(p) for p in initial),
        )

    @classmethod
    def load(cls, path: Path) -> Task:
        """A scene file (docs/scenes.md); SceneError with a one-line reason."""
        return cls.from_scene(load_scene(path), path.stem)

    def scene_dict(self) -> dict[str, Any]:
        """The task as a scene file's table, for planner.scene's validation."""
        out: dict[str, Any] = {
            "obstacles": [
                {"center_cm": list(o.center_cm), "diameter_cm": o.diameter_cm}
                for o in self.obstacles
            ],
            "table": {"z_cm": self.table_z_cm},
        }
        for key, p, pitch in (
            ("start", self.start_cm, self.start_pitch_deg),
            ("goal", self.goal_cm, self.goal_pitch_deg),
        ):
            if p is not None:
                out[key] = {"xyz_cm": list(p)} | ({} if pitch is None else {"pitch_deg": pitch})
        if self.initial_cm is not None:
            out["initial"] = {"control_points_cm": [list(p) for p in self.initial_cm]}
        return out

    def validate(self) -> None:
        """SceneError (one line) if the scene file rules refuse this task."""
        parse_scene(self.scene_dict())

    def unoptimised_length_cm(self) -> float | None:
        """True arc length of the unoptimised curve: the 'without PSO' column of Table 3."""
        return None if self.initial_cm is None else _arc_length(self.initial_cm)

    def legs(self, tcp_cm: Sequence[float] | None) -> list[tuple[str, Vec3, float | None]]:
        """The moves that run the task from where the tool is: to the start if it is not there,
        then start -> goal (the daemon plans each from the measured pose)."""
        if self.goal_cm is None:
            return []
        legs: list[tuple[str, Vec3, float | None]] = []
        if self.start_cm is not None and (
            tcp_cm is None or _dist(tcp_cm, self.start_cm) > AT_START_CM
        ):
            legs.append(("to start", self.start_cm, self.start_pitch_deg))
        legs.append(("start → goal", self.goal_cm, self.goal_pitch_deg))
        return legs


@functools.lru_cache(maxsize=16)
def _arc_length(ctrl: tuple[Vec3, ...]) -> float:
    return float(bezier.arc_length(np.array(ctrl)))  # adaptive quadrature: ms, once per curve


@functools.lru_cache(maxsize=16)
def curve_points(
    ctrl: tuple[Vec3, ...], piece_degree: int | None = None, n: int = 200
) -> NDArray[np.float64]:
    """Points along a curve, for drawing (cached: a curve is drawn at every tick): Bézier
    pieces of `piece_degree` joined (a plan's spline), or one Bézier curve of them all."""
    pieces = spline.split(np.array(ctrl), piece_degree or len(ctrl) - 1)
    pts = np.asarray(spline.evaluate(pieces, np.linspace(0.0, 1.0, n)), dtype=float)
    pts.flags.writeable = False
    return pts


def _dist(a: Sequence[float], b: Sequence[float]) -> float:
    return math.dist(a, b)


# ---------------------------------------------------------------- bars and numbers


@dataclass(frozen=True)
class JointRange:
    low: float
    high: float
    relative_to: str | None = None  # elbow and wrist pitch are limited relative to their parent


def joint_ranges(arm: ArmModel) -> dict[str, JointRange]:
    lim = arm.limits
    return {
        "base": JointRange(lim.base_deg.low, lim.base_deg.high),
        "shoulder": JointRange(lim.shoulder_deg.low, lim.shoulder_deg.high),
        "elbow": JointRange(lim.elbow_rel_deg.low, lim.elbow_rel_deg.high, "shoulder"),
        "wrist_pitch": JointRange(
            lim.wrist_pitch_rel_deg.low, lim.wrist_pitch_rel_deg.high, "elbow"
        ),
        "wrist_roll": JointRange(lim.wrist_roll_deg.low, lim.wrist_roll_deg.high),
        "gripper": JointRange(lim.gripper_mm.low, lim.gripper_mm.high),
    }


def bar(value: float, low: float, high: float, width: int) -> Text:
    """Where `value` sits between `low` and `high`: a track and a marker, red within 5 % of a
    limit, yellow within 10 %."""
    width = max(width, 3)
    frac = (value - low) / (high - low) if high > low else 0.5
    pos = round(min(max(frac, 0.0), 1.0) * (width - 1))
    edge = min(frac, 1.0 - frac)
    marker = "bold red" if edge < 0.05 else "bold yellow" if edge < 0.10 else "bold white"
    out = Text("━" * pos, style="grey50")
    out.append("●", style=marker)
    out.append("━" * (width - 1 - pos), style="grey50")
    return out


def clock(stamp: float) -> str:
    return time.strftime("%H:%M:%S", time.localtime(stamp))


# ---------------------------------------------------------------- the daemon's words

# refusals that a reset clears the cause of (the e-stop's latch, a fault)
LATCHED_CODES = frozenset({"estop_active", "fault"})
# what the daemon tells any client to send, as the keys this UI sends it with
_KEYS = (
    ("; send home first", "; press h to home first"),
    ("; send reset first", "; press r to reset first"),
)


def in_keys(what: str, message: str) -> str:
    """A refusal's message in this UI's words: the keys to press instead of the commands to
    send, and a leg to the task's start named the start (the daemon calls every target of a
    move its goal)."""
    for said, key in _KEYS:
        message = message.replace(said, key)
    if message.endswith("; reset"):
        message = message.removesuffix("; reset") + "; press r to reset"
    if what.endswith("to start"):
        message = re.sub(r"\bthe goal\b", "the start", message)
    return message


def reach_problem(arm: ArmModel, xyz: Sequence[float], pitch: float | None) -> str | None:
    """Why the arm cannot put its tool point at `xyz` (at `pitch`, else at any pitch) within
    its joint limits, or None: what the daemon would refuse a move there for, said while the
    operator types it."""
    p = np.asarray(xyz, dtype=float)
    if pitch is not None:
        try:
            arm.ik(p, pitch)
        except Unreachable as exc:
            return f"out of the arm's reach with the tool pitched at {pitch:g} deg: {exc.reason}"
        except JointLimitViolation as exc:
            return f"only beyond a joint limit at pitch {pitch:g} deg: {exc}"
        return None
    grid = np.arange(-150.0, 150.5, 1.0)
    pts = np.repeat(p[None, :], grid.size, 0)
    for elbow_up in (True, False):
        for over_top in (False, True):
            q, ok = arm.ik_array(pts, grid, elbow_up, over_top)
            if np.any(ok & (arm.limit_excess_deg(q) == 0)):
                return None
    r = math.hypot(p[0], p[1])
    return (
        f"out of the arm's reach at every tool pitch ({r:.1f} cm from the base axis, "
        f"{p[2]:.1f} cm high)"
    )


# ---------------------------------------------------------------- the model


@dataclass
class Homing:
    index: int
    total: int | None
    step: str


@dataclass
class TaskRun:
    """The task being run by this TUI: its legs, the current one and its motion."""

    legs: list[tuple[str, Vec3, float | None]]
    index: int = 0
    motion_id: str | None = None


@dataclass
class PlanShown:
    plan: PlanSummary
    what: str  # "plan" or the leg it ran
    of_task: bool  # starts at the task's start: comparable with the unoptimised curve


@dataclass
class Model:
    robot: str
    where: str
    task: Task | None = None
    alive: bool = False
    robots: set[str] = field(default_factory=set)
    state: State | None = None
    homing: Homing | None = None
    plan: PlanShown | None = None
    executed: list[Vec3] = field(default_factory=list)
    # the motion streaming now, as `state` tells it: its id, first stamp and tool points
    # (what the TUI says after it of executed against planned, as `labvolt report` does)
    traced: tuple[str, float, list[Vec3]] | None = None
    plans: dict[str, PlanSummary] = field(default_factory=dict)  # this TUI's motions' plans
    run: TaskRun | None = None
    task_step: events.TaskStepDetails | None = None  # the leg a daemon-run task is at
    refusal: str | None = None
    refusal_code: str | None = None
    # the daemon said the e-stop is latched (its `estop` event, or `ok` to cmd/estop): shown at
    # once, without waiting for the next tick's `state`; cleared by its `reset` event
    estop_latched: bool = False
    estop_stamp: float = 0.0  # when (daemon's clock, if its event said so)
    log: deque[Text] = field(default_factory=lambda: deque(maxlen=500))

    @property
    def mode(self) -> Mode | str:
        if not self.alive:
            return "no daemon"
        if self.estop_latched:
            return "estop"
        return self.state.mode if self.state is not None else "disconnected"

    # ---- inputs -----------------------------------------------------------------

    def set_alive(self, robot: str, alive: bool, stamp: float) -> Text | None:
        (self.robots.add if alive else self.robots.discard)(robot)
        if robot != self.robot or alive == self.alive:
            return None
        self.alive = alive
        self.estop_latched = False
        if not alive:
            self.state = None
            self.homing = None
            if self.run is not None:
                self.run = None
            return self._line(stamp, f"daemon labvolt/{robot}/alive vanished: waiting", "bold red")
        return self._line(stamp, f"daemon labvolt/{robot} is alive", "green")

    def apply_state(self, st: State) -> None:
        if self.state is not None and st.seq < self.state.seq and st.stamp <= self.state.stamp:
            return  # late duplicate (never seen; a restarted daemon starts a new seq and stamp)
        self.state = st
        if self.estop_latched and st.mode != "estop" and st.stamp > self.estop_stamp + LATCH_S:
            self.estop_latched = False  # a reset whose event was not seen: the state says so
        if st.mode != "homing":
            self.homing = None
        if st.mode in MOVING_MODES and st.tcp_cm is not None:
            p = vec3(st.tcp_cm)
            if not self.executed or self.executed[-1] != p:
                self.executed.append(p)
                del self.executed[:-MAX_PATH_POINTS]
        if st.motion is not None and st.tcp_cm is not None:
            if self.traced is None or self.traced[0] != st.motion.id:
                self.traced = (st.motion.id, st.stamp, [])
            self.traced[2].append(vec3(st.tcp_cm))

    def apply_event(self, ev: events.Event) -> Text:
        match ev:
            case events.HomingProgressEvent(details=d):
                self.homing = Homing(d.index, d.total, d.step)
                return self._line(ev.stamp, self._homing_text())
            case events.HomedEvent():
                return self._line(ev.stamp, "homed", "green")
            case events.HomingStoppedEvent(details=d):
                why = "stopped" if d.stopped else "FAILED"
                style = "yellow" if d.stopped else "bold red"
                return self._line(ev.stamp, f"homing {why}: {d.message}", style)
            case events.MotionStartedEvent(details=d):
                return self._line(
                    ev.stamp, f"motion {d.motion_id} started ({d.duration_s:.1f} s, {d.key})"
                )
            case events.MotionDoneEvent(details=d):
                return self._line(ev.stamp, self._done_text(d.motion_id, ev.stamp), "green")
            case events.MotionAbortedEvent(details=d):
                if self.run is not None and d.motion_id == self.run.motion_id:
                    self.run = None
                return self._line(
                    ev.stamp,
                    f"motion {d.motion_id} aborted ({d.outcome}): {d.reason}",
                    "bold yellow",
                )
            case events.FaultEvent(details=d):
                if d.code not in EVENT_ONLY_FAULTS:  # the planner down stops nothing
                    self.run = None
                return self._line(ev.stamp, f"FAULT {d.code}: {d.message}", "bold red")
            case events.EstopEvent(details=d):
                self.run = None
                self.estop_latched, self.estop_stamp = True, ev.stamp
                return self._line(ev.stamp, f"E-STOP ({d.source})", "bold red")
            case events.ResetEvent():
                self.estop_latched = False
                if self.refusal_code in LATCHED_CODES:  # what it refused for is cleared
                    self.refusal = self.refusal_code = None
                return self._line(ev.stamp, "reset", "green")
            case events.ConnectedEvent(details=d):
                kept = "kept" if d.homing_kept else "not kept"
                return self._line(
                    ev.stamp, f"controller connected on {d.port} (homing {kept})", "green"
                )
            case events.DisconnectedEvent(details=d):
                return self._line(ev.stamp, f"controller link lost: {d.message}", "bold red")
            case events.TaskStepEvent(details=d):
                self.task_step = d
                text = f"task leg {d.index}/{d.of} {d.action}, {d.where}: {d.outcome}"
                if d.reason:
                    text += f": {d.reason}"
                style = {"aborted": "bold yellow", "done": "green"}.get(d.outcome, "")
                return self._line(ev.stamp, text, style)
            case events.TaskEndedEvent(details=d):
                self.task_step = None
                if d.outcome == "done":
                    return self._line(ev.stamp, f"task {d.name} done ({d.of} legs)", "green")
                why = f"at step {d.step}: {d.reason}"
                return self._line(ev.stamp, f"task {d.name} aborted {why}", "bold yellow")
            case _:
                assert_never(ev)

    def _done_text(self, motion_id: str, stamp: float) -> str:
        """`motion X done`, and what it executed (from `state`'s tool points) against what was
        planned (this TUI's own motions), with the tool point's clearance to the scene."""
        said = f"motion {motion_id} done"
        tr, self.traced = self.traced, None
        if tr is None or tr[0] != motion_id or len(tr[2]) < 2:
            return said
        pts = np.array(tr[2])
        said += f": executed {path_length_cm(pts):.2f} cm in {stamp - tr[1]:.2f} s"
        plan = self.plans.pop(motion_id, None)
        if plan is not None:
            said += f" (planned {plan.length_cm:.2f} cm, {plan.duration_s:.2f} s)"
        if self.task is not None:
            spheres = Obstacles.of_diameters(*SceneMessage(obstacles=self.task.obstacles).arrays())
            gap = points_clearance_cm(pts, spheres)
            said += "" if gap is None else f", clearance {gap:.2f} cm"
        return said

    def apply_reply(self, what: str, reply: Reply, stamp: float) -> Text:
        """A reply to one of this TUI's requests: a refusal is shown with its message, in
        this UI's words (`in_keys`)."""
        if not reply.ok:
            err = reply.error
            code, msg = (err.code, err.message) if err is not None else ("?", "refused")
            self.refusal = f"{what} refused ({code}): {in_keys(what, msg)}"
            self.refusal_code = code
            return self._line(stamp, self.refusal, "bold red")
        self.refusal = self.refusal_code = None
        point = getattr(reply, "point", None)  # cmd/teach's PointsReply
        if what.startswith("teach") and point is not None:
            x, y, z = point.xyz_cm
            where = f"tool ({x:.2f}, {y:.2f}, {z:.2f}) cm, pitch {point.pitch_deg:.1f}"
            return self._line(stamp, f"taught {point.name}: {where}", "green")
        if what == "reset" and reply.cleared is False:
            return self._line(stamp, "reset: nothing was latched", "green")
        if what == "e-stop" and not self.estop_latched:
            self.estop_latched, self.estop_stamp = True, stamp  # `ok` means latched (docs/api.md)
        if reply.plan is not None and reply.motion_id is not None:
            self.plans[reply.motion_id] = reply.plan
            while len(self.plans) > 16:
                del self.plans[next(iter(self.plans))]
        if reply.plan is not None:
            start = reply.plan.control_points_cm[0]
            task = self.task
            of_task = (
                task is not None
                and task.start_cm is not None
                and task.goal_cm is not None
                and _dist(start, task.start_cm) <= SAME_START_CM
                and _dist(reply.plan.control_points_cm[-1], task.goal_cm) <= SAME_START_CM
            )
            self.plan = PlanShown(reply.plan, what, of_task)
            p = reply.plan
            return self._line(
                stamp,
                f"{what}: ok{' motion ' + reply.motion_id if reply.motion_id else ''}, "
                f"{p.length_cm:.2f} cm ({p.planned_for}, from the measured pose), "
                f"{p.duration_s:.2f} s, planned in {p.plan_time_s * 1e3:.0f} ms",
                "green",
            )
        return self._line(stamp, f"{what}: ok", "green")

    def _homing_text(self) -> str:
        h = self.homing
        if h is None:
            return "homing"
        of = f"/{h.total}" if h.total else ""
        step = "" if h.step.strip() in ("", str(h.index)) else f": {h.step.strip()}"
        return f"homing step {h.index}{of}{step}"

    def note(self, stamp: float, text: str, style: str = "") -> Text:
        return self._line(stamp, text, style)

    def _line(self, stamp: float, text: str, style: str = "") -> Text:
        line = Text(clock(stamp) + " ", style="grey62")
        line.append(text, style=style)
        self.log.append(line)
        return line

    # ---- what to show -----------------------------------------------------------

    def progress(self) -> tuple[str, float | None]:
        """The progress bar's label and fraction (None: nothing in progress)."""
        st = self.state
        if self.homing is not None and st is not None and st.mode == "homing":
            h = self.homing
            frac = None if not h.total else min(h.index / h.total, 1.0)
            return self._homing_text(), frac
        if st is not None and st.mode == "homing":
            return "homing…", 0.0
        ts = self.task_step  # a task the daemon runs (cmd/task): its leg, moving or not
        task = f"task leg {ts.index}/{ts.of} {ts.action} (step {ts.step}) " if ts else ""
        if st is not None and st.motion is not None:
            leg = ""
            if self.run is not None and self.run.motion_id == st.motion.id:
                name = self.run.legs[self.run.index][0]
                leg = f" leg {self.run.index + 1}/{len(self.run.legs)} {name}"
            return f"{task}motion {st.motion.id}{leg}", st.motion.progress
        if ts is not None:
            return task.rstrip(), ts.index / ts.of
        return "", None

    def banner(self) -> tuple[str, str] | None:
        """The one thing that must not be missed, and its style; None when all is well."""
        if not self.alive:
            return (
                f"waiting for labvolt/{self.robot}/alive on {self.where}: "
                "no daemon yet (it connects when one appears)",
                "bold black on yellow",
            )
        st = self.state
        if self.estop_latched or (st is not None and st.mode == "estop"):
            return ("E-STOP LATCHED: nothing moves. r resets", "bold white on red")
        if st is None:
            return None
        if st.mode == "estop":
            return ("E-STOP LATCHED: nothing moves. r resets", "bold white on red")
        if st.mode == "fault":
            f = st.fault
            what = f"{f.code}: {f.message}" if f is not None else "?"
            hint = "h homes" if f is not None and f.code in ("limit", "following_error") else ""
            return (f"FAULT {what}. r resets{', ' + hint if hint else ''}", "bold white on red")
        if st.mode == "disconnected":
            return ("controller link down: the daemon is reconnecting", "bold black on yellow")
        return None

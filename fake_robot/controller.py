"""The 5250 controller as a pure state machine: commands and simulated time in, replies out.

No clock, thread or port here (the server owns those): `handle(cmd, now)` answers one command,
`advance(now)` runs the axes up to `now` and returns the asynchronous lines (`>END`, `>LIMIT`,
`>STEP`, `>GRIP_OBJECT`, `>GRIP_CLOSED`). Time is in seconds of simulated time; it must never go
backwards.

The arm is modelled physically: `true` counts are where the axes really are in the homed frame
(the frame of the calibration and of the limit switches), and the encoders report
`true - offset`. At power-on the encoders read zero wherever the arm stands (`power_on_counts`);
HARDHOME drives to the true zero and clears the offset. So before homing the reported counts are
relative to the power-on pose, exactly why the limits "hold only after HARDHOME".

Behaviours nobody has confirmed on a real controller (docs/protocol.md "assumed") are the
daemon's own `ControllerAssumptions` (drivers/labvolt5250/assumptions.py), so the emulator
behaves as the daemon assumes; `FakeRobotSettings` adds what models the arm itself.

A scene's objects (cubes, `fake_robot/objects.py`) are gripped when the gripper closes with one
between its fingers: it stops at the cube's width and carries it until it opens again.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike
from pydantic import BaseModel, ConfigDict, Field

from drivers.labvolt5250 import protocol as p
from drivers.labvolt5250.assumptions import ControllerAssumptions
from drivers.labvolt5250.model import AXES, ArmModel
from fake_robot import contact
from fake_robot.objects import Cube, Cubes, ObjectEvent, ObjectLike, ObjectState
from fake_robot.tool_frame import joint_angles_deg, tool_axes

GRIPPER, WRIST_ROLL, WRIST_PITCH, ELBOW, SHOULDER, BASE = range(6)
SWITCHED_AXES = (WRIST_PITCH, ELBOW, SHOULDER, BASE)
"""Axes with end-of-travel switches; the gripper has none and the roll only a centre switch."""

Counts6 = tuple[int, int, int, int, int, int]


class FakeRobotSettings(BaseModel):
    """The emulated controller (`controller`: what the daemon assumes of the real one, the same
    object) and the emulated arm: what models physics and the simulation, not the protocol."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    controller: ControllerAssumptions = ControllerAssumptions()
    # Simulated duration of HARDHOME (real arm: up to ~30 s).
    hardhome_duration_s: float = Field(default=3.0, ge=0)
    # The limit switches sit this far beyond the calibrated limits (degrees of overtravel).
    switch_overtravel_deg: float = Field(default=2.0, ge=0)
    # The wrist-roll centre switch reads closed within this many degrees of zero.
    roll_centre_width_deg: float = Field(default=1.0, ge=0)
    # Where the arm stands at power-on, in true (homed-frame) counts; the encoders read 0 there.
    power_on_counts: tuple[int, int, int, int, int, int] = (0, 0, 0, 0, 0, 0)
    # Width (mm) at which the gripper meets an object (>GRIP_OBJECT, then >GRIP_CLOSED);
    # None: nothing between the fingers, the gripper closes fully.
    grip_object_mm: float | None = None
    # Collision sampling step along a motion (simulated seconds).
    collision_step_s: float = Field(default=0.005, gt=0)
    # ASSUMED: a scene's cube lies between the fingers (a closing gripper grips it) when the
    # tool point is within this distance of its centre; None: half the cube's edge.
    grasp_tolerance_cm: float | None = Field(default=None, gt=0)
    # ASSUMED: the last this much of the gripper (to the tool point) is its fingers, open
    # around a cube they may grip: while the gripper is wider than a standing cube, only the
    # rest (the palm) can knock it.
    finger_length_cm: float = Field(default=4.0, ge=0)
    # What a cube does when the fingers open: stay where it was let go (False: it stands on
    # whatever held it there, as the paper's cubes stand at its start and goal points), or
    # fall straight onto the table below (True). The emulator is not a physics engine.
    released_objects_fall: bool = False
    # ASSUMED: how the host receives what the controller sends, through its USB-serial
    # adapter (an FTDI one was used): in USB packets of up to this many bytes (62 data bytes a
    # packet on FTDI's full-speed chips), each handed over once its last byte has arrived
    # over the wire, and a line's end at once (the adapter's event character set to the line
    # feed). No byte reaches the host before the wire brought it and every line ends when its
    # last byte arrives, so a line's timing is the wire's; 1: every byte alone, as a UART
    # without a FIFO hands it over (a wake of the fake robot and of the reader a byte).
    adapter_packet_bytes: int = Field(default=62, ge=1)


class ObstaclesLike(Protocol):
    @property
    def centers_cm(self) -> ArrayLike: ...
    @property
    def radii_cm(self) -> ArrayLike: ...


class SceneLike(Protocol):
    """What the controller needs of planner.scene.Scene (kept structural: no planner import)."""

    @property
    def obstacles(self) -> ObstaclesLike: ...
    @property
    def table_z_cm(self) -> float: ...
    @property
    def objects(self) -> Sequence[ObjectLike]: ...


LINKS = ("upper_arm", "forearm", "gripper")
HELD_OBJECT = "held_object"
"""The `link` of a collision of the object the gripper holds (`held` names it)."""


@dataclass(frozen=True)
class CollisionEvent:
    """One sampled moment at which a link penetrates an obstacle (index) or the table (None),
    or a standing object (`knocked` names it; it does not move). The object the gripper holds
    collides as the link HELD_OBJECT, with `held` its name."""

    t: float
    link: str
    obstacle: int | None
    depth_cm: float
    held: str | None = None
    knocked: str | None = None

    def as_dict(self) -> dict[str, object]:
        held = {} if self.held is None else {"held": self.held}
        hit: dict[str, object] = (
            {"knocked": self.knocked}
            if self.knocked is not None
            else {"obstacle": "table" if self.obstacle is None else self.obstacle}
        )
        return {"link": self.link, **held, **hit, "depth_cm": round(self.depth_cm, 4)}


@dataclass
class _Motion:
    """Constant-velocity segment of all axes (true counts); `t1 = inf` for a jog."""

    kind: Literal["run", "jog", "home"]
    t0: float
    t1: float
    start: np.ndarray
    target: np.ndarray
    velocity: np.ndarray
    speed: int
    jog_axis: int | None = None
    jog_dir: int = 0
    steps_sent: int = 0


class Controller:
    """The emulated controller. Not thread-safe: the server serialises calls."""

    def __init__(
        self,
        settings: FakeRobotSettings | None = None,
        arm: ArmModel | None = None,
        scene: SceneLike | None = None,
    ) -> None:
        self.settings = settings or FakeRobotSettings()
        self.assumed = self.settings.controller
        self.arm = arm or ArmModel()
        self.scene = scene
        cal = [self.arm.calibration.axis(name) for name in AXES]
        self._counts_per_unit = np.array([abs(c.counts_per_unit) for c in cal])
        unit_speed = [self.assumed.max_gripper_speed_mm_s] + [
            self.assumed.max_joint_speed_deg_s
        ] * 5
        self._vmax99 = self._counts_per_unit * np.array(unit_speed)
        over = self.settings.switch_overtravel_deg * self._counts_per_unit
        ranges = self.arm.count_ranges()
        self._switch_lo = np.array([lo for lo, _ in ranges], dtype=float) - over
        self._switch_hi = np.array([hi for _, hi in ranges], dtype=float) + over
        self._gripper_open = float(ranges[GRIPPER][1])
        self._true = np.array(self.settings.power_on_counts, dtype=float)
        self._offset = self._true.copy()
        self._now = 0.0
        self._motion: _Motion | None = None
        self._queue: list[tuple[int, np.ndarray]] = []
        self.remote = not self.assumed.err_before_remote
        self.homed = False
        self.estop = False
        self.torque = True
        self.stuck: set[int] = set()
        self.tripped: set[int] = set()
        self.collisions: list[CollisionEvent] = []
        self._last_collision_t = -math.inf
        self._cubes = Cubes(scene.objects if scene is not None else ())

    # ---- observation ------------------------------------------------------------------

    @property
    def now(self) -> float:
        return self._now

    @property
    def counts(self) -> Counts6:
        """What the encoders report (controller order)."""
        return self._counts_of(self._true)

    def counts_at(self, t: float) -> Counts6:
        """What the encoders report at `t` (not before the last `advance`), without running
        the controller there: with no event due before `t`, the axes move in straight lines
        from where the last advance left them, so a record sample needs no advance (nor its
        collision checks)."""
        m = self._motion
        if m is None or t <= self._now:
            return self.counts
        return self._counts_of(self._position_at(m, t))

    def _counts_of(self, true: np.ndarray) -> Counts6:
        c = np.rint(true - self._offset).astype(int)
        return (int(c[0]), int(c[1]), int(c[2]), int(c[3]), int(c[4]), int(c[5]))

    @property
    def moving(self) -> bool:
        return self._motion is not None

    @property
    def holding(self) -> bool:
        """The gripper holds a cube (it moves with the tool: its samples need an advance)."""
        return self._cubes.held is not None

    @property
    def object_events(self) -> list[ObjectEvent]:
        """Every change of an object's state so far (`placed` at t = 0 first)."""
        return self._cubes.events

    def objects(self) -> list[ObjectState]:
        """Where each object of the scene is now."""
        tool_cm, axes = self._tool(self._true)
        return self._cubes.now(self._now, tool_cm, axes)

    def limit_mask(self) -> int:
        """Bit n: axis n's switch closed (bit 1: the wrist-roll centre switch)."""
        mask = 0
        for axis in SWITCHED_AXES:
            if (
                self._true[axis] <= self._switch_lo[axis]
                or self._true[axis] >= self._switch_hi[axis]
            ):
                mask |= 1 << axis
        centre = self.settings.roll_centre_width_deg * self._counts_per_unit[WRIST_ROLL]
        if abs(self._true[WRIST_ROLL]) <= centre:
            mask |= 1 << WRIST_ROLL
        for axis in self.tripped:
            mask |= 1 << axis
        return mask

    # ---- commands ---------------------------------------------------------------------

    def handle(
        self, cmd: p.Command | p.UnknownCommand | p.ProtocolError, now: float
    ) -> list[p.Reply]:
        """Answer one received command at simulated time `now` (async lines first)."""
        out = self.advance(now)
        out += self._answer(cmd)
        return out

    def _answer(self, cmd: p.Command | p.UnknownCommand | p.ProtocolError) -> list[p.Reply]:
        if isinstance(cmd, p.UnknownCommand | p.ProtocolError):
            return [p.Err()]
        if isinstance(cmd, p.Remote):
            self.remote = True
            return [p.Ok()]
        if not self.remote:
            return [p.Err()]
        if isinstance(cmd, p.GetPos):
            return [p.Position(self.counts, self.assumed.position_extra)]
        if isinstance(cmd, p.Status):
            return [p.StatusReport(self.limit_mask(), self.counts)]
        if isinstance(cmd, p.ClearEstop):
            self.estop = False
            return [p.Ok()]
        if isinstance(cmd, p.Stop):
            self._halt()
            return [p.Ok()]
        if isinstance(cmd, p.Free):
            self._halt()
            self.torque = False
            return [p.Ok()]
        if isinstance(cmd, p.Torque):
            self.torque = True
            return [p.Ok()]
        if isinstance(cmd, p.Shutdown):
            self._halt()
            self.remote = not self.assumed.err_before_remote
            return [p.Ok()]
        # motion commands
        if self.estop:
            return [p.EstopReply() if self.assumed.estop_refusal == "estop" else p.Err()]
        if not self.torque:
            return [p.Err()]
        if isinstance(cmd, p.HardHome):
            return self._start_home()
        if isinstance(cmd, p.Run):
            return self._run(cmd)
        return self._jog(cmd)

    def _halt(self) -> None:
        self._motion = None
        self._queue.clear()

    def _busy_homing(self) -> bool:
        return self._motion is not None and self._motion.kind == "home"

    def _start_home(self) -> list[p.Reply]:
        if self._busy_homing():
            return [p.Err()]
        self._halt()
        duration = self.settings.hardhome_duration_s
        target = np.zeros(6)
        target[GRIPPER] = self._true[GRIPPER]  # the gripper is not homed on a switch
        delta = target - self._true
        velocity = delta / duration if duration > 0 else np.zeros(6)
        self._motion = _Motion(
            "home", self._now, self._now + duration, self._true.copy(), target, velocity, 0
        )
        self.homed = False
        return self.advance(self._now)

    def _run(self, cmd: p.Run) -> list[p.Reply]:
        if self._busy_homing():
            return [p.Err()]
        if not self.homed and self.assumed.run_before_home == "refuse":
            return [p.Err()]
        target = np.array(cmd.counts, dtype=float) + self._offset
        target[GRIPPER] = min(max(target[GRIPPER], 0.0), self._gripper_open)
        active = self._motion is not None and self._motion.kind == "run"
        if active and self.assumed.run_during_move == "refuse":
            return [p.Err()]
        if active and self.assumed.run_during_move == "queue":
            self._queue.append((cmd.speed, target))
            return []
        self._start_run(cmd.speed, target)
        return self.advance(self._now)

    def _start_run(self, speed: int, target: np.ndarray) -> None:
        if self._cubes.held is not None:  # the fingers stop at the cube: never closing further
            target = target.copy()
            target[GRIPPER] = max(target[GRIPPER], self._true[GRIPPER])
        delta = target - self._true
        delta[list(self.stuck)] = 0.0
        vmax = self._vmax99 * speed / 99.0
        duration = float(np.max(np.abs(delta) / vmax))
        velocity = delta / duration if duration > 0 else np.zeros(6)
        self._motion = _Motion(
            "run", self._now, self._now + duration, self._true.copy(), target, velocity, speed
        )

    def _jog(self, cmd: p.Move) -> list[p.Reply]:
        if self._busy_homing():
            return [p.Err()]
        self._halt()
        velocity = np.zeros(6)
        if cmd.axis not in self.stuck:
            velocity[cmd.axis] = cmd.direction * self._vmax99[cmd.axis] * cmd.speed / 99.0
        t1 = math.inf
        target = self._true.copy()
        if cmd.axis == GRIPPER:
            closed = self._gripper_close_target() if cmd.direction < 0 else self._gripper_open
            target[GRIPPER] = closed
            dist = abs(closed - self._true[GRIPPER])
            speed = abs(velocity[GRIPPER])
            t1 = self._now + (dist / speed if speed > 0 else math.inf)
            if dist == 0:
                velocity[GRIPPER] = 0.0
        self._motion = _Motion(
            "jog",
            self._now,
            t1,
            self._true.copy(),
            target,
            velocity,
            cmd.speed,
            cmd.axis,
            cmd.direction,
        )
        return [p.Ok(), *self.advance(self._now)]

    def _gripper_close_target(self) -> float:
        if self._cubes.held is not None:
            return float(self._true[GRIPPER])
        mm = self.settings.grip_object_mm
        if mm is None:
            return 0.0
        return float(min(self._true[GRIPPER], mm * self._counts_per_unit[GRIPPER]))

    # ---- faults (the server's injection API) ------------------------------------------

    def press_estop(self, now: float) -> list[p.Reply]:
        """The red button: motion stops at once, >ESTOP is sent, the latch holds."""
        out = self.advance(now)
        self._halt()
        self.estop = True
        return [*out, p.EstopReply()]

    def trip_limit(self, axis: int, now: float) -> list[p.Reply]:
        """A switch closes (or a collision pushes the arm onto one): motion stops, >LIMIT."""
        out = self.advance(now)
        self._halt()
        self.tripped.add(axis)
        return [*out, p.LimitReply()]

    def release_limit(self, axis: int) -> None:
        self.tripped.discard(axis)

    def set_stuck(self, axis: int, stuck: bool, now: float) -> list[p.Reply]:
        """A stuck axis stops following; its move never arrives, so no >END until released."""
        out = self.advance(now)
        if stuck:
            self.stuck.add(axis)
        else:
            self.stuck.discard(axis)
        m = self._motion
        if m is not None and m.kind == "run":
            self._start_run(m.speed, m.target)  # re-plan from where the axes really are
        elif m is not None and stuck:
            m.start, m.t0 = self._true.copy(), self._now
            m.velocity[axis] = 0.0
        return out

    # ---- time -------------------------------------------------------------------------

    def advance(self, now: float) -> list[p.Reply]:
        """Run the axes up to `now`; returns the lines the controller sends on its own."""
        if now < self._now:
            now = self._now  # simulated time never runs backwards
        out: list[p.Reply] = []
        while True:
            m = self._motion
            if m is None:
                self._now = now
                return out
            if self._cubes.held is not None and m.velocity[GRIPPER] > 0:
                self._release()  # the fingers open beyond the cube: at once
            t_event, events = self._next_event(m, now)
            grasp = self._next_grasp(m, t_event)
            if grasp is not None:
                t_event = grasp[0]
            self._sample_collisions(m, self._now, t_event)
            self._true = self._position_at(m, t_event)
            self._now = t_event
            if grasp is not None:
                out += self._grasp(m, grasp[1])
            elif not events:
                return out
            else:
                out += self._fire(m, events)

    def next_event_s(self) -> float:
        """When `advance` next has a line to send or a state to change on its own (an arrival,
        a switch, a homing step, a grasp): until then it may be left alone, nothing is lost.
        inf: nothing happens until a command (at rest, or jogging in the free)."""
        m = self._motion
        if m is None:
            return math.inf
        if self._cubes.held is not None and m.velocity[GRIPPER] > 0:
            return self._now  # the fingers open beyond the held cube: at once
        t, _ = self._next_event(m, math.inf)
        grasp = self._next_grasp(m, t)
        return t if grasp is None else grasp[0]

    def _position_at(self, m: _Motion, t: float) -> np.ndarray:
        if m.kind == "run" and t >= m.t1:
            pos = m.target.copy()
            pos[list(self.stuck)] = m.start[list(self.stuck)]
            return pos
        return m.start + m.velocity * (min(t, m.t1) - m.t0)

    def _next_event(self, m: _Motion, now: float) -> tuple[float, list[str]]:
        """Earliest of arrival, a switch reached, a homing step, if not later than `now`."""
        candidates: list[tuple[float, str]] = [(m.t1, "arrive")]
        if m.kind == "home":
            n = self.assumed.hardhome_steps
            if m.steps_sent < n:
                frac = m.steps_sent / n
                candidates.append((m.t0 + frac * (m.t1 - m.t0), "step"))
        else:
            for axis in SWITCHED_AXES:
                v = m.velocity[axis]
                if v == 0:
                    continue
                edge = self._switch_hi[axis] if v > 0 else self._switch_lo[axis]
                t_hit = m.t0 + max(
                    0.0, (edge - m.start[axis]) / v
                )  # pushing on a closed switch: now
                if t_hit < m.t1:
                    candidates.append((t_hit, "limit"))
        t = min(c[0] for c in candidates)
        if t > now:
            return now, []
        return t, [kind for tc, kind in candidates if tc == t]

    def _fire(self, m: _Motion, events: list[str]) -> list[p.Reply]:
        if "limit" in events:
            self._halt()
            return [p.LimitReply()]
        if "step" in events:
            m.steps_sent += 1
            return [p.Step(str(m.steps_sent))]
        # arrival
        if m.kind == "home":
            self._motion = None
            self._offset = np.zeros(6)
            self._true = m.target.copy()
            self.homed = True
            self.tripped.clear()
            return [p.End()]
        if m.kind == "jog":
            self._motion = None
            if m.jog_axis == GRIPPER and m.jog_dir < 0:
                if self.settings.grip_object_mm is not None or self._cubes.held is not None:
                    return [p.GripObject(), p.GripClosed()]
                return [p.GripClosed()]
            return []  # fully open: the real gripper says nothing (lv5250 notes)
        if self.stuck and any(self._true[a] != m.target[a] for a in self.stuck):
            m.t1 = math.inf  # stalled: hold the others, never arrive while stuck
            m.start, m.t0 = self._true.copy(), self._now
            m.velocity = np.zeros(6)
            return []
        self._motion = None
        if self._queue:
            speed, target = self._queue.pop(0)
            self._start_run(speed, target)
        return [p.End()]

    # ---- objects ----------------------------------------------------------------------

    def _tool(self, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tool point (3,) and axes (3, 3) at one pose of true counts."""
        angles = joint_angles_deg(self.arm.calibration, true)
        return self.arm.link_points(angles[:, :4])[0, 3], tool_axes(angles)[0]

    def _width_counts(self, cube: Cube) -> float:
        return float(self.arm.calibration.gripper.to_counts(cube.width_mm))

    def _next_grasp(self, m: _Motion, until: float) -> tuple[float, Cube] | None:
        """The first cube the closing fingers meet by `until` with the cube between them (the
        tool point within the grasp tolerance of its centre, judged at that moment)."""
        v = m.velocity[GRIPPER]
        if v >= 0 or self._cubes.held is not None:
            return None
        first: tuple[float, Cube] | None = None
        for cube in self._cubes.standing:
            width = self._width_counts(cube)
            if width > self._true[GRIPPER] or width > self._gripper_open:
                continue  # the fingers are already narrower than the cube
            t = self._now + (width - self._true[GRIPPER]) / v
            if t > min(until, m.t1) or (first is not None and t >= first[0]):
                continue
            tool_cm, _ = self._tool(self._position_at(m, t))
            tolerance = self.settings.grasp_tolerance_cm or cube.half_cm
            if float(np.linalg.norm(tool_cm - cube.center_cm)) <= tolerance:
                first = (t, cube)
        return first

    def _grasp(self, m: _Motion, cube: Cube) -> list[p.Reply]:
        """The fingers meet the cube: they stop at its width and it moves with the tool. A jog
        (`MOVE s 0 -1`) ends there; a RUN goes on, the gripper held at the cube (ASSUMED: its
        other axes arrive and it ends with >END, as if the gripper had arrived too)."""
        self._true[GRIPPER] = self._width_counts(cube)
        tool_cm, axes = self._tool(self._true)
        self._cubes.grasp(cube, self._now, tool_cm, axes)
        if m.kind == "jog":
            self._motion = None
            return [p.GripObject(), p.GripClosed()]
        m.start, m.t0 = self._true.copy(), self._now
        m.velocity[GRIPPER] = 0.0
        m.target[GRIPPER] = self._true[GRIPPER]
        return []

    def _release(self) -> None:
        tool_cm, axes = self._tool(self._true)
        table_z = float(self.scene.table_z_cm) if self.scene is not None else -math.inf
        fall_to = table_z if self.settings.released_objects_fall else None
        self._cubes.release(self._now, tool_cm, axes, fall_to)

    def held_sample(self) -> ObjectEvent | None:
        """The held object's centre now, as a `held` record line (None: nothing held)."""
        if self._cubes.held is None:
            return None  # (without the tool's pose: the record asks 50 times a second)
        held = next((o for o in self.objects() if o.held), None)
        return None if held is None else ObjectEvent(self._now, held.name, "held", held.center_cm)

    # ---- collisions -------------------------------------------------------------------

    def _sample_collisions(self, m: _Motion, t_a: float, t_b: float) -> None:
        if self.scene is None or t_b <= self._last_collision_t:
            return
        step = self.settings.collision_step_s
        k0 = math.floor(max(t_a, self._last_collision_t) / step) + 1
        k1 = math.floor(t_b / step)
        times = [k * step for k in range(k0, k1 + 1)]
        if not times:
            return
        true = np.array([self._position_at(m, t) for t in times])
        self.check_collisions(times, true)
        self._last_collision_t = t_b

    def check_collisions(self, times: Sequence[float], true_counts: np.ndarray) -> None:
        """Record every penetration of the arm's capsules at the given poses (true counts)."""
        assert self.scene is not None
        angles = joint_angles_deg(self.arm.calibration, true_counts)
        pts = self.arm.link_points(angles[:, :4])  # (N, 4, 3)
        radii = self.arm.radii
        link_r = (radii.upper_arm_cm, radii.forearm_cm, radii.gripper_cm)
        table_z = float(self.scene.table_z_cm)
        centers = np.asarray(self.scene.obstacles.centers_cm, dtype=float).reshape(-1, 3)
        radii_cm = np.asarray(self.scene.obstacles.radii_cm, dtype=float).reshape(-1)
        if len(centers) != len(radii_cm):
            raise ValueError(f"{len(centers)} obstacle centres but {len(radii_cm)} radii")
        found: list[CollisionEvent] = []
        # every link's distance to every sphere at once: (N, link, sphere)
        dist = contact.segments_points_distance(
            pts[:, :-1, :].reshape(-1, 3), pts[:, 1:, :].reshape(-1, 3), centers
        ).reshape(len(times), len(LINKS), len(centers))
        for li, name in enumerate(LINKS):
            a, b = pts[:, li, :], pts[:, li + 1, :]
            depth_table = table_z - (np.minimum(a[:, 2], b[:, 2]) - link_r[li])
            for n in np.nonzero(depth_table > 0)[0]:
                found.append(CollisionEvent(times[int(n)], name, None, float(depth_table[n])))
            for oi, r in enumerate(radii_cm):
                depth = link_r[li] + float(r) - dist[:, li, oi]
                for n in np.nonzero(depth > 0)[0]:
                    found.append(CollisionEvent(times[int(n)], name, oi, float(depth[n])))
        held = self._cubes.held
        if held is not None:
            at, axes = self._cubes.held_poses(held, pts[:, 3, :], tool_axes(angles))
            found += self._held_collisions(times, held, at, axes, centers, radii_cm)
        found += self._knocks(times, true_counts, pts, link_r)
        self.collisions += sorted(found, key=lambda e: e.t)

    def _held_collisions(
        self,
        times: Sequence[float],
        held: Cube,
        at: np.ndarray,
        axes: np.ndarray,
        centers: np.ndarray,
        radii_cm: np.ndarray,
    ) -> list[CollisionEvent]:
        """The held cube (at its poses `at`, `axes`) against the table and the spheres."""
        assert self.scene is not None
        half = held.half_cm
        depths: list[tuple[int | None, np.ndarray]] = [
            (None, float(self.scene.table_z_cm) - contact.lowest_z(at, axes, half))
        ]
        for oi, (c, r) in enumerate(zip(centers, radii_cm, strict=True)):
            depths.append((oi, contact.sphere_depth(at, axes, half, c, float(r))))
        return [
            CollisionEvent(times[int(n)], HELD_OBJECT, hit, float(depth[n]), held=held.name)
            for hit, depth in depths
            for n in np.nonzero(depth > contact.TOUCH_CM)[0]
        ]

    def _knocks(
        self,
        times: Sequence[float],
        true_counts: np.ndarray,
        pts: np.ndarray,
        link_r: tuple[float, float, float],
    ) -> list[CollisionEvent]:
        """The links against the standing cubes; while the gripper is wider than a cube, its
        last `finger_length_cm` (the open fingers) pass around it."""
        if not self._cubes.standing:
            return []
        wrist, tip = pts[:, 2, :], pts[:, 3, :]
        length = np.linalg.norm(tip - wrist, axis=1, keepdims=True)
        keep = np.clip(1.0 - self.settings.finger_length_cm / np.maximum(length, 1e-9), 0.0, 1.0)
        palm = wrist + keep * (tip - wrist)
        found: list[CollisionEvent] = []
        for cube in self._cubes.standing:
            # (half a count's slack: the fingers meet it at a sample's float rounding)
            fingers_around = true_counts[:, GRIPPER] >= self._width_counts(cube) - 0.5
            for li, name in enumerate(LINKS):
                a, b = pts[:, li, :], pts[:, li + 1, :]
                if name == "gripper":
                    b = np.where(fingers_around[:, None], palm, b)
                depth = contact.capsule_depth(
                    a, b, link_r[li], cube.center_cm, cube.axes, cube.half_cm
                )
                found += [
                    CollisionEvent(times[int(n)], name, None, float(depth[n]), knocked=cube.name)
                    for n in np.nonzero(depth > contact.TOUCH_CM)[0]
                ]
        return found

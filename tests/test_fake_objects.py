"""The fake robot's objects: a cube gripped, carried, released and set down, its collisions,
and the record that says where each one ended (the pure core, then over a real pty)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import serial
from numpy.typing import ArrayLike

from drivers.labvolt5250.model import ArmModel
from drivers.labvolt5250.protocol import (
    End,
    GetPos,
    GripClosed,
    GripObject,
    Move,
    Ok,
    Position,
    Reply,
    Run,
)
from fake_robot.controller import HELD_OBJECT, Controller, FakeRobotSettings
from fake_robot.server import FakeRobotServer
from planner.scene import Obstacles, Scene, SceneObject
from tests.fixtures_fake_robot import FAST_CONTROLLER
from tests.test_fake_controller import homed

ARM = ArmModel()
FAST = FakeRobotSettings(hardhome_duration_s=1.0)
CUBE = np.array([40.0, 0.0, 1.0])  # a 2 cm cube standing on the table
UP_10, UP_1_5 = np.array([0.0, 0.0, 10.0]), np.array([0.0, 0.0, 1.5])
WIDTH_COUNTS = round(20.0 * ARM.calibration.gripper.counts_per_unit)
Counts = tuple[int, int, int, int, int, int]


def at(xyz: ArrayLike, gripper_mm: float) -> Counts:
    """The counts of the tool point at xyz, pointing down, the gripper that wide."""
    (pose,) = ARM.ik(np.asarray(xyz, dtype=float), -90.0, gripper_mm=gripper_mm)
    return ARM.to_counts(pose)


def turned(counts: Counts, base_deg: float) -> Counts:
    """The same pose with the base turned to base_deg: the tool point on a level circle."""
    g, wr, wp, el, sh, _ = counts
    return (g, wr, wp, el, sh, ARM.calibration.base.to_counts(base_deg))


def scene(
    *cubes: SceneObject, obstacles: Obstacles | None = None, table_z_cm: float = 0.0
) -> Scene:
    return Scene(
        start_cm=np.zeros(3),
        goal_cm=np.ones(3),
        obstacles=obstacles or Obstacles.none(),
        table_z_cm=table_z_cm,
        objects=cubes,
    )


def go(c: Controller, counts: Counts, t: float) -> float:
    """RUN to the counts and wait for >END; returns the time it came."""
    if c.handle(Run(99, counts), t) == [End()]:
        return t  # already there
    for step in range(1, 4000):
        if c.advance(t + step * 0.01) == [End()]:
            return t + step * 0.01
    raise AssertionError("no >END")


def close(c: Controller, t: float) -> list[Reply]:
    """`MOVE 60 0 -1` (the gripper closes): what follows its >OK."""
    out = c.handle(Move(60, 0, -1), t)
    assert out[0] == Ok()
    return out[1:] + c.advance(t + 20.0)


def knocks(c: Controller) -> list[str | None]:
    return [e.knocked for e in c.collisions if e.knocked is not None]


def gripped(settings: FakeRobotSettings = FAST, **kw: object) -> tuple[Controller, float]:
    """A controller that has gripped the cube at CUBE with `MOVE 60 0 -1`."""
    c = homed(settings, **kw)
    t = go(c, at(CUBE + UP_10, 60), 5.0)
    t = go(c, at(CUBE, 60), t)
    assert close(c, t) == [GripObject(), GripClosed()]
    return c, t + 20.0


def test_a_close_with_a_cube_between_the_fingers_stops_at_its_width() -> None:
    c, t = gripped(scene=scene(SceneObject("cube", tuple(CUBE))))
    assert c.counts[0] == WIDTH_COUNTS
    (reading,) = c.handle(GetPos(), t)
    assert isinstance(reading, Position) and reading.counts[0] == WIDTH_COUNTS
    assert [(e.name, e.change) for e in c.object_events] == [
        ("cube", "placed"),
        ("cube", "grasped"),
    ]
    assert c.objects()[0].held and knocks(c) == []  # the open fingers went around it
    # closing again, by MOVE or by RUN, never closes past the cube
    assert close(c, t) == [GripObject(), GripClosed()]
    assert c.counts[0] == WIDTH_COUNTS
    go(c, at(CUBE, 0), t + 20.0)
    assert c.counts[0] == WIDTH_COUNTS


def test_a_close_with_no_cube_closes_fully_as_before() -> None:
    away = SceneObject("away", (40.0, 20.0, 1.0))
    c = homed(scene=scene(away))
    t = go(c, at(CUBE + UP_10, 60), 5.0)
    t = go(c, at(CUBE + UP_1_5, 60), t)  # 1.5 cm above the centre: beyond the tolerance
    c2 = homed(scene=scene(SceneObject("cube", tuple(CUBE))))
    t2 = go(c2, at(CUBE + UP_10, 60), 5.0)
    t2 = go(c2, at(CUBE + UP_1_5, 60), t2)
    for ctl, when in ((c, t), (c2, t2)):
        assert close(ctl, when) == [GripClosed()]
        assert ctl.counts[0] == 0
        assert [e.change for e in ctl.object_events] == ["placed"]
    # a wider tolerance (a setting) takes the second one
    wide = FakeRobotSettings(hardhome_duration_s=1.0, grasp_tolerance_cm=2.0)
    c3 = homed(wide, scene=scene(SceneObject("cube", tuple(CUBE))))
    t3 = go(c3, at(CUBE + UP_10, 60), 5.0)
    t3 = go(c3, at(CUBE + UP_1_5, 60), t3)
    assert close(c3, t3) == [GripObject(), GripClosed()]


def test_a_run_closing_on_a_cube_grips_it_and_ends() -> None:
    c = homed(scene=scene(SceneObject("cube", tuple(CUBE))))
    t = go(c, at(CUBE + UP_10, 60), 5.0)
    t = go(c, at(CUBE, 60), t)
    go(c, at(CUBE, 0), t)  # the gripper's setpoint fully closed: it stops at the cube
    assert c.counts[0] == WIDTH_COUNTS and c.objects()[0].held


def test_the_held_cube_keeps_its_pose_in_the_tool_frame() -> None:
    off = CUBE + np.array([0.5, 0.0, 0.0])  # half a centimetre off the tool point, along x
    c, t = gripped(scene=scene(SceneObject("cube", tuple(off))))
    target = np.array([0.0, 40.0, 11.0])  # the base turned 90 degrees, 10 cm up
    t = go(c, at(target, 0), t)
    (obj,) = c.objects()
    # pointing down, the base's turn takes the offset from x to y
    assert np.allclose(obj.center_cm, target + np.array([0.0, 0.5, 0.0]), atol=1e-3)
    assert obj.held and c.counts[0] == WIDTH_COUNTS


@pytest.mark.parametrize("opening", ["move", "run"])
def test_opening_releases_the_cube_where_it_is(opening: str) -> None:
    c, t = gripped(scene=scene(SceneObject("cube", tuple(CUBE))))
    high = np.array([30.0, 10.0, 12.0])
    t = go(c, at(high, 0), t)
    if opening == "move":
        assert c.handle(Move(60, 0, 1), t) == [Ok()]
        c.advance(t + 10.0)
    else:
        go(c, at(high + UP_10, 30), t)
    assert [e.change for e in c.object_events] == ["placed", "grasped", "released"]
    (obj,) = c.objects()
    assert not obj.held and np.allclose(obj.center_cm, high, atol=1e-3)


@pytest.mark.parametrize("opening", ["move", "run"])
def test_opening_sets_the_cube_down_on_the_table_if_released_objects_fall(opening: str) -> None:
    falling = FAST.model_copy(update={"released_objects_fall": True})
    c, t = gripped(falling, scene=scene(SceneObject("cube", tuple(CUBE))))
    high = np.array([30.0, 10.0, 12.0])
    t = go(c, at(high, 0), t)
    if opening == "move":
        assert c.handle(Move(60, 0, 1), t) == [Ok()]
        assert c.advance(t + 10.0) == []  # fully open: the real gripper says nothing
    else:  # a RUN to a wider gripper, the arm moving on: released where the fingers opened
        go(c, at(high + UP_10, 30), t)
    events = c.object_events
    assert [e.change for e in events] == ["placed", "grasped", "released", "set_down"]
    released, down = events[2], events[3]
    assert np.allclose(released.center_cm, high, atol=1e-3)
    assert np.allclose(down.center_cm, [30.0, 10.0, 1.0], atol=1e-3)
    assert down.dropped_cm == pytest.approx(11.0, abs=1e-3)
    (obj,) = c.objects()
    assert not obj.held and obj.center_cm == down.center_cm
    assert c.counts[0] > WIDTH_COUNTS


def test_the_held_cube_collides_with_an_obstacle_and_the_table() -> None:
    big = SceneObject("big", (40.0, 0.0, 3.0), size_cm=6.0)  # sticks out of the gripper
    # a small sphere under the level circle the tool sweeps at z = 13: the cube's bottom (3 cm
    # below the tool point) reaches half a centimetre into it, the gripper's capsule (2 cm) not
    on_way = 40.0 * np.array([np.cos(np.radians(15)), -np.sin(np.radians(15)), 0.0])
    ball = Obstacles(np.array([on_way + np.array([0.0, 0.0, 9.5])]), np.array([1.0]))
    c = homed(scene=scene(big, obstacles=ball))
    t = go(c, at([40.0, 0.0, 13.0], 80), 5.0)
    t = go(c, at([40.0, 0.0, 3.0], 80), t)
    assert close(c, t) == [GripObject(), GripClosed()]
    up = at([40.0, 0.0, 13.0], 0)
    t = go(c, up, t + 20.0)
    before = len(c.collisions)
    t = go(c, turned(up, -30.0), t)
    hits = c.collisions[before:]
    assert hits and {(h.link, h.held, h.obstacle) for h in hits} == {(HELD_OBJECT, "big", 0)}
    assert max(h.depth_cm for h in hits) == pytest.approx(0.5, abs=0.01)
    depth = hits[0].as_dict()["depth_cm"]
    assert hits[0].as_dict() == {
        "link": HELD_OBJECT, "held": "big", "obstacle": 0, "depth_cm": depth
    }  # fmt: skip
    before = len(c.collisions)
    low = at([40.0 * np.cos(np.radians(30)), -20.0, 2.5], 0)  # its bottom 0.5 cm into the table
    go(c, low, t)
    table = [h for h in c.collisions[before:] if h.held == "big" and h.obstacle is None]
    assert table and table[-1].as_dict()["obstacle"] == "table"
    assert max(h.depth_cm for h in table) == pytest.approx(0.5, abs=0.1)


def test_the_arm_knocking_a_standing_cube_is_a_collision_naming_it() -> None:
    cube = SceneObject("cube", (30.0, 30.0, 12.0))  # on the closed gripper's way, in the air
    c = homed(scene=scene(cube))
    start = at([30.0 * np.sqrt(2), 0.0, 12.0], 0)
    t = go(c, start, 5.0)
    go(c, turned(start, 90.0), t)  # the base sweeps the tool through the cube
    hits = [e for e in c.collisions if e.knocked is not None]
    assert hits and {(h.link, h.knocked) for h in hits} == {("gripper", "cube")}
    depth = hits[0].as_dict()["depth_cm"]
    assert hits[0].as_dict() == {"link": "gripper", "knocked": "cube", "depth_cm": depth}
    assert [e.change for e in c.object_events] == ["placed"]  # it does not move
    assert c.objects()[0].center_cm == (30.0, 30.0, 12.0)


def _ask(port: serial.Serial, line: bytes, until: bytes | None = None) -> list[bytes]:
    """Write a line; read reply lines until one starts with `until` (or one line)."""
    port.write(line + b"\r")
    out: list[bytes] = []
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        got = port.readline().strip()
        if got:
            out.append(got)
            if until is None or got.startswith(until):
                return out
    raise AssertionError(f"no reply to {line!r}: {out}")


def _run(counts: Counts) -> bytes:
    return b"RUN 99 0 " + " ".join(map(str, counts)).encode() + b" 0 1"


@pytest.mark.process
def test_over_a_pty_a_client_grips_moves_and_releases_a_cube(tmp_path: Path) -> None:
    link, record = tmp_path / "lv5250", tmp_path / "record.jsonl"
    goal = np.array([20.0, -30.0, 6.0])
    with (
        FakeRobotServer(
            link,
            baud=0,
            settings=FAST_CONTROLLER.model_copy(update={"released_objects_fall": True}),
            scene=scene(SceneObject("cube", tuple(CUBE))),
            record=record,
        ) as server,
        serial.Serial(str(link), 9600, timeout=0.2) as port,
    ):
        assert _ask(port, b"REMOTE") == [b">OK"]
        assert _ask(port, b"HARDHOME", until=b">END")[-1] == b">END"
        assert _ask(port, _run(at(CUBE + UP_10, 60))) == [b">END"]
        assert _ask(port, _run(at(CUBE, 60))) == [b">END"]
        assert _ask(port, b"MOVE 60 0 -1", until=b">GRIP_CLOSED") == [
            b">OK",
            b">GRIP_OBJECT",
            b">GRIP_CLOSED",
        ]
        assert _ask(port, b"GET POS")[0].split()[1] == str(WIDTH_COUNTS).encode()
        assert _ask(port, _run(at(goal, 0))) == [b">END"]
        time.sleep(0.1)  # a few held samples
        assert _ask(port, b"MOVE 60 0 1") == [b">OK"]
        assert _ask(port, b"STOP") == [b">OK"]
        (state,) = server.state()["objects"]
        assert state["name"] == "cube" and not state["held"]
    lines = [json.loads(x) for x in record.read_text().splitlines()]
    changes = [x["object"] for x in lines if "object" in x]
    assert [o["change"] for o in changes if o["change"] != "held"] == [
        "placed",
        "grasped",
        "released",
        "set_down",
    ]
    assert any(o["change"] == "held" for o in changes)
    last = {o["name"]: o["center_cm"] for o in changes}  # the record alone: the last of each
    assert np.allclose(last["cube"], [20.0, -30.0, 1.0], atol=1e-3)
    assert changes[-1]["dropped_cm"] == pytest.approx(5.0, abs=1e-3)
    assert not [x for x in lines if "collision" in x and "knocked" in x["collision"]]

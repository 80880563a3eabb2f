"""The objects of the scene (cubes): where each stands, which one the gripper holds, where a
released one comes to rest, and every change on record.

Pure state: the controller decides when a grasp or a release happens and hands in the tool's
pose then. A held cube keeps its pose in the tool frame from the moment of the grasp; a
released one is set straight down onto the table below, whatever lies between (the fake robot
is not a physics engine: no falling over, no sliding, no landing on an obstacle or another
cube), keeping the orientation it had in the gripper.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike

from fake_robot.contact import lowest_z


class ObjectLike(Protocol):
    """What the controller needs of planner.scene.SceneObject (structural: no planner import)."""

    @property
    def name(self) -> str: ...
    @property
    def center_cm(self) -> ArrayLike: ...
    @property
    def size_cm(self) -> float: ...


ObjectChange = Literal["placed", "grasped", "held", "released", "set_down"]
"""`placed`: where the scene puts it (t = 0); `grasped`/`released`: the fingers closed on it /
opened; `held`: a sample while carried; `set_down`: where it came to rest on the table."""

Xyz = tuple[float, float, float]


def _xyz(p: np.ndarray) -> Xyz:
    return (float(p[0]), float(p[1]), float(p[2]))


@dataclass(frozen=True)
class ObjectEvent:
    """An object's centre when its state changed (or while carried), for the record."""

    t: float
    name: str
    change: ObjectChange
    center_cm: Xyz
    dropped_cm: float | None = None  # set_down: how far it was set down

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {
            "name": self.name,
            "change": self.change,
            "center_cm": [round(x, 4) for x in self.center_cm],
        }
        if self.dropped_cm is not None:
            out["dropped_cm"] = round(self.dropped_cm, 4)
        return out


@dataclass(frozen=True)
class ObjectState:
    """Where an object is now, and whether the gripper holds it."""

    name: str
    center_cm: Xyz
    held: bool


@dataclass(frozen=True)
class Grip:
    """A held cube's pose in the tool frame, fixed at the grasp."""

    center_cm: np.ndarray  # (3,)
    axes: np.ndarray  # (3, 3)


@dataclass
class Cube:
    """One object: while standing, its centre and axes in the base frame; while held, `grip`."""

    name: str
    size_cm: float
    center_cm: np.ndarray
    axes: np.ndarray
    grip: Grip | None = None

    @property
    def half_cm(self) -> float:
        return self.size_cm / 2.0

    @property
    def width_mm(self) -> float:
        """The gripper's width when its fingers close on it."""
        return self.size_cm * 10.0


class Cubes:
    """Every object of the scene; at most one held."""

    def __init__(self, objects: Sequence[ObjectLike]) -> None:
        self.all = [
            Cube(
                o.name, float(o.size_cm), np.asarray(o.center_cm, dtype=float).reshape(3), np.eye(3)
            )
            for o in objects
        ]
        self.events = [ObjectEvent(0.0, c.name, "placed", _xyz(c.center_cm)) for c in self.all]

    @property
    def held(self) -> Cube | None:
        return next((c for c in self.all if c.grip is not None), None)

    @property
    def standing(self) -> list[Cube]:
        return [c for c in self.all if c.grip is None]

    def grasp(self, cube: Cube, t: float, tool_cm: np.ndarray, tool_axes: np.ndarray) -> None:
        assert self.held is None, "the gripper holds one object at most"
        cube.grip = Grip(tool_axes.T @ (cube.center_cm - tool_cm), tool_axes.T @ cube.axes)
        self.events.append(ObjectEvent(t, cube.name, "grasped", _xyz(cube.center_cm)))

    def held_poses(
        self, cube: Cube, tool_cm: np.ndarray, tool_axes: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """A held cube's centres (N, 3) and axes (N, 3, 3) at tool poses (N, 3), (N, 3, 3)."""
        assert cube.grip is not None
        centers = tool_cm + np.einsum("nij,j->ni", tool_axes, cube.grip.center_cm)
        axes = np.einsum("nij,jk->nik", tool_axes, cube.grip.axes)
        return centers, axes

    def release(
        self, t: float, tool_cm: np.ndarray, tool_axes: np.ndarray, table_z_cm: float | None
    ) -> None:
        """The fingers open: the held cube stays where it is, or (`table_z_cm` given) is set
        down on the table below."""
        cube = self.held
        assert cube is not None
        centers, axes = self.held_poses(cube, tool_cm[None, :], tool_axes[None, :, :])
        cube.grip, cube.center_cm, cube.axes = None, centers[0], axes[0]
        self.events.append(ObjectEvent(t, cube.name, "released", _xyz(cube.center_cm)))
        if table_z_cm is None:
            return
        drop = float(lowest_z(centers, axes, cube.half_cm)[0]) - table_z_cm
        if drop > 0:
            cube.center_cm = cube.center_cm - np.array([0.0, 0.0, drop])
            self.events.append(ObjectEvent(t, cube.name, "set_down", _xyz(cube.center_cm), drop))

    def now(self, t: float, tool_cm: np.ndarray, tool_axes: np.ndarray) -> list[ObjectState]:
        """Every object's centre at the tool pose of time t."""
        out = []
        for c in self.all:
            center = c.center_cm
            if c.grip is not None:
                center = self.held_poses(c, tool_cm[None, :], tool_axes[None, :, :])[0][0]
            out.append(ObjectState(c.name, _xyz(center), c.grip is not None))
        return out

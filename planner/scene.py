"""Scenes: start, goal, spherical obstacles, the table plane and the objects to handle, read
from TOML.

Validation is strict because a scene file is user input that ends up moving an arm: unknown
keys (a misspelt `margin_cm` must not be silently ignored), wrong types, NaN or infinite
numbers, and geometrically impossible tasks (start or goal inside an obstacle) all raise
`SceneError` with a one-line message naming the problem. Reachability needs the arm model and
is checked by the planner.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from planner.input_errors import first_problem
from planner.presets import Preset
from planner.workspace import CoordinateCm, DiameterCm, LengthCm, SizeCm

FloatArray = NDArray[np.float64]

Finite = Annotated[float, Field(allow_inf_nan=False)]
# a point of the workspace: three coordinates, each within the workspace bound
Vec3 = Annotated[list[CoordinateCm], Field(min_length=3, max_length=3)]


class SceneError(ValueError):
    """A scene file or dict that cannot be planned; the message is one line for a person."""


class TooManyObstacles(SceneError):
    """A scene with more obstacles than its reader accepts (the daemon: `api.max_obstacles`,
    the bound of `cmd/scene` too)."""

    def __init__(self, count: int, limit: int, where: str = "") -> None:
        super().__init__(f"{where}the scene has {count} obstacles; at most {limit}")
        self.count, self.limit = count, limit


# an `[[obstacles]]` table header at the start of a line: counted in the text before it is
# parsed, since parsing a file of 200,000 spheres takes longer than refusing it should
_OBSTACLE_HEADER = re.compile(r"^[ \t]*\[\[[ \t]*obstacles[ \t]*\]\]", re.MULTILINE)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class PlannerSettings(_Strict):
    """The optional [planner] table; None means "the preset decides". `swarm`, `iterations`
    and `degree` (of its one Bézier curve) are the paper preset's; `default` plans a spline
    whose spans the scene decides, and needs no seed."""

    preset: Preset = "default"
    margin_cm: LengthCm | None = None
    seed: Annotated[int, Field(ge=0)] = 0
    swarm: Annotated[int, Field(ge=2, le=100_000)] | None = None
    iterations: Annotated[int, Field(ge=1, le=100_000)] | None = None
    degree: Annotated[int, Field(ge=2, le=20)] | None = None
    whole_arm: bool = True

    @field_validator("margin_cm", mode="before")
    @classmethod
    def _int_ok(cls, v: Any) -> Any:
        # TOML writes 1 for 1.0; accept integers for lengths, nothing else loosely.
        return float(v) if isinstance(v, int) and not isinstance(v, bool) else v


def _floatify(v: Any) -> Any:
    if isinstance(v, bool):
        return v
    if isinstance(v, int):
        return float(v)
    if isinstance(v, list):
        return [_floatify(x) for x in v]
    return v


class _Pose(_Strict):
    xyz_cm: Vec3
    pitch_deg: Finite | None = None

    _f = field_validator("xyz_cm", "pitch_deg", mode="before")(lambda cls, v: _floatify(v))


class _Obstacle(_Strict):
    center_cm: Vec3
    diameter_cm: DiameterCm

    _f = field_validator("center_cm", "diameter_cm", mode="before")(lambda cls, v: _floatify(v))


class _Object(_Strict):
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
    center_cm: Vec3
    size_cm: SizeCm = 2.0

    _f = field_validator("center_cm", "size_cm", mode="before")(lambda cls, v: _floatify(v))


class _Table(_Strict):
    z_cm: CoordinateCm = 0.0

    _f = field_validator("z_cm", mode="before")(lambda cls, v: _floatify(v))


class _Initial(_Strict):
    control_points_cm: Annotated[list[Vec3], Field(min_length=2)]

    _f = field_validator("control_points_cm", mode="before")(lambda cls, v: _floatify(v))


class _SceneFile(_Strict):
    start: _Pose
    goal: _Pose
    obstacles: list[_Obstacle] = []
    objects: list[_Object] = []
    table: _Table = _Table()
    initial: _Initial | None = None
    planner: PlannerSettings = PlannerSettings()


@dataclass(frozen=True, eq=False)
class Obstacles:
    """A scene's obstacles as the paper models every one, a sphere: the centres (N, 3) and
    radii (N,) as arrays, because every consumer (exact clearance, capsule checks, the fake
    robot's collision record) works on all of them at once. Scene files and the wire give
    diameters (`of_diameters`); the arrays are read-only, so one value is shared safely."""

    centers_cm: FloatArray
    radii_cm: FloatArray

    def __post_init__(self) -> None:
        c = np.array(self.centers_cm, dtype=float).reshape(-1, 3)
        r = np.array(self.radii_cm, dtype=float).reshape(-1)
        if c.shape[0] != r.shape[0]:
            raise SceneError(f"{c.shape[0]} obstacle centres but {r.shape[0]} radii")
        for i in range(r.shape[0]):
            if not (np.all(np.isfinite(c[i])) and math.isfinite(r[i]) and r[i] > 0):
                raise SceneError(
                    f"obstacle {i + 1} (centre {c[i].tolist()}, radius {r[i]} cm): "
                    "not a finite positive size"
                )
        c.setflags(write=False)
        r.setflags(write=False)
        object.__setattr__(self, "centers_cm", c)
        object.__setattr__(self, "radii_cm", r)

    @classmethod
    def of_diameters(cls, centers_cm: ArrayLike, diameters_cm: ArrayLike) -> Obstacles:
        return cls(np.asarray(centers_cm, dtype=float), 0.5 * np.asarray(diameters_cm, dtype=float))

    @classmethod
    def none(cls) -> Obstacles:
        return cls(np.zeros((0, 3)), np.zeros(0))

    @property
    def diameters_cm(self) -> FloatArray:
        out: FloatArray = 2.0 * self.radii_cm
        return out

    def __len__(self) -> int:
        return int(self.radii_cm.shape[0])

    def __add__(self, other: Obstacles) -> Obstacles:
        return Obstacles(
            np.vstack([self.centers_cm, other.centers_cm]),
            np.concatenate([self.radii_cm, other.radii_cm]),
        )

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Obstacles)
            and np.array_equal(self.centers_cm, other.centers_cm)
            and np.array_equal(self.radii_cm, other.radii_cm)
        )

    def containing(self, point_cm: ArrayLike, margin_cm: float = 0.0) -> int | None:
        """The index of the first obstacle whose inside, grown by margin_cm, holds the
        point, else None."""
        d = np.linalg.norm(self.centers_cm - np.asarray(point_cm, dtype=float), axis=1)
        inside = np.flatnonzero(d < self.radii_cm + margin_cm)
        return int(inside[0]) if inside.size else None


@dataclass(frozen=True)
class SceneObject:
    """A cube to be handled (the paper's tasks move 2 cm cubes), standing where the file puts
    it, axis-aligned. Not an obstacle: the gripper must reach it, so the planner ignores it;
    the fake robot grips it, carries it and records where it ends."""

    name: str
    center_cm: tuple[float, float, float]
    size_cm: float = 2.0  # the cube's edge

    def __post_init__(self) -> None:
        if not (all(math.isfinite(x) for x in self.center_cm) and math.isfinite(self.size_cm)):
            raise SceneError(f"object {self.name!r}: not a finite position and size")
        if self.size_cm <= 0:
            raise SceneError(f"object {self.name!r}: size_cm must be > 0, got {self.size_cm}")


@dataclass(frozen=True)
class Scene:
    """A planning task. `initial_control_points_cm` is the unoptimised curve (paper's rule:
    start, obstacle centres, goal) when the file does not give one."""

    start_cm: FloatArray
    goal_cm: FloatArray
    obstacles: Obstacles = field(default_factory=Obstacles.none)
    table_z_cm: float = 0.0
    planner: PlannerSettings = field(default_factory=PlannerSettings)
    initial_control_points_cm: FloatArray | None = None
    start_pitch_deg: float | None = None
    goal_pitch_deg: float | None = None
    objects: tuple[SceneObject, ...] = ()

    def initial_curve(self) -> FloatArray:
        """The paper's initial curve: the obstacle centres as inner control points."""
        if self.initial_control_points_cm is not None:
            return np.asarray(self.initial_control_points_cm, dtype=float)
        return np.vstack([self.start_cm, self.obstacles.centers_cm, self.goal_cm])


def _describe(err: ValidationError) -> str:
    """One line naming the key a person wrote: obstacles counted from 1 (as every other
    message counts them), an unknown key with the key it was probably meant to be."""
    problem = first_problem(err, _SceneFile)
    loc, kind = problem.loc, problem.kind
    where = _where(loc)
    if kind == "missing":
        return f"{where}missing key '{loc[-1]}'"
    if kind == "extra_forbidden":
        guess, known = problem.guess, problem.known
        hint = f" (did you mean '{guess}'?)" if guess else f" (known: {', '.join(known)})"
        return f"{where}unknown key '{loc[-1]}'{hint}"
    inner = loc[2:] if where.startswith(("obstacle", "object")) else loc[1:] if where else loc
    name = ".".join(str(p) for p in inner if not isinstance(p, int)) or "scene"
    if kind == "finite_number":
        return f"{where}'{name}' must be a finite number, got {problem.value!r}"
    return f"{where}'{name}': {problem.message} (got {problem.value!r})"


def _where(loc: tuple[Any, ...]) -> str:
    """'obstacle 2: ' for a key of the second [[obstacles]] table ('object 2: ' of
    [[objects]]), '' at the top level."""
    if len(loc) >= 2 and loc[0] in ("obstacles", "objects") and isinstance(loc[1], int):
        return f"{str(loc[0])[:-1]} {loc[1] + 1}: "
    if len(loc) >= 2 and isinstance(loc[0], str) and not isinstance(loc[1], int):
        return f"[{loc[0]}] "
    return ""


def parse_scene(data: dict[str, Any], max_obstacles: int | None = None) -> Scene:
    """Validate a scene dict (as TOML gives it) and build the Scene; more than
    `max_obstacles` obstacles are refused before any is validated."""
    if not isinstance(data, dict):
        raise SceneError("a scene must be a table of keys")
    listed = data.get("obstacles")
    if max_obstacles is not None and isinstance(listed, list) and len(listed) > max_obstacles:
        raise TooManyObstacles(len(listed), max_obstacles)
    try:
        raw = _SceneFile.model_validate(data)
    except ValidationError as err:
        raise SceneError(_describe(err)) from None
    obstacles = Obstacles.of_diameters(
        [o.center_cm for o in raw.obstacles], [o.diameter_cm for o in raw.obstacles]
    )
    start, goal = np.array(raw.start.xyz_cm), np.array(raw.goal.xyz_cm)
    if np.allclose(start, goal, atol=1e-9):
        raise SceneError("start and goal are the same point: nothing to plan")
    for name, p in (("start", start), ("goal", goal)):
        i = obstacles.containing(p)
        if i is not None:
            raise SceneError(
                f"{name} {p.round(3).tolist()} is inside obstacle {i + 1} (centre "
                f"{obstacles.centers_cm[i].round(3).tolist()}, diameter "
                f"{obstacles.diameters_cm[i]:g} cm)"
            )
        if p[2] < raw.table.z_cm:
            raise SceneError(
                f"{name} {p.round(3).tolist()} is below the table (z = {raw.table.z_cm:g})"
            )
    objects = _objects(raw.objects, obstacles, raw.table.z_cm)
    initial = None
    if raw.initial is not None:
        initial = np.array(raw.initial.control_points_cm, dtype=float)
        if not (np.allclose(initial[0], start) and np.allclose(initial[-1], goal)):
            raise SceneError("initial.control_points_cm must begin at start and end at goal")
    return Scene(
        start_cm=start,
        goal_cm=goal,
        obstacles=obstacles,
        table_z_cm=raw.table.z_cm,
        planner=raw.planner,
        initial_control_points_cm=initial,
        start_pitch_deg=raw.start.pitch_deg,
        goal_pitch_deg=raw.goal.pitch_deg,
        objects=objects,
    )


def _objects(
    raw: list[_Object], obstacles: Obstacles, table_z_cm: float
) -> tuple[SceneObject, ...]:
    """The objects, each named once, none inside an obstacle or reaching below the table."""
    out: list[SceneObject] = []
    for i, o in enumerate(raw):
        where = f"object {i + 1} ({o.name!r})"
        taken = next((k for k, other in enumerate(out) if other.name == o.name), None)
        if taken is not None:
            raise SceneError(f"{where}: 'name' is already object {taken + 1}'s")
        c = np.array(o.center_cm)
        j = obstacles.containing(c)
        if j is not None:
            raise SceneError(f"{where}: centre {c.round(3).tolist()} is inside obstacle {j + 1}")
        if c[2] - o.size_cm / 2 < table_z_cm:
            raise SceneError(
                f"{where}: reaches below the table (z = {table_z_cm:g}): its centre is "
                f"{c[2]:g}, its half edge {o.size_cm / 2:g} cm"
            )
        x, y, z = o.center_cm
        out.append(SceneObject(o.name, (x, y, z), o.size_cm))
    return tuple(out)


def load_scene(path: str | Path, max_obstacles: int | None = None) -> Scene:
    """Read and validate a TOML scene file of at most `max_obstacles` obstacles (if given)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise SceneError(f"cannot read scene file {p}: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise SceneError(f"scene file {p} is not UTF-8 text") from None
    try:
        if max_obstacles is not None:
            headers = len(_OBSTACLE_HEADER.findall(text))
            if headers > max_obstacles:
                raise TooManyObstacles(headers, max_obstacles)
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise SceneError(f"not valid TOML: {err}") from None
        return parse_scene(data, max_obstacles)
    except TooManyObstacles as err:
        raise TooManyObstacles(err.count, err.limit, f"{p}: ") from None
    except SceneError as err:
        raise SceneError(f"{p}: {err}") from None

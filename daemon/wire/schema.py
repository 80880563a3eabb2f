"""The wire contract: pydantic models of every message of the Zenoh API (docs/api.md); the
`events` publication's are in daemon/wire/events.py, the table of keys in
daemon/wire/api_table.py.

Requests are strict: unknown fields are refused (a misspelt option must never be silently
ignored), numbers must be finite, a move has exactly one kind of target. `parse_request`
turns any bad payload into a RequestError with a one-line message naming the field.
What the daemon publishes and replies is read leniently (unknown fields ignored), so a
client keeps working against a newer daemon that says more.

No import beyond pydantic (and planner/workspace.py, the workspace bound scene files share,
and planner/presets/__init__.py, the planner's preset names, which import nothing else): any
Python program can use these models (with
daemon/wire/client.py) without the daemon's own dependencies.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Annotated, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from planner.input_errors import first_problem
from planner.presets import Preset
from planner.workspace import CoordinateCm, DiameterCm

ErrorCode = Literal[
    "invalid_request",
    "unreachable",
    "joint_limit",
    "collision",
    "no_path",
    "busy",
    "not_homed",
    "estop_active",
    "link_down",
    "fault",
    "journal_unavailable",
]
ERROR_CODES: tuple[str, ...] = ErrorCode.__args__  # type: ignore[attr-defined]

Mode = Literal["disconnected", "unhomed", "homing", "idle", "moving", "stopping", "estop", "fault"]
FaultKind = Literal[
    "link_down",
    "protocol",
    "controller",
    "limit",
    "following_error",
    "joint_limit",
    "overrun",
    "home_failed",
    "journal",
    "planner",
]
"""Why streaming stopped (`state.fault.code`). `limit` and `following_error` mean the arm may
have lost its position (home again); the others need `cmd/reset` (`journal`: once the journal
writes again). `planner` is a `fault` event only, never a mode: the planner's worker cannot be
kept running (plans are refused `fault` until it is back, said in the journal; nothing to
reset)."""
EVENT_ONLY_FAULTS: frozenset[str] = frozenset({"planner"})
"""Fault codes published as `fault` events that stop nothing: a motion running goes on."""

JointName = Literal["base", "shoulder", "elbow", "wrist_pitch", "wrist_roll"]
"""The joints (drivers/labvolt5250/joints.py JOINTS), spelt out because a type checker reads
a Literal only as written; tests/test_schema.py holds the two equal."""

Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
# a point's name (taught, or a task's), as a person types it on a command line and in a task
# file: a letter or _ first, so that no number reads as a name
PointName = Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_.-]{0,63}$")]
POINT_NAME_RULE = "a letter or _ first, then letters, digits, _ . - (at most 64)"


class Strict(BaseModel):
    """Base of every request: no coercion of strings to numbers, no unknown fields."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


class Message(BaseModel):
    """Base of what the daemon publishes and replies (built by it, read by clients)."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=False)


# ---------------------------------------------------------------- requests


class JointsDeg(Strict):
    """Joint angles in degrees: a move's target, and the pose and setpoint in `state`."""

    base: Finite
    shoulder: Finite
    elbow: Finite
    wrist_pitch: Finite
    wrist_roll: Finite = 0.0


class Target(Strict):
    """A tool point (`xyz_cm`, optional `pitch_deg`), joint angles, or a taught `point`'s
    name (its joints): exactly one."""

    xyz_cm: Vec3 | None = None
    pitch_deg: Annotated[float, Field(ge=-180.0, le=180.0, allow_inf_nan=False)] | None = None
    joints_deg: JointsDeg | None = None
    point: PointName | None = None

    @model_validator(mode="after")
    def _one_kind(self) -> Target:
        given = [v for v in (self.xyz_cm, self.joints_deg, self.point) if v is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of target.xyz_cm, target.joints_deg or target.point")
        if self.pitch_deg is not None and self.xyz_cm is None:
            raise ValueError("target.pitch_deg only goes with target.xyz_cm")
        return self


class MoveOptions(Strict):
    preset: Preset | None = None
    # at least 1 % of the planned speed: slower than that is not a motion but a stall
    speed_scale: Annotated[float, Field(ge=0.01, le=1.0, allow_inf_nan=False)] = 1.0
    replace: bool = False
    # false: no search, the paper's unoptimised curve (one Bézier curve of the start, the
    # obstacles' centres in order and the goal), judged like any plan: refused if not safe
    optimise: bool = True


class MoveRequest(Strict):
    """`cmd/move` and `cmd/plan`."""

    target: Target
    options: MoveOptions = MoveOptions()


class EmptyRequest(Strict):
    """`cmd/home`, `cmd/stop`, `cmd/estop`, `cmd/reset`: no fields (an empty payload is fine)."""


class GripperRequest(Strict):
    action: Literal["open", "close"] | None = None
    mm: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _one_kind(self) -> GripperRequest:
        if (self.action is None) == (self.mm is None):
            raise ValueError("give exactly one of action (open/close) or mm")
        return self


class JogRequest(Strict):
    joint: JointName
    delta_deg: Finite


class Obstacle(Strict):
    """A sphere, as in scene files, and bounded to the same workspace (planner/workspace.py)."""

    center_cm: tuple[CoordinateCm, CoordinateCm, CoordinateCm]
    diameter_cm: DiameterCm


class SceneMessage(Strict):
    """`cmd/scene` request and `scene` reply: the obstacles, as in scene files."""

    obstacles: tuple[Obstacle, ...]

    @classmethod
    def of_arrays(
        cls, centers_cm: Iterable[Iterable[float]], diameters_cm: Iterable[float]
    ) -> SceneMessage:
        """The wire form of obstacles held as arrays (planner.scene.Obstacles: the one
        domain type; the wire keeps no import of the planner)."""
        return cls(
            obstacles=tuple(
                Obstacle(center_cm=_vec3(c), diameter_cm=float(d))
                for c, d in zip(centers_cm, diameters_cm, strict=True)
            )
        )

    def arrays(self) -> tuple[list[tuple[float, float, float]], list[float]]:
        """Centres and diameters, for planner.scene.Obstacles.of_diameters."""
        return [o.center_cm for o in self.obstacles], [o.diameter_cm for o in self.obstacles]


def _vec3(v: Iterable[float]) -> tuple[float, float, float]:
    x, y, z = (float(a) for a in v)
    return (x, y, z)


# ---------------------------------------------------------------- replies


class ErrorInfo(Message):
    code: ErrorCode
    message: str


class FaultInfo(Message):
    """Why the daemon is in `fault`: `code` names the kind (link_down, following_error, ...)."""

    code: FaultKind
    message: str


class PlanSummary(Message):
    # Bezier pieces of degree `piece_degree` joined, each joint point once (piece k is
    # points[k*d : k*d + d + 1]); no `piece_degree`: one Bezier curve of all the points
    control_points_cm: list[tuple[float, float, float]]
    piece_degree: int | None = None
    length_cm: float
    duration_s: float
    min_clearance_cm: float
    arm_clearance_cm: float | None
    plan_time_s: float

    @property
    def planned_for(self) -> str:
        """ "whole arm" or "tool point": what the plan keeps clear. `length_cm` is always the
        tool point's path, planned from the arm's measured pose."""
        return "tool point" if self.arm_clearance_cm is None else "whole arm"


class Reply(Message):
    """Every queryable answers with one of these: ok, or a refusal with its code."""

    ok: bool
    error: ErrorInfo | None = None
    motion_id: str | None = None
    plan: PlanSummary | None = None
    scene: SceneMessage | None = None
    scene_version: int | None = None  # with `scene`: changes every time the scene is set
    # with `cmd/reset`: whether it cleared a latched e-stop or fault (false: nothing was
    # latched, nothing was sent to the controller)
    cleared: bool | None = None
    run_id: str | None = None  # with `cmd/task`: the run its `task_step` events name

    @classmethod
    def refuse(cls, code: ErrorCode, message: str) -> Reply:
        return cls(ok=False, error=ErrorInfo(code=code, message=message))

    def to_json(self) -> bytes:
        return self.model_dump_json(exclude_none=True).encode()


# ---------------------------------------------------------------- publications


class MotionInfo(Message):
    id: str
    progress: Annotated[float, Field(ge=0.0, le=1.0)]


class LinkStats(Message):
    rate_hz: float
    period_jitter_p99_ms: float
    tx_utilization: float
    errors: int


class State(Message):
    seq: int
    stamp: float
    mode: Mode
    joints_deg: JointsDeg | None
    gripper_mm: float | None
    counts: tuple[int, int, int, int, int, int] | None
    tcp_cm: tuple[float, float, float] | None
    setpoint_deg: JointsDeg | None
    motion: MotionInfo | None
    fault: FaultInfo | None
    link: LinkStats


# ---------------------------------------------------------------- parsing

M = TypeVar("M", bound=BaseModel)


class RequestError(ValueError):
    """A request payload that cannot be accepted; `code` is always invalid_request."""

    code: ErrorCode = "invalid_request"


def parse_request(model: type[M], payload: bytes | str | None) -> M:
    """Validate one JSON object; an empty payload means `{}`.

    pydantic's own JSON parser does all of it (no second parse): it refuses NaN and
    infinities, and nesting deeper than its recursion limit, with a ValidationError rather
    than a RecursionError, so any payload ends as the request or a RequestError.
    """
    data = payload.encode() if isinstance(payload, str) else payload
    if data is None or not data.strip():
        data = b"{}"
    try:
        return model.model_validate_json(data)
    except ValidationError as exc:
        raise RequestError(describe(exc)) from None


def describe(err: ValidationError) -> str:
    """One line naming the bad field, e.g. `options.speed_scale: ...`."""
    problem = first_problem(err)
    loc, msg = problem.path, problem.message
    match problem.kind:
        case "extra_forbidden":
            msg = "unknown field"
        case "model_type" if not loc:
            msg = "the payload must be a JSON object"
        case "json_invalid":
            msg = "the payload is not valid JSON: " + msg.removeprefix("Invalid JSON: ")
    return f"{loc}: {msg}" if loc else msg

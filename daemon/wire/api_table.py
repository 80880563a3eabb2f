"""The API's keys in one table: each key under `labvolt/<robot>/`, what it is, the model a
client sends it and the model that comes back.

The client (daemon/wire/client.py) asks through it, the daemon declares its queryables and
parses every request by it (daemon/api.py, daemon/handlers.py), and docs/api.md's key table is
held equal to it (tests/test_api_table.py): a key, or a key's model, changes here or nowhere.
No import beyond pydantic and the wire's models.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from pydantic import BaseModel, TypeAdapter

from daemon.wire.events import EVENT, Event
from daemon.wire.points import ForgetRequest, PointsReply, TeachRequest
from daemon.wire.schema import (
    EmptyRequest,
    GripperRequest,
    JogRequest,
    MoveRequest,
    Reply,
    SceneMessage,
    State,
)
from daemon.wire.task import Task

Req = TypeVar("Req", bound=BaseModel)
T = TypeVar("T")


@dataclass(frozen=True)
class Query(Generic[Req]):
    """A queryable: one `request` in, exactly one `reply` out."""

    key: str
    request: type[Req]
    reply: type[Reply] = Reply


@dataclass(frozen=True)
class Publication(Generic[T]):
    """What the daemon puts on `key`: `model` (named `name` in docs/api.md) each time."""

    key: str
    model: TypeAdapter[T]
    name: str

    def parse(self, data: bytes) -> T:
        return self.model.validate_json(data)


@dataclass(frozen=True)
class Token:
    """A liveliness token: present while the daemon runs; no payload."""

    key: str


STATE = Publication("state", TypeAdapter(State), "State")
EVENTS: Publication[Event] = Publication("events", EVENT, "Event")
MOVE = Query("cmd/move", MoveRequest)
PLAN = Query("cmd/plan", MoveRequest)
HOME = Query("cmd/home", EmptyRequest)
STOP = Query("cmd/stop", EmptyRequest)
ESTOP = Query("cmd/estop", EmptyRequest)  # its payload is never parsed: an e-stop is never refused
RESET = Query("cmd/reset", EmptyRequest)
GRIPPER = Query("cmd/gripper", GripperRequest)
JOG = Query("cmd/jog", JogRequest)
SCENE = Query("scene", EmptyRequest)  # read-only, its payload unread
SET_SCENE = Query("cmd/scene", SceneMessage)
TEACH = Query("cmd/teach", TeachRequest, PointsReply)
POINTS = Query("cmd/points", EmptyRequest, PointsReply)
FORGET = Query("cmd/forget", ForgetRequest, PointsReply)
TASK = Query("cmd/task", Task)
ALIVE = Token("alive")

ApiKey = Publication[Any] | Query[Any] | Token
KEYS: tuple[ApiKey, ...] = (
    STATE, EVENTS, MOVE, PLAN, HOME, STOP, ESTOP, RESET, GRIPPER, JOG, SCENE, SET_SCENE,
    TEACH, POINTS, FORGET, TASK, ALIVE,
)  # fmt: skip
"""Every key, in docs/api.md's order."""
QUERIES: tuple[Query[Any], ...] = tuple(k for k in KEYS if isinstance(k, Query))
COMMANDS: tuple[Query[Any], ...] = tuple(q for q in QUERIES if q is not SCENE)
"""The queries the daemon's handlers answer (`scene` is answered from its cached reply)."""
COMMAND_KEYS: tuple[str, ...] = tuple(q.key for q in COMMANDS)
_BY_KEY: dict[str, Query[Any]] = {q.key: q for q in QUERIES}


def query(key: str) -> Query[Any]:
    """The query at `key` (a KeyError names the keys there are)."""
    try:
        return _BY_KEY[key]
    except KeyError:
        raise KeyError(f"{key!r} is no query of the API: {', '.join(_BY_KEY)}") from None

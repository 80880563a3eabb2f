"""docs/api.md's key table is daemon/wire/api_table.py's: the same keys in the same order, of
the same kind, with the same models; and the table's models are the ones the wire parses."""

from __future__ import annotations

from typing import assert_never

import pytest

from daemon.wire.api_table import (
    COMMAND_KEYS,
    COMMANDS,
    EVENTS,
    KEYS,
    QUERIES,
    SCENE,
    STATE,
    ApiKey,
    Publication,
    Query,
    Token,
    query,
)
from daemon.wire.events import HomedEvent
from daemon.wire.schema import JointsDeg, LinkStats, State
from tests.conftest import REPO


def _docs_rows() -> list[tuple[str, str, str]]:
    """(key, kind, models) of every row of docs/api.md's `## Keys` table."""
    text = (REPO / "docs" / "api.md").read_text()
    section = text.split("## Keys\n", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        if line.startswith("| `"):
            key, kind, models, _content = (c.strip() for c in line.strip("|").split("|", 3))
            rows.append((key.strip("`"), kind, models))
    return rows


def _kind(k: ApiKey) -> str:
    match k:
        case Publication():
            return "publication"
        case Query():
            return "query"
        case Token():
            return "liveliness token"
        case _:
            assert_never(k)


def _models(k: ApiKey) -> str:
    match k:
        case Publication(name=name):
            return f"`{name}`"
        case Query(request=request, reply=reply):
            return f"`{request.__name__}` → `{reply.__name__}`"
        case Token():
            return "–"
        case _:
            assert_never(k)


def test_the_docs_key_table_is_the_code_table() -> None:
    rows = _docs_rows()
    assert [key for key, _, _ in rows] == [k.key for k in KEYS]
    for (key, kind, models), k in zip(rows, KEYS, strict=True):
        assert kind.split(",")[0] == _kind(k), key
        assert models == _models(k), key


def test_queries_and_commands() -> None:
    assert [q.key for q in QUERIES] == [k.key for k in KEYS if isinstance(k, Query)]
    assert SCENE in QUERIES and SCENE not in COMMANDS
    assert tuple(q.key for q in COMMANDS) == COMMAND_KEYS
    assert all(q.key.startswith("cmd/") for q in COMMANDS)
    assert len({k.key for k in KEYS}) == len(KEYS)
    assert query("cmd/move").key == "cmd/move"
    with pytest.raises(KeyError, match="no query of the API"):
        query("cmd/teleport")


def test_publications_parse_their_models() -> None:
    link = LinkStats(rate_hz=10.0, period_jitter_p99_ms=0.1, tx_utilization=0.2, errors=0)
    st = State(
        seq=1, stamp=2.0, mode="idle", joints_deg=JointsDeg(base=0, shoulder=90, elbow=0,
        wrist_pitch=-45), gripper_mm=None, counts=None, tcp_cm=None, setpoint_deg=None,
        motion=None, fault=None, link=link,
    )  # fmt: skip
    assert STATE.parse(st.model_dump_json().encode()) == st
    ev = HomedEvent(seq=3, stamp=4.0)
    assert EVENTS.parse(ev.model_dump_json().encode()) == ev

"""The `events` publication typed (daemon/wire/events.py) says on the wire exactly what the
daemon said when `details` was a plain dict: the same kinds, the same details keys in the
same order, the same values. The JSON below is what the dict-based daemon published (its
events captured from `Daemon._on_loop_event`, the stamp set to 0), so a client that reads
`details` as a JSON object never sees a difference."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from pydantic import ValidationError

from daemon.config import load_config
from daemon.loop_events import (
    Connected,
    EstopSeen,
    Fault,
    Homed,
    HomingEnded,
    HomingProgress,
    LinkUnavailable,
    LoopEvent,
    MotionAborted,
    MotionDone,
    ResetDone,
)
from daemon.service import Daemon
from daemon.wire.events import (
    EVENT_KINDS,
    ConnectedDetails,
    DisconnectedDetails,
    EstopDetails,
    Event,
    EventDetails,
    FaultDetails,
    HomedDetails,
    HomingProgressDetails,
    HomingStoppedDetails,
    MotionAbortedDetails,
    MotionDoneDetails,
    MotionStartedDetails,
    ResetDetails,
    TaskEndedDetails,
    TaskStepDetails,
    event_of,
    motion_id_of,
    parse_event,
)
from tests.conftest import REPO
from tui.feed import read_items

STAMP = 1797331061.4093053
COUNTS = (114990, 0, -1200, 3400, 5600, -7800)
MID = "613c42c7f1fd"

# each kind, typed, and the JSON the dict-based daemon published for the same event
PINNED: list[tuple[EventDetails, str]] = [
    (
        ConnectedDetails(port="/dev/ttyUSB0", homing_kept=True, why="homing kept"),
        '{"seq":1,"stamp":1797331061.4093053,"kind":"connected","details":'
        '{"port":"/dev/ttyUSB0","homing_kept":true,"why":"homing kept"}}',
    ),
    (
        DisconnectedDetails(message="serial link lost"),
        '{"seq":2,"stamp":1797331061.4093053,"kind":"disconnected","details":'
        '{"message":"serial link lost"}}',
    ),
    (
        HomingProgressDetails(step=">STEP 2", index=2, total=6),
        '{"seq":3,"stamp":1797331061.4093053,"kind":"homing_progress","details":'
        '{"step":">STEP 2","index":2,"total":6}}',
    ),
    (
        HomingProgressDetails(step="3", index=3, total=None),
        '{"seq":4,"stamp":1797331061.4093053,"kind":"homing_progress","details":'
        '{"step":"3","index":3,"total":null}}',
    ),
    (HomedDetails(), '{"seq":5,"stamp":1797331061.4093053,"kind":"homed","details":{}}'),
    (
        HomingStoppedDetails(message="homing ended unhomed: stopped", stopped=True),
        '{"seq":6,"stamp":1797331061.4093053,"kind":"homing_stopped","details":'
        '{"message":"homing ended unhomed: stopped","stopped":true}}',
    ),
    (
        MotionStartedDetails(motion_id=MID, duration_s=7.12253218069414, key="cmd/move"),
        '{"seq":7,"stamp":1797331061.4093053,"kind":"motion_started","details":'
        '{"motion_id":"613c42c7f1fd","duration_s":7.12253218069414,"key":"cmd/move"}}',
    ),
    (
        MotionDoneDetails(motion_id=MID, counts=COUNTS),
        '{"seq":8,"stamp":1797331061.4093053,"kind":"motion_done","details":'
        '{"motion_id":"613c42c7f1fd","counts":[114990,0,-1200,3400,5600,-7800]}}',
    ),
    (
        MotionAbortedDetails(motion_id=MID, reason="emergency stop requested", outcome="estop"),
        '{"seq":9,"stamp":1797331061.4093053,"kind":"motion_aborted","details":'
        '{"motion_id":"613c42c7f1fd","reason":"emergency stop requested","outcome":"estop"}}',
    ),
    (
        FaultDetails(code="following_error", message="base: 2.1 deg behind"),
        '{"seq":10,"stamp":1797331061.4093053,"kind":"fault","details":'
        '{"code":"following_error","message":"base: 2.1 deg behind"}}',
    ),
    (
        EstopDetails(source="controller"),
        '{"seq":11,"stamp":1797331061.4093053,"kind":"estop","details":{"source":"controller"}}',
    ),
    (ResetDetails(), '{"seq":12,"stamp":1797331061.4093053,"kind":"reset","details":{}}'),
    (
        TaskStepDetails(
            run_id="r1",
            index=2,
            of=9,
            step="3.2",
            line=14,
            action="move",
            outcome="done",
            motion_id=MID,
        ),
        '{"seq":13,"stamp":1797331061.4093053,"kind":"task_step","details":{"run_id":"r1",'
        '"index":2,"of":9,"step":"3.2","line":14,"action":"move","outcome":"done",'
        '"motion_id":"613c42c7f1fd","reason":null}}',
    ),
    (
        TaskEndedDetails(
            run_id="r1",
            name="pick",
            outcome="aborted",
            legs_done=2,
            of=9,
            step="4",
            reason="stopped by cmd/stop",
        ),
        '{"seq":14,"stamp":1797331061.4093053,"kind":"task_ended","details":{"run_id":"r1",'
        '"name":"pick","outcome":"aborted","legs_done":2,"of":9,"step":"4",'
        '"reason":"stopped by cmd/stop"}}',
    ),
]


def typed(i: int, details: EventDetails) -> Event:
    return event_of(i + 1, STAMP, details)


def test_every_kind_is_pinned_and_documented() -> None:
    kinds = [json.loads(wire)["kind"] for _, wire in PINNED]
    assert sorted(set(kinds)) == sorted(EVENT_KINDS)
    table = _docs_table("## Events")
    assert [kind for kind, _ in table] == list(EVENT_KINDS)


@pytest.mark.parametrize(("i", "details", "wire"), [(i, d, w) for i, (d, w) in enumerate(PINNED)])
def test_a_typed_event_is_the_old_json(i: int, details: EventDetails, wire: str) -> None:
    ev = typed(i, details)
    assert ev.model_dump_json() == wire
    assert ev.kind == json.loads(wire)["kind"]


@pytest.mark.parametrize(("i", "details", "wire"), [(i, d, w) for i, (d, w) in enumerate(PINNED)])
def test_the_old_json_reads_as_its_typed_event(i: int, details: EventDetails, wire: str) -> None:
    assert parse_event(wire) == typed(i, details)
    assert parse_event(json.loads(wire)) == typed(i, details)


def test_the_documented_details_are_the_models_fields() -> None:
    """docs/api.md's events table names each kind's details, in the order they are sent."""
    by_kind: dict[str, list[str]] = {
        typed(i, d).kind: list(type(d).model_fields) for i, (d, _) in enumerate(PINNED)
    }
    for kind, cell in _docs_table("## Events"):
        named = re.findall(r"`(\w+)`", re.sub(r"\([^)]*\)", "", cell))
        assert named == by_kind[kind], kind


def test_the_daemon_publishes_the_old_json(tmp_path: Path) -> None:
    """The daemon's own events from its loop's, against what the dict-based daemon published
    for the same loop events (the stamp aside)."""
    published: list[str] = []

    class Api:
        def publish_event(self, ev: Event) -> None:
            published.append(ev.model_dump_json())

    d = Daemon(load_config(journal=tmp_path / "journal.jsonl"), "/dev/ttyUSB0")
    d.api = Api()  # type: ignore[assignment]
    loop: list[LoopEvent] = [
        Connected(True, "homing kept"),
        HomingProgress(">STEP 1", 1, 6),
        HomingProgress("2", 2, None),
        Homed(),
        HomingEnded("homing ended unhomed: stopped", True),
        MotionDone(MID, COUNTS),
        MotionAborted(MID, "emergency stop requested", "estop"),
        EstopSeen("controller"),
        ResetDone(),
        Fault("following_error", "base: 2.1 deg behind"),
        LinkUnavailable("serial link lost"),
    ]
    try:
        for ev in loop:
            d._on_loop_event(ev)
    finally:
        d.journal.close()
        d.journal.journal.close()
    stamps = [json.loads(p)["stamp"] for p in published]
    assert all(isinstance(s, float) and s > 1e9 for s in stamps)
    got = [re.sub(r'"stamp":[0-9.e+]+', '"stamp":0.0', p) for p in published]
    assert got == [
        '{"seq":1,"stamp":0.0,"kind":"connected","details":{"port":"/dev/ttyUSB0",'
        '"homing_kept":true,"why":"homing kept"}}',
        '{"seq":2,"stamp":0.0,"kind":"homing_progress","details":{"step":">STEP 1","index":1,'
        '"total":6}}',
        '{"seq":3,"stamp":0.0,"kind":"homing_progress","details":{"step":"2","index":2,'
        '"total":null}}',
        '{"seq":4,"stamp":0.0,"kind":"homed","details":{}}',
        '{"seq":5,"stamp":0.0,"kind":"homing_stopped","details":{"message":'
        '"homing ended unhomed: stopped","stopped":true}}',
        '{"seq":6,"stamp":0.0,"kind":"motion_done","details":{"motion_id":"613c42c7f1fd",'
        '"counts":[114990,0,-1200,3400,5600,-7800]}}',
        '{"seq":7,"stamp":0.0,"kind":"motion_aborted","details":{"motion_id":"613c42c7f1fd",'
        '"reason":"emergency stop requested","outcome":"estop"}}',
        '{"seq":8,"stamp":0.0,"kind":"estop","details":{"source":"controller"}}',
        '{"seq":9,"stamp":0.0,"kind":"reset","details":{}}',
        '{"seq":10,"stamp":0.0,"kind":"fault","details":{"code":"following_error",'
        '"message":"base: 2.1 deg behind"}}',
        '{"seq":11,"stamp":0.0,"kind":"disconnected","details":{"message":"serial link lost"}}',
    ]


def test_a_recorded_feed_reads_back_as_it_was_recorded() -> None:
    """The TUI's recording (written by the dict-based daemon and client) reads as typed
    events and dumps back to the very same JSON."""
    recorded = read_items(REPO / "tests" / "data" / "tui_case2.jsonl")
    items = [i for i in recorded if i.kind == "event"]
    assert items
    for item in items:
        assert parse_event(item.data).model_dump(mode="json") == item.data


def test_reading_is_lenient_about_details_and_strict_about_kinds() -> None:
    """A newer daemon's extra details are ignored; a kind this client does not know, or
    details missing a field, are not an event."""
    ev = parse_event(
        '{"seq":1,"stamp":1.0,"kind":"estop","details":{"source":"cmd/estop","extra":1}}'
    )
    assert ev == event_of(1, 1.0, EstopDetails(source="cmd/estop"))
    assert parse_event('{"seq":1,"stamp":1.0,"kind":"reset"}').model_dump_json() == (
        '{"seq":1,"stamp":1.0,"kind":"reset","details":{}}'
    )
    for bad in (
        '{"seq":1,"stamp":1.0,"kind":"teleported","details":{}}',
        '{"seq":1,"stamp":1.0,"kind":"fault","details":{"message":"no code"}}',
    ):
        with pytest.raises(ValidationError):
            parse_event(bad)


def test_which_motion_an_event_is_about() -> None:
    ids = {typed(i, d).kind: motion_id_of(typed(i, d)) for i, (d, _) in enumerate(PINNED)}
    assert {k for k, v in ids.items() if v is not None} == {
        "motion_started",
        "motion_done",
        "motion_aborted",
        "task_step",  # a move's or a gripper's leg names its motion
    }
    assert {v for v in ids.values() if v is not None} == {MID}


def _docs_table(heading: str) -> list[tuple[str, str]]:
    """The first table under `heading` in docs/api.md: (first cell unquoted, second cell)."""
    text = (REPO / "docs" / "api.md").read_text()
    section = text.split(heading + "\n", 1)[1]
    rows: list[tuple[str, str]] = []
    for line in section.splitlines():
        if not line.startswith("|"):
            if rows:
                break
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[0] in ("kind", "---"):
            continue
        rows.append((cells[0].strip("`"), cells[1]))
    return rows

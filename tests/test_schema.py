"""The wire contract: strict requests, one-line refusals naming the field."""

from __future__ import annotations

import contextlib
import json
from typing import get_args

import pytest
from hypothesis import given
from hypothesis import strategies as st

from daemon.motions import SceneState
from daemon.wire.schema import (
    ERROR_CODES,
    EmptyRequest,
    GripperRequest,
    JogRequest,
    JointName,
    JointsDeg,
    MoveRequest,
    Reply,
    RequestError,
    SceneMessage,
    parse_request,
)
from drivers.labvolt5250.joints import JOINTS
from planner.scene import Obstacles

XYZ_MOVE = {"target": {"xyz_cm": [21.62, -27.067, 20.614], "pitch_deg": -90}}
JOINTS_MOVE = {
    "target": {
        "joints_deg": {"base": 0, "shoulder": 90, "elbow": 0, "wrist_pitch": -90, "wrist_roll": 0}
    }
}


def test_design_examples_parse() -> None:
    m = parse_request(MoveRequest, json.dumps({**XYZ_MOVE, "options": {"speed_scale": 0.5}}))
    assert m.target.xyz_cm == (21.62, -27.067, 20.614)
    assert m.target.pitch_deg == -90
    assert m.options.speed_scale == 0.5 and m.options.replace is False
    j = parse_request(MoveRequest, json.dumps(JOINTS_MOVE).encode())
    assert j.target.joints_deg is not None and j.target.joints_deg.shoulder == 90


@pytest.mark.parametrize(
    ("payload", "needle"),
    [
        ('{"target": {"xyz_cm": [1, 2, NaN]}}', "target.xyz_cm.2: Input should be a finite"),
        ('{"target": {"xyz_cm": [1, 2, Infinity]}}', "target.xyz_cm.2: Input should be a finite"),
        ('{"target": {"xyz_cm": [1, 2, 3]}, "options": {"speed_scale": 1e-6}}', "speed_scale"),
        ('{"target": {"xyz_cm": [1, 2, 3], "pitch_deg": -450}}', "target.pitch_deg"),
        ('{"target": {"xyz_cm": [1, 2, 3], "pitch_deg": 180.5}}', "less than or equal to 180"),
        ("[" * 100_000, "not valid JSON"),
        ('{"target": ' + "[" * 3000 + "]" * 3000 + "}", "recursion limit"),
        ('{"target": {"xyz_cm": [1, 2, 1e999]}}', "target.xyz_cm.2"),
        ('{"target": {"xyz_cm": [1, 2, "3"]}}', "target.xyz_cm.2"),
        ('{"target": {"xyz_cm": [1, 2]}}', "target.xyz_cm"),
        ('{"target": {"xyz_cm": [1, 2, 3]}, "options": {"sped_scale": 1}}', "options.sped_scale"),
        ('{"target": {"xyz_cm": [1, 2, 3]}, "options": {"speed_scale": 0}}', "speed_scale"),
        ('{"target": {"xyz_cm": [1, 2, 3]}, "options": {"speed_scale": 1.5}}', "speed_scale"),
        ('{"target": {"xyz_cm": [1, 2, 3]}, "options": {"replace": "yes"}}', "replace"),
        ('{"target": {"pitch_deg": 3}}', "exactly one"),
        ('{"target": {}}', "exactly one"),
        ('{"options": {}}', "target"),
        ('{"target": {"joints_deg": {"base": 0, "shoulder": 0, "elbow": 0}}}', "wrist_pitch"),
        ("[1, 2]", "JSON object"),
        ("{not json", "not valid JSON"),
    ],
)
def test_bad_moves_are_refused_naming_the_problem(payload: str, needle: str) -> None:
    with pytest.raises(RequestError) as err:
        parse_request(MoveRequest, payload)
    assert needle in str(err.value)
    assert "\n" not in str(err.value)
    assert err.value.code == "invalid_request"


def test_both_targets_at_once_is_refused() -> None:
    both = {"target": {**XYZ_MOVE["target"], **JOINTS_MOVE["target"]}}
    with pytest.raises(RequestError, match="exactly one"):
        parse_request(MoveRequest, json.dumps(both))


def test_empty_requests() -> None:
    assert parse_request(EmptyRequest, b"") == EmptyRequest()
    assert parse_request(EmptyRequest, None) == EmptyRequest()
    with pytest.raises(RequestError, match="force: unknown field"):
        parse_request(EmptyRequest, b'{"force": true}')


def test_gripper_jog_scene() -> None:
    assert parse_request(GripperRequest, '{"action": "open"}').action == "open"
    assert parse_request(GripperRequest, '{"mm": 20}').mm == 20
    for bad in ('{"action": "open", "mm": 3}', "{}", '{"action": "wide"}', '{"mm": -1}'):
        with pytest.raises(RequestError):
            parse_request(GripperRequest, bad)
    assert parse_request(JogRequest, '{"joint": "elbow", "delta_deg": -2}').delta_deg == -2
    with pytest.raises(RequestError, match="joint"):
        parse_request(JogRequest, '{"joint": "knee", "delta_deg": 1}')
    s = parse_request(SceneMessage, '{"obstacles": [{"center_cm": [1, 2, 3], "diameter_cm": 4}]}')
    assert s.obstacles[0].diameter_cm == 4
    with pytest.raises(RequestError, match="diameter_cm"):
        parse_request(SceneMessage, '{"obstacles": [{"center_cm": [1, 2, 3], "diameter_cm": 0}]}')


def test_scene_message_and_planner_spheres_round_trip() -> None:
    text = '{"obstacles": [{"center_cm": [1.5, -2, 3], "diameter_cm": 4}]}'
    state = SceneState.of_message(7, parse_request(SceneMessage, text))
    obstacles = state.obstacles
    assert obstacles.radii_cm.tolist() == [2.0]
    assert obstacles.centers_cm.tolist() == [[1.5, -2.0, 3.0]]
    back = Reply.model_validate_json(state.reply)
    assert back.scene == parse_request(SceneMessage, text) and back.scene_version == 7
    empty = Reply.model_validate_json(SceneState.of(1, Obstacles.none()).reply)
    assert empty.scene is not None and empty.scene.obstacles == ()


def test_refusal_reply_shape() -> None:
    body = json.loads(Reply.refuse("busy", "the arm is moving").to_json())
    assert body == {"ok": False, "error": {"code": "busy", "message": "the arm is moving"}}
    assert set(ERROR_CODES) == {
        "invalid_request", "unreachable", "joint_limit", "collision", "no_path",
        "busy", "not_homed", "estop_active", "link_down", "fault", "journal_unavailable",
    }  # fmt: skip


@given(st.binary(max_size=200))
def test_arbitrary_bytes_never_escape_as_other_errors(data: bytes) -> None:
    with contextlib.suppress(RequestError):
        parse_request(MoveRequest, data)


@given(
    st.tuples(*[st.floats(allow_nan=False, allow_infinity=False)] * 3),
    st.floats(min_value=0.01, max_value=1),
)
def test_valid_moves_round_trip(xyz: tuple[float, float, float], scale: float) -> None:
    payload = json.dumps({"target": {"xyz_cm": list(xyz)}, "options": {"speed_scale": scale}})
    m = parse_request(MoveRequest, payload)
    assert m.target.xyz_cm == xyz and m.options.speed_scale == scale


def test_one_joint_vocabulary() -> None:
    """The wire's joint names are the arm model's, in its order."""
    assert get_args(JointName) == JOINTS
    assert tuple(JointsDeg.model_fields) == JOINTS


def test_the_planners_codes_are_the_apis() -> None:
    import typing

    from daemon.wire.schema import ERROR_CODES
    from planner.results import PlanErrorCode

    assert set(typing.get_args(PlanErrorCode)) <= set(ERROR_CODES)

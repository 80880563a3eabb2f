"""One reading of a pydantic error for every refusal of bad input: which error is said,
its message, and the key a misspelt one was meant to be."""

from __future__ import annotations

import pytest
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator

from planner.input_errors import first_problem, keys_at


class _Inner(BaseModel):
    model_config = ConfigDict(extra="forbid")
    center_cm: float
    diameter_cm: float = 1.0

    @field_validator("diameter_cm")
    @classmethod
    def _positive(cls, v: float) -> float:
        if v <= 0:
            raise ValueError("must be > 0")
        return v


class _Outer(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    items: list[_Inner] = []
    one: _Inner | None = None


def _error(data: object) -> ValidationError:
    with pytest.raises(ValidationError) as info:
        _Outer.model_validate(data)
    return info.value


def test_a_misspelt_key_is_said_before_the_missing_one_it_causes() -> None:
    p = first_problem(_error({"name": "a", "items": [{"centre_cm": 1.0}]}), _Outer)
    assert (p.kind, p.loc, p.guess) == ("extra_forbidden", ("items", 0, "centre_cm"), "center_cm")
    assert p.known == ("center_cm", "diameter_cm") and p.count == 2 and p.more == " (and 1 more)"


def test_a_value_error_loses_pydantics_prefix_and_keeps_its_value() -> None:
    p = first_problem(_error({"name": "a", "one": {"center_cm": 0, "diameter_cm": -2}}))
    assert (p.path, p.message, p.value, p.more) == ("one.diameter_cm", "must be > 0", -2, "")


def test_without_a_model_or_far_from_any_key_there_is_no_guess() -> None:
    assert first_problem(_error({"name": "a", "nme": 1})).guess is None
    assert first_problem(_error({"name": "a", "zzz": 1}), _Outer).guess is None
    assert keys_at(_Outer, ("name",)) == [] and keys_at(_Outer, ("one",)) == [
        "center_cm",
        "diameter_cm",
    ]


def test_a_bad_flag_is_named_as_the_user_typed_it() -> None:
    import argparse

    from cli.commands.motion import move_request

    args = argparse.Namespace(
        xyz=[30.0, 0.0, 40.0], joints=None, pitch=None, speed_scale=7.0, preset=None
    )
    assert move_request(args) == "--speed-scale: Input should be less than or equal to 1"
    args.speed_scale, args.pitch = 1.0, float("nan")
    assert move_request(args) == "--pitch: Input should be a finite number"

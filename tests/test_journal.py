"""The journal: durable JSON lines, torn tails tolerated, open motions closed on start."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from daemon.journal import Journal, read_records


def test_records_are_on_disk_when_append_returns(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "j.jsonl"
    j = Journal(path, clock=lambda: 12.5)
    j.append("request", key="cmd/move", requester="abc", payload={"a": 1})
    # read through a separate handle without closing the writer
    lines = path.read_text().splitlines()
    assert json.loads(lines[-1]) == {
        "t": 12.5, "kind": "request", "key": "cmd/move", "requester": "abc", "payload": {"a": 1},
    }  # fmt: skip
    j.close()


def test_numpy_values_and_nan_refusal(tmp_path: Path) -> None:
    import numpy as np

    with Journal(tmp_path / "j.jsonl") as j:
        rec = j.append("plan", control_points_cm=np.zeros((2, 3)))
        assert rec["control_points_cm"].shape == (2, 3)
        with pytest.raises(ValueError):
            j.append("plan", length_cm=float("nan"))
    recs = list(read_records(tmp_path / "j.jsonl"))
    assert recs[0]["control_points_cm"] == [[0.0] * 3] * 2
    assert len(recs) == 1


def test_torn_last_line_is_skipped_and_fenced(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    with Journal(path) as j:
        j.append("mode", old="idle", new="moving")
    with open(path, "ab") as f:
        f.write(b'{"t": 1, "kind": "pla')  # crash in the middle of a record
    with Journal(path) as j:
        j.append("mode", old="moving", new="idle")
    kinds = [r["kind"] for r in read_records(path)]
    assert kinds == ["mode", "mode"]
    assert path.read_bytes().count(b"\n") == 3


def test_motion_without_outcome_is_recorded_interrupted(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    with Journal(path) as j:
        j.append("motion_started", motion_id="m1")
        j.append("motion_done", motion_id="m1")
        j.append("motion_started", motion_id="m2")
        j.append("motion_started", motion_id="m3")
        j.append("motion_aborted", motion_id="m3", reason="estop")
    with Journal(path) as j:
        assert j.recovered == ["m2"]
    outcomes = [r for r in read_records(path) if r["kind"] == "motion_interrupted"]
    assert [r["motion_id"] for r in outcomes] == ["m2"]
    with Journal(path) as j:  # nothing left open the second time
        assert j.recovered == []

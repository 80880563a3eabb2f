"""The taught points' file: atomic on every change (a SIGKILL leaves the old file or the
new one, never a torn one), and a file it cannot read is refused, never overwritten."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from daemon.points import PointsFile, PointsFileError
from daemon.wire.points import TaughtPoint
from daemon.wire.schema import JointsDeg
from tests.conftest import REPO


def point(name: str, base: float = 10.0) -> TaughtPoint:
    return TaughtPoint(
        name=name,
        joints_deg=JointsDeg(base=base, shoulder=20.0, elbow=-30.0, wrist_pitch=-80.0),
        gripper_mm=40.0,
        xyz_cm=(30.0, 5.0, 20.0),
        pitch_deg=-90.0,
        taught_at=1.0,
    )


def test_points_are_taught_replaced_forgotten_and_read_back(tmp_path: Path) -> None:
    path = tmp_path / "points.json"
    store = PointsFile(path)
    assert store.all() == [] and not path.exists()
    store.teach(point("pick"))
    store.teach(point("place", 50.0))
    store.teach(point("pick", 12.0))  # same name: replaced
    again = PointsFile(path)
    assert [p.name for p in again.all()] == ["pick", "place"]
    pick = again.get("pick")
    assert pick is not None and pick.joints_deg.base == 12.0
    assert again.forget("pick") == pick and again.forget("pick") is None
    assert [p.name for p in PointsFile(path).all()] == ["place"]
    assert [p.name for p in tmp_path.iterdir()] == ["points.json"]  # no temporary left


@pytest.mark.parametrize(
    ("text", "words"),
    [
        (b"{not json", "not a points file"),
        (b'{"points": {"a": {"name": "a"}}}', "points.a.joints_deg"),
        (b'{"points": {}, "extra": 1}', "extra"),
    ],
)
def test_a_file_it_cannot_read_is_refused_and_left_as_it_is(
    tmp_path: Path, text: bytes, words: str
) -> None:
    path = tmp_path / "points.json"
    path.write_bytes(text)
    with pytest.raises(PointsFileError, match=words) as err:
        PointsFile(path)
    assert str(path) in str(err.value) and path.read_bytes() == text


def test_a_point_under_another_name_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "points.json"
    PointsFile(path).teach(point("a"))
    path.write_text(path.read_text().replace('"a": {', '"b": {'))
    with pytest.raises(PointsFileError, match="'b' is stored under another name"):
        PointsFile(path)


_TEACHER = """
import sys, itertools
from pathlib import Path
from daemon.points import PointsFile
from daemon.wire.points import TaughtPoint
store = PointsFile(Path(sys.argv[1]))
print("ready", flush=True)
taught = TaughtPoint.model_validate_json(sys.argv[2])
for i in itertools.count():
    store.teach(taught.model_copy(update={"name": f"p{i % 50}"}))
"""


@pytest.mark.process
def test_a_sigkill_while_teaching_leaves_a_whole_file(tmp_path: Path) -> None:
    path = tmp_path / "points.json"
    for trial in range(8):
        proc = subprocess.Popen(
            [sys.executable, "-c", _TEACHER, str(path), point("p").model_dump_json()],
            cwd=REPO,
            stdout=subprocess.PIPE,
            env={**os.environ, "PYTHONPATH": str(REPO)},
        )
        assert proc.stdout is not None and proc.stdout.readline() == b"ready\n"
        time.sleep(0.05 + 0.037 * trial)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        names = [p.name for p in PointsFile(path).all()]  # reads whole, or raises
        assert names, trial
    assert [p.name for p in tmp_path.iterdir() if not p.name.startswith(".")] == ["points.json"]

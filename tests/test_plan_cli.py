"""`labvolt plan` as a user meets it: summary, --json, --plot, and one-line refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from daemon.cli import main


def test_summary_for_paper_case2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plan", "scenes/paper_case2.toml"]) == 0
    out = capsys.readouterr().out
    assert "unoptimized: length 53.2589 cm" in out
    assert "optimized (default" in out and "within limits: yes" in out


def test_json_object_on_stdout(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plan", "scenes/paper_case1.toml", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["preset"] == "default"
    assert doc["optimized"]["length_cm"] <= 63.499
    assert doc["optimized"]["min_clearance_cm"] >= 0
    assert doc["optimized"]["arm_clearance_cm"] is None
    assert doc["optimized"]["control_points_cm"][0] == [22.26, -32.88, 25.56]
    assert doc["unoptimized"]["length_cm"] == pytest.approx(64.5327, abs=1e-4)


@pytest.mark.slow
def test_plot_writes_a_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "case1.png"
    assert main(["plan", "scenes/paper_case1.toml", "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 20_000
    assert str(png) in capsys.readouterr().out


def test_the_views_hide_a_curve_only_behind_a_sphere() -> None:
    """A point over a sphere shows in the top view and hides in the side view if it lies
    behind (+y); beside the sphere's outline it always shows."""
    import numpy as np

    from planner.figure import SIDE, TOP, hidden
    from planner.scene import load_scene

    scene = load_scene("scenes/paper_case1.toml")
    c, r = scene.obstacles.centers_cm[0], float(scene.obstacles.radii_cm[0])
    x, y, z = np.eye(3) * (r + 1)
    above, below, behind, before, beside = c + z, c - z, c + y, c - y, c + x
    pts = np.array([above, below, behind, before, beside])
    assert hidden(pts, scene, TOP).tolist() == [False, True, False, False, False]
    assert hidden(pts, scene, SIDE).tolist() == [False, False, True, False, False]


def _write(tmp_path: Path, text: str) -> str:
    f = tmp_path / "scene.toml"
    f.write_text(text)
    return str(f)


BASE = "[start]\nxyz_cm = [45.087, 16.498, 25.399]\n[goal]\nxyz_cm = {goal}\n"


@pytest.mark.parametrize(
    ("text", "needle", "code"),
    [
        (BASE.format(goal="[21.62, -27.067, nan]"), "finite number", 2),
        (BASE.format(goal="[21.62, -27.067]"), "[goal] 'xyz_cm'", 2),
        (
            BASE.format(goal="[21.62, -27.067, 20.614]") + "[planner]\nspeed = 3\n",
            "[planner] unknown key 'speed'",
            2,
        ),
        (BASE.format(goal="[150.0, 0.0, 20.0]"), "out of reach at every tool pitch", 1),
        (
            BASE.format(goal="[21.62, -27.067, 20.614]")
            + "[[obstacles]]\ncenter_cm = [21.0, -27.0, 21.0]\ndiameter_cm = 4.0\n",
            "inside obstacle 1",
            2,
        ),
    ],
)
def test_refusals_are_one_line_on_stderr(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, needle: str, code: int
) -> None:
    assert main(["plan", _write(tmp_path, text)]) == code
    captured = capsys.readouterr()
    assert captured.out == ""
    err = captured.err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err


def test_missing_file(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plan", "/nonexistent/scene.toml"]) == 2
    assert "cannot read scene file" in capsys.readouterr().err


@pytest.mark.process  # starts a process
def test_console_script_end_to_end(tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("labvolt")
    ok = subprocess.run(
        [str(exe), "plan", "scenes/paper_case2.toml", "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["optimized"]["length_cm"] <= 49.773
    bad = subprocess.run(
        [str(exe), "plan", _write(tmp_path, "[start]\n")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode != 0
    assert "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    helptext = subprocess.run([str(exe), "plan", "--help"], capture_output=True, text=True)
    assert "--preset" in helptext.stdout and "--plot" in helptext.stdout

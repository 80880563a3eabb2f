"""`labvolt plan` as a user meets it: summary, --json, --plot, and one-line refusals."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cli.launch import labvolt_argv
from cli.main import main
from tests.conftest import REPO


def test_summary_for_paper_case2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plan", "scenes/paper_case2.toml"]) == 0
    out = capsys.readouterr().out
    assert "unoptimized: length 53.2589 cm" in out
    assert "optimized (default" in out and "within limits: yes" in out
    # which length this is: the tool point alone, from the scene's start
    assert out.startswith("paper_case2.toml: tool point, margin 0, from the scene's start")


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


def _png_text(png: bytes) -> dict[str, str]:
    """A PNG's tEXt chunks."""
    import struct

    out, i = {}, 8
    while i < len(png):
        (n,) = struct.unpack(">I", png[i : i + 4])
        if png[i + 4 : i + 8] == b"tEXt":
            key, _, value = png[i + 8 : i + 8 + n].partition(b"\0")
            out[key.decode()] = value.decode("latin-1")
        i += 12 + n
    return out


@pytest.mark.process  # two fresh Python processes
def test_make_plan_writes_the_same_bytes_as_the_committed_picture(tmp_path: Path) -> None:
    """`make plan`'s command, twice, in fresh processes (another hash seed; a matplotlibrc
    that changes the style): the same bytes each time, no version or date in them, and the
    picture of docs/paper_case2.png (else `make plan` and commit it).

    The committed picture is compared by its pixels, not its bytes: another CPU takes other
    SIMD paths through numpy, and a last-bit difference moves a curve by a fraction of a
    pixel (an AMD EPYC here drew 601 of 840,000 pixels other than the machine that committed
    it). A stale picture differs far more: a changed plan moves whole curves and the title's
    lengths."""
    rc = tmp_path / "matplotlibrc"
    rc.write_text("lines.linewidth: 4\nfont.size: 20\nsavefig.dpi: 300\n")
    plot = labvolt_argv("plan", "scenes/paper_case2.toml", "--plot")
    pngs = []
    for k, extra in enumerate(
        ({"PYTHONHASHSEED": "1"}, {"PYTHONHASHSEED": "2", "MATPLOTLIBRC": str(rc)})
    ):
        png = tmp_path / f"case2_{k}.png"
        r = subprocess.run(
            [*plot, str(png)],
            capture_output=True, text=True, timeout=120, cwd=REPO, env={**os.environ, **extra},
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        pngs.append(png.read_bytes())
    assert pngs[0] == pngs[1]
    meta = _png_text(pngs[0])
    assert "Software" not in meta and b"Matplotlib" not in pngs[0]
    assert "tool point, margin 0" in meta["Title"]
    import matplotlib.image
    import numpy as np

    committed = REPO / "docs" / "paper_case2.png"
    stale = "docs/paper_case2.png is not what `make plan` draws: run it"
    assert _png_text(committed.read_bytes()) == meta, stale
    drawn = matplotlib.image.imread(tmp_path / "case2_0.png")
    kept = matplotlib.image.imread(committed)
    assert drawn.shape == kept.shape, stale
    differing = int((np.abs(drawn - kept).max(axis=2) > 0.02).sum())
    assert differing < 0.002 * drawn.shape[0] * drawn.shape[1], (stale, differing)


def test_the_picture_marks_where_the_path_touches_a_sphere() -> None:
    """Case 2's tool-point optimum touches sphere 1 (clearance 0 at margin 0) and no other;
    in neither view is any of it behind a sphere: it rides on sphere 1's near side."""
    import numpy as np

    from drivers.labvolt5250.model import ArmModel
    from planner.figure import SIDE, TOP, contacts, hidden, what_was_planned
    from planner.plan import plan_path
    from planner.scene import load_scene

    scene = load_scene("scenes/paper_case2.toml")
    plan = plan_path(scene, ArmModel(table_z_cm=scene.table_z_cm), None)
    pts = plan.points_at(np.linspace(0.0, 1.0, 2000))
    touching = contacts(pts, scene, plan.margin_cm)
    assert [i for i, _ in touching] == [0]
    c, r = scene.obstacles.centers_cm[0], scene.obstacles.radii_cm[0]
    assert np.all(np.abs(np.linalg.norm(pts[touching[0][1]] - c, axis=1) - r) < 0.01)
    assert not hidden(pts, scene, TOP).any() and not hidden(pts, scene, SIDE).any()
    assert what_was_planned(plan) == "tool point, margin 0, from the scene's start"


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

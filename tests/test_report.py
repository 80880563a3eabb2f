"""`labvolt report`: planned against executed, from journals written here with the daemon's
own journal writer, holding the counts of the arm model along paths whose length, offset and
clearance are known."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cli.main import main
from daemon.journal import Journal
from drivers.labvolt5250.model import ArmModel
from planner import bezier
from planner.scene import load_scene
from tests.conftest import REPO

ARM = ArmModel()
PITCH_DEG = -90.0
DT_S = 0.1  # the daemon's 10 Hz
START_CM = (30.0, -10.0, 20.0)
GOAL_CM = (50.0, -10.0, 20.0)
SPHERE = {"center_cm": [40.0, 0.0, 20.0], "diameter_cm": 6.0}  # 10 cm from the line: 7 cm clear


class Clock:
    """The journal's clock: each record's `t` is what the test says."""

    def __init__(self) -> None:
        self.now = 1_800_000_000.0

    def __call__(self) -> float:
        return self.now


def counts_at(points_cm: Any, pitch_deg: tuple[float, float]) -> list[list[int]]:
    """The controller's counts of the arm with its tool point at each point, the tool's
    pitch from the first to the second."""
    pitch = np.linspace(*pitch_deg, len(points_cm))
    return [list(ARM.to_counts(ARM.ik(p, w)[0])) for p, w in zip(points_cm, pitch, strict=True)]


def line(n: int, start: Sequence[float] = START_CM, goal: Sequence[float] = GOAL_CM) -> Any:
    return np.linspace(start, goal, n)


class Writer:
    """Journals as the daemon writes them: scene, plan, start, ticks, outcome."""

    def __init__(self, path: Path) -> None:
        self.clock = Clock()
        self.journal = Journal(path, clock=self.clock)
        self.path = path

    def scene(self, version: int = 1, obstacles: Sequence[dict[str, Any]] = (SPHERE,)) -> None:
        self.journal.append("scene", version=version, obstacles=list(obstacles), table_z_cm=0.0)

    def motion(
        self,
        motion_id: str,
        points_cm: Any,
        *,
        control_points_cm: Any = None,
        length_cm: float | None = None,
        offset_counts: Sequence[int] = (0,) * 6,
        ticks: bool = True,
        settle_s: float = 0.3,
        pitch_deg: tuple[float, float] = (PITCH_DEG, PITCH_DEG),
        outcome: str = "motion_done",
    ) -> None:
        pts = np.asarray(points_cm, dtype=float)
        ctrl = np.asarray(pts[[0, -1]] if control_points_cm is None else control_points_cm, float)
        plan_len = float(np.linalg.norm(pts[-1] - pts[0])) if length_cm is None else length_cm
        counts = counts_at(pts, pitch_deg)
        self.journal.append(
            "plan", motion_id=motion_id, requester={"user": None, "zid": "z"}, scene_version=1,
            control_points_cm=ctrl.tolist(), piece_degree=None,
            length_cm=plan_len, duration_s=(len(pts) - 1) * DT_S, min_clearance_cm=6.9,
            arm_clearance_cm=1.0, plan_time_s=0.01, goal_counts=counts[-1],
        )  # fmt: skip
        self.clock.now += 0.05
        self.journal.append("motion_started", motion_id=motion_id)
        start = self.clock.now
        for k, c in enumerate(counts if ticks else []):
            self.clock.now = start + k * DT_S
            # the arm as the daemon reads it: a tick's reading is where the setpoint of the
            # tick before took it (taken as the tick's own RUN leaves)
            reached = counts[max(k - 1, 0)]
            measured = [a + b for a, b in zip(reached, offset_counts, strict=True)]
            self.journal.append("motion_tick", motion_id=motion_id, sent=c, measured=measured)
        self.clock.now = start + (len(pts) - 1) * DT_S + settle_s
        rest = [a + b for a, b in zip(counts[-1], offset_counts, strict=True)]
        if outcome == "motion_done":
            self.journal.append(outcome, motion_id=motion_id, counts=rest)
        else:
            self.clock.now += 3600.0  # an interruption is journalled at the next start
            self.journal.append(outcome, motion_id=motion_id, reason="daemon stopped")
        self.clock.now += 1.0


def report_json(capsys: pytest.CaptureFixture[str], *args: str) -> list[dict[str, Any]]:
    assert main(["report", *args, "--json"]) == 0
    return [json.loads(line) for line in capsys.readouterr().out.splitlines()]


@pytest.fixture
def writer(tmp_path: Path) -> Writer:
    w = Writer(tmp_path / "journal.jsonl")
    w.journal.append("daemon_started", port="/dev/null", robot="arm1")
    w.scene()
    return w


# ---------------------------------------------------------------- the measures


def test_executed_length_of_a_straight_path_is_its_length(
    writer: Writer, capsys: pytest.CaptureFixture[str]
) -> None:
    writer.motion("m1", line(41))
    [doc] = report_json(capsys, "--journal", str(writer.path), "--motion", "m1")
    assert doc["motion_id"] == "m1" and doc["outcome"] == "done" and doc["ticks"] == 41
    assert doc["planned"] == {"length_cm": 20.0, "duration_s": 4.0, "min_clearance_cm": 6.9}
    ex = doc["executed"]
    assert set(ex) == {"length_cm", "duration_s", "min_clearance_cm", "max_following_error_mm"}
    assert ex["length_cm"] == pytest.approx(20.0, abs=0.01)  # the counts' rounding only
    assert ex["duration_s"] == pytest.approx(4.0 + 0.3)  # motion_started to motion_done
    assert ex["min_clearance_cm"] == pytest.approx(7.0, abs=0.005)  # at x = 40, 10 cm off
    assert ex["max_following_error_mm"] == pytest.approx(0.0, abs=1e-9)


def test_executed_length_of_an_arc_is_within_the_chords(
    writer: Writer, capsys: pytest.CaptureFixture[str]
) -> None:
    """A half circle of radius 8 cm in 31 ticks: the path through the ticks is its chords."""
    n, r = 31, 8.0
    a = np.linspace(0.0, math.pi, n)
    pts = np.stack([40.0 + r * np.cos(a), -10.0 + r * np.sin(a), np.full(n, 20.0)], axis=1)
    writer.motion("arc", pts, length_cm=math.pi * r)
    [doc] = report_json(capsys, "--journal", str(writer.path), "--last")
    chords = 2 * (n - 1) * r * math.sin(math.pi / (2 * (n - 1)))
    assert doc["executed"]["length_cm"] == pytest.approx(chords, abs=0.01)
    assert math.pi * r - doc["executed"]["length_cm"] < 0.03  # the discretisation: 0.18 %


def test_following_error_of_a_known_offset(
    writer: Writer, capsys: pytest.CaptureFixture[str]
) -> None:
    """The base read 660 counts behind its setpoint: the tool point is off by the chord of
    that turn at its radius (largest at the far end of the line: the last tick's reading is
    where the tick before's setpoint took it)."""
    pts = line(21)
    writer.motion("lag", pts, offset_counts=(0, 0, 0, 0, 0, 660))
    [doc] = report_json(capsys, "--journal", str(writer.path), "--motion", "lag")
    turn = math.radians(660 / ARM.calibration.base.counts_per_unit)
    radius = math.hypot(pts[-2][0], pts[-2][1])
    want_mm = 10 * 2 * radius * math.sin(turn / 2)
    assert doc["executed"]["max_following_error_mm"] == pytest.approx(want_mm, abs=0.01)


def test_clearance_is_the_surface_distance_to_the_plans_scene(
    writer: Writer, capsys: pytest.CaptureFixture[str]
) -> None:
    """A later scene (version 2) is not the one the motion was planned in; a new daemon's
    version 1 is another scene again."""
    writer.motion("near", line(41))
    writer.scene(version=2, obstacles=[{"center_cm": [40.0, -10.0, 30.0], "diameter_cm": 2.0}])
    writer.journal.append("daemon_started", port="/dev/null", robot="arm1")
    writer.scene(obstacles=[{"center_cm": [40.0, -10.0, 26.0], "diameter_cm": 4.0}])
    writer.motion("below", line(41))
    docs = {
        d["motion_id"]: d
        for mid in ("near", "below")
        for d in report_json(capsys, "--journal", str(writer.path), "--motion", mid)
    }
    assert docs["near"]["executed"]["min_clearance_cm"] == pytest.approx(7.0, abs=0.005)
    assert docs["below"]["executed"]["min_clearance_cm"] == pytest.approx(4.0, abs=0.005)


def test_an_interrupted_motion_ends_at_its_last_tick(
    writer: Writer, capsys: pytest.CaptureFixture[str]
) -> None:
    writer.motion("cut", line(21), outcome="motion_interrupted")
    [doc] = report_json(capsys, "--journal", str(writer.path))
    assert doc["outcome"] == "interrupted"
    assert doc["executed"]["duration_s"] == pytest.approx(2.0)  # 20 ticks, no settling
    # no rest pose: the path ends at the last reading, one tick (1 cm) short of the end
    assert doc["executed"]["length_cm"] == pytest.approx(19.0, abs=0.01)


def test_no_obstacles_no_clearance(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    w = Writer(tmp_path / "journal.jsonl")
    w.scene(obstacles=[])
    w.motion("free", line(11))
    [doc] = report_json(capsys, "--journal", str(w.path))
    assert doc["planned"]["min_clearance_cm"] is None
    assert doc["executed"]["min_clearance_cm"] is None


def test_a_task_run_reports_its_motions_and_totals(
    writer: Writer, capsys: pytest.CaptureFixture[str]
) -> None:
    writer.motion("a", line(21))
    writer.motion("b", line(21, GOAL_CM, START_CM))
    writer.motion("c", line(11))
    for i, (run, mid) in enumerate([("r1", "a"), ("r1", None), ("r2", "c"), ("r1", "b")]):
        step = {"motion_id": mid} if mid else {}
        writer.journal.append(
            "task_step", run_id=run, index=i, action="move", outcome="done", **step
        )
    *motions, total = report_json(capsys, "--journal", str(writer.path), "--task", "r1")
    assert [m["motion_id"] for m in motions] == ["a", "b"]
    assert {m["run_id"] for m in motions} == {"r1"}
    assert total["motions"] == ["a", "b"]
    assert total["total"]["planned"]["length_cm"] == pytest.approx(40.0)
    assert total["total"]["executed"]["length_cm"] == pytest.approx(40.0, abs=0.02)
    assert total["total"]["executed"]["duration_s"] == pytest.approx(2 * (2.0 + 0.3))
    assert main(["report", "--journal", str(writer.path), "--task", "r1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("task run r1: 2 motions") and "\ntotal " in out


def test_text_table(writer: Writer, capsys: pytest.CaptureFixture[str]) -> None:
    writer.motion("m1", line(41))
    assert main(["report", "--journal", str(writer.path)]) == 0
    head, units, row = capsys.readouterr().out.splitlines()
    assert "length (cm)" in head and "max (mm)" in units
    assert row.split()[:5] == ["m1", "done", "41", "20.000", "20.000"]


# ---------------------------------------------------------------- refusals, one line each


def test_errors_are_one_line(writer: Writer, capsys: pytest.CaptureFixture[str]) -> None:
    def err(*args: str) -> tuple[int, str]:
        code = main(["report", *args])
        text = capsys.readouterr().err
        assert text.count("\n") == 1, text
        return code, text

    code, text = err("--journal", str(writer.path.with_name("none.jsonl")))
    assert code == 2 and "no journal at" in text
    code, text = err("--journal", str(writer.path))
    assert code == 1 and "holds no motion that started" in text
    writer.motion("still", line(11), ticks=False)
    code, text = err("--journal", str(writer.path), "--motion", "nope")
    assert code == 2 and "no motion nope" in text and "still" in text
    code, text = err("--journal", str(writer.path), "--motion", "still")
    assert code == 1 and "no motion_tick records" in text
    code, text = err("--journal", str(writer.path), "--task", "r9")
    assert code == 2 and "no task run r9" in text
    writer.journal.append("motion_tick", motion_id="still", sent=[1, 2], measured=[0] * 6)
    code, text = err("--journal", str(writer.path), "--motion", "still")
    assert code == 1 and "'motion_tick' record" in text and "sent" in text


# ---------------------------------------------------------------- the paper's Table 4


def test_table4_beside_the_papers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Case 1 run twice (its unoptimised curve, then an optimised one), case 2 once, told
    apart by their plans; a label makes a motion of other points case 2 without PSO."""
    w = Writer(tmp_path / "journal.jsonl")
    chords: dict[str, float] = {}
    for case, pitch in (("paper_case1", -80.0), ("paper_case2", -90.0)):
        scene = load_scene(REPO / "scenes" / f"{case}.toml")
        spheres = [
            {"center_cm": list(map(float, c)), "diameter_cm": float(d)}
            for c, d in zip(scene.obstacles.centers_cm, scene.obstacles.diameters_cm, strict=True)
        ]
        w.journal.append("daemon_started", port="/dev/null", robot="arm1")
        w.scene(obstacles=spheres)
        start = scene.start_cm + np.array([0.01, -0.02, 0.0])  # measured: a fraction of a mm off
        initial = np.vstack([start, scene.initial_curve()[1:]])
        path = bezier.evaluate(initial, np.linspace(0.0, 1.0, 31))  # one the arm can follow
        chords[case] = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        kw: dict[str, Any] = {"pitch_deg": (pitch, pitch)}
        if case == "paper_case1":
            w.motion("c1-without", path, control_points_cm=initial, length_cm=64.53, **kw)
        other = [start, [40.0, 0.0, 30.0], scene.goal_cm]  # not the unoptimised curve's
        length = 63.41 if case == "paper_case1" else 49.72
        w.motion(f"c{case[-1]}-with", path, control_points_cm=other, length_cm=length, **kw)
    w.motion("elsewhere", line(11))
    assert main(["report", "--journal", str(w.path), "--table4"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert "Table 4" in lines[0] and "Table 3" in lines[0]
    paper1, ours1, paper2, ours2 = (ln.split() for ln in lines[3:7])
    assert paper1 == ["case", "1", "paper", "8.961", "8.547", "67.210", "64.104", "64.511",
                      "63.499", "+4.18", "%", "+0.95", "%"]  # fmt: skip
    assert paper2[:11] == ["case", "2", "paper", "7.397", "6.848", "55.482", "51.365", "53.109",
                           "49.773", "+4.47", "%"]  # fmt: skip
    assert ours1[0] == "ours" and ours1[1:3] == ["3.300", "3.300"]  # 30 ticks + 0.3 s settling
    assert float(ours1[3]) == pytest.approx(chords["paper_case1"], abs=0.01)
    assert ours1[5:7] == ["64.530", "63.410"]
    assert ours2[:2] == ["ours", "-"] and ours2[3] == "-" and ours2[6] == "49.720"
    assert float(ours2[4]) == pytest.approx(chords["paper_case2"], abs=0.01)
    assert "case 1 without PSO: motion c1-without" in out
    assert "case 2 without PSO: no motion of the journal" in out

    docs = report_json(
        capsys, "--journal", str(w.path), "--table4", "--label", "elsewhere=case2:without"
    )
    assert [d["case"] for d in docs] == ["case1", "case2"]
    assert docs[0]["paper"]["with"]["length_cm"] == 64.104
    assert docs[1]["ours"]["without"]["motion_id"] == "elsewhere"
    assert docs[1]["ours"]["without"]["length_cm"] == pytest.approx(20.0, abs=0.01)
    with pytest.raises(SystemExit) as usage:
        main(["report", "--journal", str(w.path), "--table4", "--label", "x=case3:with"])
    assert usage.value.code == 2
    assert "is not ID=CASE:VARIANT" in capsys.readouterr().err


# ---------------------------------------------------------------- the figure


@pytest.mark.slow
def test_plot_writes_a_png(writer: Writer, capsys: pytest.CaptureFixture[str]) -> None:
    writer.motion("m1", line(41), offset_counts=(0, 0, 0, 0, 0, 200))
    png = writer.path.with_name("motion.png")
    assert main(["report", "--journal", str(writer.path), "--plot", str(png)]) == 0
    assert f"figure written to {png}" in capsys.readouterr().out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["report", "--journal", str(writer.path), "--table4", "--plot", str(png)]) == 2

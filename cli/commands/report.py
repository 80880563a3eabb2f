"""`labvolt report`: a motion (or a task run) as planned and as executed, from the daemon's
journal alone (no daemon needed); `--table4`: the paper's Table 4 beside ours."""

from __future__ import annotations

import argparse
import json
import math
import textwrap
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from cli.commands.common import EXIT_FAILED, EXIT_OK, EXIT_USAGE, fail

if TYPE_CHECKING:
    from collections.abc import Mapping

    from daemon.journal_motions import JournalMotions, Motion
    from daemon.paper_table4 import CaseName, Cell, Label, Row, Variant
    from daemon.report import Executed, MotionReport, Planned, RunReport
    from drivers.labvolt5250.model import ArmModel

HELP = (
    "a motion or task run as planned and as executed (length, duration, clearance, following "
    "error), from the daemon's journal; --table4: the paper's Table 4 beside ours"
)
NAME = "report"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cli.commands.common import epilog, robot_id

    p.epilog = epilog(
        "labvolt report                     # the last motion of this robot's journal",
        "labvolt report --journal journal.jsonl --motion 4d64c202c0ef --plot motion.png",
        "labvolt report --task 7f3a --json",
        "labvolt report --journal bench.jsonl --table4",
    )
    p.add_argument(
        "--robot",
        type=robot_id,
        help="whose journal: the daemon's for this robot (default: $LABVOLT_ROBOT, else the "
        "--config file's robot, else arm1)",
    )
    p.add_argument(
        "--journal",
        type=Path,
        metavar="FILE",
        help="the daemon's journal (default: the daemon's, ~/.local/state/labvolt/<robot>/)",
    )
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="the daemon's settings file: its arm model (and journal) are the report's",
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument("--motion", metavar="ID", help="this motion")
    which.add_argument("--last", action="store_true", help="the last motion started (default)")
    which.add_argument("--task", metavar="RUN", help="the motions of this task run, and totals")
    which.add_argument(
        "--table4",
        action="store_true",
        help="the paper's Table 4 (both cases without and with optimisation) beside ours",
    )
    p.add_argument(
        "--label",
        action="append",
        type=label,
        metavar="ID=CASE:VARIANT",
        help="with --table4: take motion ID as this case (case1, case2) and variant (without, "
        "with), whatever its plan says; repeatable",
    )
    p.add_argument("--plot", metavar="FILE.png", help="draw the motion: paths and joint angles")
    p.add_argument("--json", action="store_true", help="one JSON object per motion")


def label(text: str) -> tuple[str, Label]:
    """argparse type: `ID=case1:without`."""
    from daemon.paper_table4 import CASES, VARIANTS

    mid, _, rest = text.partition("=")
    case_text, _, variant_text = rest.partition(":")
    case = next((c for c in CASES if c == case_text), None)
    variant = next((v for v in VARIANTS if v == variant_text), None)
    if not mid or case is None or variant is None:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not ID=CASE:VARIANT (CASE one of {', '.join(CASES)}; VARIANT one of "
            f"{', '.join(VARIANTS)})"
        )
    return mid, (case, variant)


def run(args: argparse.Namespace) -> int:
    from daemon.config import ConfigError, load_config
    from daemon.journal import read_records
    from daemon.journal_motions import JournalFormatError, motions_of
    from daemon.report import ReportError

    if args.plot and (args.task or args.table4):
        return fail(NAME, "--plot draws one motion: give --motion ID or --last", EXIT_USAGE)
    if args.label and not args.table4:
        return fail(NAME, "--label only goes with --table4", EXIT_USAGE)
    try:
        cfg = load_config(args.config, robot=args.robot, journal=args.journal)
    except ConfigError as exc:
        return fail(NAME, str(exc), EXIT_USAGE)
    path = cfg.journal_path
    if not path.is_file():
        return fail(
            NAME, f"no journal at {path} (give --journal FILE, or the daemon's --robot)", EXIT_USAGE
        )
    try:
        journal = motions_of(read_records(path))
    except JournalFormatError as exc:
        return fail(NAME, f"{path}: {exc}")
    except OSError as exc:
        return fail(NAME, f"cannot read {path}: {exc.strerror or exc}", EXIT_USAGE)
    try:
        if args.table4:
            return _table4(args, journal, cfg.arm)
        if args.task:
            return _run_report(args, journal, cfg.arm)
        return _one_motion(args, journal, cfg.arm, path)
    except ReportError as exc:
        return fail(NAME, f"{path}: {exc}")


def _one_motion(
    args: argparse.Namespace, journal: JournalMotions, arm: ArmModel, path: Path
) -> int:
    from daemon.report import report_motion

    motion = journal.last_started() if args.motion is None else journal.by_id(args.motion)
    if motion is None:
        if args.motion is None:
            return fail(NAME, f"{path} holds no motion that started")
        known = ", ".join(m.motion_id for m in journal.motions[-5:]) or "none"
        return fail(NAME, f"no motion {args.motion} in {path} (its last: {known})", EXIT_USAGE)
    report = report_motion(motion, arm)
    if args.plot:
        status = _plot(motion, report, arm, args.plot)
        if status != EXIT_OK:
            return status
    if args.json:
        print(json.dumps(_motion_json(report)))
    else:
        print(_motion_table([report]))
        if args.plot:
            print(f"figure written to {args.plot}")
    return EXIT_OK


def _run_report(args: argparse.Namespace, journal: JournalMotions, arm: ArmModel) -> int:
    from daemon.report import report_run

    if args.task not in journal.run_ids():
        known = ", ".join(journal.run_ids()[-5:]) or "none"
        return fail(NAME, f"no task run {args.task} in the journal (its last: {known})", EXIT_USAGE)
    run = report_run(args.task, journal.of_run(args.task), arm)
    if args.json:
        for r in run.motions:
            print(json.dumps({"run_id": run.run_id, **_motion_json(r)}))
        print(json.dumps(_totals_json(run)))
    else:
        print(f"task run {run.run_id}: {len(run.motions)} motions")
        print(_motion_table(run.motions, run))
    return EXIT_OK


# ---------------------------------------------------------------- one motion: JSON, text


def _motion_json(r: MotionReport) -> dict[str, object]:
    return {
        "motion_id": r.motion_id,
        "outcome": r.outcome,
        "ticks": r.ticks,
        "planned": asdict(r.planned),
        "executed": asdict(r.executed),
    }


def _totals_json(run: RunReport) -> dict[str, object]:
    return {
        "run_id": run.run_id,
        "motions": [r.motion_id for r in run.motions],
        "total": {"planned": asdict(run.planned), "executed": asdict(run.executed)},
    }


def _num(value: float | None, width: int, digits: int = 3) -> str:
    return f"{'-' if value is None else f'{value:.{digits}f}':>{width}}"


_HEAD = (
    f"{'motion':<14}{'outcome':<12}{'ticks':>6}"
    f"{'length (cm)':>20}{'duration (s)':>20}{'min clearance (cm)':>20}{'following':>11}\n"
    f"{'':<32}" + f"{'planned':>10}{'executed':>10}" * 3 + f"{'max (mm)':>11}"
)


def _motion_table(reports: Sequence[MotionReport], run: RunReport | None = None) -> str:
    lines = [_HEAD]
    rows: list[tuple[str, str, str, Planned, Executed]] = [
        (r.motion_id, r.outcome or "running", str(r.ticks), r.planned, r.executed) for r in reports
    ]
    if run is not None:
        rows.append(("total", "", str(sum(r.ticks for r in reports)), run.planned, run.executed))
    for name, outcome, ticks, p, e in rows:
        lines.append(
            f"{name:<14}{outcome:<12}{ticks:>6}"
            f"{_num(p.length_cm, 10)}{_num(e.length_cm, 10)}"
            f"{_num(p.duration_s, 10)}{_num(e.duration_s, 10)}"
            f"{_num(p.min_clearance_cm, 10)}{_num(e.min_clearance_cm, 10)}"
            f"{_num(e.max_following_error_mm, 11, 2)}"
        )
    return "\n".join(lines)


def _plot(motion: Motion, report: MotionReport, arm: ArmModel, target: str) -> int:
    import numpy as np

    from daemon.report import planned_curve_cm, trace
    from planner.scene import Obstacles, Scene

    tr = trace(motion, arm)
    plan, scene = motion.plan, motion.scene
    drawn = Scene(
        start_cm=np.asarray(plan.start_cm, dtype=float),
        goal_cm=np.asarray(plan.goal_cm, dtype=float),
        obstacles=Obstacles.none() if scene is None else scene.obstacles,
        table_z_cm=arm.table_z_cm
        if scene is None or scene.table_z_cm is None
        else scene.table_z_cm,
    )
    title = (
        f"motion {report.motion_id} ({report.outcome or 'running'}): planned "
        f"{report.planned.length_cm:.2f} cm, executed {report.executed.length_cm:.2f} cm in "
        f"{report.executed.duration_s:.2f} s; lengths of the tool point's path"
        + ("" if scene is not None else " (its scene is not in the journal: no spheres)")
    )
    try:
        from planner.figure import Joints, save_execution_figure

        joints = Joints(tr.t_s, ("base", "shoulder", "elbow", "wrist_pitch"), tr.sent_deg,
                        tr.measured_deg)  # fmt: skip
        save_execution_figure(drawn, planned_curve_cm(plan), tr.executed_cm, joints, target, title)
    except ImportError:
        return fail(NAME, "--plot needs matplotlib (pip install labvolt[plot])", EXIT_USAGE)
    except (OSError, ValueError) as err:
        return fail(NAME, f"cannot write {target}: {err}", EXIT_USAGE)
    return EXIT_OK


# ---------------------------------------------------------------- the paper's Table 4


def _table4(args: argparse.Namespace, journal: JournalMotions, arm: ArmModel) -> int:
    from cli.commands.demo import REPO
    from daemon.paper_table4 import CASES, table4
    from planner.scene import SceneError, load_scene

    labels = dict(args.label or [])
    unknown = [mid for mid in labels if journal.by_id(mid) is None]
    if unknown:
        return fail(
            NAME, f"--label names no motion of the journal: {', '.join(unknown)}", EXIT_USAGE
        )
    try:
        scenes = {case: load_scene(REPO / "scenes" / f"paper_{case}.toml") for case in CASES}
    except SceneError as exc:
        return fail(NAME, f"the paper's scene files: {exc}", EXIT_USAGE)
    rows = table4(journal.motions, scenes, arm, labels)
    if args.json:
        for row in rows:
            print(json.dumps(_row_json(row)))
    else:
        print(_table4_text(rows))
    return EXIT_OK if any(row.ours for row in rows) else EXIT_FAILED


def _cells_json(cells: Mapping[Variant, Cell]) -> dict[str, object]:
    return {
        v: {**asdict(c), "executed_over_planned_pct": c.executed_over_planned_pct}
        for v, c in cells.items()
    }


def _row_json(row: Row) -> dict[str, object]:
    return {"case": row.case, "paper": _cells_json(row.paper), "ours": _cells_json(row.ours)}


def _pct(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:+.2f} %"


def _table4_text(rows: Sequence[Row]) -> str:
    from daemon.paper_table4 import VARIANTS

    w = 13
    lines = [
        "The paper's Table 4 (what its arm executed) with its Table 3 (what it planned), and "
        "ours from the journal",
        f"{'':<16}{'total time taken (s)':^{2 * w}}{'total distance (cm)':^{2 * w}}"
        f"{'planned distance (cm)':^{2 * w}}{'executed / planned':^{2 * w}}",
        f"{'case':<8}{'source':<8}" + f"{'without PSO':>{w}}{'with PSO':>{w}}" * 4,
    ]
    notes = []
    for row in rows:
        for source, cells in (("paper", row.paper), ("ours", row.ours)):
            got = [cells.get(v) for v in VARIANTS]
            line = f"{_case_name(row.case) if source == 'paper' else '':<8}{source:<8}"
            line += "".join(_num(None if c is None else c.time_s, w) for c in got)
            line += "".join(_num(None if c is None else c.length_cm, w) for c in got)
            line += "".join(_num(None if c is None else c.planned_length_cm, w) for c in got)
            line += "".join(
                f"{_pct(None if c is None else c.executed_over_planned_pct):>{w}}" for c in got
            )
            lines.append(line)
        for v in VARIANTS:
            c = row.ours.get(v)
            if c is not None:
                runs = f" (the last of {c.runs})" if c.runs > 1 else ""
                notes.append(f"{_case_name(row.case)} {v} PSO: motion {c.motion_id}{runs}")
            else:
                notes.append(f"{_case_name(row.case)} {v} PSO: no motion of the journal")
    lines += [
        "",
        *textwrap.wrap(
            "ours: time from motion_started to motion_done, distance the tool point's measured "
            "path, planned distance the plan's. A motion is told by its start, goal and spheres "
            "(scenes/paper_case*.toml) and by its inner control points (the unoptimised "
            "curve's: without PSO), or by --label.",
            100,
        ),
        *notes,
    ]
    return "\n".join(lines)


def _case_name(case: CaseName) -> str:
    return f"case {case[-1]}"

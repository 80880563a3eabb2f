"""Benchmark of the Bezier-PSO planner against the physical limit and against OMPL.

    .venv/bin/python bench/planner.py            # full run, a few minutes
    .venv/bin/python bench/planner.py --quick    # smoke run, margin 0 only, few runs

Prints markdown tables (the README quotes them): per paper case and margin, the shortest
collision-free path for a point (bench/lower_bound.py), the planner's presets and OMPL's
planners on the same spheres; then what planning the whole arm costs. Timing targets are
reported here, never asserted in tests (the machine is shared and noisy).
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    # `python bench/planner.py` puts bench/ first on sys.path, where this very file would
    # shadow the `planner` package: put the project root there instead.
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import argparse
import os
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bench.lower_bound import ShortestPath, polyline_clearance, shortest_path
from drivers.labvolt5250.model import ArmModel
from planner.bezier import arc_length
from planner.clearance import curve_sphere_clearance
from planner.plan import curve_arm_clearance, plan_path
from planner.presets import Preset
from planner.results import Plan, PlanError
from planner.scene import Scene, load_scene

ROOT = Path(__file__).resolve().parent.parent
CASES = ("paper_case1", "paper_case2")
TARGET_GAP_PCT = {0.0: 0.01, 1.0: 0.1}  # the targets: default vs the lower bound
TARGET_PEER_PCT = 0.01  # default vs AORRTC's 0.5 s length
TARGET_SPEEDUP = 10.0
TARGET_MS = 50.0
PEERS: tuple[tuple[str, str, float, bool], ...] = (
    # label, OMPL planner, time budget (s), simplify afterwards
    ("OMPL RRTConnect + simplify", "RRTConnect", 0.5, True),
    ("OMPL BIT* 0.05 s", "BITstar", 0.05, False),
    ("OMPL BIT* 0.5 s", "BITstar", 0.5, False),
    ("OMPL AORRTC 0.05 s", "AORRTC", 0.05, False),
    ("OMPL AORRTC 0.5 s", "AORRTC", 0.5, False),
)


@dataclass(frozen=True)
class Config:
    margins: tuple[float, ...]
    default_runs: int
    paper_runs: int
    peer_runs: int
    segments: int
    n_sides: int
    n_mixed: int
    whole_arm_paper: bool


FULL = Config((0.0, 1.0), 20, 5, 10, 200, 8, 8, True)
QUICK = Config((0.0,), 3, 1, 2, 60, 4, 2, False)


@dataclass(frozen=True)
class Row:
    method: str
    runs: int
    length_cm: float
    clearance_cm: float
    time_s: float
    corner_deg: float | None  # None: a smooth curve
    note: str = ""


def _median(values: Sequence[float]) -> float:
    return float(statistics.median(values)) if values else float("nan")


def _gap_pct(length: float, bound: float) -> float:
    return 100.0 * (length - bound) / bound


def _fmt_ms(seconds: float) -> str:
    return f"{1e3 * seconds:.1f}"


def _plans(scene: Scene, arm: ArmModel, preset: Preset, runs: int, **kw: object) -> list[Plan]:
    """`runs` plans with seeds 0..runs-1 (the default preset ignores the seed)."""
    return [plan_path(scene, arm, preset, seed=s, **kw) for s in range(runs)]  # type: ignore[arg-type]


def _planner_row(scene: Scene, arm: ArmModel, preset: Preset, runs: int, margin: float) -> Row:
    try:
        plans = _plans(scene, arm, preset, runs, margin_cm=margin)
    except PlanError as err:
        return Row(
            f"Bezier `{preset}`",
            runs,
            float("nan"),
            float("nan"),
            float("nan"),
            None,
            f"failed: {err.message}",
        )
    lengths = [p.length_cm for p in plans]
    note = (
        ""
        if max(lengths) - min(lengths) < 1e-9
        else (f"seeds 0..{runs - 1}: {min(lengths):.4f}..{max(lengths):.4f}")
    )
    return Row(
        f"Bezier `{preset}`",
        runs,
        _median(lengths),
        min(float(p.min_clearance_cm or np.inf) for p in plans),
        _median([p.plan_time_s for p in plans]),
        None,
        note,
    )


def scene_line_free(scene: Scene, radii: np.ndarray) -> bool:
    line = np.vstack([scene.start_cm, scene.goal_cm])
    return polyline_clearance(line, scene.obstacles.centers_cm, radii) > 0.0


def _peer_rows(scene: Scene, margin: float, runs: int) -> list[Row]:
    try:
        from bench import ompl_peers
    except ImportError as err:  # ompl is the `bench` extra
        return [
            Row("OMPL", 0, float("nan"), float("nan"), float("nan"), None, f"not installed ({err})")
        ]
    rows = []
    radii = scene.obstacles.radii_cm + margin
    for label, name, budget, simplify in PEERS:
        out = [
            ompl_peers.solve(
                scene.start_cm,
                scene.goal_cm,
                scene.obstacles.centers_cm,
                radii,
                name,
                budget,
                simplify=simplify,
            )
            for _ in range(runs)
        ]
        ok = [r for r in out if r.solved]
        note = (
            ""
            if len(ok) == runs
            else (
                f"solved {len(ok)}/{runs} "
                f"({', '.join(sorted({r.status for r in out if not r.solved}))})"
            )
        )
        if not ok and scene_line_free(scene, radii):
            note += "; OMPL logs 'Zero-length path found': here the straight line is free"
        if ok:
            note = (note + "; " if note else "") + (
                f"length {min(r.length_cm for r in ok):.4f}..{max(r.length_cm for r in ok):.4f}"
            )
        rows.append(
            Row(
                label,
                runs,
                _median([r.length_cm for r in ok]),
                min((r.clearance_cm for r in ok), default=float("nan")) + margin,
                _median([r.time_s for r in out]),
                max((r.max_corner_deg for r in ok), default=float("nan")),
                note,
            )
        )
    return rows


def _lower_bound_text(lb: ShortestPath, seconds: float) -> str:
    head = (
        f"Lower bound (point robot, shortest collision-free path): **{lb.length_cm:.6f} cm** "
        f"({lb.source}; accuracy ±{lb.accuracy_cm:.1e} cm). Straight line {lb.straight_cm:.6f} cm."
    )
    if lb.starts == 0:
        return head + " The straight line clears every sphere: nothing to optimise."
    poly = ", ".join(f"{n} segments {v:.6f}" for n, v in lb.polyline_cm.items())
    touched = ", ".join(str(j + 1) for j in lb.touched) or "none"
    return (
        f"{head} Polyline (SLSQP, every segment clears every sphere): {poly}; extrapolated "
        f"{lb.extrapolated_cm:.6f}. Obstacles wrapped (numbered as in the scene file): "
        f"{touched}. Local minima from {lb.starts} starts: "
        f"{', '.join(f'{v:.6f}' for v in lb.local_minima_cm)}. Solved in {seconds:.1f} s."
    )


def _table(rows: Sequence[Row], bound: float) -> list[str]:
    out = [
        "| method | runs | length (cm) | gap to lower bound | min clearance (cm) "
        "| time, median (ms) | max corner (deg) | note |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        corner = "smooth" if r.corner_deg is None else f"{r.corner_deg:.2f}"
        out.append(
            f"| {r.method} | {r.runs} | {r.length_cm:.6f} | {_gap_pct(r.length_cm, bound):+.5f} % "
            f"| {r.clearance_cm:.6f} | {_fmt_ms(r.time_s)} | {corner} | {r.note} |"
        )
    return out


def _verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


def _targets(rows: Sequence[Row], bound: float, margin: float) -> list[str]:
    by = {r.method: r for r in rows}
    d = by["Bezier `default`"]
    lines = []
    if margin in TARGET_GAP_PCT:
        gap = _gap_pct(d.length_cm, bound)
        lines.append(
            f"- `default` gap to the lower bound {gap:+.5f} % (target <= "
            f"{TARGET_GAP_PCT[margin]} %): {_verdict(gap <= TARGET_GAP_PCT[margin])}"
        )
    ao = by.get("OMPL AORRTC 0.5 s")
    if ao is not None and np.isfinite(ao.length_cm):
        rel = _gap_pct(d.length_cm, ao.length_cm)
        speed = ao.time_s / d.time_s
        lines.append(
            f"- `default` vs AORRTC 0.5 s: length {rel:+.5f} % (target <= +{TARGET_PEER_PCT} %): "
            f"{_verdict(rel <= TARGET_PEER_PCT)}; {speed:.0f}x faster (target >= "
            f"{TARGET_SPEEDUP:.0f}x): {_verdict(speed >= TARGET_SPEEDUP)}; and smooth "
            f"(AORRTC's polyline turns by up to {ao.corner_deg:.2f} deg at a corner)"
        )
    lines.append(
        f"- `default` median plan time {_fmt_ms(d.time_s)} ms, tool point only (target "
        f"<= {TARGET_MS:.0f} ms with the whole arm: see the whole-arm table)"
    )
    return lines


def bench_case(name: str, scene: Scene, arm: ArmModel, cfg: Config, margin: float) -> list[str]:
    t0 = time.perf_counter()
    lb = shortest_path(
        scene.start_cm,
        scene.goal_cm,
        scene.obstacles.centers_cm,
        scene.obstacles.radii_cm,
        margin_cm=margin,
        segments=cfg.segments,
        n_sides=cfg.n_sides,
        n_mixed=cfg.n_mixed,
    )
    lb_s = time.perf_counter() - t0
    line = np.vstack([scene.start_cm, scene.goal_cm])
    line_clr = polyline_clearance(line, scene.obstacles.centers_cm, scene.obstacles.radii_cm)
    rows = [
        Row(
            "straight line (lower bound too)",
            1,
            lb.straight_cm,
            line_clr,
            float("nan"),
            0.0,
            "collides" if line_clr < margin else "free",
        )
    ]
    rows.append(_planner_row(scene, arm, "default", cfg.default_runs, margin))
    paper = _planner_row(scene, arm, "paper", cfg.paper_runs, margin)
    if cfg.paper_runs < 20:
        paper = Row(
            paper.method,
            paper.runs,
            paper.length_cm,
            paper.clearance_cm,
            paper.time_s,
            None,
            "; ".join(x for x in (f"fewer runs ({cfg.paper_runs}): seconds each", paper.note) if x),
        )
    rows.append(paper)
    rows += _peer_rows(scene, margin, cfg.peer_runs)
    title = f"### {name}, margin {margin:g} cm (tool point only, as in the paper)"
    return [
        title,
        "",
        _lower_bound_text(lb, lb_s),
        "",
        *_table(rows, lb.length_cm),
        "",
        *_targets(rows, lb.length_cm, margin),
        "",
    ]


def _arm_clearance_of(
    scene: Scene, arm: ArmModel, ctrl: np.ndarray, margin: float, plan: Plan | None = None
) -> float:
    """Whole-arm clearance of a given curve (a plan's: its pieces and pitch), judged by the
    planner's own rule (elbow branch, capsules, refinement): a tool-point-only curve gets the
    same test as a plan."""
    if plan is None:
        return float(curve_arm_clearance(scene, arm, ctrl, margin))
    return float(
        curve_arm_clearance(
            scene, arm, ctrl, margin, piece_degree=plan.piece_degree,
            pitch_control_deg=plan.pitch_control_deg,
        )
    )  # fmt: skip


def _safe(arm_clearance: float) -> str:
    return "yes" if arm_clearance >= 0 else "**no**"


def bench_whole_arm(names: Sequence[str], arm: ArmModel, cfg: Config) -> list[str]:
    out = [
        "### Whole arm: what planning every link costs (margin 0 cm, the paper's scenes)",
        "",
        "| case | curve | runs | length (cm) | duration (s) | tool clearance (cm) "
        "| arm clearance (cm) | safe for the arm | time, median (ms) |",
        "|---|---|---:|---:|---:|---:|---:|---|---:|",
    ]
    # label, preset, whole_arm, runs
    variants: list[tuple[str, Preset, bool, int]] = [
        ("`paper`, tool point", "paper", False, cfg.paper_runs),
        ("`default`, tool point", "default", False, cfg.default_runs),
        ("`default`, whole arm", "default", True, cfg.default_runs),
    ]
    if cfg.whole_arm_paper:
        variants.append(("`paper`, whole arm", "paper", True, 1))
    worst_ms = 0.0
    for name in names:
        scene = load_scene(ROOT / "scenes" / f"{name}.toml")
        init = scene.initial_curve()
        init_tool = float(
            curve_sphere_clearance(init, scene.obstacles.centers_cm, scene.obstacles.radii_cm)[
                0
            ].min()
        )
        init_arm = _arm_clearance_of(scene, arm, init, 0.0)
        out.append(
            f"| {name} | paper's initial curve | 1 | {arc_length(init):.4f} | - "
            f"| {init_tool:.4f} | {init_arm:.3f} | {_safe(init_arm)} | - |"
        )
        tool_only: Plan | None = None
        for label, preset, whole, runs in variants:
            try:
                plans = _plans(scene, arm, preset, runs, whole_arm=whole, margin_cm=0.0)
            except PlanError as err:
                out.append(f"| {name} | {label} | {runs} | failed: {err.message} | | | | | |")
                continue
            p = plans[0]
            arm_c = p.arm_clearance_cm
            if arm_c is None:  # a tool-point plan: judge it by the whole-arm rule anyway
                arm_c = _arm_clearance_of(scene, arm, p.control_points_cm, 0.0, p)
            ms = 1e3 * _median([q.plan_time_s for q in plans])
            cost = ""
            if preset == "default" and not whole:
                tool_only = p
            elif preset == "default" and tool_only is not None:
                worst_ms = max(worst_ms, ms)
                cost = (
                    f" (+{p.length_cm - tool_only.length_cm:.4f} cm, "
                    f"{p.duration_s - tool_only.duration_s:+.3f} s)"
                )
            out.append(
                f"| {name} | {label} | {runs} | {p.length_cm:.4f}{cost} | {p.duration_s:.3f} "
                f"| {p.min_clearance_cm or float('nan'):.4f} | {arm_c:.3f} | {_safe(arm_c)} "
                f"| {ms:.1f} |"
            )
    out += [
        "",
        f"- `default` with the whole arm, median plan time, worst case: {worst_ms:.1f} ms "
        f"(target <= {TARGET_MS:.0f} ms): {_verdict(worst_ms <= TARGET_MS)}",
        "- Arm clearance: the planner's sampled capsule check (upper arm, forearm, gripper vs "
        "spheres and table) less half the largest link move between samples; negative: some "
        "link enters an obstacle. Durations: the planner's time law (joint and tool-speed limits).",
        "",
    ]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="fast smoke run: margin 0, few runs")
    parser.add_argument("--seed", type=int, default=1, help="OMPL's global seed (default 1)")
    args = parser.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    try:
        from bench import ompl_peers

        ompl_peers.quiet()
        ompl_peers.seed(args.seed)
    except ImportError:
        pass
    arm = ArmModel()
    t0 = time.perf_counter()
    print(f"## Planner benchmark ({'quick' if args.quick else 'full'} run)\n")
    for name in CASES:
        scene = load_scene(ROOT / "scenes" / f"{name}.toml")
        for margin in cfg.margins:
            print("\n".join(bench_case(name, scene, arm, cfg, margin)), flush=True)
    print("\n".join(bench_whole_arm(CASES, arm, cfg)), flush=True)
    print(f"Total benchmark time {load_note(time.perf_counter() - t0)}")
    return 0


def load_note(elapsed_s: float) -> str:
    """How long a run took and how busy the machine was meanwhile: its wall-clock times mean
    little without the load (the machine is shared)."""
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    return (
        f"{elapsed_s:.0f} s; load average {load} on {os.cpu_count()} CPUs (times are wall "
        "clock on a shared machine)."
    )


if __name__ == "__main__":
    sys.exit(main())

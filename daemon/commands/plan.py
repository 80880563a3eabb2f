"""`labvolt plan SCENE.toml`: plan a scene offline and print the plan (or why there is none)."""

from __future__ import annotations

import argparse
import json
import sys

HELP = "plan a collision-free Bezier path for a scene file (no arm, no daemon needed)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from daemon.commands.common import Formatter, epilog

    parser.formatter_class = Formatter
    parser.epilog = epilog(
        "labvolt plan scenes/paper_case2.toml",
        "labvolt plan scenes/paper_case1.toml --preset paper --json",
        "labvolt plan scenes/paper_case2.toml --plot case2.png",
    )
    parser.add_argument("scene", metavar="SCENE.toml", help="scene file (format: docs/scenes.md)")
    parser.add_argument(
        "--preset",
        choices=("paper", "default"),
        default=None,
        help="paper = the paper's particle swarm; default = fast exact optimiser "
        "(default: the scene's [planner] preset, else default)",
    )
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object (docs/scenes.md)"
    )
    parser.add_argument("--plot", metavar="FILE.png", help="draw the paper's Figures 2-3 view")


def _summary(plan: object) -> str:
    from planner.plan import Plan

    assert isinstance(plan, Plan)
    lines = []
    if plan.initial is not None:
        c0 = plan.initial.min_clearance_cm
        lines.append(
            f"unoptimized: length {plan.initial.length_cm:.4f} cm, paper time "
            f"{plan.initial.paper_time_s:.3f} s"
            + ("" if c0 is None else f", clearance {c0:.4f} cm")
        )
    arm = "not checked" if plan.arm_clearance_cm is None else f"{plan.arm_clearance_cm:.4f} cm"
    clr = "no obstacles" if plan.min_clearance_cm is None else f"{plan.min_clearance_cm:.4f} cm"
    lines.append(
        f"optimized ({plan.preset}, {plan.spans} x degree {plan.piece_degree}): length "
        f"{plan.length_cm:.4f} cm, paper time {plan.paper_time_s:.3f} s, duration "
        f"{plan.duration_s:.3f} s"
    )
    lines.append(
        f"  tool clearance {clr}, whole-arm clearance {arm}, joint path within limits: "
        f"{'yes' if plan.joint_path_ok else 'no'}, tool pitch {plan.pitch_deg[0]:g} -> "
        f"{plan.pitch_deg[1]:g} deg"
    )
    lines.append(f"  planned in {plan.plan_time_s * 1e3:.1f} ms")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from drivers.labvolt5250.model import ArmModel
    from planner.plan import PlanError, plan_path
    from planner.scene import SceneError, load_scene

    try:
        scene = load_scene(args.scene)
        arm = ArmModel(table_z_cm=scene.table_z_cm)
        plan = plan_path(scene, arm, args.preset)
    except SceneError as err:
        print(f"labvolt plan: {err}", file=sys.stderr)
        return 2
    except PlanError as err:
        print(f"labvolt plan: no plan ({err.code}): {err.message}", file=sys.stderr)
        return 1
    if args.plot:
        try:
            from planner.figure import save_figure

            save_figure(scene, plan, args.plot)
        except ImportError:
            print(
                "labvolt plan: --plot needs matplotlib (pip install labvolt[plot])", file=sys.stderr
            )
            return 2
        except (OSError, ValueError) as err:
            print(f"labvolt plan: cannot write {args.plot}: {err}", file=sys.stderr)
            return 2
    if args.json:
        print(json.dumps(plan.to_json()))
    else:
        print(_summary(plan))
        if args.plot:
            print(f"  figure written to {args.plot}")
    return 0

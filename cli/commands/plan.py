"""`labvolt plan SCENE.toml`: plan a scene file offline and print the plan (or why there is
none); `labvolt plan --xyz X Y Z`: ask the daemon to plan from the arm's pose in its own scene
(`cmd/plan`: nothing moves)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HELP = (
    "plan a collision-free Bezier path: for a scene file (no arm, no daemon needed), or by "
    "the daemon from the arm's pose in its scene (--xyz / --joints; nothing moves)"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cli.commands.common import add_connection, epilog
    from cli.commands.motion import add_target

    parser.epilog = epilog(
        "labvolt plan scenes/paper_case2.toml",
        "labvolt plan scenes/paper_case1.toml --preset paper --json",
        "labvolt plan scenes/paper_case2.toml --plot case2.png",
        "labvolt plan --xyz 54.521 20.685 15.028     # by the daemon, from the arm's pose",
    )
    parser.add_argument(
        "scene",
        metavar="SCENE.toml",
        nargs="?",
        help="scene file (format: docs/scenes.md); without it, the daemon plans (--xyz/--joints)",
    )
    add_target(parser, required=False)
    parser.add_argument("--plot", metavar="FILE.png", help="draw the paper's Figures 2-3 view")
    add_connection(parser)


def _summary(plan: object, scene_file: str) -> str:
    from planner.figure import what_was_planned
    from planner.results import Plan

    assert isinstance(plan, Plan)
    lines = [
        f"{Path(scene_file).name}: {what_was_planned(plan)} (every length: the tool point's path)"
    ]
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
    from cli.commands.common import EXIT_USAGE, fail

    by_daemon = args.xyz is not None or args.joints is not None
    if by_daemon == (args.scene is not None):
        return fail(
            "plan", "give a scene file, or a goal for the daemon (--xyz / --joints)", EXIT_USAGE
        )
    if by_daemon:
        if args.plot:
            return fail("plan", "--plot draws a scene file's plan; give SCENE.toml", EXIT_USAGE)
        return _by_daemon(args)
    return _offline(args)


def _by_daemon(args: argparse.Namespace) -> int:
    """`cmd/plan` with the flags of `move`: the daemon's scene, the arm's measured pose."""
    from cli.commands.common import EXIT_OK, EXIT_USAGE, connect, fail, refused
    from cli.commands.motion import move_request

    req = move_request(args)
    if isinstance(req, str):
        return fail("plan", req, EXIT_USAGE)
    with connect(args, "plan", controller=True) as client:
        reply = client.plan(req, timeout=args.timeout)
    if args.json:
        print(reply.model_dump_json(exclude_none=True), flush=True)
    if not reply.ok:
        return refused("plan", reply.error)
    if not args.json and reply.plan is not None:
        p = reply.plan
        arm = "not checked" if p.arm_clearance_cm is None else f"{p.arm_clearance_cm:.4f} cm"
        print(
            f"planned by the daemon from the arm's pose (measured), {p.planned_for}: length "
            f"{p.length_cm:.4f} cm (the tool point's path), duration {p.duration_s:.3f} s, "
            f"{len(p.control_points_cm)} control points\n"
            f"  tool clearance {p.min_clearance_cm:.4f} cm, whole-arm clearance {arm}\n"
            f"  planned in {p.plan_time_s * 1e3:.1f} ms (nothing moved: `labvolt move` runs it)"
        )
    return EXIT_OK


def _offline(args: argparse.Namespace) -> int:
    from drivers.labvolt5250.model import ArmModel
    from planner.plan import plan_path
    from planner.results import PlanError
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

            save_figure(scene, plan, args.plot, name=Path(args.scene).stem)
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
        print(_summary(plan, args.scene))
        if args.plot:
            print(f"  figure written to {args.plot}")
    return 0

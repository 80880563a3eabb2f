"""`labvolt teach NAME | points | forget NAME`: the taught points (the arm's measured pose
stored under a name, in the points file beside the daemon's journal)."""

from __future__ import annotations

import argparse

from cli.commands.common import EXIT_OK, EXIT_USAGE, add_connection, ask, epilog, fail

HELP = "the taught points"
HELP_FOR = {
    "teach": "store the arm's pose as measured now under NAME (a move or a task can go there)",
    "points": "list the taught points",
    "forget": "remove the taught point NAME",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    name = p.prog.split()[-1]
    examples = {
        "points": ("labvolt points", "labvolt points --json"),
        "teach": ("labvolt teach pick", "labvolt teach place --json"),
        "forget": ("labvolt teach spare && labvolt forget spare",),
    }
    p.epilog = epilog(*examples[name])
    if name != "points":
        p.add_argument("name", help="the point's name: letters, digits, _ . - (a letter first)")
    add_connection(p)


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from daemon.wire.points import ForgetRequest, PointsReply, TeachRequest
    from daemon.wire.schema import POINT_NAME_RULE

    name = args.command
    try:
        body = {"teach": TeachRequest, "forget": ForgetRequest}[name](name=args.name)
    except KeyError:
        body = None  # `points`: nothing to send
    except ValidationError:
        return fail(name, f"not a point name: {args.name!r} ({POINT_NAME_RULE})", EXIT_USAGE)
    reply, status = ask(args, name, f"cmd/{name}", body)
    if status is not None:
        return status
    assert isinstance(reply, PointsReply)
    if not args.json:
        shown = (reply.points or []) if name == "points" else [reply.point] if reply.point else []
        if name == "forget":
            print(f"forgot {args.name}")
        elif not shown:
            print("no point is taught yet (labvolt teach NAME stores the arm's pose)")
        for p in shown:
            j = p.joints_deg
            x, y, z = p.xyz_cm
            print(
                f"{p.name}: tool ({x:.2f}, {y:.2f}, {z:.2f}) cm, pitch {p.pitch_deg:.1f} deg; "
                f"joints {j.base:.2f} {j.shoulder:.2f} {j.elbow:.2f} {j.wrist_pitch:.2f} "
                f"{j.wrist_roll:.2f} deg, gripper {p.gripper_mm:.1f} mm"
            )
    return EXIT_OK

"""`labvolt home | move | gripper | jog`: start something on the arm and, unless --no-wait,
wait for its end with progress; the exit status says how it ended (cli/commands/waiting.py).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from cli.commands.common import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    add_connection,
    connect,
    epilog,
    fail,
    finite,
    refused,
)
from planner.input_errors import first_problem
from planner.presets import PRESETS

if TYPE_CHECKING:
    from pydantic import BaseModel, ValidationError

    from cli.commands.waiting import Bar, Outcome
    from daemon.wire.client import Outcome as WireOutcome
    from daemon.wire.events import Event
    from daemon.wire.schema import MoveRequest, State

    Judge = Callable[[Event], Outcome | None]
    Shows = Callable[[Bar, Event | None, State | None], None]

HELP = "start a motion on the arm and wait for its end"
HELP_FOR = {
    "home": "home the arm (HARDHOME) and wait until it is homed, showing the controller's steps",
    "move": "plan a collision-free motion to a tool point (--xyz) or joint angles (--joints), "
    "run it and wait for its end, showing progress",
    "gripper": "open or close the gripper, or set its width (--mm), and wait",
    "jog": "move one joint by a small angle (degrees) and wait",
}
EXAMPLES = {
    "home": ("labvolt home", "labvolt home --no-wait"),
    "move": (
        "labvolt move --xyz 54.521 20.685 15.028",
        "labvolt move --xyz 22.26 -32.88 25.56 --pitch -90 --speed-scale 0.5",
        "labvolt move --joints 0 90 0 -45",
    ),
    "gripper": ("labvolt gripper open", "labvolt gripper --mm 20"),
    "jog": ("labvolt jog base 5", "labvolt jog wrist_roll -10"),
}
JOINT_ORDER = "base shoulder elbow wrist_pitch [wrist_roll]"


def add_arguments(p: argparse.ArgumentParser) -> None:
    name = p.prog.split()[-1]
    p.epilog = epilog(*EXAMPLES[name])
    if name == "move":
        add_target(p, required=True)
        p.add_argument("--replace", action="store_true", help="replace a motion in progress")
    elif name == "gripper":
        p.add_argument("action", nargs="?", choices=("open", "close"), help="open or close")
        p.add_argument("--mm", type=finite, help="opening width instead, mm")
    elif name == "jog":
        from drivers.labvolt5250.joints import JOINTS

        p.add_argument("joint", choices=JOINTS, help="the joint to move")
        p.add_argument("delta_deg", type=finite, metavar="DELTA_DEG", help="degrees (signed)")
    p.add_argument("--no-wait", action="store_true", help="return once accepted, without waiting")
    p.add_argument(
        "--wait-timeout",
        type=float,
        default=180.0,
        help="longest wait for the end, s (a motion: its duration + this)",
    )
    add_connection(p)


def _request(args: argparse.Namespace) -> tuple[str, BaseModel | None] | str:
    """The key and request for this command, or why the arguments are wrong (usage)."""
    from pydantic import ValidationError

    from daemon.wire.api_table import GRIPPER, HOME, JOG, MOVE
    from daemon.wire.schema import GripperRequest, JogRequest

    try:
        match args.command:
            case "home":
                return HOME.key, None
            case "move":
                move = move_request(args)
                return move if isinstance(move, str) else (MOVE.key, move)
            case "gripper":
                if (args.action is None) == (args.mm is None):
                    return "give open, close or --mm W (one of them)"
                body = {"action": args.action} if args.action else {"mm": args.mm}
                return GRIPPER.key, GripperRequest.model_validate(body)
            case _:
                return JOG.key, JogRequest(joint=args.joint, delta_deg=args.delta_deg)
    except ValidationError as exc:
        return _flag_error(exc)


_FLAGS = {"speed_scale": "--speed-scale", "pitch_deg": "--pitch", "mm": "--mm"}


def add_target(p: argparse.ArgumentParser, *, required: bool) -> None:
    """The goal of `move` and of `plan` against the daemon: the same flags, one meaning."""
    t = p.add_mutually_exclusive_group(required=required)
    t.add_argument("--xyz", nargs=3, type=finite, metavar=("X", "Y", "Z"), help="tool point, cm")
    t.add_argument("--joints", nargs="+", type=finite, metavar="DEG", help=JOINT_ORDER)
    p.add_argument("--pitch", type=finite, help="tool pitch with --xyz, deg from horizontal")
    p.add_argument("--speed-scale", type=finite, default=1.0, help="fraction of the planned speed")
    p.add_argument(
        "--preset",
        choices=PRESETS,
        default=None,
        help="planner: default (fast, exact) or paper (the paper's swarm; seconds); "
        "unset: the scene file's or the daemon's [planner] preset",
    )


def move_request(args: argparse.Namespace) -> MoveRequest | str:
    """The `cmd/move` / `cmd/plan` request of the target flags, or why they are wrong."""
    from pydantic import ValidationError

    from daemon.wire.schema import MoveRequest

    target: dict[str, object]
    if args.xyz is not None:
        target = {"xyz_cm": tuple(args.xyz)}
        if args.pitch is not None:
            target["pitch_deg"] = args.pitch
    else:
        if args.pitch is not None:
            return "--pitch goes with --xyz, not --joints"
        if not 4 <= len(args.joints) <= 5:
            return f"--joints takes 4 or 5 angles: {JOINT_ORDER}"
        from drivers.labvolt5250.joints import JOINTS

        target = {"joints_deg": dict(zip(JOINTS, args.joints, strict=False))}
    options: dict[str, object] = {"speed_scale": args.speed_scale}
    if args.preset:
        options["preset"] = args.preset
    if getattr(args, "replace", False):
        options["replace"] = True
    try:
        return MoveRequest.model_validate({"target": target, "options": options})
    except ValidationError as exc:
        return _flag_error(exc)


def _flag_error(exc: ValidationError) -> str:
    """A pydantic error in the words of the flag the user typed."""
    problem = first_problem(exc)
    name = str(problem.loc[-1]) if problem.loc else "the request"
    return f"{_FLAGS.get(name, name)}: {problem.message}"


def run(args: argparse.Namespace) -> int:
    from cli.commands.waiting import Bar, Watcher, outcome_line

    name = args.command
    req = _request(args)
    if isinstance(req, str):
        return fail(name, req, EXIT_USAGE)
    key, body = req
    with connect(args, name, controller=True) as client:
        watcher = Watcher(client)  # before the request: no outcome can slip past
        try:
            reply = client.request(key, body, timeout=args.timeout)
        except KeyboardInterrupt:  # it may have started: stop whatever it started
            client.stop(timeout=5.0)
            return fail(name, "interrupted while the daemon planned it: sent cmd/stop")
        if args.json:
            print(reply.model_dump_json(exclude_none=True), flush=True)
        if not reply.ok:
            return refused(name, reply.error)
        if args.no_wait:
            if not args.json:
                mid = f" (motion {reply.motion_id})" if reply.motion_id else ""
                print(f"accepted{mid}", flush=True)
            return EXIT_OK
        if name == "home":
            judge, progress, timeout = _homing(args)
        else:
            assert reply.motion_id is not None
            duration = reply.plan.duration_s if reply.plan is not None else 0.0
            judge, progress = _motion(args, reply.motion_id, duration)
            timeout = duration + args.wait_timeout
        with Bar(name, plain=True if args.json else None) as bar:
            outcome = watcher.wait(judge, lambda e, s: progress(bar, e, s), timeout, name)
    if args.json:
        return outcome.status
    return outcome_line(name, outcome)


def _said(ended: WireOutcome | None, done: str) -> Outcome | None:
    """The client's outcome (daemon/wire/client.py judges the events) as an exit status and
    a line: `done` if it is done."""
    from cli.commands.waiting import Outcome

    if ended is None:
        return None
    return Outcome(EXIT_OK, done) if ended.ok else Outcome(EXIT_FAILED, ended.message)


def _homing(args: argparse.Namespace) -> tuple[Judge, Shows, float]:
    from daemon.wire.client import homing_outcome
    from daemon.wire.events import HomingProgressEvent

    def judge(e: Event) -> Outcome | None:
        if args.json:
            print(e.model_dump_json(), flush=True)
        return _said(homing_outcome(e), "homed")

    def progress(bar: Bar, e: Event | None, s: State | None) -> None:
        if isinstance(e, HomingProgressEvent):
            i, total, step = e.details.index, e.details.total, e.details.step
            of = f" of {total}" if total else ""
            said = "" if step == str(i) else f" ({step})"  # the controller's own words
            bar.update(i / total if total else None, f"step {i}{of}{said}")

    return judge, progress, args.wait_timeout


def _motion(args: argparse.Namespace, motion_id: str, duration_s: float) -> tuple[Judge, Shows]:
    from daemon.wire.client import motion_outcome
    from daemon.wire.events import motion_id_of

    t0 = time.monotonic()

    def judge(e: Event) -> Outcome | None:
        if motion_id_of(e) not in (None, motion_id):
            return None
        if args.json and e.kind.startswith("motion"):
            print(e.model_dump_json(), flush=True)
        return _said(motion_outcome(e, motion_id), f"done in {time.monotonic() - t0:.1f} s")

    def progress(bar: Bar, e: Event | None, s: State | None) -> None:
        if s is None or s.motion is None or s.motion.id != motion_id:
            return
        f = s.motion.progress
        left = _distance_left(args, s)
        eta = max(duration_s * (1.0 - f), 0.0)
        bar.update(f, f"{left} to go, {eta:.1f} s left" if left else f"{eta:.1f} s left")

    return judge, progress


def _distance_left(args: argparse.Namespace, s: State) -> str:
    if getattr(args, "xyz", None) is not None and s.tcp_cm is not None:
        d = math.dist(s.tcp_cm, args.xyz)
        return f"{d:.1f} cm"
    return ""

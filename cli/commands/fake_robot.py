"""`labvolt fake-robot`: the controller emulator on a pty, until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fake_robot.controller import FakeRobotSettings

HELP = "run the Lab-Volt 5250 controller emulator on a pseudo-terminal (a stand-in for the arm)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cli.commands.common import epilog

    parser.epilog = epilog(
        "labvolt fake-robot --link /tmp/lv5250",
        "labvolt fake-robot --link /tmp/lv5250 --config labvolt.toml   # its [controller]",
        "labvolt fake-robot --link /tmp/lv5250 --scene scenes/paper_case1.toml "
        '--record /tmp/record.jsonl --faults "garbage@2s:20,drop@5s:2s"',
    )
    parser.add_argument(
        "--link", required=True, help="symlink to create for the device, e.g. /tmp/lv5250"
    )
    parser.add_argument(
        "--baud", type=int, default=9600, help="pacing in baud; 0 = no pacing (default 9600)"
    )
    parser.add_argument(
        "--faults",
        default="",
        help='scheduled faults, e.g. "garbage@2s:20,silence@3s:1.5s,drop@5s:2s" '
        "(grammar in fake_robot/faults.py)",
    )
    parser.add_argument(
        "--scene",
        help="scene TOML: record collisions of the arm with its obstacles; its objects (cubes) "
        "can be gripped",
    )
    parser.add_argument(
        "--record",
        help="write a JSON-lines record (rx, tx, counts at 50 Hz, collisions, objects; "
        "docs/cli.md)",
    )
    parser.add_argument(
        "--control", help="UNIX socket for run-time faults and state (one JSON object a line)"
    )
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=30,
        help="SCHED_FIFO priority of the emulator's thread, if allowed (default 30)",
    )
    assumed = parser.add_mutually_exclusive_group()
    assumed.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="emulate the controller a `labvolt daemon --config FILE` assumes: its [controller] "
        "section, and LABVOLT_CONTROLLER__* variables (default: the assumptions' defaults)",
    )
    assumed.add_argument(
        "--controller",
        metavar="JSON",
        help="the controller's assumptions as JSON (drivers/labvolt5250/assumptions.py), as "
        "`labvolt daemon --fake` hands them to its fake robot",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a setting of the emulated arm (fake_robot.controller.FakeRobotSettings, e.g. "
        "hardhome_duration_s=0.5), value as JSON; repeatable",
    )


def settings(args: argparse.Namespace) -> FakeRobotSettings:
    """What to emulate: the controller the daemon assumes (from --config or --controller,
    validated by the same model), in an arm of --set's settings."""
    from pydantic import ValidationError

    from daemon.config import format_validation_error, load_config
    from drivers.labvolt5250.assumptions import ControllerAssumptions, renamed_key
    from fake_robot.controller import FakeRobotSettings

    try:
        if args.config is not None:
            controller = load_config(args.config).controller
        elif args.controller is not None:
            controller = ControllerAssumptions.model_validate_json(args.controller)
        else:
            controller = ControllerAssumptions()
    except ValidationError as exc:
        why = format_validation_error(exc, ControllerAssumptions)
        raise ValueError(f"--controller: {why}") from None
    values: dict[str, Any] = {}
    for pair in args.set:
        key, sep, raw = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set {pair!r}: expected KEY=VALUE")
        assumption = key in ControllerAssumptions.model_fields or renamed_key(key, raw) is not None
        if key == "controller" or assumption:
            raise ValueError(
                f"--set {key}: an assumption about the controller, not the arm: give it in the "
                "[controller] section of --config FILE, so the daemon assumes it too"
            )
        try:
            values[key] = json.loads(raw)
        except ValueError:
            values[key] = raw  # a bare word
    try:
        return FakeRobotSettings(controller=controller, **values)
    except ValidationError as exc:
        raise ValueError(f"--set: {format_validation_error(exc, FakeRobotSettings)}") from None


def run(args: argparse.Namespace) -> int:
    from daemon.realtime import promote_current_thread
    from fake_robot.faults import FaultSpecError, parse_faults
    from fake_robot.server import FakeRobotServer

    done = threading.Event()
    prio = args.realtime_priority
    # before the pty exists: a Ctrl-C as soon as it appears must stop the server (and remove
    # the pty's link), not leave the command as "interrupted" with its threads running
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    try:
        emulated = settings(args)
        faults = parse_faults(args.faults)
        scene = None
        if args.scene:
            from planner.scene import load_scene

            scene = load_scene(args.scene)
        server = FakeRobotServer(
            args.link,
            baud=args.baud,
            settings=emulated,
            scene=scene,
            faults=faults,
            record=args.record,
            control_path=args.control,
            # the emulated controller has a CPU of its own: on a loaded machine its threads
            # ask for SCHED_FIFO (above the daemon's loop), as the hardware would run. Every
            # thread of this process is real-time, and the main thread sleeps until the end:
            # a normal-priority thread waiting for the GIL makes a real-time holder hand it
            # over and wait until that thread gets a CPU (seen: 100-200 ms stalls under load)
            thread_setup=lambda role: promote_current_thread(
                None if prio is None else prio - (role == "record")
            ),
            on_end=done.set,
        )
        server.start()
    except (ValueError, FaultSpecError, OSError) as exc:
        print(f"labvolt fake-robot: {exc}", file=sys.stderr)
        return 2
    print(f"fake-robot: {args.link} ready at {args.baud} baud", file=sys.stderr, flush=True)
    try:
        done.wait()  # a signal, or the server's thread ended
        if server.error is not None:
            print(f"labvolt fake-robot: server failed: {server.error!r}", file=sys.stderr)
            return 1
    finally:
        server.stop()
    return 0

"""`labvolt fake-robot`: the controller emulator on a pty, until SIGINT/SIGTERM.

`--arms N` runs N emulated arms (arm1..armN) in this one process, each with its own pty,
controller, record and control socket, exactly as N separate `labvolt fake-robot` would:
a classroom's emulators then share one interpreter and its imports (numpy, pydantic: most
of an emulator's memory) instead of paying for them once an arm.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cli.launch import ARM

if TYPE_CHECKING:
    from fake_robot.controller import FakeRobotSettings, SceneLike
    from fake_robot.faults import Fault
    from fake_robot.server import FakeRobotServer, SharedThreads

UNIX_PATH_MAX = 108  # sockaddr_un's sun_path on Linux, its terminating NUL included

HELP = "run the Lab-Volt 5250 controller emulator on a pseudo-terminal (a stand-in for the arm)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cli.commands.common import epilog

    parser.epilog = epilog(
        "labvolt fake-robot --link /tmp/lv5250",
        "labvolt fake-robot --link /tmp/lv5250 --config labvolt.toml   # its [controller]",
        "labvolt fake-robot --link /tmp/lv5250 --scene scenes/paper_case1.toml "
        '--record /tmp/record.jsonl --faults "garbage@2s:20,drop@5s:2s"',
        "labvolt fake-robot --arms 3 --link /tmp/lab/{arm}/lv5250 "
        "--control /tmp/lab/{arm}/control.sock   # arm1..arm3, one process",
    )
    parser.add_argument(
        "--link",
        required=True,
        help="symlink to create for the device, e.g. /tmp/lv5250; with --arms N, with {arm} "
        "in it (a directory named by {arm} is made if missing)",
    )
    from cli.commands.common import MAX_ARMS, arms_count

    parser.add_argument(
        "--arms",
        type=arms_count,
        default=1,
        metavar="N",
        help=f"emulate N arms, arm1..armN (1 to {MAX_ARMS}), in this one process: each its "
        "own pty, controller, record and control socket; --link, --record and --control "
        "then name each arm's with {arm} (scene, faults, settings, baud and controller are "
        "every arm's)",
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
        "docs/cli.md); with --arms N, with {arm} in it",
    )
    parser.add_argument(
        "--control",
        help="UNIX socket for run-time faults and state (one JSON object a line); with --arms "
        "N, with {arm} in it",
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


@dataclass(frozen=True)
class ArmPaths:
    """One emulated arm's files: its robot id, its pty's symlink, its record and socket."""

    robot: str
    link: Path
    record: Path | None
    control: Path | None


def arm_paths(args: argparse.Namespace) -> tuple[list[ArmPaths], list[Path]]:
    """Each arm's paths, `{arm}` replaced by its robot id, and the directories to make for
    them. With more than one arm every per-arm path must hold `{arm}` (else every arm would
    share one file: refused, naming the option). Each is checked here, before any pty is
    made (ValueError): a file its directory must take; a directory of its own (`{arm}` in
    the directory's part: /tmp/lab/{arm}/lv5250) is made at start if it is missing, so its
    nearest existing parent must be a directory this user may write in."""
    from cli.classroom import robot
    from daemon.config import check_writable

    given = {"--link": args.link, "--record": args.record, "--control": args.control}
    if args.arms > 1:
        for option, template in given.items():
            if template is not None and ARM not in template:
                raise ValueError(
                    f"{option} {template}: with --arms {args.arms} each arm needs its own, "
                    f"so the path takes {ARM} (e.g. /tmp/lab/{ARM}/lv5250)"
                )
    arms, missing = [], set()
    for k in range(1, args.arms + 1):
        name = robot(k)
        each = {o: None if t is None else Path(t.replace(ARM, name)) for o, t in given.items()}
        link = each["--link"]
        assert link is not None
        arms.append(ArmPaths(name, link, each["--record"], each["--control"]))
        for option, path in each.items():
            if path is None:
                continue
            if option == "--link" and path.exists() and not path.is_symlink():
                raise ValueError(f"--link={path} exists and is not a symlink; not replacing it")
            if option == "--control" and len(os.fsencode(path)) >= UNIX_PATH_MAX:
                raise ValueError(f"--control={path}: longer than a UNIX socket's path may be")
            if ARM in str(Path(given[option]).parent) and not path.parent.exists():
                _can_make(path.parent, f"{option}={path}")
                missing.add(path.parent)
            elif not (path.exists() or path.is_symlink()):  # what is there is replaced
                check_writable(path, option, make_parents=False)
    return arms, sorted(missing)


def _can_make(folder: Path, where: str) -> None:
    """Refuse a directory that could not be made: its nearest existing parent must be a
    directory this user may write in."""
    parent = next(p for p in folder.parents if p.exists())
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{where}: cannot make its directory {folder} ({parent} is not writable)")


def _make_dirs(folders: list[Path]) -> list[Path]:
    """Make `folders` (their missing parents too); what was made, parents first."""
    made = []
    for folder in folders:
        for d in [*reversed(folder.parents), folder]:
            if not d.exists():
                d.mkdir()
                made.append(d)
    return made


def run(args: argparse.Namespace) -> int:
    from fake_robot.faults import FaultSpecError, parse_faults

    done = threading.Event()
    # before the pty exists: a Ctrl-C as soon as it appears must stop the server (and remove
    # the pty's link), not leave the command as "interrupted" with its threads running
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    lab = _Running()
    try:
        arms, missing = arm_paths(args)
        emulated = settings(args)
        faults = parse_faults(args.faults)
        scene = None
        if args.scene:
            from planner.scene import load_scene

            scene = load_scene(args.scene)
        make = _server_factory(args, lab, emulated, scene, faults, done.set)
        lab.made = _make_dirs(missing)
        for arm in arms:
            try:
                lab.servers.append((arm.robot, make(arm).start()))
            except OSError as exc:
                raise OSError(f"{arm.robot}: {exc}" if args.arms > 1 else str(exc)) from None
    except (ValueError, FaultSpecError, OSError) as exc:
        lab.stop()
        print(f"labvolt fake-robot: {exc}", file=sys.stderr)
        return 2
    if args.arms == 1:
        ready = args.link.replace(ARM, arms[0].robot)
    else:
        ready = f"{arms[0].robot}..{arms[-1].robot} at {args.link}"
    print(f"fake-robot: {ready} ready at {args.baud} baud", file=sys.stderr, flush=True)
    try:
        done.wait()  # a signal, or the pacing thread ended
    finally:
        lab.stop()  # its thread joined: what it said of a failure is said before ours
    failed = [(name, s.error) for name, s in lab.servers if s.error is not None]
    for name, error in failed:
        which = f"{name}'s server" if args.arms > 1 else "server"
        print(f"labvolt fake-robot: {which} failed: {error!r}", file=sys.stderr)
    return 1 if failed else 0


@dataclass
class _Running:
    """What run() started, to be stopped whatever fails: the arms' servers, the threads
    they share (more than one arm), the directories made for them."""

    servers: list[tuple[str, FakeRobotServer]] = field(default_factory=list)
    shared: SharedThreads | None = None
    made: list[Path] = field(default_factory=list)

    def stop(self) -> None:
        """Every arm stopped, its link and socket removed: all of them, whichever fails;
        then their threads, and the directories made for them that are left empty (a
        record keeps its own)."""
        for _, server in self.servers:
            server.stop()
        if self.shared is not None:
            self.shared.stop()
        for d in reversed(self.made):
            with contextlib.suppress(OSError):
                d.rmdir()


def _server_factory(
    args: argparse.Namespace,
    lab: _Running,
    emulated: FakeRobotSettings,
    scene: SceneLike | None,
    faults: list[Fault],
    on_end: Callable[[], object],
) -> Callable[[ArmPaths], FakeRobotServer]:
    """An arm's server, made alike for every arm but for its paths. More than one arm share
    one pacing thread and one record writer (`lab.shared`): a wake serves every arm due."""
    from daemon.realtime import promote_current_thread
    from fake_robot.server import FakeRobotServer, SharedThreads

    prio = args.realtime_priority

    # the emulated controller has a CPU of its own: on a loaded machine its threads ask for
    # SCHED_FIFO (above the daemon's loop), as the hardware would run. Every thread of this
    # process is real-time, and the main thread sleeps until the end: a normal-priority
    # thread waiting for the GIL makes a real-time holder hand it over and wait until that
    # thread gets a CPU (seen: 100-200 ms stalls under load)
    def thread_setup(role: str) -> object:
        return promote_current_thread(None if prio is None else prio - (role == "record"))

    if args.arms > 1:
        lab.shared = SharedThreads.start(thread_setup)

    def make(arm: ArmPaths) -> FakeRobotServer:
        return FakeRobotServer(
            arm.link,
            baud=args.baud,
            settings=emulated,
            scene=scene,
            faults=faults,
            record=arm.record,
            control_path=arm.control,
            thread_setup=thread_setup,
            on_end=on_end,
            threads=lab.shared,
        )

    return make

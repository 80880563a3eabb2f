"""`labvolt demo`: the main job in one command. Starts the fake robot and the daemon (one
child, `labvolt daemon --fake`, in a process group of its own), then the TUI with the paper's
case 2 loaded: `h` homes, `enter` runs it. Quitting the TUI stops everything it started.

`--arms N`: a classroom of N emulated arms (robots arm1..armN), each daemon a Zenoh client of
one `labvolt router` on loopback (cli/lab.py) and on its own pty of one `labvolt fake-robot
--arms N` that emulates every arm (one interpreter for all: a few MiB an arm); `--acl` makes
the router ask every session to log in and enforce the classroom's access control
(cli/classroom.py)."""

from __future__ import annotations

import argparse
import contextlib
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from cli.lab import Daemon, Lab, start_daemon

if TYPE_CHECKING:
    from tui.app import LabvoltApp
    from tui.feed import ZenohFeed
    from tui.model import Task

HELP = "run the fake robot, the daemon and the TUI with the paper's case 2: h homes, enter runs"
REPO = Path(__file__).resolve().parents[2]
CASE2 = REPO / "scenes" / "paper_case2.toml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cli.classroom import INSTRUCTOR
    from cli.commands.common import add_robot, arms_count, epilog
    from daemon.wire.keys import default_endpoint

    p.epilog = epilog(
        "labvolt demo   # then h homes, enter runs case 2, q quits and stops all",
        "labvolt demo --endpoint tcp/127.0.0.1:7450 --scene scenes/paper_case1.toml",
        "labvolt demo --arms 4 --acl   # a classroom: arm1..arm4, student1..student4, instructor",
    )
    p.add_argument(
        "--endpoint",
        default=default_endpoint(),
        action=_Given,
        metavar="ENDPOINT",
        help="Zenoh endpoint the demo's daemon listens on ($LABVOLT_ENDPOINT, else "
        "tcp/127.0.0.1:7447); with --arms, its router's (else a free loopback port)",
    )
    add_robot(p)
    p.add_argument("--scene", type=Path, default=CASE2, help="scene (the paper's case 2)")
    p.add_argument(
        "--keep", action="store_true", help="keep the daemon's journal and logs (path printed)"
    )
    p.add_argument(
        "--arms",
        type=arms_count,
        default=None,
        metavar="N",
        help="a classroom: N emulated arms, robots arm1..armN, behind one router (the TUI "
        "follows arm1; d switches)",
    )
    p.add_argument(
        "--acl",
        action="store_true",
        help="the classroom's router asks every session to log in and enforces its access "
        "control: studentK commands armK only, the instructor every arm (docs/security.md)",
    )
    p.add_argument(
        "--login",
        default=None,
        metavar="NAME",
        help=f"with --acl: the login the TUI uses ({INSTRUCTOR}, or studentK: it follows armK)",
    )


class _Given(argparse.Action):
    """Stores the value, and that it was given (a classroom's router takes a free port
    unless told one)."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[object] | None,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, values)
        setattr(namespace, f"{self.dest}_given", True)


def port_in_use(endpoint: str) -> bool:
    """A `tcp/HOST:PORT` endpoint something already listens on (another daemon, maybe of a
    real arm: the demo must not drive that one)."""
    import socket

    proto, _, where = endpoint.partition("/")
    host, _, port = where.rpartition(":")
    if proto != "tcp" or not port.isdigit():
        return False
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host.strip("[]"), int(port)))
        except OSError:
            return True
    return False


def demo_app(feed: ZenohFeed, task: Task, scene: Path, classroom: bool) -> LabvoltApp:
    """The demo's TUI, made here only: a classroom's starts in the lab view of every arm."""
    from tui.app import LabvoltApp

    return LabvoltApp(
        feed, task, scene_dirs=[scene.parent, REPO / "scenes"], start_in_lab=classroom
    )


def _leave_if_it_dies(lab: Lab, app: LabvoltApp, quitting: threading.Event) -> None:
    """A daemon (or the router) exited by itself (refused to start: another daemon for this
    robot on this machine, say): the TUI would wait for it for ever, so it leaves, and the
    demo prints its own reason."""
    procs = lab.procs()
    while all(p.poll() is None for p in procs) and not quitting.wait(0.2):
        pass
    end = time.monotonic() + 30
    while not app.is_running and not quitting.is_set() and time.monotonic() < end:
        time.sleep(0.05)  # it died before the app had started
    if not quitting.is_set():
        with contextlib.suppress(Exception):  # the app ended meanwhile
            app.call_from_thread(app.exit, None, 1)


def _fail(message: str) -> int:
    print(f"labvolt demo: {message}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from planner.scene import SceneError
    from tui.model import Task

    try:
        task = Task.load(args.scene)
    except SceneError as exc:
        return _fail(str(exc))
    classroom = args.arms is not None or args.acl
    if args.login is not None:
        refused = _login_refused(args.login, args.arms or 1, args.acl)
        if refused:
            return _fail(refused)
    # one arm: where its daemon listens, as ever; a classroom: its router's, else a free port
    given = getattr(args, "endpoint_given", False)
    endpoint: str | None = args.endpoint if given or not classroom else None
    if endpoint is not None and port_in_use(endpoint):
        return _fail(
            f"{endpoint} is in use (another daemon?); "
            "choose another with --endpoint tcp/127.0.0.1:PORT"
        )
    lab = Lab(Path(tempfile.mkdtemp(prefix="labvolt-demo-")))
    code = 0
    quitting = threading.Event()
    try:
        if classroom or endpoint is None:
            feed = _start(lab, args, endpoint)
        else:
            feed = _start_one(lab, args, endpoint)
        app = demo_app(feed, task, args.scene, classroom)

        def hang_up() -> None:  # the terminal closed: the app leaves at once, after this
            lab.stop()
            if not args.keep:
                shutil.rmtree(lab.folder, ignore_errors=True)

        app.on_hang_up = hang_up
        threading.Thread(target=_leave_if_it_dies, args=(lab, app, quitting), daemon=True).start()
        app.run()
        quitting.set()
        if lab.exited_early():
            code = 1
    except RuntimeError as exc:  # the router, the fake robots or the daemons' settings
        print(f"labvolt demo: {exc}", file=sys.stderr)
        code = 1
    finally:
        quitting.set()
        lab.stop()
        if code or args.keep:
            print(
                f"labvolt demo: the daemon's output, log and journal are in {lab.folder}",
                file=sys.stderr,
            )
        else:
            shutil.rmtree(lab.folder, ignore_errors=True)
    for said in lab.exited_early():
        print(f"labvolt demo: {said}", file=sys.stderr)
    return code


def _login_refused(login: str, arms: int, acl: bool) -> str | None:
    from cli.classroom import INSTRUCTOR, robot_of

    if not acl:
        return "--login is the classroom's (--acl): without it nobody logs in"
    if login != INSTRUCTOR and robot_of(login, arms) is None:
        return f"--login {login}: the TUI logs in as {INSTRUCTOR} or student1..student{arms}"
    return None


def _start_one(lab: Lab, args: argparse.Namespace, endpoint: str) -> ZenohFeed:
    """Today's demo: one daemon, listening on `endpoint` itself, and the TUI its peer."""
    from tui.feed import ZenohFeed

    proc = start_daemon(args.robot, args.scene, lab.folder, listen=endpoint)
    lab.daemons[args.robot] = Daemon(proc, lab.folder)
    return ZenohFeed(args.robot, [endpoint])


def _start(lab: Lab, args: argparse.Namespace, endpoint: str | None) -> ZenohFeed:
    """A classroom: its router and arms, and the TUI logged in as `--login` (following that
    student's own arm, else arm1)."""
    from cli.classroom import INSTRUCTOR, robot_of, start_classroom
    from cli.lab import free_port
    from tui.feed import ZenohFeed

    arms = args.arms or 1
    where = endpoint or f"tcp/127.0.0.1:{free_port()}"
    room = start_classroom(lab, where, arms, args.scene, args.acl)
    login = args.login or INSTRUCTOR
    robot = robot_of(login, arms) or "arm1"
    lines = [f"{arms} arm(s), {room.robots[0]}..{room.robots[-1]}, behind the router at {where}"]
    if room.logins is not None:
        lines += [
            f"logins in {room.logins.folder}: users.txt (the router's dictionary), and a "
            "client config a login (instructor.json5, student1.json5, ...)",
            f"e.g. labvolt home --robot arm1 --zenoh-config {room.logins.config('student1')}",
            f"the TUI logs in as {login}",
        ]
    print("labvolt demo: " + "\n  ".join(lines), file=sys.stderr, flush=True)
    return ZenohFeed(robot, config_file=room.config(login))

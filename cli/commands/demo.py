"""`labvolt demo`: the main job in one command. Starts the fake robot and the daemon (one
child, `labvolt daemon --fake`, in a process group of its own), then the TUI with the paper's
case 2 loaded: `h` homes, `enter` runs it. Quitting the TUI stops everything it started."""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from cli.launch import daemon_argv

if TYPE_CHECKING:
    from tui.app import LabvoltApp

HELP = "run the fake robot, the daemon and the TUI with the paper's case 2: h homes, enter runs"
REPO = Path(__file__).resolve().parents[2]
CASE2 = REPO / "scenes" / "paper_case2.toml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cli.commands.common import add_robot, epilog
    from daemon.wire.keys import default_endpoint

    p.epilog = epilog(
        "labvolt demo   # then h homes, enter runs case 2, q quits and stops all",
        "labvolt demo --endpoint tcp/127.0.0.1:7450 --scene scenes/paper_case1.toml",
    )
    p.add_argument(
        "--endpoint",
        default=default_endpoint(),
        metavar="ENDPOINT",
        help="Zenoh endpoint the demo's daemon listens on ($LABVOLT_ENDPOINT, else "
        "tcp/127.0.0.1:7447)",
    )
    add_robot(p)
    p.add_argument("--scene", type=Path, default=CASE2, help="scene (the paper's case 2)")
    p.add_argument(
        "--keep", action="store_true", help="keep the daemon's journal and logs (path printed)"
    )


def _die_with_parent() -> None:
    """In the child: SIGTERM when the demo dies, however it dies (Linux)."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def start_daemon(endpoint: str, robot: str, scene: Path, tmp: Path) -> subprocess.Popen[bytes]:
    cmd = daemon_argv(
        fake=True,
        listen=endpoint,
        robot=robot,
        scene=scene,
        journal=tmp / "journal.jsonl",
        log_file=tmp / "daemon.log",
    )
    with open(tmp / "daemon.out", "wb") as out:
        return subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # terminal signals reach the TUI only; we stop it ourselves
            preexec_fn=_die_with_parent,
        )


def stop_daemon(proc: subprocess.Popen[bytes], timeout: float = 15.0) -> None:
    """SIGINT (it stops its fake robot and removes its pty), then the whole group killed."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)  # anything of its group still there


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


def _leave_if_it_dies(
    daemon: subprocess.Popen[bytes], app: LabvoltApp, quitting: threading.Event
) -> None:
    """The demo's daemon exited by itself (refused to start: another daemon for this robot
    on this machine, say): the TUI would wait for it for ever, so it leaves, and the demo
    prints the daemon's own reason."""
    daemon.wait()
    end = time.monotonic() + 30
    while not app.is_running and not quitting.is_set() and time.monotonic() < end:
        time.sleep(0.05)  # it died before the app had started
    if not quitting.is_set():
        with contextlib.suppress(Exception):  # the app ended meanwhile
            app.call_from_thread(app.exit, None, 1)


def run(args: argparse.Namespace) -> int:
    from planner.scene import SceneError
    from tui.app import LabvoltApp
    from tui.feed import ZenohFeed
    from tui.model import Task

    try:
        task = Task.load(args.scene)
    except SceneError as exc:
        print(f"labvolt demo: {exc}", file=sys.stderr)
        return 2
    if port_in_use(args.endpoint):
        print(
            f"labvolt demo: {args.endpoint} is in use (another daemon?); "
            "choose another with --endpoint tcp/127.0.0.1:PORT",
            file=sys.stderr,
        )
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="labvolt-demo-"))
    daemon = start_daemon(args.endpoint, args.robot, args.scene, tmp)
    code = 0
    quitting = threading.Event()
    try:
        feed = ZenohFeed(args.robot, [args.endpoint])
        app = LabvoltApp(feed, task, scene_dirs=[args.scene.parent, REPO / "scenes"])

        def hang_up() -> None:  # the terminal closed: the app leaves at once, after this
            stop_daemon(daemon)
            if not args.keep:
                shutil.rmtree(tmp, ignore_errors=True)

        app.on_hang_up = hang_up
        threading.Thread(
            target=_leave_if_it_dies, args=(daemon, app, quitting), daemon=True
        ).start()
        app.run()
        quitting.set()
        if daemon.poll() is not None and daemon.returncode not in (0, -signal.SIGINT):
            code = 1
    finally:
        quitting.set()
        stop_daemon(daemon)
        if code or args.keep:
            print(
                f"labvolt demo: the daemon's output, log and journal are in {tmp}", file=sys.stderr
            )
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    if code:
        tail = (tmp / "daemon.out").read_text(errors="replace").strip().splitlines()[-5:]
        print("labvolt demo: the daemon exited early:\n  " + "\n  ".join(tail), file=sys.stderr)
    return code

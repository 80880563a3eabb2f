"""`labvolt planner-host --socket PATH`: fork the planner workers of every daemon on this
machine from one pre-loaded parent (daemon/planner_host.py), until SIGINT/SIGTERM.

A daemon uses it when its `planner.host_socket` names the same path; one that cannot reach
it spawns its own worker, so the host can be stopped or restarted with the arms running.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cli.commands.common import EXIT_OK, EXIT_USAGE, epilog

HELP = "fork every daemon's planner worker from one pre-loaded parent (saves memory per arm)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from daemon.planner_host import MAX_WORKERS

    p.epilog = epilog(
        "labvolt planner-host --socket /tmp/labvolt-planner.sock",
        "LABVOLT_PLANNER__HOST_SOCKET=/tmp/labvolt-planner.sock labvolt daemon ...",
    )
    p.add_argument(
        "--socket", type=Path, required=True, metavar="PATH",
        help="the UNIX socket to listen on (made 0600; daemons set planner.host_socket to it)",
    )  # fmt: skip
    p.add_argument(
        "--max-workers", type=int, default=MAX_WORKERS, metavar="N",
        help=f"workers running at once, at most (default: {MAX_WORKERS}); beyond: refused",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from daemon.planner_host import serve

    if not 1 <= args.max_workers <= 1024:
        return _fail(f"--max-workers {args.max_workers}: give 1 to 1024")
    if not args.socket.parent.is_dir():
        return _fail(f"--socket {args.socket}: its folder {args.socket.parent} does not exist")
    try:
        serve(
            args.socket,
            max_workers=args.max_workers,
            ready=lambda: print(
                f"labvolt planner-host: forking workers at {args.socket}", flush=True
            ),
        )
    except OSError as exc:
        return _fail(f"--socket {args.socket}: {exc.strerror or exc}")
    return EXIT_OK


def _fail(message: str) -> int:
    print(f"labvolt planner-host: {message}", file=sys.stderr)
    return EXIT_USAGE

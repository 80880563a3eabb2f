"""What every client subcommand shares: its Zenoh options, the exit statuses, finding the
daemon (or saying in 2 s that there is none), flag-worded number checks, and examples in
`--help`."""

from __future__ import annotations

import argparse
import math
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

if TYPE_CHECKING:
    from pydantic import BaseModel

    from daemon.wire.client import Client
    from daemon.wire.schema import Reply

EXIT_OK = 0  # done
EXIT_FAILED = 1  # refused by the daemon, or the motion/homing failed or was aborted
EXIT_USAGE = 2  # bad arguments or settings (argparse's own status)
EXIT_NO_DAEMON = 3  # no daemon answered / not connected
EXIT_ALREADY_RUNNING = 4  # `labvolt daemon`: another daemon already serves this robot
EXIT_STATUSES = """exit status:
  0  done
  1  refused by the daemon, or the motion or homing failed or was aborted
  2  usage error: bad arguments or settings (named in one line)
  3  no daemon: none answered for this robot at the endpoint, or no connection
  4  labvolt daemon: another daemon already serves this robot"""

ROBOT_ID = re.compile(r"[A-Za-z0-9_\-]+")  # the daemon's `robot` setting's pattern
# the most arms one `labvolt demo --arms` or `labvolt fake-robot --arms` runs: each emulated
# arm holds up to 8 file descriptors in the one emulator process (its pty pair, the spare
# pair of an unplug fault, a wake pipe, its control socket, its record) and 2 threads, so
# 64 arms stay well inside the default limit of 1024 open files; a classroom is far smaller
MAX_ARMS = 64
FIND_DAEMON_S = 0.8  # a client says "no daemon" within this long (plus its start-up)


class Formatter(argparse.RawDescriptionHelpFormatter):
    """Defaults shown in every --help (the ones that say something), examples kept as
    written."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        quiet = action.default in (None, False, argparse.SUPPRESS) or "default" in text
        if quiet or not action.option_strings:
            return text
        return f"{text} (default: {action.default})"


def epilog(*examples: str) -> str:
    lines = ["examples:", *(f"  {e}" for e in examples), "", EXIT_STATUSES]
    return "\n".join(lines)


def add_connection(p: argparse.ArgumentParser) -> None:
    """--robot, --connect, --listen, --zenoh-config, --timeout, --wait-daemon, --json."""
    add_endpoints(p)
    p.add_argument(
        "--timeout", type=float, default=10.0, help="seconds to wait for the daemon's answer"
    )
    p.add_argument(
        "--wait-daemon",
        type=float,
        default=FIND_DAEMON_S,
        metavar="S",
        help="seconds to wait for a daemon to appear before giving up (a script that has "
        "just started one)",
    )
    p.add_argument("--json", action="store_true", help="print the daemon's messages as JSON")


def robot_id(text: str) -> str:
    """argparse type: a robot id, as the daemon's `robot` setting allows them."""
    if not ROBOT_ID.fullmatch(text):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a robot id (letters, digits, '_' and '-' only)"
        )
    return text


def arms_count(text: str) -> int:
    """`--arms N`: a whole number from 1 to MAX_ARMS."""
    if not text.isdigit() or not 1 <= int(text) <= MAX_ARMS:
        raise argparse.ArgumentTypeError(f"a number of arms from 1 to {MAX_ARMS}")
    return int(text)


def add_robot(p: argparse.ArgumentParser, default: str | None = None) -> None:
    """--robot, its default $LABVOLT_ROBOT, else arm1 (`default`: the daemon's own rule)."""
    from daemon.wire.keys import ROBOT_ENV, default_robot

    p.add_argument(
        "--robot",
        type=robot_id,
        default=default_robot() if default is None else default,
        help=f"robot id: the keys labvolt/<robot>/... (default: ${ROBOT_ENV}, else arm1)",
    )


def add_endpoints(p: argparse.ArgumentParser) -> None:
    """--robot, --connect, --listen, --zenoh-config: which daemon, where (the TUI's too)."""
    add_robot(p)
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="daemon or router endpoint, repeatable (default $LABVOLT_ENDPOINT, else "
        "tcp/127.0.0.1:7447)",
    )
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="also listen here")
    p.add_argument(
        "--zenoh-config", type=Path, metavar="FILE", help="a standard Zenoh JSON5 config file"
    )


def where(args: argparse.Namespace) -> str:
    """The endpoint(s) a client looks for the daemon at, for messages."""
    if args.zenoh_config is not None:
        return f"the endpoints of {args.zenoh_config}"
    from daemon.wire.keys import default_endpoint

    return ", ".join(args.connect or [default_endpoint()])


def open_client(args: argparse.Namespace) -> Client:
    """A Zenoh session for the client; else exit 3, saying why. Zenoh tells a refused login
    (no or wrong credentials, no certificate) only as "Unable to connect", like an endpoint
    where nothing listens; a Zenoh `client` fails at once, a `peer` keeps trying."""
    import zenoh

    from daemon.wire.client import Client

    try:
        return Client(args.robot, args.connect, args.listen, args.zenoh_config)
    except zenoh.ZError as exc:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        hint = ""
        if "connect" in text.lower():
            hint = (
                ": nothing listens there, or the router refused this login (no or wrong "
                "user/password or certificate in --zenoh-config; docs/security.md)"
            )
        print(f"labvolt {args.command}: cannot connect to {where(args)}{hint} ({text})",
              file=sys.stderr)  # fmt: skip
        sys.exit(EXIT_NO_DAEMON)


def connect(args: argparse.Namespace, name: str, *, controller: bool = False) -> Client:
    """A client whose daemon answers; else exit 3 within --wait-daemon, saying why.

    `controller`: also wait (within --wait-daemon) until the daemon has reached its
    controller, for a command that moves the arm right after a daemon was started."""
    client = open_client(args)
    end = time.monotonic() + args.wait_daemon
    if not client.wait_alive(args.wait_daemon):
        client.close()
        no_daemon(args, name)
    if controller:  # past the deadline the command goes on, and the daemon says why not
        client.wait_ready(max(end - time.monotonic(), 0.0))
    return client


def no_daemon(args: argparse.Namespace, name: str) -> NoReturn:
    print(
        f"labvolt {name}: no daemon for robot {args.robot!r} at {where(args)} (nothing answers "
        f"on labvolt/{args.robot}/alive). Start one with `labvolt daemon --fake` (an emulated "
        "arm) or `labvolt daemon --port DEVICE`, or give --connect / --robot",
        file=sys.stderr,
    )
    sys.exit(EXIT_NO_DAEMON)


def finite(text: str) -> float:
    """argparse type: a finite number, refused in the flag's own words."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text} is not a finite number")
    return value


def fail(name: str, message: str, status: int = EXIT_FAILED) -> int:
    print(f"labvolt {name}: {message}", file=sys.stderr)
    return status


def ask(
    args: argparse.Namespace, name: str, key: str, body: BaseModel | None = None
) -> tuple[Reply, int | None]:
    """One request and its reply (printed as JSON with --json); the exit status when the
    daemon refused it, else None."""
    with connect(args, name) as client:
        reply = client.request(key, body, timeout=args.timeout)
    if args.json:
        print(reply.model_dump_json(exclude_none=True))
    return reply, None if reply.ok else refused(name, reply.error)


def refused(name: str, error: object) -> int:
    """A refusal from the daemon, in one line: its code and its message."""
    code = getattr(error, "code", "?")
    message = getattr(error, "message", str(error))
    return fail(name, f"refused ({code}): {message}")


def pairs(values: Sequence[float], names: Sequence[str], unit: str) -> str:
    return "  ".join(f"{n} {v:.2f}{unit}" for n, v in zip(names, values, strict=True))

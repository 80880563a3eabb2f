"""`labvolt router --config FILE`: a Zenoh router from the Python package, until SIGINT/SIGTERM.

No `zenohd` binary comes with pip or Debian, but a Zenoh session in `router` mode is a router:
it authenticates sessions (`transport.auth.usrpwd`, TLS certificates) and enforces the
config's `access_control` on everything that passes through it. The config is a standard
Zenoh JSON5 file (deploy/router.json5 is the example: default deny, the daemon, operator and
observer roles); this command only opens it, says in a few lines what it exposes, and waits.

Like the daemon, it refuses to listen beyond loopback without authentication unless told
`--insecure`: a router that lets anyone in would hand them every arm behind it.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING

from cli.commands.common import EXIT_OK, EXIT_USAGE, epilog

if TYPE_CHECKING:
    import zenoh

    from daemon.zenoh_security import Exposure

HELP = "run a Zenoh router (authentication, access control) for daemons and clients"
ACL_LOG_TARGET = "zenoh::net::routing::interceptor::access_control=trace"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = epilog(
        "labvolt router --config deploy/router.json5",
        "labvolt router --config deploy/router.json5 --acl-log   # Zenoh's own ACL decisions",
    )
    p.add_argument(
        "--config", type=Path, required=True, metavar="FILE", help="a Zenoh JSON5 router config"
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="listen beyond loopback even where nobody must log in (anyone could command)",
    )
    p.add_argument(
        "--zenoh-log",
        default="error",
        metavar="FILTER",
        help="Zenoh's own log on stdout: a level or a RUST_LOG filter ($RUST_LOG wins)",
    )
    p.add_argument(
        "--acl-log",
        action="store_true",
        help="print Zenoh's access-control decisions on stdout (session id, user name, "
        "message, key; verbose)",
    )


def run(args: argparse.Namespace) -> int:
    import zenoh

    from daemon.zenoh_security import exposure

    if not args.config.is_file():
        return _fail(f"config file not found: {args.config}")
    try:
        conf = zenoh.Config.from_file(str(args.config))
    except zenoh.ZError as exc:
        return _fail(f"{args.config} is not a Zenoh config: {_first_line(exc)}")
    seen = exposure(conf)
    if json.loads(conf.get_json("mode")) is None:
        conf.insert_json5("mode", '"router"')
        seen = exposure(conf)
    if seen.mode != "router":
        return _fail(f"{args.config} sets mode {seen.mode!r}; a router's config has mode: router")
    open_to_all = seen.unauthenticated_beyond_loopback()
    if open_to_all and not args.insecure:
        return _fail(
            f"refusing to listen on {', '.join(open_to_all)} without authentication: anyone "
            "who reaches it could command every arm behind this router. Configure "
            "transport.auth.usrpwd with a dictionary_file, or tls/ endpoints with "
            "enable_mtls (deploy/, docs/security.md), listen on loopback only, or pass "
            "--insecure"
        )
    zenoh.init_log_from_env_or(
        f"{args.zenoh_log},{ACL_LOG_TARGET}" if args.acl_log else args.zenoh_log
    )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        return _fail(f"Zenoh would not start the router: {_first_line(exc)}")
    try:
        print(startup_block(session, seen, open_to_all), flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()  # type: ignore[no-untyped-call]
    return EXIT_OK


def startup_block(session: zenoh.Session, seen: Exposure, open_to_all: list[str]) -> str:
    """What the router exposes, in a few lines: the endpoints it really listens on (from its
    admin space when the config enables it: `tcp/...:0` becomes the port it got)."""
    listening = _locators(session) or list(seen.listen)
    lines = [
        f"labvolt router: zid {session.zid()}",
        f"  listening  {', '.join(listening) or 'nowhere'}",
        f"  connecting {', '.join(seen.connect) or 'to nobody'}",
        f"  auth       {seen.auth_words()}",
        f"  access     {seen.acl_words()}",
    ]
    if open_to_all:
        lines.append(
            f"  WARNING    {', '.join(open_to_all)}: nobody must log in (--insecure); anyone "
            "who reaches it can command every arm behind this router"
        )
    return "\n".join(lines)


def _locators(session: zenoh.Session) -> list[str]:
    try:
        for reply in session.get(f"@/{session.zid()}/router", timeout=1.0):
            if reply.ok is not None:
                found = json.loads(reply.ok.payload.to_bytes()).get("locators", [])
                return [str(x) for x in found]
    except (ValueError, AttributeError):
        pass
    return []


def _first_line(exc: Exception) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def _fail(message: str) -> int:
    print(f"labvolt router: {message}", file=sys.stderr)
    return EXIT_USAGE

# PYTHON_ARGCOMPLETE_OK  (argcomplete's marker: `labvolt` completes in bash and zsh)
"""`labvolt` command line: one console script, one small module per subcommand.

Each module in `daemon.commands` exposes `HELP`, `add_arguments(parser)` and
`run(args) -> int`. The modules themselves are light: they import their heavy
dependencies (Zenoh, serial, matplotlib) inside `run`, so `labvolt plan` never
pays for a Zenoh session and `--help` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import textwrap
from collections.abc import Sequence

# subcommand name -> module in daemon.commands (the one place to register one)
COMMANDS: dict[str, str] = {
    "daemon": "daemon",
    "home": "motion",
    "move": "motion",
    "gripper": "motion",
    "jog": "motion",
    "stop": "simple",
    "estop": "simple",
    "reset": "simple",
    "state": "watch",
    "events": "watch",
    "scene": "scene",
    "plan": "plan",
    "fake-robot": "fake_robot",
    "router": "router",
    "tui": "tui",
    "demo": "demo",
}


def build_parser() -> argparse.ArgumentParser:
    from daemon.commands.common import EXIT_STATUSES, Formatter

    parser = argparse.ArgumentParser(
        prog="labvolt",
        description="Hardware-in-the-loop controller for the Lab-Volt 5250 robot arm.",
        epilog=f"`labvolt COMMAND --help` says more, with examples.\n{EXIT_STATUSES}",
        formatter_class=Formatter,
    )
    parser.add_argument("--version", action="version", version=f"labvolt {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"daemon.commands.{module_name}")
        text = getattr(module, "HELP_FOR", {}).get(name, module.HELP)
        p = sub.add_parser(
            name, help=text, description=textwrap.fill(text, 80), formatter_class=Formatter
        )
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("labvolt")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "(not installed)"


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    if "_ARGCOMPLETE" in os.environ:  # the shell asks for completions: answer and exit
        import argcomplete

        argcomplete.autocomplete(parser)
    args = parser.parse_args(argv)
    try:
        return int(args._run(args))
    except BrokenPipeError:  # `labvolt state --follow | head`: the reader left, not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:  # a Ctrl-C that no command turned into its own outcome
        print(f"labvolt {args.command}: interrupted", file=sys.stderr)
        return 1
    except Exception as exc:
        from daemon.wire.client import NoDaemon  # only on this path: the CLI starts light

        if not isinstance(exc, NoDaemon):
            raise
        # the daemon was seen (its liveliness token) but this request got no reply: behind an
        # access-control router, a request this user's role may not send is dropped there
        print(
            f"labvolt {args.command}: {exc}: the daemon stopped, or the router's access "
            "control does not let this user send it (docs/security.md)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())

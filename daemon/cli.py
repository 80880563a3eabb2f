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
from collections.abc import Sequence

# subcommand name -> module in daemon.commands (the one place to register one)
COMMANDS: dict[str, str] = {
    "plan": "plan",
    "fake-robot": "fake_robot",
    "daemon": "daemon",
    "home": "client",
    "stop": "client",
    "estop": "client",
    "reset": "client",
    "state": "client",
    "move": "client",
    "tui": "tui",
    "demo": "demo",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="labvolt",
        description="Hardware-in-the-loop controller for the Lab-Volt 5250 robot arm.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"daemon.commands.{module_name}")
        text = getattr(module, "HELP_FOR", {}).get(name, module.HELP)
        p = sub.add_parser(name, help=text, description=text)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args))
    except BrokenPipeError:  # `labvolt state --follow | head`: the reader left, not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())

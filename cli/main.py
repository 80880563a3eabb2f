# PYTHON_ARGCOMPLETE_OK  (argcomplete's marker: `labvolt` completes in bash and zsh)
"""`labvolt` command line: one console script, one small module per subcommand.

Each module in `cli.commands` exposes `HELP`, `add_arguments(parser)` and
`run(args) -> int`. The modules themselves are light: they import their heavy
dependencies (Zenoh, serial, matplotlib) inside `run`, so `labvolt plan` never
pays for a Zenoh session and `--help` is instant.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import re
import sys
import textwrap
from collections.abc import Sequence
from typing import Any

# subcommand name -> module in cli.commands (the one place to register one)
COMMANDS: dict[str, str] = {
    "daemon": "daemon",
    "home": "motion",
    "move": "motion",
    "gripper": "motion",
    "jog": "motion",
    "stop": "stop",
    "estop": "stop",
    "reset": "stop",
    "state": "watch",
    "events": "watch",
    "scene": "scene",
    "teach": "points",
    "points": "points",
    "forget": "points",
    "task": "task",
    "plan": "plan",
    "report": "report",
    "fake-robot": "fake_robot",
    "router": "router",
    "planner-host": "planner_host",
    "tui": "tui",
    "demo": "demo",
}


# Any number, as the commands' number arguments take them: `jog wrist_roll -10`, `--xyz 22
# -32.5 -1e1` (argparse's own pattern takes -10 and -.5, not -1e1, for an unknown option)
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


class Parser(argparse.ArgumentParser):
    """A subcommand's parser: negative numbers are values wherever they stand, and a flag it
    does not know is named in its own usage (argparse first complains about a required
    argument the mistyped flag was meant to give, or names it in the top-level usage)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_NUMBER

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        given = list(sys.argv[1:] if args is None else args)
        unknown = self.unknown_flags(given)
        if unknown:
            self.error("; ".join(self._unknown_words(flag) for flag in unknown))
        parsed, extra = super().parse_known_args(given, namespace)
        if extra:  # in this command's usage, not the top level's
            after_dashes = given[given.index("--") + 1 :] if "--" in given else []
            hint = (
                " (after `--` every argument is a value: give options before it; a negative "
                "number needs no `--`)"
                if set(extra) & set(after_dashes)
                else ""
            )
            self.error(f"unrecognized arguments: {' '.join(extra)}{hint}")
        return parsed, extra

    def unknown_flags(self, args: Sequence[str]) -> list[str]:
        """The arguments that are flags this parser does not know (before any `--`)."""
        known = list(self._option_string_actions)
        out = []
        for arg in args:
            if arg == "--":
                break
            if not arg.startswith("-") or arg == "-" or _NEGATIVE_NUMBER.match(arg):
                continue
            flag = arg.split("=", 1)[0]
            if flag in known or (
                self.allow_abbrev
                and flag.startswith("--")
                and any(k.startswith(flag) for k in known)
            ):
                continue
            out.append(flag)
        return out

    def _unknown_words(self, flag: str) -> str:
        close = difflib.get_close_matches(flag, list(self._option_string_actions), n=1)
        return f"unknown option {flag}" + (f" (did you mean {close[0]}?)" if close else "")


def build_parser() -> argparse.ArgumentParser:
    from cli.commands.common import EXIT_STATUSES, Formatter

    parser = argparse.ArgumentParser(
        prog="labvolt",
        description="Hardware-in-the-loop controller for the Lab-Volt 5250 robot arm.",
        epilog=f"`labvolt COMMAND --help` says more, with examples.\n{EXIT_STATUSES}",
        formatter_class=Formatter,
    )
    parser.add_argument("--version", action="version", version=f"labvolt {_version()}")
    sub = parser.add_subparsers(
        dest="command", metavar="COMMAND", required=True, parser_class=Parser
    )
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"cli.commands.{module_name}")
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

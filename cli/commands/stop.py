"""`labvolt stop | estop | reset`: stopping the arm (controlled, or latched until reset) and
clearing the latch; one request, its answer, nothing to wait for."""

from __future__ import annotations

import argparse

from cli.commands.common import EXIT_OK, add_connection, ask, epilog

HELP = "send one command to the daemon"
HELP_FOR = {
    "stop": "stop the current motion (or homing) in a controlled way; the arm stays where it stops",
    "estop": "emergency stop: no further setpoint is sent; motion is refused until reset",
    "reset": "clear a latched emergency stop or a fault (the setpoint re-syncs to the arm first)",
}
SAID = {"stop": "stopped", "estop": "emergency stop latched", "reset": "reset"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    name = p.prog.split()[-1]
    p.epilog = epilog(f"labvolt {name}", f"labvolt {name} --robot arm2 --connect tcp/10.0.0.5:7447")
    add_connection(p)


def run(args: argparse.Namespace) -> int:
    name = args.command
    reply, status = ask(args, name, f"cmd/{name}")
    if status is not None:
        return status
    if not args.json:
        nothing = name == "reset" and reply.cleared is False
        print("nothing was latched: nothing to reset" if nothing else SAID[name])
    return EXIT_OK

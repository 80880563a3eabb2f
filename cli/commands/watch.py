"""`labvolt state | events`: what the daemon publishes, for a person (units on every
number) or as JSON. With --follow they wait for a daemon that is not there yet, and say so.
"""

from __future__ import annotations

import argparse
import queue
import sys
import time
from datetime import datetime
from typing import TYPE_CHECKING

from cli.commands.common import (
    EXIT_FAILED,
    EXIT_OK,
    add_connection,
    epilog,
    no_daemon,
    open_client,
    where,
)

if TYPE_CHECKING:
    from daemon.wire.client import Client
    from daemon.wire.events import Event
    from daemon.wire.schema import State

HELP = "show what the daemon publishes"
HELP_FOR = {
    "state": "print the arm's state (mode, joints, tool point, gripper, motion, fault, link); "
    "--follow for all of them",
    "events": "print the daemon's next event (homing steps, motions, faults, e-stops); "
    "--follow for all of them",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    name = p.prog.split()[-1]
    p.epilog = epilog(
        f"labvolt {name}", f"labvolt {name} --follow", *(("labvolt state --follow --rate 2",)
                                                        if name == "state" else ())
    )  # fmt: skip
    p.add_argument("--follow", action="store_true", help="keep printing until Ctrl-C")
    if name == "state":
        p.add_argument("--rate", type=float, default=10.0, help="with --follow: at most, per s")
    add_connection(p)


def run(args: argparse.Namespace) -> int:
    name = args.command
    client = open_client(args)
    try:
        if not client.wait_alive(args.wait_daemon):
            if not args.follow:
                client.close()
                no_daemon(args, name)
            print(
                f"labvolt {name}: waiting for labvolt/{args.robot}/alive at {where(args)} ...",
                file=sys.stderr,
                flush=True,
            )
        return _follow(client, args) if args.follow else _one(client, args)
    except KeyboardInterrupt:
        return EXIT_OK
    finally:
        client.close()


def _one(client: Client, args: argparse.Namespace) -> int:
    got: queue.Queue[State | Event] = queue.Queue()
    if args.command == "state":
        client.on_state(got.put)
    else:
        client.on_events(got.put)
    try:
        msg = got.get(timeout=args.timeout)
    except queue.Empty:
        print(f"labvolt {args.command}: nothing published in {args.timeout:g} s", file=sys.stderr)
        return EXIT_FAILED
    print(msg.model_dump_json() if args.json else _show(msg, block=True), flush=True)
    return EXIT_OK


def _follow(client: Client, args: argparse.Namespace) -> int:
    got: queue.Queue[State | Event] = queue.Queue(1000)
    if args.command == "state":
        client.on_state(lambda s: _offer(got, s))
    else:
        client.on_events(lambda e: _offer(got, e))
    every = 1.0 / args.rate if args.command == "state" and args.rate > 0 else 0.0
    last = 0.0
    while True:
        msg = got.get()
        now = time.monotonic()
        if now - last < every:
            continue
        last = now
        print(msg.model_dump_json() if args.json else _show(msg, block=False), flush=True)


def _offer(q: queue.Queue[State | Event], msg: State | Event) -> None:
    try:
        q.put_nowait(msg)
    except queue.Full:  # a slow terminal: drop the oldest, keep the newest
        q.get_nowait()
        q.put_nowait(msg)


def _show(msg: State | Event, *, block: bool) -> str:
    from daemon.wire.schema import State

    return show_state(msg, block) if isinstance(msg, State) else show_event(msg)


def show_state(s: State, block: bool) -> str:
    j = s.joints_deg
    joints = (
        "joints unknown"
        if j is None
        else f"base {j.base:.2f}  shoulder {j.shoulder:.2f}  elbow {j.elbow:.2f}  "
        f"wrist_pitch {j.wrist_pitch:.2f}  wrist_roll {j.wrist_roll:.2f} deg"
    )
    tool = "tool unknown"
    if s.tcp_cm is not None and j is not None:
        x, y, z = s.tcp_cm
        tool = f"tool ({x:.2f}, {y:.2f}, {z:.2f}) cm, pitch {j.wrist_pitch:.1f} deg"
    grip = "" if s.gripper_mm is None else f"gripper {s.gripper_mm:.2f} mm"
    motion = "" if s.motion is None else f"motion {s.motion.id}: {s.motion.progress:.0%}"
    fault = "" if s.fault is None else f"FAULT {s.fault.code}: {s.fault.message}"
    link = (
        f"link {s.link.rate_hz:.2f} Hz, jitter p99 {s.link.period_jitter_p99_ms:.2f} ms, "
        f"tx {s.link.tx_utilization:.0%}, {s.link.errors} errors"
    )
    head = f"#{s.seq} {s.mode.upper() if s.mode in ('estop', 'fault') else s.mode}"
    parts = [joints, tool, grip, motion, fault, link]
    if block:
        return "\n".join([f"{head}  {joints}", *(f"  {p}" for p in parts[1:] if p)])
    return " | ".join(
        [f"{head} {joints}", *(p for p in parts[1:4] if p), *(p for p in [fault] if p)]
    )


def show_event(e: Event) -> str:
    when = datetime.fromtimestamp(e.stamp).strftime("%H:%M:%S.%f")[:-3]
    details = " ".join(f"{k}={v}" for k, v in e.details.model_dump(mode="json").items())
    return f"{when} {e.kind} {details}".rstrip()

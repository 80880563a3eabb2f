"""`labvolt home|stop|estop|reset|state|move`: one Zenoh request to the daemon, one reply.

Prints the reply (JSON with --json) and exits 1 on a refusal, 2 when no daemon answers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

HELP = "talk to a running daemon over Zenoh (home, stop, estop, reset, state, move)"
HELP_FOR = {
    "home": "home the arm (HARDHOME): needed after start-up, a tripped limit or a following error",
    "stop": "stop the current motion in a controlled way; the arm stays where it stops",
    "estop": "emergency stop: no further setpoint is sent; motion is refused until reset",
    "reset": "clear a latched emergency stop or fault (the setpoint re-syncs to the arm first)",
    "state": "print the daemon's latest state (mode, joints, tool point); --follow for all",
    "move": "plan a collision-free motion to a tool point (--xyz) or joint angles (--joints) "
    "and run it",
}
"""Per-subcommand help: each of the six says what it does (cli.py falls back to HELP)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="arm1", help="robot id (default arm1)")
    p.add_argument(
        "--connect", action="append", help="daemon endpoint (default tcp/127.0.0.1:7447)"
    )
    p.add_argument("--listen", action="append", help="Zenoh endpoint to listen on")
    p.add_argument("--zenoh-config", type=Path, help="a standard Zenoh JSON5 config file")
    p.add_argument("--json", action="store_true", help="print the reply as JSON")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the daemon")
    name = p.prog.split()[-1]
    if name == "move":
        t = p.add_mutually_exclusive_group(required=True)
        t.add_argument("--xyz", nargs=3, type=float, metavar=("X", "Y", "Z"), help="tool point, cm")
        t.add_argument(
            "--joints", nargs="+", type=float, metavar="DEG",
            help="base shoulder elbow wrist_pitch [wrist_roll], degrees",
        )  # fmt: skip
        p.add_argument("--pitch", type=float, help="tool pitch with --xyz, degrees")
        p.add_argument("--speed-scale", type=float, help="(0, 1], default 1")
        p.add_argument("--preset", choices=["default", "paper"])
        p.add_argument("--replace", action="store_true", help="replace a running motion")
    if name == "state":
        p.add_argument("--follow", action="store_true", help="print every state until Ctrl-C")


def move_body(args: argparse.Namespace) -> dict[str, Any]:
    if args.xyz is not None:
        target: dict[str, Any] = {"xyz_cm": args.xyz}
        if args.pitch is not None:
            target["pitch_deg"] = args.pitch
    else:
        if not 4 <= len(args.joints) <= 5:
            raise ValueError("--joints takes 4 or 5 angles: base shoulder elbow wrist_pitch [roll]")
        from drivers.labvolt5250.model import JOINTS

        target = {"joints_deg": dict(zip(JOINTS, args.joints, strict=False))}
    options: dict[str, Any] = {}
    if args.speed_scale is not None:
        options["speed_scale"] = args.speed_scale
    if args.preset:
        options["preset"] = args.preset
    if args.replace:
        options["replace"] = True
    return {"target": target, **({"options": options} if options else {})}


def run(args: argparse.Namespace) -> int:
    from daemon.wire.client import Client, NoDaemon

    name = args.command
    try:
        body = move_body(args) if name == "move" else {}
    except ValueError as exc:
        print(f"labvolt {name}: {exc}", file=sys.stderr)
        return 2
    with Client(args.robot, args.connect, args.listen, args.zenoh_config) as client:
        if not client.wait_alive(args.timeout):
            print(f"labvolt {name}: no daemon for robot {args.robot!r}", file=sys.stderr)
            return 2
        if name == "state":
            return _state(client, args)
        try:
            reply = client.request_json(f"cmd/{name}", body, timeout=args.timeout)
        except NoDaemon as exc:
            print(f"labvolt {name}: {exc}", file=sys.stderr)
            return 2
    if args.json:
        print(json.dumps(reply))
    elif reply.get("ok"):
        extra = f" motion {reply['motion_id']}" if reply.get("motion_id") else ""
        plan = reply.get("plan")
        if plan:
            extra += f" ({plan['length_cm']:.2f} cm, {plan['duration_s']:.2f} s)"
        print(f"ok{extra}")
    else:
        err = reply.get("error", {})
        print(f"refused ({err.get('code')}): {err.get('message')}", file=sys.stderr)
    return 0 if reply.get("ok") else 1


def _state(client: Any, args: argparse.Namespace) -> int:
    import queue

    q: queue.Queue[dict[str, Any]] = queue.Queue()
    client.subscribe_json("state", q.put)
    end = time.monotonic() + args.timeout
    try:
        while True:
            try:
                st = q.get(timeout=max(end - time.monotonic(), 0.01))
            except queue.Empty:
                print("labvolt state: no state published", file=sys.stderr)
                return 2
            print(json.dumps(st) if args.json else _line(st), flush=True)
            if not args.follow:
                return 0
            end = time.monotonic() + args.timeout
    except KeyboardInterrupt:
        return 0


def _line(st: dict[str, Any]) -> str:
    j = st.get("joints_deg") or {}
    tcp = st.get("tcp_cm")
    where = " ".join(f"{k}={v:.2f}" for k, v in j.items())
    tcp_s = f" tcp=({tcp[0]:.2f}, {tcp[1]:.2f}, {tcp[2]:.2f}) cm" if tcp else ""
    return f"#{st['seq']} {st['mode']} {where}{tcp_s}"

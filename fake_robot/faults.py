"""Fault specs for the fake robot: one small grammar for `--faults`, `server.inject` and the
control channel, so a test, a shell user and the TUI demo all say the same thing.

    spec   := item ("," item)*
    item   := kind ["@" time] (":" arg)*
    time   := number ["s" | "ms"]          (seconds; "@" omitted = at once)

    drop[@T][:DOWN]        close the pty (the device vanishes) and bring it back at the same
                           symlink after DOWN (default 1s; 0 = never)
    unplug[@T][:DOWN]      the USB adapter is pulled and plugged back after DOWN (default 2s;
                           0 = never): the device vanishes, and comes back as another device
                           (another /dev/pts/N) behind the same stable path, as an adapter
                           re-enumerated behind /dev/serial/by-id does
    garbage[@T][:N]        send N (default 16) non-ASCII noise bytes, then CR LF
    silence@T:FOR          the controller neither reads nor answers for FOR
    delay@T:BY[:FOR]       every reply is held back BY, for FOR (default: from then on)
    dropreply[@T][:N[:TEXT]] the next N (default 1) reply lines (only those starting with
                           TEXT, e.g. `>END`, when given; case-insensitive) are never sent
    stuck[@T]:AXIS[:FOR]   AXIS stops following its setpoint (for FOR; default: for good)
    estop[@T]              the e-stop button is pressed (>ESTOP, latched until SET ESTOP 0)
    limit[@T]:AXIS         AXIS's limit switch trips (>LIMIT, motion stops)

AXIS is an index 0..5 in controller order or a name (gripper, wrist_roll, wrist_pitch, elbow,
shoulder, base). In `--faults` T counts from the server's start; at run time from now.
Example: "garbage@2s:20,silence@3s:1.5s,drop@5s:2s,stuck@6s:base".
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from drivers.labvolt5250.model import AXES

KINDS = ("drop", "unplug", "garbage", "silence", "delay", "dropreply", "stuck", "estop", "limit")


class FaultSpecError(ValueError):
    """A fault spec that does not follow the grammar; the message names the bad item."""


@dataclass(frozen=True)
class Fault:
    """One fault to inject `at` seconds (from start or from now) with its parameters."""

    kind: str
    at: float = 0.0
    duration: float = math.inf  # drop: down time; silence/delay/stuck: how long
    count: int = 1  # garbage: bytes; dropreply: lines
    delay: float = 0.0  # delay: by how much
    axis: int = -1  # stuck/limit
    text: str = ""  # dropreply: only lines starting with this


_TIME = re.compile(r"^([0-9]*\.?[0-9]+)(ms|s)?$")


def parse_time(text: str, what: str) -> float:
    m = _TIME.match(text.strip())
    if not m:
        raise FaultSpecError(f"{what}: {text!r} is not a time (e.g. 2s, 500ms, 1.5)")
    value = float(m.group(1))
    return value / 1000.0 if m.group(2) == "ms" else value


def parse_axis(text: str, what: str) -> int:
    t = text.strip().lower()
    if t.isdigit() and int(t) < len(AXES):
        return int(t)
    if t in AXES:
        return AXES.index(t)
    raise FaultSpecError(f"{what}: {text!r} is not an axis (0..5 or one of {', '.join(AXES)})")


def _count(text: str, what: str) -> int:
    if not text.strip().isdigit() or int(text) < 1:
        raise FaultSpecError(f"{what}: {text!r} is not a positive integer")
    return int(text)


def parse_item(item: str) -> Fault:
    """One item of the grammar above."""
    head, *args = item.strip().split(":")
    kind, _, at_text = head.partition("@")
    kind = kind.strip().lower()
    what = f"fault {item.strip()!r}"
    if kind not in KINDS:
        raise FaultSpecError(f"{what}: unknown kind {kind!r} (one of {', '.join(KINDS)})")
    at = parse_time(at_text, what) if at_text else 0.0
    need = {"silence": 1, "delay": 1, "stuck": 1, "limit": 1}.get(kind, 0)
    most = {"estop": 0, "limit": 1, "drop": 1, "unplug": 1, "garbage": 1, "silence": 1}.get(kind, 2)
    if not need <= len(args) <= most:
        raise FaultSpecError(f"{what}: {kind} takes {need}..{most} ':' arguments")
    if kind in ("drop", "unplug"):
        down = parse_time(args[0], what) if args else (1.0 if kind == "drop" else 2.0)
        return Fault(kind, at, duration=down if down > 0 else math.inf)
    if kind == "garbage":
        return Fault(kind, at, count=_count(args[0], what) if args else 16)
    if kind == "dropreply":
        text = args[1].strip().upper() if len(args) > 1 else ""
        return Fault(kind, at, count=_count(args[0], what) if args else 1, text=text)
    if kind == "silence":
        return Fault(kind, at, duration=parse_time(args[0], what))
    if kind == "delay":
        dur = parse_time(args[1], what) if len(args) > 1 else math.inf
        return Fault(kind, at, delay=parse_time(args[0], what), duration=dur)
    if kind == "stuck":
        dur = parse_time(args[1], what) if len(args) > 1 else math.inf
        return Fault(kind, at, axis=parse_axis(args[0], what), duration=dur)
    if kind == "limit":
        return Fault(kind, at, axis=parse_axis(args[0], what))
    return Fault(kind, at)


def parse_faults(spec: str) -> list[Fault]:
    """A whole spec, in time order; an empty spec is no faults."""
    items = [s for s in spec.split(",") if s.strip()]
    return sorted((parse_item(s) for s in items), key=lambda f: f.at)

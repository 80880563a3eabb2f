"""Sustained RUN + GET POS cycles through the fake robot at 9600 baud, beside the wire's limit.

One cycle is what the daemon's executor does each tick: write a RUN with the next setpoint
and a GET POS, then read the P line. Lock-step, the wire limit of a cycle is
(bytes out + bytes in) x 10 bits / baud; the table compares the measured rate with it
(target: >= 95 %). Run: .venv/bin/python bench/link.py [--seconds 5] [--baud 9600]
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path[0] = str(Path(__file__).resolve().parent.parent)  # as bench/stream.py

import argparse
import tempfile
import time

import serial

from fake_robot.controller import FakeRobotSettings
from fake_robot.server import BITS_PER_BYTE, FakeRobotServer


def measure(baud: int, seconds: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "lv5250"
        settings = FakeRobotSettings(hardhome_duration_s=0.0)
        with (
            FakeRobotServer(link, baud=baud, settings=settings) as server,
            serial.Serial(str(link), 9600, timeout=2) as port,
        ):
            for line in (b"REMOTE\r", b"HARDHOME\r"):
                port.write(line)
                while not port.readline().startswith((b">OK", b">END")):
                    pass
            out_bytes = in_bytes = cycles = 0
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds:
                # a slow move toward a receding target: replaced every tick, never arrives
                base = -20000 - 100 * cycles
                msg = f"RUN 10 0 0 0 -12000 15000 -30000 {base} 0 1\rGET POS\r".encode()
                port.write(msg)
                out_bytes += len(msg)
                while True:
                    reply = port.readline()
                    if not reply:
                        raise RuntimeError("the fake robot stopped answering")
                    in_bytes += len(reply)
                    if reply.startswith(b"P "):
                        break
                cycles += 1
            elapsed = time.monotonic() - t0
            if server.error is not None:
                raise server.error
    wire_s = (out_bytes + in_bytes) * BITS_PER_BYTE / baud
    return {
        "cycles": cycles,
        "out": out_bytes / cycles,
        "in": in_bytes / cycles,
        "rate": cycles / elapsed,
        "limit": cycles / wire_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--baud", type=int, default=9600)
    args = parser.parse_args()
    r = measure(args.baud, args.seconds)
    print(
        f"{'baud':>6} {'cycles':>7} {'B out':>6} {'B in':>6} "
        f"{'rate Hz':>8} {'limit Hz':>9} {'%':>6}"
    )
    print(
        f"{args.baud:>6} {r['cycles']:>7.0f} {r['out']:>6.1f} {r['in']:>6.1f} "
        f"{r['rate']:>8.2f} {r['limit']:>9.2f} {100 * r['rate'] / r['limit']:>6.1f}"
    )


if __name__ == "__main__":
    main()

"""`labvolt tui --lab`: its own CPU while it follows a lab of N arms, each at 10 Hz.

N fake robots at 9600 baud and N daemons (arm1..armN, each a Zenoh client of one `labvolt
router` on loopback: bench/fleet.py's lab), the TUI in tmux (a real terminal, 120x40) in
the lab view as a Zenoh client of the router, as a teacher runs it. It homes every arm, then
measures the TUI's CPU (/proc of its process, % of one core) over `--rest-seconds` with
every arm at rest (state at 10 Hz each) and over `--seconds` with every arm moving back
and forth between the paper goals (bench/fleet.py's movers), and prints the lab view as it
was on the screen at the end. The target: under 15 % of a core with 16 arms.

    .venv/bin/python bench/tui_lab.py [--arms 16] [--seconds 30] [--rest-seconds 10]
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path[0] = str(Path(__file__).resolve().parent.parent)  # as bench/stream.py

import argparse
import shutil
import tempfile
import threading
import time

from bench.fleet import Mover, Observer, home_all, lab_arms, lab_router, unwind_on_sigterm
from bench.harness import cpu_s
from bench.tui import tmux_tui
from daemon.wire.client import Client


def cpu_pct(pid: int, seconds: float) -> float:
    """CPU of `pid` and its descendants over the next `seconds`, in % of one core."""
    c0, t0 = cpu_s(pid), time.monotonic()
    time.sleep(seconds)
    return 100 * (cpu_s(pid) - c0) / (time.monotonic() - t0)


def run(tmp: Path, args: argparse.Namespace, tmux: str) -> None:
    robots = [f"arm{k}" for k in range(1, args.arms + 1)]
    with lab_router(tmp) as (_, endpoint), lab_arms(tmp, args.arms, endpoint, False):
        observer = Observer(endpoint, robots, tmp / "observer.json5")
        operator = Client(robots[0], config_file=tmp / "observer.json5")
        stop = threading.Event()
        movers: list[Mover] = []
        try:
            home_all(observer, operator, robots)
            conf = tmp / "observer.json5"  # the TUI: a client of the router like the observer
            with tmux_tui(tmux, "--lab", "--zenoh-config", str(conf)) as pane:
                time.sleep(5.0)  # started, connected, every row drawn
                rest = cpu_pct(pane.pid, args.rest_seconds)
                movers = [
                    Mover(operator.for_robot(r), observer.arms[r], observer.lock, stop)
                    for r in robots
                ]
                for m in movers:
                    m.start()
                time.sleep(2.0)  # every arm's first plan and start
                moving = cpu_pct(pane.pid, args.seconds)
                screen = pane.text()
                moves = sum(m.moves for m in movers)
        finally:
            stop.set()
            for m in movers:
                m.join(60)
            operator.close()
            observer.close()
    print(screen.rstrip())
    print(f"\nbench/tui_lab.py: {args.arms} arms at 10 Hz, the TUI in the lab view (tmux 120x40)")
    print(f"TUI CPU (one core): every arm at rest {rest:.1f} %, every arm moving {moving:.1f} % "
          f"({moves} moves in {args.seconds:g} s; target < 15 %)")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=16, help="arms in the lab (default 16)")
    ap.add_argument("--seconds", type=float, default=30.0, help="moving window (default 30)")
    ap.add_argument("--rest-seconds", type=float, default=10.0, help="rest window (default 10)")
    args = ap.parse_args()
    tmux = shutil.which("tmux")
    if tmux is None:
        raise SystemExit("bench: tmux is not installed")
    unwind_on_sigterm()
    with tempfile.TemporaryDirectory(prefix="labvolt-tui-lab-") as tmp:
        run(Path(tmp), args, tmux)


if __name__ == "__main__":
    main()

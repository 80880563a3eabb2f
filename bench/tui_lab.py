"""`labvolt tui --lab`: its own CPU while it follows a lab of N arms, each at 10 Hz.

N fake robots at 9600 baud and N daemons (arm1..armN, each a Zenoh client of one `labvolt
router` on loopback: bench/fleet.py's lab), the TUI in tmux (a real terminal, 120x40) in
the lab view as a Zenoh client of the router, as a teacher runs it. It homes every arm, then
measures the TUI's CPU (/proc of its process, % of one core) over `--rest-seconds` with
every arm at rest (state at 10 Hz each) and over `--seconds` with every arm moving: one
slow move each (`--speed-scale`), all planned before the window, so that sixteen planners
do not starve the machine while the TUI is measured, and every row changes at every tick.
It prints the lab view as it was on the screen then, and stops every arm with stop_all.
The target: under 15 % of a core with 16 arms.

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
import time

from bench.fleet import (
    GOALS,
    Observer,
    home_all,
    lab_arms,
    lab_router,
    unwind_on_sigterm,
    wait_modes,
)
from bench.harness import cpu_s, wait_for
from bench.tui import tmux_tui
from daemon.wire.client import Client
from daemon.wire.lab import stop_all
from tui.lab_model import stop_summary


def cpu_pct(pid: int, seconds: float) -> float:
    """CPU of `pid` and its descendants over the next `seconds`, in % of one core."""
    c0, t0 = cpu_s(pid), time.monotonic()
    time.sleep(seconds)
    return 100 * (cpu_s(pid) - c0) / (time.monotonic() - t0)


def start_slow_moves(operator: Client, robots: list[str], scale: float) -> float:
    """One slow move an arm (to the first paper goal), all streaming at once and no plan
    made while they do: what the TUI is measured against. The shortest move's duration."""
    durations = []
    for r in robots:
        body = {"target": {"xyz_cm": GOALS[0]}, "options": {"speed_scale": scale}}
        reply = operator.for_robot(r).request_json("cmd/move", body, timeout=60)
        if not reply.get("ok"):
            raise SystemExit(f"bench: {r} refused the move: {reply}")
        durations.append(float(reply["plan"]["duration_s"]))
    return min(durations)


def run(tmp: Path, args: argparse.Namespace, tmux: str) -> None:
    robots = [f"arm{k}" for k in range(1, args.arms + 1)]
    conf = tmp / "observer.json5"  # the TUI: a client of the router like the observer
    with lab_router(tmp) as (_, endpoint), lab_arms(tmp, args.arms, endpoint, False):
        observer = Observer(endpoint, robots, conf)
        operator = Client(robots[0], config_file=conf)
        try:
            home_all(observer, operator, robots)
            with tmux_tui(tmux, "--lab", "--zenoh-config", str(conf)) as pane:
                wait_for(lambda: f"{args.arms} arms" in pane.text(), 120, "every row drawn")
                time.sleep(2.0)
                rest = cpu_pct(pane.pid, args.rest_seconds)
                shortest_s = start_slow_moves(operator, robots, args.speed_scale)
                wait_modes(observer, "moving", 30)
                if shortest_s < args.seconds + 10:
                    print(f"bench: the shortest move lasts {shortest_s:.0f} s: lower --speed-scale")
                moving = cpu_pct(pane.pid, args.seconds)
                still = sum(m == "moving" for m in observer.modes())
                screen = pane.text()
                t0 = time.monotonic()
                stopped = stop_all(operator, robots)
                stop_s = time.monotonic() - t0
                wait_modes(observer, "idle", 30)
        finally:
            operator.close()
            observer.close()
    print(screen.rstrip())
    print(f"\nbench/tui_lab.py: {args.arms} arms at 10 Hz, the TUI in the lab view (tmux 120x40)")
    print(f"TUI CPU (one core): every arm at rest {rest:.1f} %, every arm moving {moving:.1f} % "
          f"({still} of {args.arms} still moving at the window's end; target < 15 %)")  # fmt: skip
    print(f"{stop_summary(stopped)} in {stop_s * 1e3:.0f} ms (daemon/wire/lab.py stop_all)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arms", type=int, default=16, help="arms in the lab (default 16)")
    ap.add_argument("--seconds", type=float, default=30.0, help="moving window (default 30)")
    ap.add_argument("--rest-seconds", type=float, default=10.0, help="rest window (default 10)")
    ap.add_argument(
        "--speed-scale", type=float, default=0.1, help="of the moves measured (default 0.1)"
    )
    args = ap.parse_args()
    tmux = shutil.which("tmux")
    if tmux is None:
        raise SystemExit("bench: tmux is not installed")
    unwind_on_sigterm()
    with tempfile.TemporaryDirectory(prefix="labvolt-tui-lab-") as tmp:
        run(Path(tmp), args, tmux)


if __name__ == "__main__":
    main()

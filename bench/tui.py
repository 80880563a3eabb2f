"""`labvolt tui`: its own CPU while it follows 10 state updates a second, and the e-stop key's
latency to the `estop` mode, against the real daemon and fake robot (child processes).

1. CPU: the TUI in tmux (a real terminal, 120x40) as an operator runs it; /proc of its process
   over `--seconds` while idle (state at 10 Hz, nothing moving), then while the arm moves back
   and forth through the paper's case 2 (its views redrawn every tick).
2. E-stop, `--trials` times in the middle of a move:
   - real terminal: `tmux send-keys space` -> the first `state` in mode estop (and the `estop`
     event) seen by an independent Zenoh subscriber in this script;
   - in process (Textual's Pilot, the same app class): the key handled -> ESTOP on the screen
     (the daemon's `estop` event or its `ok`), and -> the app's first `estop` state.

    .venv/bin/python bench/tui.py [--seconds 30] [--trials 20]
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path[0] = str(Path(__file__).resolve().parent.parent)  # as bench/stream.py

import argparse
import asyncio
import contextlib
import shlex
import shutil
import statistics
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from bench.harness import REPO, connect, cpu_s, home, running, wait_for
from cli.launch import labvolt_argv
from daemon.wire.client import Client

CASE2 = REPO / "scenes" / "paper_case2.toml"
START = [45.087, 16.498, 25.399]
GOAL = [21.62, -27.067, 20.614]


class Seen:
    """States and events as this script's own subscriber receives them, with arrival times."""

    def __init__(self, client: Client) -> None:
        self.lock = threading.Lock()
        self.mode: str | None = None
        self.estop_state_at: float | None = None
        self.estop_event_at: float | None = None
        client.subscribe_json("state", self._state)
        client.subscribe_json("events", self._event)

    def _state(self, s: dict[str, Any]) -> None:
        with self.lock:
            self.mode = s["mode"]
            if s["mode"] == "estop" and self.estop_state_at is None:
                self.estop_state_at = time.monotonic()

    def _event(self, e: dict[str, Any]) -> None:
        with self.lock:
            if e["kind"] == "estop" and self.estop_event_at is None:
                self.estop_event_at = time.monotonic()

    def arm(self) -> None:
        with self.lock:
            self.estop_state_at = self.estop_event_at = None


def start_move(client: Client, seen: Seen, i: int) -> None:
    reply = client.request_json("cmd/move", {"target": {"xyz_cm": GOAL if i % 2 else START}})
    if not reply["ok"]:
        raise SystemExit(f"bench: move refused: {reply}")
    wait_for(lambda: seen.mode == "moving", 10, "moving")
    time.sleep(0.8)  # well inside the motion


def reset(client: Client, seen: Seen) -> None:
    wait_for(lambda: seen.mode == "estop", 5, "estop")
    time.sleep(0.3)
    assert client.request_json("cmd/reset")["ok"]
    wait_for(lambda: seen.mode == "idle", 10, "idle after reset")


def summary(name: str, xs: list[float]) -> str:
    """Median, p99 (interpolated between the order statistics: with n=20 it lies between
    the two largest) and max, in ms."""
    ms = sorted(1e3 * x for x in xs)
    p99 = statistics.quantiles(ms, n=100, method="inclusive")[98] if len(ms) > 1 else ms[0]
    return (
        f"{name}: median {statistics.median(ms):.1f} ms, p99 {p99:.1f} ms, "
        f"max {ms[-1]:.1f} ms (n={len(ms)})"
    )


@dataclass(frozen=True)
class Pane:
    """`labvolt tui` in a tmux session of its own: `pid` is the TUI's process."""

    base: list[str]  # tmux -S SOCKET
    pid: int

    def send(self, *keys: str) -> None:
        subprocess.run([*self.base, "send-keys", "-t", "b", *keys], check=True)

    def text(self) -> str:
        """The screen as text (colours dropped)."""
        shot = subprocess.run([*self.base, "capture-pane", "-p", "-t", "b"],
                              capture_output=True, text=True, check=True)  # fmt: skip
        return shot.stdout


@contextlib.contextmanager
def tmux_tui(tmux: str, *args: str, size: tuple[int, int] = (120, 40)) -> Iterator[Pane]:
    """`labvolt tui ARGS` in a real terminal (tmux, `size` columns x rows), killed on exit."""
    sock = Path(tempfile.mkdtemp(prefix="lv-tmux-"))  # not -L: its socket would stay
    base = [tmux, "-S", str(sock / "sock")]
    cmd = f"cd {REPO} && exec env -u COLUMNS -u LINES {shlex.join(labvolt_argv('tui', *args))}"
    x, y = (str(n) for n in size)
    subprocess.run([*base, "new-session", "-d", "-x", x, "-y", y, "-s", "b", cmd], check=True)
    try:
        pane = subprocess.run([*base, "display", "-p", "-t", "b", "#{pane_pid}"],
                              capture_output=True, text=True, check=True)  # fmt: skip
        yield Pane(base, int(pane.stdout.strip()))
    finally:
        subprocess.run([*base, "kill-server"], check=False)
        shutil.rmtree(sock, ignore_errors=True)


def tmux_part(endpoint: str, client: Client, seen: Seen, seconds: float, trials: int) -> None:
    tmux = shutil.which("tmux")
    if tmux is None:
        print("tmux: not installed, real-terminal part skipped")
        return
    with tmux_tui(tmux, "--connect", endpoint, "--scene", str(CASE2)) as pane:
        pid = pane.pid
        time.sleep(3.0)  # started, connected, first frames drawn
        c0, t0 = cpu_s(pid), time.monotonic()
        time.sleep(seconds)
        idle = 100 * (cpu_s(pid) - c0) / (time.monotonic() - t0)
        c0, t0, i = cpu_s(pid), time.monotonic(), 0
        while time.monotonic() - t0 < seconds:
            start_move(client, seen, i)
            wait_for(lambda: seen.mode == "idle", 30, "the move's end")
            i += 1
        moving = 100 * (cpu_s(pid) - c0) / (time.monotonic() - t0)
        print(f"TUI CPU (one core), state at 10 Hz: idle {idle:.1f} %, arm moving {moving:.1f} %")
        state_lat, event_lat = [], []
        for k in range(trials):
            start_move(client, seen, i + k)
            seen.arm()
            t_key = time.monotonic()
            pane.send("Space")
            wait_for(lambda: seen.estop_state_at is not None, 5, "estop state")
            assert seen.estop_state_at is not None and seen.estop_event_at is not None
            state_lat.append(seen.estop_state_at - t_key)
            event_lat.append(seen.estop_event_at - t_key)
            reset(client, seen)
        if trials:
            print(summary("tmux key -> estop event", event_lat))
            print(summary("tmux key -> first estop state", state_lat))


def pilot_part(endpoint: str, client: Client, seen: Seen, trials: int) -> None:
    from tui.app import LabvoltApp
    from tui.feed import ZenohFeed
    from tui.model import Task

    async def main() -> tuple[list[float], list[float]]:
        app = LabvoltApp(ZenohFeed(connect=[endpoint]), Task.load(CASE2))
        async with app.run_test(size=(120, 40)) as pilot:
            for k in range(trials):
                await asyncio.to_thread(start_move, client, seen, k)
                await pilot.press("space")
                end = time.monotonic() + 5
                while len(app.estop_state_latencies_s) <= k and time.monotonic() < end:
                    await pilot.pause(0.01)
                await asyncio.to_thread(reset, client, seen)
            return list(app.estop_latencies_s), list(app.estop_state_latencies_s)

    shown, state = asyncio.run(main())
    print(summary("in-app key -> ESTOP on the screen (the daemon's event or reply)", shown))
    print(summary("in-app key -> the app's first estop state", state))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--trials", type=int, default=20)
    args = ap.parse_args()
    with (
        tempfile.TemporaryDirectory(prefix="labvolt-bench-") as tmp,
        running(Path(tmp), CASE2) as r,  # its own state folder (the robot lock): harness
    ):
        client = connect(r.endpoint)
        try:
            seen = Seen(client)
            home(client, lambda: seen.mode)
            tmux_part(r.endpoint, client, seen, args.seconds, args.trials)
            if args.trials:
                pilot_part(r.endpoint, client, seen, args.trials)
        finally:
            client.close()


if __name__ == "__main__":
    main()

"""The daemon's streaming loop against the fake robot at 9600 baud: a table of what it achieves.

Starts the fake robot and the daemon as child processes (as a user would), homes, then moves
back and forth between the two paper goals through case 1's obstacles for `--seconds`, and
prints one table against the streaming targets. Sources, so nothing is taken on trust:

* rate, period jitter p50/p99/max, overruns, link utilisation: the executor's own LoopStats
  (its last 600 ticks), journalled by the daemon when it stops;
* request -> first RUN byte: our monotonic clock when the request leaves, the fake robot's
  record for the RUN line (its `t` is monotonic from its start; the offset is measured on its
  control socket, error under half a round trip), minus the line's wire time, minus the
  plan's own plan_time_s;
* state latency: stamp in each `state` vs our receive time (same host clock);
* CPU % and RSS: /proc of the daemon process over the measured window;
* tracking and clearance: the fake robot's counts (50 Hz) -> FK, against the planned curve and
  the scene's spheres (tool point and whole-arm capsules).

    .venv/bin/python bench/stream.py [--seconds 60] [--rate 10]
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    # `python bench/stream.py` puts bench/ first on sys.path, where bench/planner.py would
    # shadow the `planner` package: put the project root there instead (as bench/planner.py does).
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import argparse
import tempfile
import threading
import time
from typing import Any

import numpy as np

from bench.harness import BAUD, connect, cpu_s, home, records, rss_mb, running, wait_for
from daemon.journal import read_records
from daemon.wire.client import Client
from drivers.labvolt5250.model import ArmModel
from fake_robot.control import fake_control
from planner import spline
from planner.clearance import capsule_sphere_clearance
from planner.scene import load_scene

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "scenes" / "paper_case1.toml"
GOALS = ([54.521, 20.685, 15.028], [21.62, -27.067, 20.614])


def clock_offset(control: Path) -> float:
    """Our monotonic clock minus the fake robot's record clock, best of a few round trips."""
    best = (float("inf"), 0.0)
    for _ in range(5):
        a = time.monotonic()
        t = fake_control(control, {"state": True})["state"]["t"]
        b = time.monotonic()
        best = min(best, (b - a, (a + b) / 2 - t))
    return best[1]


class Listener:
    def __init__(self, client: Client) -> None:
        self.lock = threading.Lock()
        self.latency: list[float] = []
        self.mode: str | None = None
        self.done: list[str] = []
        client.subscribe_json("state", self._state)
        client.subscribe_json("events", self._event)

    def _state(self, s: dict[str, Any]) -> None:
        now = time.time()
        with self.lock:
            self.latency.append(now - s["stamp"])
            self.mode = s["mode"]

    def _event(self, e: dict[str, Any]) -> None:
        if e["kind"] in ("motion_done", "motion_aborted"):
            with self.lock:
                self.done.append(e["details"].get("motion_id", ""))


def measure(seconds: float, rate: float) -> None:
    with tempfile.TemporaryDirectory(prefix="labvolt-bench-") as tmp:
        _measure(Path(tmp), seconds, rate)


def _measure(tmp: Path, seconds: float, rate: float) -> None:
    arm = ArmModel()
    with running(tmp, SCENE, rate) as run:
        daemon = run.daemon
        client = connect(run.endpoint)
        try:
            watch = Listener(client)
            home(client, lambda: watch.mode)
            offset = clock_offset(run.control)
            with watch.lock:
                watch.latency.clear()
            cpu0, t0 = cpu_s(daemon.pid), time.monotonic()
            moves: list[dict[str, Any]] = []
            k = 0
            while time.monotonic() - t0 < seconds:
                goal = GOALS[k % 2]
                t_req = time.monotonic()
                reply = client.request_json("cmd/move", {"target": {"xyz_cm": goal}}, timeout=30)
                if not reply.get("ok"):
                    raise SystemExit(f"bench: move refused: {reply}")
                mid = reply["motion_id"]
                wait_for(lambda mid=mid: mid in watch.done, 60, "motion end")
                wait_for(lambda: watch.mode == "idle", 10, "idle")
                moves.append({"t_req": t_req, "t_end": time.monotonic(), **reply})
                k += 1
            cpu1, t1 = cpu_s(daemon.pid), time.monotonic()
            rss = rss_mb(daemon.pid)
            time.sleep(0.1)
        finally:
            client.close()
        daemon.terminate()
        daemon.wait(15)
        time.sleep(0.2)
        recs = records(run.record)
    loop = next(r["loop"] for r in read_records(run.journal) if r["kind"] == "daemon_stopped")
    report(seconds, rate, loop, moves, recs, offset, watch.latency, cpu1 - cpu0, t1 - t0, rss, arm)


def report(
    seconds: float,
    rate: float,
    loop: dict[str, Any],
    moves: list[dict[str, Any]],
    recs: list[dict[str, Any]],
    offset: float,
    latency: list[float],
    cpu: float,
    wall: float,
    rss: float,
    arm: ArmModel,
) -> None:
    byte_s = 10.0 / BAUD
    run_lines = [
        (r["t"] + offset, r["rx"]) for r in recs if r.get("rx", "").upper().startswith("RUN")
    ]
    counts = [(r["t"] + offset, r["counts"]) for r in recs if "counts" in r]
    scene = load_scene(SCENE)
    centers, radii = scene.obstacles.centers_cm, scene.obstacles.radii_cm
    radius = np.array([arm.radii.upper_arm_cm, arm.radii.forearm_cm, arm.radii.gripper_cm])
    first_setpoint, tracking, clear_tool, clear_arm = [], [], [], []
    for m in moves:
        plan = m["plan"]
        firsts = [t - (len(line) + 1) * byte_s for t, line in run_lines if t > m["t_req"]]
        first_setpoint.append(firsts[0] - m["t_req"] - plan["plan_time_s"])
        points = np.array(plan["control_points_cm"])
        # a composite curve's pieces (the reply's piece_degree); one Bezier curve if none
        pieces = spline.split(points, plan.get("piece_degree") or points.shape[0] - 1)
        curve = spline.evaluate(pieces, np.linspace(0, 1, 4001))
        q = np.array(
            [arm.from_counts(c).as_array() for t, c in counts if m["t_req"] <= t <= m["t_end"]]
        )
        tool = arm.fk_array(q)
        d = np.linalg.norm(tool[:, None, :] - curve[None, :, :], axis=2).min(axis=1)
        tracking.append(float(d.max()))
        tool_c = np.linalg.norm(tool[:, None, :] - centers[None], axis=2) - radii
        pts = arm.link_points(q)
        caps = capsule_sphere_clearance(pts[:, :-1], pts[:, 1:], radius, centers, radii)
        clear_tool.append((float(tool_c.min()), plan["min_clearance_cm"]))
        clear_arm.append((float(caps.min()), plan["arm_clearance_cm"]))
    lat = np.array(latency) * 1000
    fs = np.array(first_setpoint) * 1000
    tool_loss = max(p - e for e, p in clear_tool) * 10
    arm_loss = max(p - e for e, p in clear_arm if p is not None) * 10

    def row(name: str, value: str, target: str, ok: bool) -> None:
        print(f"| {name:<42} | {value:>24} | {target:<22} | {'yes' if ok else 'NO':<4} |")

    print(f"\nbench/stream.py: {wall:.1f} s measured at {rate:g} Hz, {BAUD} baud, {len(moves)} "
          "moves between the paper goals (case 1 obstacles, whole-arm plans)\n")  # fmt: skip
    print(f"| {'measure':<42} | {'value':>24} | {'target':<22} | {'met':<4} |")
    print(f"|{'-' * 44}|{'-' * 26}|{'-' * 24}|{'-' * 6}|")
    achieved = loop["rate_hz"] / rate
    row("achieved rate (last 600 ticks)", f"{loop['rate_hz']:.3f} Hz ({achieved:.2%})",
        ">= 99.5 % of nominal", achieved >= 0.995)  # fmt: skip
    row("period jitter p50 / p99 / max",
        " / ".join(f"{loop[k]:.2f}" for k in ("jitter_p50_ms", "jitter_p99_ms", "jitter_max_ms"))
        + " ms",
        "p99 <= 2 ms", loop["jitter_p99_ms"] <= 2.0)  # fmt: skip
    row("overruns (whole run)", f"{loop['overruns']} of {loop['ticks']} ticks", "-", True)
    row("link utilisation (out)", f"{loop['tx_utilization']:.1%}", "<= 90 %",
        loop["tx_utilization"] <= 0.9)  # fmt: skip
    # a new motion's first RUN leaves at the next tick (ticks are fixed: a command never adds
    # one), so this is up to a period; before they were fixed a command re-phased them (~3 ms)
    period_ms = 1000.0 / rate
    row("request -> 1st RUN byte - plan time p50/max",
        f"{np.median(fs):.1f} / {fs.max():.1f} ms", "<= 1 period + 20 ms",
        fs.max() <= period_ms + 20)  # fmt: skip
    row("state latency p50 / p99 / max",
        f"{np.median(lat):.2f} / {np.percentile(lat, 99):.2f} / {lat.max():.2f} ms",
        "<= 5 ms", np.percentile(lat, 99) <= 5)  # fmt: skip
    row("daemon CPU incl. planner (one core)", f"{cpu / wall:.1%}", "<= 10 %", cpu / wall <= 0.10)
    row("daemon RSS", f"{rss:.0f} MB", "-", True)
    row("tracking error, max over moves", f"{max(tracking) * 10:.2f} mm", "-", True)
    row("tool clearance: planned - executed, worst", f"{tool_loss:.2f} mm", "<= 2 mm",
        tool_loss <= 2)  # fmt: skip
    row("arm clearance: planned - executed, worst", f"{arm_loss:.2f} mm", "<= 2 mm",
        arm_loss <= 2)  # fmt: skip
    print(f"\nplan time p50/max: {np.median([m['plan']['plan_time_s'] for m in moves]) * 1000:.0f}"
          f" / {max(m['plan']['plan_time_s'] for m in moves) * 1000:.0f} ms; "
          f"state messages: {lat.size}")  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="measured time (default 60)")
    p.add_argument("--rate", type=float, default=10.0, help="control rate in Hz (default 10)")
    args = p.parse_args()
    measure(args.seconds, args.rate)


if __name__ == "__main__":
    main()

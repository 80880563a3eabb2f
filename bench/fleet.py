"""A lab of N arms behind one router: what each arm costs, at rest and moving, as N grows.

For each N of `--arms` in turn: N emulated arms at 9600 baud (one `labvolt fake-robot --arms
N` process for all, as `labvolt demo --arms N` runs them; `--emulators each`: a process an
arm, the old layout, for comparison) and N daemons (robots arm1..armN, each a Zenoh client
of one `labvolt router` on loopback), one observer session following
every arm's `state` and `events`, one operator session commanding them. It homes every arm,
measures `--rest-seconds` at rest, then moves all arms at once back and forth between the
paper goals through case 1's obstacles (whole-arm plans, as bench/stream.py) and measures
`--seconds` of it. Sources:

* CPU: /proc/<pid>/stat of each arm's daemon, its planner worker and its fake robot (and of
  the router), the difference over the window, in % of one core; the shared fake robot
  process's divided by N, each arm's share, and so the planner host's with every worker it
  forked (`--workers host`, the default, as `labvolt demo --arms N`; `each`: every daemon
  spawns its own);
* memory: VmRSS (/proc/<pid>/status) and Pss (/proc/<pid>/smaps_rollup) at the moving
  window's end (bench/fleet_stats.py says which is which); a shared process's PSS divided by
  N, each arm's share; RSS a process's, whole (it counts every page the process maps,
  however many arms share it: divided by N it would mean nothing);
* rate, seq gaps, publish-stamp jitter: the `state` messages' `seq` and `stamp`; arrival
  jitter: the observer's monotonic clock at each (same process as the operator);
* faults: `fault` events, and arms that ended in mode `fault`.

Everything it starts it stops, on Ctrl-C, SIGTERM or an error too.

    .venv/bin/python bench/fleet.py [--arms 1,2,4,8,16] [--seconds 30] [--rest-seconds 10]
        [--emulators shared|each] [--workers host|each]
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    # `python bench/fleet.py` puts bench/ first on sys.path, where bench/planner.py would
    # shadow the `planner` package: put the project root there instead.
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import argparse
import contextlib
import os
import signal
import subprocess
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from bench.fleet_stats import ArmCost, Sample, Timing, mean_cost, slope, timing
from bench.harness import BAUD, family, own_cpu_s, planner_workers, pss_mb, rss_mb
from cli.lab import (
    client_config,
    emulated_link,
    free_port,
    router_config,
    start_emulator,
    start_planner_host,
    start_router,
    stop_all,
)
from cli.launch import FakeSetting, daemon_argv, fake_robot_argv
from daemon.wire.client import Client

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "scenes" / "paper_case1.toml"
GOALS = ([54.521, 20.685, 15.028], [21.62, -27.067, 20.614])
STARTUP_S = 180.0  # sixteen daemons importing and spawning their workers on two cores


@contextlib.contextmanager
def running(start: Callable[[], subprocess.Popen[bytes]]) -> Iterator[subprocess.Popen[bytes]]:
    """A lab's service (cli/lab.py starts it, up once it says so), stopped at the end; one
    that does not start ends the bench, saying why."""
    try:
        proc = start()
    except RuntimeError as exc:
        raise SystemExit(f"bench: {exc}") from exc
    try:
        yield proc
    finally:
        stop_all([proc])


@contextlib.contextmanager
def lab_router(tmp: Path) -> Iterator[tuple[subprocess.Popen[bytes], str]]:
    """`labvolt router` on a free loopback port, once it listens there."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = tmp / "router.json5"
    conf.write_text(router_config(endpoint))
    with running(lambda: start_router(conf, tmp / "router.out", endpoint)) as proc:
        yield proc, endpoint


@contextlib.contextmanager
def lab_planner_host(tmp: Path, on: bool) -> Iterator[tuple[subprocess.Popen[bytes], Path] | None]:
    """`labvolt planner-host` for every daemon of the lab and its socket (`--workers host`),
    or None."""
    if not on:
        yield None
        return
    sock = tmp / "planner.sock"
    with running(lambda: start_planner_host(sock, tmp / "planner-host.out")) as proc:
        yield proc, sock


EMULATORS = ("shared", "each")  # --emulators: one fake robot process for all, or one an arm


@dataclass
class Arm:
    robot: str
    fake: subprocess.Popen[bytes]  # its fake robot's process: with "shared", every arm's
    daemon: subprocess.Popen[bytes]
    fake_arms: int  # how many arms that process emulates (its cost is theirs in equal parts)


@contextlib.contextmanager
def lab_arms(
    tmp: Path,
    n: int,
    router: str,
    record: bool,
    emulators: str = "shared",
    host: Path | None = None,
) -> Iterator[list[Arm]]:
    """N emulated arms, then N daemons on them behind the router; the daemons stopped
    first. `emulators`: "shared", one `labvolt fake-robot --arms N` (as `labvolt demo
    --arms N` runs them), or "each", a fake robot process an arm; `host`: the planner host's
    socket the daemons fork their workers from."""
    fakes: list[subprocess.Popen[bytes]] = []
    daemons: list[subprocess.Popen[bytes]] = []
    conf = tmp / "daemon.json5"
    conf.write_text(client_config(router))
    robots = [f"arm{k}" for k in range(1, n + 1)]
    settings: dict[str, FakeSetting] = {"hardhome_duration_s": 0.5}
    try:
        for r in robots:
            (tmp / r).mkdir()
        if emulators == "shared":
            try:
                fakes.append(start_emulator(tmp, n, SCENE, record=record, settings=settings))
            except RuntimeError as exc:
                raise SystemExit(f"bench: {exc}") from exc
        else:
            for r in robots:
                link = emulated_link(tmp, r)
                rec = link.parent / "record.jsonl" if record else None
                argv = fake_robot_argv(link, baud=BAUD, scene=SCENE, record=rec, settings=settings)
                fakes.append(subprocess.Popen(argv, stdout=subprocess.DEVNULL))
        arm_fakes = fakes * n if emulators == "shared" else fakes  # each arm's process
        for r, fake in zip(robots, arm_fakes, strict=True):
            link = emulated_link(tmp, r)
            end = time.monotonic() + STARTUP_S
            while not link.exists():
                if fake.poll() is not None or time.monotonic() > end:
                    raise SystemExit(f"bench: fake robot {r} never came up")
                time.sleep(0.05)
            argv = daemon_argv(
                port=link,
                robot=r,
                zenoh_config=conf,
                journal=link.parent / "journal.jsonl",
                log_file=link.parent / "daemon.log",
                scene=SCENE,
            )
            # its own state folder: the robot lock of a daemon the user runs is not ours
            env = {**os.environ, "XDG_STATE_HOME": str(link.parent / "state")}
            if host is not None:
                env["LABVOLT_PLANNER__HOST_SOCKET"] = str(host)
            daemons.append(subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL))
        shared_by = n if emulators == "shared" else 1
        yield [Arm(r, f, d, shared_by) for r, f, d in zip(robots, arm_fakes, daemons, strict=True)]
    finally:
        stop_all(daemons)
        stop_all(fakes)


@dataclass
class Watched:
    samples: list[Sample] = field(default_factory=list)
    mode: str | None = None
    done: set[str] = field(default_factory=set)
    faults: Counter[str] = field(default_factory=Counter)  # by code


class Observer:
    """Every arm's `state` and `events` on one session of its own."""

    def __init__(self, router: str, robots: list[str], conf: Path) -> None:
        conf.write_text(client_config(router))
        self.client = Client(robots[0], config_file=conf)
        self.lock = threading.Lock()
        self.arms = {r: Watched() for r in robots}
        for r in robots:
            c = self.client.for_robot(r)
            c.subscribe_json("state", partial(self._state, r))
            c.subscribe_json("events", partial(self._event, r))

    def _state(self, robot: str, s: dict[str, Any]) -> None:
        arrival = time.monotonic()
        with self.lock:
            w = self.arms[robot]
            w.samples.append(Sample(s["seq"], s["stamp"], arrival))
            w.mode = s["mode"]

    def _event(self, robot: str, e: dict[str, Any]) -> None:
        with self.lock:
            w = self.arms[robot]
            if e["kind"] in ("motion_done", "motion_aborted"):
                w.done.add(e["details"].get("motion_id", ""))
            if e["kind"] == "fault":
                w.faults[e["details"]["code"]] += 1

    def modes(self) -> list[str | None]:
        with self.lock:
            return [w.mode for w in self.arms.values()]

    def window(self, t0: float, t1: float) -> list[list[Sample]]:
        with self.lock:
            return [[s for s in w.samples if t0 <= s.arrival_s <= t1] for w in self.arms.values()]

    def close(self) -> None:
        self.client.close()


def wait_modes(observer: Observer, want: str, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while any(m != want for m in observer.modes()):
        if time.monotonic() > end:
            raise SystemExit(f"bench: not every arm reached {want}: {observer.modes()}")
        time.sleep(0.05)


def home_all(observer: Observer, operator: Client, robots: list[str]) -> None:
    """Every arm homed (each once its daemon has reached its controller), all at once."""
    wait_modes(observer, "unhomed", STARTUP_S)
    for r in robots:
        if not operator.for_robot(r).request_json("cmd/home")["ok"]:
            raise SystemExit(f"bench: {r} refused cmd/home")
    wait_modes(observer, "idle", 60)


class Mover(threading.Thread):
    """One arm back and forth between the goals until `stop`; counts the moves it finished."""

    def __init__(
        self, client: Client, watched: Watched, lock: threading.Lock, stop: threading.Event
    ) -> None:
        super().__init__(daemon=True, name=f"mover-{client.robot}")
        self.client, self.watched, self.lock, self.stop = client, watched, lock, stop
        self.moves = 0
        self.refused: Counter[str] = Counter()  # by the daemon's code, or the client's error

    def run(self) -> None:
        k = 0
        while not self.stop.is_set():
            try:
                reply = self.client.request_json(
                    "cmd/move", {"target": {"xyz_cm": GOALS[k % 2]}}, timeout=30
                )
            except Exception as exc:  # an overloaded lab: counted, and the arm tried again
                reply = {"ok": False, "error": {"code": type(exc).__name__}}
            if not reply.get("ok"):
                self.refused[str((reply.get("error") or {}).get("code"))] += 1
                self.stop.wait(0.5)
                continue
            mid = reply["motion_id"]
            end = time.monotonic() + 60
            while time.monotonic() < end and not self.stop.is_set():
                with self.lock:
                    if mid in self.watched.done and self.watched.mode == "idle":
                        break
                time.sleep(0.02)
            self.moves += 1
            k += 1


@dataclass(frozen=True)
class Window:
    """CPU seconds of every process at one moment."""

    t_s: float
    arms: list[tuple[float, float, float]]  # daemon, its workers, fake robot
    router_s: float
    bench_s: float


def daemon_side(daemon_pid: int) -> tuple[list[int], list[int]]:
    """The daemon's own processes (it and multiprocessing's resource tracker), its workers."""
    workers = planner_workers(daemon_pid)
    return [p for p in family(daemon_pid) if p not in workers], sorted(workers)


def hosted(host: subprocess.Popen[bytes] | None) -> list[int]:
    """The workers the planner host forked (not their daemons' children)."""
    return [] if host is None else [p for p in family(host.pid) if p != host.pid]


def snapshot(
    arms: list[Arm], router: subprocess.Popen[bytes], host: subprocess.Popen[bytes] | None
) -> Window:
    """A hosted worker is not known by its daemon: each arm counts an N-th of the planner
    host and of every worker it forked (an arm's mean is what is reported)."""
    per_arm = []
    share = 0.0 if host is None else sum(map(own_cpu_s, family(host.pid))) / len(arms)
    for a in arms:
        own, workers = daemon_side(a.daemon.pid)
        cpu = [sum(own_cpu_s(p) for p in pids) for pids in (own, workers)]
        per_arm.append((cpu[0], cpu[1] + share, own_cpu_s(a.fake.pid) / a.fake_arms))
    return Window(time.monotonic(), per_arm, own_cpu_s(router.pid), time.process_time())


def costs(
    a: Window,
    b: Window,
    arms: list[Arm] | None = None,
    host: subprocess.Popen[bytes] | None = None,
) -> list[ArmCost]:
    """Per arm over [a, b], as CPU seconds per second; with `arms`, its memory now. A process
    shared by several arms (the fake robot of `fake-robot --arms N`, the planner host) counts
    for each its CPU and PSS divided by their number; RSS is a process's, whole (it counts
    every page the process maps, however many share it: divided it would mean nothing)."""
    wall = b.t_s - a.t_s
    out = []
    for k, (x, y) in enumerate(zip(a.arms, b.arms, strict=True)):
        d, w, f = ((yi - xi) / wall for xi, yi in zip(x, y, strict=True))
        mem: dict[str, float] = {}
        if arms is not None:
            own, workers = daemon_side(arms[k].daemon.pid)
            forked = hosted(host)
            mem["daemon_rss_mib"] = sum(map(rss_mb, own))
            mem["daemon_pss_mib"] = sum(map(pss_mb, own))
            rss = [rss_mb(p) for p in workers + forked]  # the mean worker's
            mem["worker_rss_mib"] = sum(rss) / len(rss) if rss else 0.0
            mem["worker_pss_mib"] = sum(map(pss_mb, workers))
            if host is not None:
                mem["worker_pss_mib"] += sum(map(pss_mb, family(host.pid))) / len(arms)
            fake, shared_by = arms[k].fake.pid, arms[k].fake_arms
            mem["fake_rss_mib"] = rss_mb(fake)
            mem["fake_pss_mib"] = pss_mb(fake) / shared_by
        out.append(ArmCost(d, w, f, **mem))
    return out


@dataclass(frozen=True)
class Result:
    n: int
    timing: Timing
    rest: ArmCost
    moving: ArmCost
    rest_total: float  # CPU of all arms together, share of one core
    moving_total: float
    router_rest: float
    router_moving: float
    bench_moving: float
    moves: int
    refused: Counter[str]
    faults: Counter[str]
    host_rss_mib: float | None  # the planner host's, whole (None: no host)


def run_n(
    tmp: Path, n: int, router: tuple[subprocess.Popen[bytes], str], args: argparse.Namespace
) -> Result:
    proc, endpoint = router
    robots = [f"arm{k}" for k in range(1, n + 1)]
    with (
        lab_planner_host(tmp, args.workers == "host") as planner,
        lab_arms(
            tmp, n, endpoint, args.record, args.emulators, planner[1] if planner else None
        ) as arms,
    ):
        host = planner[0] if planner else None
        observer = Observer(endpoint, robots, tmp / "observer.json5")
        operator = Client(robots[0], config_file=tmp / "observer.json5")
        try:
            home_all(observer, operator, robots)
            time.sleep(1.0)
            a = snapshot(arms, proc, host)
            time.sleep(args.rest_seconds)
            b = snapshot(arms, proc, host)
            rest = costs(a, b)
            stop = threading.Event()
            movers = [
                Mover(operator.for_robot(r), observer.arms[r], observer.lock, stop) for r in robots
            ]
            for m in movers:
                m.start()
            time.sleep(2.0)  # every arm's first plan and start
            c = snapshot(arms, proc, host)
            time.sleep(args.seconds)
            d = snapshot(arms, proc, host)
            moving = costs(c, d, arms, host)
            host_rss = rss_mb(host.pid) if host is not None else None
            stop.set()
            for m in movers:
                m.join(60)
            faults = sum((w.faults for w in observer.arms.values()), Counter[str]())
            faults["ended in fault"] = sum(m == "fault" for m in observer.modes())
            t = timing(observer.window(c.t_s, d.t_s), d.t_s - c.t_s, 1.0 / args.rate)
        finally:
            operator.close()
            observer.close()
    rest_wall, moving_wall = b.t_s - a.t_s, d.t_s - c.t_s
    return Result(
        n, t, mean_cost(rest), mean_cost(moving),
        sum(x.cpu_s for x in rest), sum(x.cpu_s for x in moving),
        (b.router_s - a.router_s) / rest_wall, (d.router_s - c.router_s) / moving_wall,
        (d.bench_s - c.bench_s) / moving_wall,
        sum(m.moves for m in movers), sum((m.refused for m in movers), Counter[str]()), faults,
        host_rss,
    )  # fmt: skip


def _counts(c: Counter[str]) -> str:
    """`3: busy 2, Timeout 1`, or 0."""
    total = sum(c.values())
    return f"{total}: " + ", ".join(f"{k} {n}" for k, n in c.most_common() if n) if total else "0"


def print_tables(results: list[Result], args: argparse.Namespace) -> None:
    print(f"\nbench/fleet.py: {args.seconds:g} s moving, {args.rest_seconds:g} s at rest, "
          f"{args.rate:g} Hz, {BAUD} baud, record {'on' if args.record else 'off'}, "
          f"fake robots: {args.emulators}, planner workers: {args.workers}\n")  # fmt: skip
    print("| arms | state Hz min / mean | seq gaps | stamp jitter p99 | arrival jitter p99 "
          "| moves (refused) | faults | router CPU rest / moving | bench CPU |")  # fmt: skip
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        t = r.timing
        print(f"| {r.n} | {t.rate_hz_min:.2f} / {t.rate_hz_mean:.2f} | {t.seq_gaps} "
              f"| {t.stamp_jitter_p99_ms:.2f} ms | {t.arrival_jitter_p99_ms:.2f} ms "
              f"| {r.moves} ({_counts(r.refused)}) | {_counts(r.faults)} "
              f"| {r.router_rest:.1%} / {r.router_moving:.1%} "
              f"| {r.bench_moving:.1%} |")  # fmt: skip
    shared, host = args.emulators == "shared", args.workers == "host"
    print("\nper arm (mean): CPU in % of one core, daemon (with multiprocessing's resource "
          "tracker, where it spawns its own worker) / planner worker / fake robot = total; PSS "
          "in MiB, the same three = total. "
          + ("The fake robots are one process for all N arms (fake-robot --arms N): each arm "
             "counts an N-th of its CPU and PSS. " if shared else "A fake robot process an "
             "arm (--emulators each). ")
          + ("The planner workers are forked by one planner host: each arm counts an N-th of "
             "the host's and all its workers' CPU and PSS. " if host else "Each daemon spawns "
             "its own planner worker (--workers each). ")
          + "RSS is a process's own, whole (every page it maps, shared or not): the daemon, "
          "the mean worker, the fake robot process" + (" and the planner host" if host else "")
          + "\n")  # fmt: skip
    print("| arms | CPU moving | CPU at rest | RSS a process (MiB) | PSS an arm (MiB) |")
    print("|---:|---|---|---|---|")
    for r in results:
        m, s = r.moving, r.rest
        rss = f"{m.daemon_rss_mib:.0f} / {m.worker_rss_mib:.0f} / {m.fake_rss_mib:.0f}"
        if r.host_rss_mib is not None:
            rss += f" / host {r.host_rss_mib:.0f}"
        print(f"| {r.n} | {m.daemon_cpu_s:.1%} / {m.worker_cpu_s:.1%} / {m.fake_cpu_s:.1%} "
              f"= **{m.cpu_s:.1%}** | {s.daemon_cpu_s:.1%} / {s.worker_cpu_s:.1%} / "
              f"{s.fake_cpu_s:.1%} = **{s.cpu_s:.1%}** | {rss} "
              f"| {m.daemon_pss_mib:.0f} / {m.worker_pss_mib:.0f} / {m.fake_pss_mib:.1f} "
              f"= **{m.pss_mib:.0f}** |")  # fmt: skip
    ns = [r.n for r in results]
    moving = slope(ns, [r.moving_total for r in results])
    rest = slope(ns, [r.rest_total for r in results])
    router = slope(ns, [r.router_moving for r in results])
    print(f"\nslope (least squares over N): moving {moving:.2%} of a core per added arm, "
          f"at rest {rest:.2%}; the router, moving, {router:.2%} per added arm")  # fmt: skip


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def unwind_on_sigterm() -> None:
    """SIGTERM unwinds like Ctrl-C, so every `finally` stops what it started."""
    signal.signal(signal.SIGTERM, _interrupt)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--arms", default="1,2,4,8,16", help="the lab sizes, in turn (default 1,2,4,8,16)"
    )
    p.add_argument("--seconds", type=float, default=30.0, help="moving window (default 30)")
    p.add_argument("--rest-seconds", type=float, default=10.0, help="rest window (default 10)")
    p.add_argument(
        "--rate", type=float, default=10.0, help="the daemons' control rate (default 10)"
    )
    p.add_argument(
        "--no-record", dest="record", action="store_false", help="fake robots without their record"
    )
    p.add_argument(
        "--workers", choices=("host", "each"), default="host",
        help="the planner workers forked by one `labvolt planner-host` for the lab (default, "
        "as `labvolt demo --arms N` runs them), or each spawned by its daemon",
    )  # fmt: skip
    p.add_argument(
        "--emulators",
        choices=EMULATORS,
        default="shared",
        help="shared: one `labvolt fake-robot --arms N` for every arm, as `labvolt demo --arms "
        "N` runs them (default); each: a fake robot process an arm, for comparison",
    )
    args = p.parse_args()
    sizes = [int(x) for x in args.arms.split(",")]
    unwind_on_sigterm()
    results = []
    with (
        tempfile.TemporaryDirectory(prefix="labvolt-fleet-") as tmp,
        lab_router(Path(tmp)) as router,
    ):
        try:
            for n in sizes:
                d = Path(tmp) / f"n{n}"
                d.mkdir()
                results.append(run_n(d, n, router, args))
                print(f"bench: {n} arm(s) done", file=sys.stderr, flush=True)
        finally:  # what was measured, even when a larger lab failed
            if results:
                print_tables(results, args)


if __name__ == "__main__":
    main()

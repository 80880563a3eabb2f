"""The daemon under load while the arm streams: does every request get an answer in time, and
does the control loop notice nothing?

Starts the fake robot (9600 baud) and the daemon as child processes, homes, then keeps the
arm moving between two goals through case 1's obstacles. Everything shares the machine's
CPUs; `--isolate-controller` gives the fake robot (which stands in for a controller with a CPU
of its own) the last CPU and the load clients the others.
Meanwhile `--clients` processes (each its own Zenoh session) send `--rate` requests a second
each for `--seconds`: one in ten a `cmd/plan` (to goals spread over the workspace), the rest
`scene` gets; every request has a 2 s timeout, sent without waiting for the previous one
(Zenoh callbacks). A separate, unloaded subscriber measures the `state` stream (arrival
jitter, sequence gaps). Reported in one table against the targets under load; RSS, file
descriptors and threads of the daemon and its planner before, at the end of and after the
load.

    .venv/bin/python bench/load.py [--clients 20] [--rate 50] [--seconds 30]
    .venv/bin/python bench/load.py --soak 600      # moves and queries for 10 min: leaks?
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path[0] = str(Path(__file__).resolve().parent.parent)  # as bench/stream.py

import argparse
import contextlib
import json
import multiprocessing
import os
import tempfile
import threading
import time
from typing import Any

import numpy as np
import zenoh

from bench.harness import (
    connect,
    cpu_s,
    family,
    home,
    open_fds,
    rss_mb,
    running,
    threads,
    wait_for,
)
from daemon.journal import read_records
from daemon.wire.client import Client
from daemon.wire.keys import make_zenoh_config, request_attachment

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "scenes" / "paper_case1.toml"
GOALS = ([54.521, 20.685, 15.028], [21.62, -27.067, 20.614])
TIMEOUT_S = 2.0


# ---------------------------------------------------------------- a load client (own process)


def load_client(endpoint: str, rate: float, seconds: float, seed: int, out: Any) -> None:
    """Send `rate` requests a second for `seconds`, each with a 2 s timeout; report latencies."""
    conf = make_zenoh_config("peer", connect=[endpoint])
    session = zenoh.open(conf)
    # one querier per key (as a program that asks often would): no per-request routing
    queriers = {
        key: session.declare_querier(f"labvolt/arm1/{key}", timeout=TIMEOUT_S)
        for key in ("scene", "cmd/plan")
    }
    rng = np.random.default_rng(seed)
    lock = threading.Lock()
    done: dict[int, tuple[str, float]] = {}  # request -> (outcome, latency)
    sent: dict[int, tuple[str, float]] = {}
    try:
        # independent clients: each its own phase, not 20 requests at the same instant
        t0 = time.monotonic() + float(rng.uniform(0.0, 1.0 / rate))
        time.sleep(max(0.0, t0 - time.monotonic()))
        k = 0
        while (now := time.monotonic()) - t0 < seconds:
            key = "cmd/plan" if k % 10 == 0 else "scene"
            body = "{}"
            if key == "cmd/plan":
                goal = [float(rng.uniform(25, 45)), float(rng.uniform(-25, 25)), 30.0]
                body = json.dumps({"target": {"xyz_cm": goal}})
            sent[k] = (key, now)
            _send(queriers[key], body, k, now, lock, done)
            k += 1
            time.sleep(max(0.0, t0 + k / rate - time.monotonic()))
        time.sleep(TIMEOUT_S + 0.5)  # the last ones' answers (or their timeouts)
    finally:
        session.close()  # type: ignore[no-untyped-call]
    with lock:
        rows = [(sent[i][0], *done.get(i, ("unanswered", float("nan")))) for i in sent]
    t = os.times()
    out.send((rows, t.user + t.system))


def _send(
    querier: zenoh.Querier,
    body: str,
    k: int,
    t_sent: float,
    lock: threading.Lock,
    done: dict[int, tuple[str, float]],
) -> None:
    def on_reply(reply: zenoh.Reply) -> None:
        dt = time.monotonic() - t_sent
        if reply.ok is None:
            outcome = "error"
        else:
            data = json.loads(reply.ok.payload.to_bytes())
            outcome = "ok" if data.get("ok") else data["error"]["code"]
        with lock:
            done.setdefault(k, (outcome, dt))

    querier.get(
        zenoh.handlers.Callback(on_reply),
        payload=body,
        attachment=request_attachment(TIMEOUT_S),
    )


# ---------------------------------------------------------------- the unloaded observer


class Observer:
    """The mover's view: mode, last state and events (in this, the loaded, process)."""

    def __init__(self, client: Client) -> None:
        self.lock = threading.Lock()
        self.mode: str | None = None
        self.last: dict[str, Any] = {}
        self.events: list[dict[str, Any]] = []
        client.subscribe_json("state", self._state)
        client.subscribe_json("events", self._event)

    def _state(self, s: dict[str, Any]) -> None:
        with self.lock:
            self.mode, self.last = s["mode"], s

    def _event(self, e: dict[str, Any]) -> None:
        with self.lock:
            self.events.append(e)


def unloaded_subscriber(endpoint: str, seconds: float, nice: int, out: Any) -> None:
    """Its own process, doing nothing else: when each `state` arrives, and its seq."""
    os.setpriority(os.PRIO_PROCESS, 0, nice)  # before Zenoh's threads exist: they inherit it
    client = Client(connect=[endpoint])
    arrivals: list[tuple[float, int, float]] = []
    client.subscribe_json(
        "state", lambda s: arrivals.append((time.monotonic(), int(s["seq"]), float(s["stamp"])))
    )
    out.send("ready")
    # a control: how late this process's own 10 ms timer wakes (its scheduling, not the
    # daemon's), measured on the same machine at the same time
    wakes: list[float] = []
    end = time.monotonic() + seconds
    while (t := time.monotonic()) < end:
        time.sleep(0.01)
        wakes.append(time.monotonic() - t - 0.01)
    client.close()
    out.send((list(arrivals), wakes))


def mover(client: Client, obs: Observer, stop: threading.Event, log: list[dict[str, Any]]) -> None:
    """Keep the arm moving between the goals until `stop`; log every move's outcome."""
    k = 0
    while not stop.is_set():
        goal = GOALS[k % 2]
        reply = client.request_json("cmd/move", {"target": {"xyz_cm": goal}}, timeout=20)
        entry: dict[str, Any] = {"goal": goal, "reply": reply}
        log.append(entry)
        if not reply.get("ok"):
            time.sleep(0.5)
            continue
        mid = reply["motion_id"]

        def ended(mid: str = mid) -> dict[str, Any] | None:
            with obs.lock:
                for e in obs.events:
                    ends = e["kind"] in ("motion_done", "motion_aborted")
                    if ends and e["details"].get("motion_id") == mid:
                        return e
            return None

        end = wait_for(ended, 60, "motion end")
        if end["kind"] == "motion_done":
            wait_for(lambda: obs.mode == "idle", 5, "idle")
        entry["end"] = end["kind"]
        entry["tcp"] = obs.last.get("tcp_cm")
        k += 1


def footprint(pid: int) -> dict[str, float]:
    fam = family(pid)
    return {
        "rss_mb": sum(rss_mb(p) for p in fam),
        "daemon_rss_mb": rss_mb(pid),
        "fds": open_fds(pid),
        "threads": threads(pid),
    }


def measure(
    clients: int,
    rate: float,
    seconds: float,
    soak: float | None,
    subscriber_nice: int = 0,
    keep: bool = False,
    isolate_controller: bool = False,
) -> None:
    with contextlib.ExitStack() as stack:
        if keep:
            tmp = tempfile.mkdtemp(prefix="labvolt-load-")
            print(f"the run's files (daemon log, journal, fake robot's record) stay in {tmp}")
        else:
            tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="labvolt-load-"))
        cpus = sorted(os.sched_getaffinity(0))
        controller_cpu = {cpus[-1]} if isolate_controller and len(cpus) >= 2 else None
        with running(Path(tmp), SCENE, fake_cpus=controller_cpu) as run:
            client = connect(run.endpoint)
            try:
                obs = Observer(client)
                home(client, lambda: obs.mode)
                if soak is not None:
                    _soak(run.daemon.pid, run.endpoint, client, obs, soak)
                else:
                    load_cpus = None if controller_cpu is None else set(cpus[:-1])
                    _load(run.daemon.pid, run.endpoint, client, obs, clients, rate, seconds,
                          subscriber_nice, load_cpus)  # fmt: skip
            finally:
                client.close()
            run.daemon.terminate()
            run.daemon.wait(15)
        stopped = next(r for r in read_records(run.journal) if r["kind"] == "daemon_stopped")
        loop = stopped["loop"]
        late = " / ".join(f"{loop[k]:.2f}" for k in ("jitter_p50_ms", "jitter_p99_ms",
                                                       "jitter_max_ms"))  # fmt: skip
        over = f"overruns {loop['overruns']} of {loop['ticks']}"
        print(f"control loop (its own stats, last 600 ticks): rate {loop['rate_hz']:.3f} Hz, "
              f"lateness p50/p99/max {late} ms, {over}")  # fmt: skip
        j = stopped["journal"]
        print(f"journal: {j['written']} records written, {j['dropped']} dropped, lag "
              f"p99 {j['lag_p99_s'] * 1e3:.1f} ms, max {j['lag_max_s'] * 1e3:.1f} ms; busy "
              f"at the door: {stopped['refused_busy']}; planner: {stopped['planner']}")  # fmt: skip


def _load(
    pid: int,
    endpoint: str,
    client: Client,
    obs: Observer,
    n: int,
    rate: float,
    seconds: float,
    subscriber_nice: int,
    load_cpus: set[int] | None,
) -> None:
    stop = threading.Event()
    moves: list[dict[str, Any]] = []
    th = threading.Thread(target=mover, args=(client, obs, stop, moves), daemon=True)
    th.start()
    time.sleep(3.0)  # the arm is streaming; the daemon warm
    print(f"load average before the load: {Path('/proc/loadavg').read_text().split()[:3]}")
    before = footprint(pid)
    cpu0 = cpu_s(pid)
    ctx = multiprocessing.get_context("spawn")
    watch_pipe, watch_child = ctx.Pipe(duplex=False)
    watcher = ctx.Process(
        target=unloaded_subscriber, args=(endpoint, seconds + 2.0, subscriber_nice, watch_child)
    )
    watcher.start()
    watch_pipe.recv()  # subscribed
    pipes, procs = [], []
    for i in range(n):
        parent, child = ctx.Pipe(duplex=False)
        p = ctx.Process(target=load_client, args=(endpoint, rate, seconds, i, child))
        p.start()
        if load_cpus is not None and p.pid is not None:
            os.sched_setaffinity(p.pid, load_cpus)
        pipes.append(parent)
        procs.append(p)
    t0 = time.monotonic()
    rows: list[tuple[str, str, float]] = []
    client_cpu = 0.0
    for parent in pipes:
        got, cpu = parent.recv()
        rows += got
        client_cpu += cpu
    t1 = t0 + seconds
    for p in procs:
        p.join(10)
    during = footprint(pid)
    cpu1 = cpu_s(pid)
    got, wakes = watch_pipe.recv()
    arrivals = [a for a in got if t0 + 1.0 <= a[0] <= t1]
    watcher.join(10)
    stop.set()
    th.join(90)
    time.sleep(5.0)
    after = footprint(pid)
    _report(n, rate, seconds, rows, arrivals, moves, obs, before, during, after,
            (cpu1 - cpu0) / (time.monotonic() - t0), client_cpu / seconds, wakes)  # fmt: skip


def _report(
    n: int,
    rate: float,
    seconds: float,
    rows: list[tuple[str, str, float]],
    arrivals: list[tuple[float, int, float]],
    moves: list[dict[str, Any]],
    obs: Observer,
    before: dict[str, float],
    during: dict[str, float],
    after: dict[str, float],
    cpu: float,
    client_cpu: float,
    wakes: list[float],
) -> None:
    lat = np.array([dt for _, _, dt in rows])
    answered = np.isfinite(lat)
    in_time = int(np.sum(answered & (lat <= TIMEOUT_S)))
    outcomes: dict[str, dict[str, int]] = {}
    for key, outcome, _ in rows:
        outcomes.setdefault(key, {}).setdefault(outcome, 0)
        outcomes[key][outcome] += 1
    t = np.array([a[0] for a in arrivals])
    seq = np.array([a[1] for a in arrivals])
    gaps = int(np.sum(np.diff(seq) != 1)) if seq.size > 1 else 0
    jitter = np.abs(np.diff(t) - 0.1) * 1e3 if t.size > 1 else np.zeros(1)
    stamps = np.array([a[2] for a in arrivals])
    tick_jitter = np.abs(np.diff(stamps) - 0.1) * 1e3 if stamps.size > 1 else np.zeros(1)
    latency = (t - t[0]) - (stamps - stamps[0])  # arrival minus stamp, up to a constant
    latency = (latency - latency.min()) * 1e3 if latency.size else np.zeros(1)
    faults = [e for e in obs.events if e["kind"] == "fault"]
    refused = [m["reply"]["error"] for m in moves if not m["reply"].get("ok")]
    done = [m for m in moves if m.get("end") == "motion_done"]
    at_goal = [
        m for m in done if m["tcp"] and np.linalg.norm(np.subtract(m["tcp"], m["goal"])) < 0.05
    ]
    growth = after["rss_mb"] / before["rss_mb"] - 1

    def row(name: str, value: str, target: str, ok: bool | None) -> None:
        met = "-" if ok is None else ("yes" if ok else "NO")
        print(f"| {name:<44} | {value:>26} | {target:<20} | {met:<4} |")

    print(f"\nbench/load.py: {n} client processes x {rate:g} requests/s for {seconds:g} s "
          f"(cmd/plan 1 in 10, the rest scene gets; {TIMEOUT_S:g} s timeouts) while the arm "
          f"streams moves between the paper goals\n")  # fmt: skip
    print(f"| {'measure':<44} | {'value':>26} | {'target':<20} | {'met':<4} |")
    print(f"|{'-' * 46}|{'-' * 28}|{'-' * 22}|{'-' * 6}|")
    row("requests answered within 2 s", f"{in_time} of {len(rows)}", "all",
        in_time == len(rows))  # fmt: skip
    for key in sorted(outcomes):
        parts = ", ".join(f"{k} {v}" for k, v in sorted(outcomes[key].items()))
        row(f"  {key} outcomes", parts, "-", None)
    if answered.any():
        row("  answer latency p50 / p99 / max",
            f"{np.median(lat[answered]) * 1e3:.1f} / {np.percentile(lat[answered], 99) * 1e3:.0f}"
            f" / {lat[answered].max() * 1e3:.0f} ms", "-", None)  # fmt: skip
    row("state: sequence gaps (unloaded subscriber)", f"{gaps} in {seq.size} messages", "0",
        gaps == 0)  # fmt: skip
    row("state arrival jitter p50 / p99 / max",
        f"{np.median(jitter):.2f} / {np.percentile(jitter, 99):.2f} / {jitter.max():.1f} ms",
        "p99 <= 5 ms", float(np.percentile(jitter, 99)) <= 5.0)  # fmt: skip
    row("  of it: the daemon's ticks (state stamps)",
        f"{np.median(tick_jitter):.2f} / {np.percentile(tick_jitter, 99):.2f} / "
        f"{tick_jitter.max():.1f} ms", "-", None)  # fmt: skip
    row("  state delivery (arrival - stamp, above min)",
        f"{np.median(latency):.2f} / {np.percentile(latency, 99):.2f} / {latency.max():.1f} ms",
        "-", None)  # fmt: skip
    w = np.array(wakes) * 1e3
    row("  the subscriber's own 10 ms timer: lateness",
        f"{np.median(w):.2f} / {np.percentile(w, 99):.2f} / {w.max():.1f} ms", "-",
        None)  # fmt: skip
    row("faults", str(len(faults)), "0", not faults)
    row("moves done at their goal (0.5 mm)", f"{len(at_goal)} of {len(moves)}", "all",
        len(at_goal) == len(moves) and bool(moves))  # fmt: skip
    row("RSS daemon + planner: before / end / after",
        f"{before['rss_mb']:.0f} / {during['rss_mb']:.0f} / {after['rss_mb']:.0f} MB",
        "after within 10 %", abs(growth) <= 0.10)  # fmt: skip
    row("daemon fds / threads: before / after",
        f"{before['fds']:.0f}/{before['threads']:.0f} -> {after['fds']:.0f}/{after['threads']:.0f}",
        "-", None)  # fmt: skip
    row("CPU (of one core): daemon + planner / clients", f"{cpu:.0%} / {client_cpu:.0%}", "-",
        None)  # fmt: skip
    if faults:
        print("faults:", faults)
    for r in refused:
        print(f"move refused: {r['code']}: {r['message']}")


def _soak(pid: int, endpoint: str, client: Client, obs: Observer, seconds: float) -> None:
    """Moves back and forth, and a plan, a scene get and a jog between them, for `seconds`;
    RSS, fds and threads sampled each minute."""
    stop = threading.Event()
    moves: list[dict[str, Any]] = []
    th = threading.Thread(target=mover, args=(client, obs, stop, moves), daemon=True)
    th.start()
    t0 = time.monotonic()
    samples = [(0.0, footprint(pid))]
    queries = 0
    while (elapsed := time.monotonic() - t0) < seconds:
        client.request_json("cmd/plan", {"target": {"xyz_cm": GOALS[queries % 2]}}, timeout=5)
        client.request_json("scene", timeout=5)
        queries += 2
        if elapsed - samples[-1][0] >= 60:
            samples.append((elapsed, footprint(pid)))
        time.sleep(0.2)
    stop.set()
    th.join(90)
    time.sleep(3.0)
    samples.append((time.monotonic() - t0, footprint(pid)))
    faults = [e for e in obs.events if e["kind"] == "fault"]
    done = sum(m.get("end") == "motion_done" for m in moves)
    for m in moves:  # what became of the others: said, not left to guess
        if m.get("end") != "motion_done":
            why = m.get("end") or m["reply"].get("error") or m["reply"]
            print(f"move to {m['goal']} not done: {why}")
    print(f"\nbench/load.py --soak {seconds:g}: {done} moves done of {len(moves)}, {queries} "
          f"queries, {len(faults)} faults\n")  # fmt: skip
    print("| minute | RSS daemon + planner (MB) | daemon RSS (MB) | fds | threads |")
    print("|---:|---:|---:|---:|---:|")
    for t, f in samples:
        print(f"| {t / 60:.1f} | {f['rss_mb']:.1f} | {f['daemon_rss_mb']:.1f} | {f['fds']:.0f} | "
              f"{f['threads']:.0f} |")  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--clients", type=int, default=20, help="load processes (default 20)")
    p.add_argument("--rate", type=float, default=50.0, help="requests/s per client (default 50)")
    p.add_argument("--seconds", type=float, default=30.0, help="load duration (default 30)")
    p.add_argument("--soak", type=float, default=None, help="soak for this many seconds instead")
    p.add_argument(
        "--subscriber-nice", type=int, default=0,
        help="niceness of the unloaded subscriber (default 0; below 0 needs CAP_SYS_NICE)",
    )  # fmt: skip
    p.add_argument("--keep", action="store_true", help="keep the run's logs, journal, record")
    p.add_argument(
        "--isolate-controller", action="store_true",
        help="give the fake robot a CPU of its own (see above)",
    )  # fmt: skip
    args = p.parse_args()
    measure(args.clients, args.rate, args.seconds, args.soak, args.subscriber_nice, args.keep,
            args.isolate_controller)  # fmt: skip


if __name__ == "__main__":
    main()

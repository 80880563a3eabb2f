"""The planner's worker killed at every stage under the real daemon: is every request still
answered within its deadline, and does the planner come back?

Starts the fake robot (9600 baud) and the daemon as child processes (bench/harness.py),
homes, then kills the daemon's planner worker (SIGKILL, found in /proc as the daemon's
child that multiprocessing spawned):

- idle:       a worker at rest, then a `cmd/plan` at once;
- mid-plan:   while it plans a slow `cmd/plan` (the paper preset);
- respawn:    a worker at rest, and the next one the moment it appears, while it starts;
- repeated:   for `--seconds`, two clients asking (`cmd/plan` every ~0.25 s, `cmd/move`
              between two goals every ~1 s) while the worker is killed every 0.3-2 s,
              whatever it is doing, one time in three its successor too as it starts.

Every request has a `--timeout` deadline (its Zenoh timeout and the daemon's). After each
stage a `cmd/plan` is asked every 0.5 s until one is planned (those count in the stage too).
One row a stage: kills, requests, how they were answered, the slowest reply against the
deadline, how long after the stage a plan was planned again, and how often the planner went
down (a `planner` fault); then the daemon's journal and its exit status on SIGTERM. The
stages run one after the other on one daemon with its shipped settings, so failures of one
stage still count in the restart window of the next.

    .venv/bin/python bench/planner_kills.py [--seconds 30] [--rounds 3] [--timeout 3]
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path[0] = str(Path(__file__).resolve().parent.parent)  # as bench/stream.py

import argparse
import random
import signal
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from bench.harness import Killer, connect, home, kill, planner_workers, running, wait_for
from daemon.journal import read_records
from daemon.wire.client import Client, NoDaemon

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "scenes" / "paper_case1.toml"
PLAN = {"target": {"xyz_cm": [35.0, 20.0, 35.0]}}
SLOW_PLAN = {"target": {"xyz_cm": [35.0, 20.0, 35.0]}, "options": {"preset": "paper"}}
MOVES = ({"target": {"xyz_cm": [30.0, -25.0, 35.0]}}, {"target": {"xyz_cm": [35.0, 20.0, 35.0]}})


@dataclass
class Stage:
    name: str
    kills: int = 0
    outcomes: Counter[str] = field(default_factory=Counter)
    slowest_s: float = 0.0
    recovered_s: float = 0.0  # the longest wait for a plan after a kill
    downs: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def ask(self, client: Client, key: str, body: Any, timeout: float) -> str:
        t0 = time.monotonic()
        try:
            outcome = _outcome(client.request_json(key, body, timeout))
        except NoDaemon:
            outcome = "unanswered"
        took = time.monotonic() - t0
        with self.lock:
            self.outcomes[outcome] += 1
            if outcome != "unanswered":
                self.slowest_s = max(self.slowest_s, took)
        return outcome


def _outcome(reply: dict[str, Any]) -> str:
    """ok, or the refusal's code; a `fault` told apart by what it says of the planner."""
    if reply["ok"]:
        return "ok"
    code, message = str(reply["error"]["code"]), str(reply["error"]["message"])
    if code == "fault":
        for words, name in (("died during", "died"), ("restarting", "restarting"),
                            ("is down", "down")):  # fmt: skip
            if words in message:
                return name
    return code


class Bench:
    def __init__(self, client: Client, daemon_pid: int, timeout: float) -> None:
        self.client, self.daemon_pid, self.timeout = client, daemon_pid, timeout
        self.downs = 0  # `fault` events with code `planner`, so far

        def on_event(e: dict[str, Any]) -> None:
            if e["kind"] == "fault" and e.get("details", {}).get("code") == "planner":
                self.downs += 1

        client.subscribe_json("events", on_event)

    def run(self, stage: Stage, fn: Any, *args: Any) -> Stage:
        downs = self.downs
        fn(stage, *args)
        self.recover(stage)
        stage.downs = self.downs - downs
        return stage

    def worker(self, wait_s: float = 60.0) -> int:
        """A live worker's pid, once there is one."""
        pids: set[int] = wait_for(lambda: planner_workers(self.daemon_pid), wait_s, "a worker")
        return max(pids)

    def recover(self, stage: Stage) -> None:
        """Until a plan is planned again (asked as any client would, counted in the stage);
        the stage keeps its longest such wait."""
        t0 = time.monotonic()
        while stage.ask(self.client, "cmd/plan", PLAN, self.timeout) != "ok":
            if time.monotonic() - t0 > 120:
                return
            time.sleep(0.5)
        stage.recovered_s = max(stage.recovered_s, time.monotonic() - t0)

    def idle(self, stage: Stage, rounds: int) -> None:
        for _ in range(rounds):
            kill(self.worker())
            stage.kills += 1
            stage.ask(self.client, "cmd/plan", PLAN, self.timeout)
            self.recover(stage)

    def mid_plan(self, stage: Stage, rounds: int) -> None:
        for _ in range(rounds):
            pid = self.worker()
            asker = threading.Thread(
                target=stage.ask, args=(self.client, "cmd/plan", SLOW_PLAN, self.timeout)
            )
            asker.start()
            time.sleep(0.5)  # the swarm is searching
            kill(pid)
            stage.kills += 1
            asker.join()
            self.recover(stage)

    def respawn(self, stage: Stage, rounds: int) -> None:
        for _ in range(rounds):
            pid = self.worker()
            killer = Killer(self.daemon_pid, {pid}, limit=1)
            kill(pid)
            stage.ask(self.client, "cmd/plan", PLAN, self.timeout)
            wait_for(lambda k=killer: k.killed, 60, "the next worker, to kill it as it starts")
            killer.stop()
            stage.kills += 2
            self.recover(stage)

    def repeated(self, stage: Stage, seconds: float, endpoint: str, seed: int) -> None:
        rng = random.Random(seed)
        end = time.monotonic() + seconds

        def planner_client() -> None:
            with Client(connect=[endpoint]) as c:
                while time.monotonic() < end:
                    stage.ask(c, "cmd/plan", PLAN, self.timeout)
                    time.sleep(0.25)

        def mover() -> None:
            with Client(connect=[endpoint]) as c:
                k = 0
                while time.monotonic() < end:
                    stage.ask(c, "cmd/move", MOVES[k % 2], self.timeout)
                    k += 1
                    time.sleep(1.0)

        clients = [threading.Thread(target=planner_client), threading.Thread(target=mover)]
        for t in clients:
            t.start()
        killers: list[Killer] = []
        while time.monotonic() < end:
            time.sleep(rng.uniform(0.3, 2.0))
            pids = planner_workers(self.daemon_pid)
            if not pids:
                continue
            if rng.random() < 1 / 3:
                killers.append(Killer(self.daemon_pid, pids, limit=1))
            for pid in pids:
                kill(pid)
                stage.kills += 1
        for t in clients:
            t.join()
        for k in killers:
            k.stop()
            stage.kills += len(k.killed)


def table(stages: list[Stage], timeout: float) -> None:
    codes = ("ok", "died", "restarting", "down", "busy", "unanswered")
    cols = ["stage", "kills", "requests", *codes, "other", "slowest reply s",
            "planned again after s", "downs"]  # fmt: skip
    print(f"\nbench/planner_kills.py: every request's deadline {timeout:g} s")
    print("(died: refused fault, the worker died during its plan; restarting: no worker before")
    print("its deadline; down: refused at once, the planner down; downs: `planner` faults)\n")
    rows = []
    for s in stages:
        n = sum(s.outcomes.values())
        other = n - sum(s.outcomes[c] for c in codes)
        cells = [s.name, s.kills, n, *(s.outcomes[c] for c in codes), other,
                 f"{s.slowest_s:.2f}", f"{s.recovered_s:.1f}", s.downs]  # fmt: skip
        rows.append([str(v) for v in cells])
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    print("| " + " | ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for r in rows:
        print("| " + " | ".join(v.rjust(w) for v, w in zip(r, widths, strict=True)) + " |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=30.0, help="the repeated stage's length")
    p.add_argument("--rounds", type=int, default=3, help="kills in each of the other stages")
    p.add_argument("--timeout", type=float, default=3.0, help="every request's deadline (s)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a daemon setting, e.g. PLANNER__MAX_RESTARTS=2")  # fmt: skip
    args = p.parse_args()
    env = {f"LABVOLT_{k}": v for k, v in (kv.split("=", 1) for kv in args.set)}
    with (
        tempfile.TemporaryDirectory(prefix="labvolt-bench-") as tmp,
        running(Path(tmp), SCENE, env=env) as run,
    ):
        client = connect(run.endpoint)
        try:
            modes: list[str] = []
            client.subscribe_json("state", lambda s: modes.append(s["mode"]))
            home(client, lambda: modes[-1] if modes else None)
            b = Bench(client, run.daemon.pid, args.timeout)
            stages = [
                b.run(Stage("idle"), b.idle, args.rounds),
                b.run(Stage("mid-plan"), b.mid_plan, args.rounds),
                b.run(Stage("respawn"), b.respawn, args.rounds),
                b.run(Stage(f"repeated {args.seconds:g} s"), b.repeated, args.seconds,
                      run.endpoint, args.seed),
            ]  # fmt: skip
        finally:
            client.close()
        run.daemon.send_signal(signal.SIGTERM)
        code = run.daemon.wait(30)
        records = list(read_records(run.journal))
    table(stages, args.timeout)
    downs = sum(1 for r in records if r.get("kind") == "fault" and r.get("fault") == "planner")
    ups = sum(1 for r in records if r.get("kind") == "planner_up")
    stopped = [r for r in records if r.get("kind") == "daemon_stopped"]
    planner = stopped[-1].get("planner") if stopped else None
    print(f"\njournal: {downs} planner faults (down), {ups} planner_up; at stop: {planner}")
    print(f"daemon exit status on SIGTERM: {code}")
    unanswered = sum(s.outcomes["unanswered"] for s in stages)
    late = [s.name for s in stages if s.slowest_s >= args.timeout]
    if unanswered or late or code != 0:
        raise SystemExit(f"FAILED: {unanswered} unanswered, late in {late}, exit {code}")


if __name__ == "__main__":
    main()

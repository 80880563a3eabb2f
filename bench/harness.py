"""What the daemon benchmarks share: the fake robot and the daemon as child processes (as a
user starts them), and the /proc readings they report.

    with running(tmp, scene, rate=10) as run:   # run.endpoint, run.daemon, run.record, ...
        ...
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cli.lab import free_port
from cli.launch import daemon_argv, fake_robot_argv, stop_process
from daemon.wire.client import Client

REPO = Path(__file__).resolve().parents[1]
BAUD = 9600
TICK = os.sysconf("SC_CLK_TCK")


def wait_for(pred: Any, timeout: float, what: str) -> Any:
    end = time.monotonic() + timeout
    while not (v := pred()):
        if time.monotonic() > end:
            raise SystemExit(f"bench: timed out waiting for {what}")
        time.sleep(0.02)
    return v


def records(path: Path) -> list[dict[str, Any]]:
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def family(pid: int) -> list[int]:
    """The process and its descendants (the daemon and its planner worker)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        with contextlib.suppress(OSError):
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
    return out


def planner_workers(daemon_pid: int) -> set[int]:
    """The daemon's planner workers: its children that multiprocessing spawned (not its
    resource tracker, the other child a spawning process has)."""
    out = set()
    with contextlib.suppress(OSError):
        for task in Path(f"/proc/{daemon_pid}/task").iterdir():
            for pid in (task / "children").read_text().split():
                with contextlib.suppress(OSError):
                    if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes():
                        out.add(int(pid))
    return out


def kill(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGKILL)


class Killer:
    """Kills every new planner worker of the daemon as soon as it appears (polling /proc every
    few ms: long before the child has imported the planner), until `stop()` or `limit` kills."""

    def __init__(self, daemon_pid: int, known: set[int], limit: int | None = None) -> None:
        self.daemon_pid, self.known, self.limit = daemon_pid, set(known), limit
        self.killed: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for pid in planner_workers(self.daemon_pid) - self.known:
                self.known.add(pid)
                kill(pid)
                self.killed.append(pid)
                if self.limit is not None and len(self.killed) >= self.limit:
                    return
            time.sleep(0.002)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)


def own_cpu_s(pid: int) -> float:
    """CPU seconds (user + system) of the process alone; 0 once it is gone."""
    with contextlib.suppress(OSError):
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / TICK
    return 0.0


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system) of the process and its descendants alive now."""
    return sum(own_cpu_s(p) for p in family(pid))


def _proc_mib(path: str, field: str) -> float:
    """A field of /proc/<pid>/status or smaps_rollup in MiB; 0 for a process gone meanwhile
    (a planner worker restarted between listing and reading)."""
    with contextlib.suppress(OSError):
        for line in Path(path).read_text().splitlines():
            if line.startswith(field):
                return int(line.split()[1]) / 1024
    return 0.0


def rss_mb(pid: int) -> float:
    return _proc_mib(f"/proc/{pid}/status", "VmRSS:")


def pss_mb(pid: int) -> float:
    """Proportional set size: each shared page counted once across the processes that map
    it (daemons and planner workers share the interpreter's and the libraries' pages)."""
    return _proc_mib(f"/proc/{pid}/smaps_rollup", "Pss:")


def open_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def threads(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/task"))


def connect(endpoint: str) -> Client:
    client = Client(connect=[endpoint])
    if not client.wait_alive(15):
        client.close()
        raise SystemExit("bench: the daemon never came up")
    return client


def home(client: Client, mode: Callable[[], str | None]) -> None:
    """Home the arm once the daemon has connected to the controller; back when idle."""
    wait_for(lambda: mode() == "unhomed", 15, "unhomed")
    if not client.request_json("cmd/home")["ok"]:
        raise SystemExit("bench: cmd/home refused")
    wait_for(lambda: mode() == "idle", 15, "homed")


@dataclass
class Running:
    endpoint: str
    daemon: subprocess.Popen[bytes]
    fake: subprocess.Popen[bytes]
    link: Path
    control: Path
    record: Path
    journal: Path


@contextlib.contextmanager
def running(
    tmp: Path,
    scene: Path,
    rate: float = 10.0,
    env: dict[str, str] | None = None,
    fake_cpus: set[int] | None = None,
) -> Iterator[Running]:
    """The fake robot at 9600 baud and a daemon on it, stopped (and waited for) on exit.

    `fake_cpus`: the CPUs the fake robot may use (the real controller has its own)."""
    link, control, record = tmp / "lv5250", tmp / "ctl.sock", tmp / "record.jsonl"
    journal = tmp / "journal.jsonl"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        fake = subprocess.Popen(
            fake_robot_argv(
                link,
                baud=BAUD,
                scene=scene,
                record=record,
                control=control,
                settings={"hardhome_duration_s": 0.5},
            )
        )
        procs.append(fake)
        if fake_cpus is not None:
            os.sched_setaffinity(fake.pid, fake_cpus)
        wait_for(lambda: link.exists() and control.exists(), 10, "the fake robot")
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        daemon = subprocess.Popen(
            daemon_argv(
                port=link,
                listen=endpoint,
                journal=journal,
                rate_hz=rate,
                log_file=tmp / "daemon.log",
                scene=scene,
            ),
            # its own state folder: the robot lock of a daemon the user runs is not ours
            env={**os.environ, "XDG_STATE_HOME": str(tmp / "state"), **(env or {})},
        )
        procs.append(daemon)
        yield Running(endpoint, daemon, fake, link, control, record, journal)
    finally:
        for p in reversed(procs):
            stop_process(p, 15)

"""Shared fixtures: free ports, a fake robot on a real pty, a daemon, a Zenoh client.

Every process a test needs is started here and stopped (and waited for) here.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing.process
import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

import tests.profiles  # noqa: F401  (hypothesis's profile, loaded before any test module)
from cli.lab import free_port as free_port  # the tests import it from here
from cli.launch import FakeSetting, daemon_argv, fake_robot_argv, stop_process
from daemon.journal import read_records
from daemon.wire.client import Client
from daemon.wire.events import MotionAbortedEvent, MotionDoneEvent, parse_event
from fake_robot.control import fake_control

REPO = Path(__file__).resolve().parents[1]
# How long a test waits for a process it started to come up (a daemon's Zenoh token, its
# first state, a fake robot's pty, a router's listener): a set-up wait, not a claim. Loaded
# by neighbours, this 2-core machine took over 15 s to start a daemon (it imports the
# planner, and starts the planner's worker process, before it declares itself alive).
STARTUP_S = 60.0
# a daemon whose plans move quicker than the defaults, for tests that are about what moves
# and in which order, not about the time law (the fake robot's axes still keep up)
QUICK_MOTIONS = {
    "LABVOLT_PLANNER__JOINT_SPEED_DEG_S": "45",
    "LABVOLT_PLANNER__JOINT_ACCEL_DEG_S2": "120",
    "LABVOLT_PLANNER__TOOL_SPEED_CM_S": "25",
}


def pytest_configure(config: pytest.Config) -> None:
    """The tests press Ctrl-C (SIGINT) on the commands they start, as a person at a terminal
    does. A suite started in the background of a script (`make test &`, nohup, some CI
    runners) inherits SIGINT ignored, and so would every command it starts, which then never
    hears the Ctrl-C: the suite takes it back to the default first, as a terminal gives it to
    a foreground job."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _refuse(what: str) -> Any:
    def refused(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError(
            f"{what} in a test not marked `process`: mark it (@pytest.mark.process) or keep "
            "it in memory; `make check` runs the unmarked ones"
        )

    return refused


@pytest.fixture(autouse=True)
def _in_memory_unless_marked(request: pytest.FixtureRequest) -> Iterator[None]:
    """A test not marked `process` starts no Python process (nor a multiprocessing child)
    and opens no pty and no Zenoh session: each attempt fails it, so that the mark stays
    true (`make check` selects by it). Other programs (matplotlib asks fontconfig for fonts
    once) are let through."""
    if request.node.get_closest_marker("process") is not None:
        yield
        return
    popen_init = subprocess.Popen.__init__

    def guarded_init(self: Any, args: Any, *rest: Any, **kwargs: Any) -> None:
        argv0 = Path(str(args if isinstance(args, str | os.PathLike) else args[0])).name
        if argv0.startswith("python") or argv0 == "labvolt":
            _refuse(f"starting {argv0}")()
        popen_init(self, args, *rest, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(subprocess.Popen, "__init__", guarded_init)
        mp.setattr(multiprocessing.process.BaseProcess, "start", _refuse("a child process"))
        mp.setattr(os, "openpty", _refuse("a pty"))
        mp.setattr(zenoh, "open", _refuse("a Zenoh session"))
        yield


def wait_for(predicate: Any, timeout: float, what: str, step: float = 0.02) -> Any:
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(step)


@dataclass
class Rig:
    """A fake robot process at 9600 baud and a daemon process connected to it."""

    tmp: Path
    endpoint: str
    link: Path
    control: Path
    record: Path
    journal: Path
    scene: Path
    fake: subprocess.Popen[bytes] | None = None
    daemon: subprocess.Popen[bytes] | None = None
    fake_settings: Mapping[str, FakeSetting] = field(default_factory=dict)
    config: Path | None = None  # a labvolt.toml both read: the daemon and the fake robot

    def inject(self, spec: str) -> dict[str, Any]:
        return fake_control(self.control, {"inject": spec})

    def state(self) -> dict[str, Any]:
        """The fake robot's own state, through its control socket."""
        return dict(fake_control(self.control, {"state": True})["state"])

    def records(self) -> list[dict[str, Any]]:
        out = []
        for line in self.record.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                continue
        return out

    def journal_records(self) -> list[dict[str, Any]]:
        return list(read_records(self.journal)) if self.journal.exists() else []

    def start_fake(self, record: Path | None = None) -> None:
        """Start (or, after kill_fake, power up again) the fake robot at the same link."""
        if record is not None:
            self.record = record
        self.fake = subprocess.Popen(
            fake_robot_argv(
                self.link,
                baud=9600,
                scene=self.scene,
                record=self.record,
                control=self.control,
                settings={"hardhome_duration_s": 0.5, **self.fake_settings},
            )
            + self._config_args()
        )
        wait_for(
            lambda: self.link.exists() and self.control.exists(), STARTUP_S, "the fake robot's pty"
        )

    def kill_fake(self) -> None:
        """Cut the controller's power: SIGKILL, its pty and socket vanish with it."""
        assert self.fake is not None
        self.fake.kill()
        self.fake.wait()
        for p in (self.link, self.control):
            p.unlink(missing_ok=True)

    def start_daemon(self, env: dict[str, str] | None = None) -> None:
        self.daemon = subprocess.Popen(
            daemon_argv(
                port=self.link,
                listen=self.endpoint,
                journal=self.journal,
                log_file=self.tmp / "daemon.log",
                scene=self.scene,
                config=self.config,
            ),
            env={**os.environ, "XDG_STATE_HOME": str(self.tmp / "state"), **(env or {})},
        )

    def _config_args(self) -> list[str]:
        return [] if self.config is None else ["--config", str(self.config)]

    def stop(self) -> None:
        if self.daemon is not None:
            stop_process(self.daemon, 10)
        if self.fake is not None:
            stop_process(self.fake, 10)


@contextlib.contextmanager
def make_rig(
    tmp_path: Path,
    scene: str = "paper_case1.toml",
    env: dict[str, str] | None = None,
    fake_settings: Mapping[str, FakeSetting] | None = None,
    journal: Path | None = None,
    config: str = "",
) -> Iterator[Rig]:
    """A fake robot (extra settings of the emulated arm) and a daemon (extra LABVOLT_* env),
    whose journal is `journal` (default: journal.jsonl in `tmp_path`); `config`: the text of
    a labvolt.toml both are started with (`--config`), so that the fake robot emulates the
    controller the daemon assumes."""
    r = Rig(
        tmp_path, f"tcp/127.0.0.1:{free_port()}", tmp_path / "lv5250", tmp_path / "ctl.sock",
        tmp_path / "record.jsonl", journal or tmp_path / "journal.jsonl", REPO / "scenes" / scene,
        fake_settings=fake_settings or {},
    )  # fmt: skip
    if config:
        r.config = tmp_path / "labvolt.toml"
        r.config.write_text(config, encoding="utf-8")
    try:
        r.start_fake()
        r.start_daemon(env)
        yield r
    finally:
        r.stop()


@contextlib.contextmanager
def rig_with_client(
    tmp_path: Path, alive_s: float = STARTUP_S, **rig_args: Any
) -> Iterator[tuple[Rig, Client]]:
    """make_rig(tmp_path, **rig_args) and a client of its daemon, once the daemon is alive
    (it may take `alive_s` to come up: its first planner worker starts first)."""
    with make_rig(tmp_path, **rig_args) as r:
        c = Client(connect=[r.endpoint])
        try:
            assert c.wait_alive(alive_s), "the daemon's liveliness token never appeared"
            yield r, c
        finally:
            c.close()


@pytest.fixture
def small_disk(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Path]:
    """A tmpfs of 64 KiB (or the size given as the fixture's param), unmounted after the
    test; mounting needs root: skipped otherwise."""
    where = tmp_path / "small_disk"
    where.mkdir()
    size = getattr(request, "param", "64k")
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        yield where
    finally:  # lazily if a file is still open there (a failed test), never left mounted
        if subprocess.run(["umount", str(where)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "--lazy", str(where)], check=True)


def fill(disk: Path, leave: int = 0) -> Path:
    """A filler file on `disk` that leaves about `leave` bytes free (0: not a block)."""
    st = os.statvfs(disk)
    filler = disk / "filler"
    with open(filler, "wb", buffering=0) as f:
        f.write(b"\0" * max(st.f_bavail * st.f_frsize - leave, 0))
    return filler


@pytest.fixture
def rig(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Rig]:
    with make_rig(tmp_path, getattr(request, "param", "paper_case1.toml")) as r:
        yield r


@pytest.fixture
def rig_client(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[tuple[Rig, Client]]:
    """A rig with extra daemon env / fake settings from the test's `rig_args` marker (and
    `alive_s`: how long the daemon may take to come up)."""
    marker = request.node.get_closest_marker("rig_args")
    with rig_with_client(tmp_path, **(marker.kwargs if marker else {})) as rc:
        yield rc


@pytest.fixture
def homed(rig_client: tuple[Rig, Client]) -> tuple[Rig, Client, Watch]:
    """A rig whose arm is homed, and a Watch of all it published from before the homing."""
    rig, client = rig_client
    watch = Watch(client)
    home(client, watch)
    return rig, client, watch


class Watch:
    """Everything the daemon publishes, collected from a Zenoh subscriber."""

    def __init__(self, client: Client) -> None:
        self.lock = threading.Lock()
        self.states: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        client.subscribe_json("state", self._state)
        client.subscribe_json("events", self._event)

    def _state(self, s: dict[str, Any]) -> None:
        with self.lock:
            self.states.append(s)

    def _event(self, e: dict[str, Any]) -> None:
        with self.lock:
            self.events.append(e)

    def mode(self) -> str | None:
        with self.lock:
            return self.states[-1]["mode"] if self.states else None

    def wait_mode(self, mode: str, timeout: float = 30) -> dict[str, Any]:
        wait_for(lambda: self.mode() == mode, timeout, f"mode {mode} (now {self.mode()})")
        return self.states[-1]

    def kinds(self) -> list[str]:
        with self.lock:
            return [e["kind"] for e in self.events]

    def wait_event(self, kind: str, timeout: float = 30, **details: Any) -> dict[str, Any]:
        """The first event of `kind` whose details include `details`."""

        def found() -> dict[str, Any] | None:
            with self.lock:
                for e in self.events:
                    d = e.get("details", {})
                    if e["kind"] == kind and all(d.get(k) == v for k, v in details.items()):
                        return e
            return None

        event: dict[str, Any] = wait_for(found, timeout, f"event {kind} {details or ''}")
        return event

    def motion_ended(self, motion_id: str) -> bool:
        """The daemon has said that motion `motion_id` ended (done or aborted)."""
        with self.lock:
            events = [parse_event(e) for e in self.events]
        return any(
            isinstance(e, MotionDoneEvent | MotionAbortedEvent) and e.details.motion_id == motion_id
            for e in events
        )

    def wait_done(self, reply: dict[str, Any], timeout: float = 40) -> None:
        """Wait for the end of the motion a `cmd/move` reply started, then for `idle`."""
        assert reply["ok"], reply
        self.wait_event("motion_done", timeout, motion_id=reply["motion_id"])
        self.wait_mode("idle", 5)


@pytest.fixture
def client(rig: Rig) -> Iterator[Client]:
    c = Client(connect=[rig.endpoint])
    try:
        assert c.wait_alive(STARTUP_S), "the daemon's liveliness token never appeared"
        yield c
    finally:
        c.close()


def home(client: Client, watch: Watch) -> None:
    watch.wait_mode("unhomed", STARTUP_S)
    assert client.request_json("cmd/home")["ok"]
    watch.wait_mode("idle", 15)


def runs(rig: Rig) -> list[tuple[float, list[int]]]:
    out = []
    for r in rig.records():
        rx = r.get("rx", "")
        if rx.upper().startswith("RUN"):
            f = rx.split()
            out.append((r["t"], [int(v) for v in f[3:9]]))
    return out

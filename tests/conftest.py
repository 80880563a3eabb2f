"""Shared fixtures: free ports, a fake robot on a real pty, a daemon, a Zenoh client.

Every process a test needs is started here and stopped (and waited for) here.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from daemon.client import Client
from daemon.supervise_fake import fake_control, stop_process

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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


@pytest.fixture
def rig(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Rig]:
    scene = REPO / "scenes" / getattr(request, "param", "paper_case1.toml")
    link, control = tmp_path / "lv5250", tmp_path / "ctl.sock"
    record, journal = tmp_path / "record.jsonl", tmp_path / "journal.jsonl"
    fake = subprocess.Popen(
        [sys.executable, "-m", "daemon.cli", "fake-robot", "--link", str(link), "--baud", "9600",
         "--scene", str(scene), "--record", str(record), "--control", str(control),
         "--set", "hardhome_duration_s=0.5"],
    )  # fmt: skip
    daemon = None
    try:
        wait_for(lambda: link.exists() and control.exists(), 10, "the fake robot's pty")
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        daemon = subprocess.Popen(
            [sys.executable, "-m", "daemon.cli", "daemon", "--port", str(link),
             "--listen", endpoint, "--journal", str(journal),
             "--log-file", str(tmp_path / "daemon.log"), "--scene", str(scene)],
        )  # fmt: skip
        yield Rig(tmp_path, endpoint, link, control, record, journal)
    finally:
        if daemon is not None:
            stop_process(daemon, 10)
        stop_process(fake, 10)


class Watch:
    """Everything the daemon publishes, collected from a Zenoh subscriber."""

    def __init__(self, client: Client) -> None:
        self.lock = threading.Lock()
        self.states: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        client.subscribe("state", self._state)
        client.subscribe("events", self._event)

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


@pytest.fixture
def client(rig: Rig) -> Iterator[Client]:
    c = Client(connect=[rig.endpoint])
    try:
        assert c.wait_alive(15), "the daemon's liveliness token never appeared"
        yield c
    finally:
        c.close()


def home(client: Client, watch: Watch) -> None:
    watch.wait_mode("unhomed", 15)
    assert client.request("cmd/home")["ok"]
    watch.wait_mode("idle", 15)


def runs(rig: Rig) -> list[tuple[float, list[int]]]:
    out = []
    for r in rig.records():
        rx = r.get("rx", "")
        if rx.upper().startswith("RUN"):
            f = rx.split()
            out.append((r["t"], [int(v) for v in f[3:9]]))
    return out

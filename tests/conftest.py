"""Shared fixtures: free ports, a fake robot on a real pty, a daemon, a Zenoh client.

Every process a test needs is started here and stopped (and waited for) here.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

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


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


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
        with socket.socket(socket.AF_UNIX) as s:
            s.connect(str(self.control))
            s.sendall(json.dumps({"inject": spec}).encode() + b"\n")
            data = b""
            while not data.endswith(b"\n"):
                chunk = s.recv(4096)
                if not chunk:
                    break
                data += chunk
        return dict(json.loads(data))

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
            _stop(daemon)
        _stop(fake)

"""`labvolt daemon --fake`: the fake robot as a child process on its own pty."""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drivers.labvolt5250.assumptions import ControllerAssumptions


class FakeStartError(RuntimeError):
    pass


def stop_process(proc: subprocess.Popen[bytes], timeout: float = 5.0) -> None:
    """SIGTERM, then SIGKILL if it is still there after `timeout`; always reaped."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def fake_control(path: Path, request: dict[str, Any]) -> dict[str, Any]:
    """One request on the fake robot's control socket (`{"inject": SPEC}`, `{"state": true}`)."""
    with socket.socket(socket.AF_UNIX) as s:
        s.connect(str(path))
        s.sendall(json.dumps(request).encode() + b"\n")
        data = b""
        while not data.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    return dict(json.loads(data))


@dataclass
class FakeChild:
    proc: subprocess.Popen[bytes]
    link: Path
    tmpdir: Path

    @classmethod
    def start(
        cls,
        scene: Path | None,
        record: Path | None,
        baud: int,
        controller: ControllerAssumptions | None = None,
        timeout: float = 10.0,
    ) -> FakeChild:
        """The fake robot as a child process; `controller`: what it is to emulate (the
        daemon's own assumptions, so the two agree)."""
        tmp = Path(tempfile.mkdtemp(prefix="labvolt-fake-"))
        link = tmp / "lv5250"
        cmd = [sys.executable, "-m", "daemon.cli", "fake-robot", "--link", str(link)]
        cmd += ["--baud", str(baud), "--control", str(tmp / "control.sock")]
        if scene is not None:
            cmd += ["--scene", str(scene)]
        if record is not None:
            cmd += ["--record", str(record)]
        if controller is not None:
            cmd += ["--controller", controller.model_dump_json()]
        # stderr to a file, not a pipe nobody reads once started (a full pipe would block it)
        with open(tmp / "stderr.log", "wb") as err_file:
            proc = subprocess.Popen(cmd, stderr=err_file)
        child = cls(proc, link, tmp)
        end = time.monotonic() + timeout
        try:
            while not link.exists():
                if proc.poll() is not None:
                    lines = (tmp / "stderr.log").read_text(errors="replace").strip().splitlines()
                    raise FakeStartError(f"the fake robot exited: {lines[-1] if lines else '?'}")
                if time.monotonic() > end:
                    raise FakeStartError("the fake robot did not create its link in time")
                time.sleep(0.02)
        except BaseException:  # a failed start or a Ctrl-C while waiting leaves nothing behind
            child.stop()
            raise
        return child

    @property
    def control(self) -> Path:
        return self.tmpdir / "control.sock"

    def stop(self) -> None:
        stop_process(self.proc)
        for p in self.tmpdir.glob("*"):
            with contextlib.suppress(OSError):
                p.unlink()
        with contextlib.suppress(OSError):
            self.tmpdir.rmdir()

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
    from daemon.config import ControllerSection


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


def fake_settings(ctl: ControllerSection) -> dict[str, Any]:
    """The fake robot's settings that emulate the controller the daemon assumes it has.

    `labvolt daemon --fake` gives these to its child, so the daemon's config stays the one
    place those assumed behaviours are set (a `labvolt fake-robot` started by hand can
    still be told otherwise, to try the daemon against a controller that differs).
    """
    return {
        "max_joint_speed_deg_s": ctl.max_joint_speed_deg_s,
        "max_gripper_speed_mm_s": ctl.max_gripper_speed_mm_s,
        "run_during_move": "replace" if ctl.run_replaces_target else "queue",
        "require_remote": ctl.err_before_remote,
    }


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
        settings: dict[str, Any] | None = None,
        timeout: float = 10.0,
    ) -> FakeChild:
        tmp = Path(tempfile.mkdtemp(prefix="labvolt-fake-"))
        link = tmp / "lv5250"
        cmd = [sys.executable, "-m", "daemon.cli", "fake-robot", "--link", str(link)]
        cmd += ["--baud", str(baud), "--control", str(tmp / "control.sock")]
        if scene is not None:
            cmd += ["--scene", str(scene)]
        if record is not None:
            cmd += ["--record", str(record)]
        for key, value in (settings or {}).items():
            cmd += ["--set", f"{key}={json.dumps(value)}"]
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

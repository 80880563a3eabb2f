"""`labvolt daemon --fake`: the fake robot as a child process on its own pty, started by its
command line (the daemon never imports the emulator)."""

from __future__ import annotations

import contextlib
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from cli.launch import fake_robot_argv, stop_process

if TYPE_CHECKING:
    from drivers.labvolt5250.assumptions import ControllerAssumptions


class FakeStartError(RuntimeError):
    pass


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
        cmd = fake_robot_argv(
            link,
            baud=baud,
            control=tmp / "control.sock",
            scene=scene,
            record=record,
            controller_json=None if controller is None else controller.model_dump_json(),
        )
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

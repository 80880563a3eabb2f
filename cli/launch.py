"""The one spelling of starting labvolt's own processes: the command line of any `labvolt`
subcommand as this interpreter runs it, of a fake robot and of a daemon, and stopping one.

Everything that starts them as children (`labvolt daemon --fake`, `labvolt demo`, the tests,
the benchmarks) builds its argv here, so a renamed module or flag is changed in one place.
How each child is started (its environment, session, output) stays with its caller.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

ARM = "{arm}"  # in a per-arm path of `labvolt fake-robot --arms N`: that arm's robot id
# a setting of the fake robot (fake_robot.controller.FakeRobotSettings), by name
FakeSetting = bool | int | float | str


def labvolt_argv(*args: str) -> list[str]:
    """`labvolt ARGS`, run by this interpreter (no installed console script needed)."""
    return [sys.executable, "-m", "cli", *args]


def fake_robot_argv(
    link: Path,
    *,
    baud: int = 9600,
    control: Path | None = None,
    scene: Path | None = None,
    record: Path | None = None,
    faults: str | None = None,
    settings: Mapping[str, FakeSetting] | None = None,
    controller_json: str | None = None,
    arms: int = 1,
) -> list[str]:
    """`labvolt fake-robot`: its pty's symlink at `link`, paced at `baud` (0: unpaced);
    `faults` in the grammar of fake_robot/faults.py; `controller_json` the controller it
    emulates (a ControllerAssumptions as JSON: what the daemon that starts it assumes).
    `arms` > 1: that many arms in the one process, `link`, `record` and `control` each with
    `{arm}` in it (cli/commands/fake_robot.py)."""
    argv = labvolt_argv("fake-robot", "--link", str(link), "--baud", str(baud))
    if arms != 1:
        argv += ["--arms", str(arms)]
    argv += _given(
        ("--control", control),
        ("--scene", scene),
        ("--record", record),
        ("--faults", faults),
        ("--controller", controller_json),
    )
    for key, value in (settings or {}).items():
        argv += ["--set", f"{key}={json.dumps(value)}"]
    return argv


def daemon_argv(
    *,
    port: Path | None = None,
    fake: bool = False,
    listen: str | None = None,
    robot: str | None = None,
    config: Path | None = None,
    zenoh_config: Path | None = None,
    journal: Path | None = None,
    log_file: Path | None = None,
    scene: Path | None = None,
    rate_hz: float | None = None,
    fake_record: Path | None = None,
) -> list[str]:
    """`labvolt daemon` on the controller at serial `port`, or (`fake`) on a fake robot of
    its own; exactly one of them, as the command itself requires."""
    if (port is None) == (not fake):
        raise ValueError("a daemon runs on a serial port or on its own fake robot: one of them")
    argv = labvolt_argv("daemon", *(["--fake"] if fake else ["--port", str(port)]))
    argv += _given(
        ("--listen", listen),
        ("--robot", robot),
        ("--config", config),
        ("--zenoh-config", zenoh_config),
        ("--journal", journal),
        ("--log-file", log_file),
        ("--scene", scene),
        ("--rate", rate_hz),
        ("--fake-record", fake_record),
    )
    return argv


def _given(*options: tuple[str, object | None]) -> list[str]:
    return [word for flag, value in options if value is not None for word in (flag, str(value))]


def stop_process(proc: subprocess.Popen[Any], timeout: float = 5.0) -> None:
    """SIGTERM, then SIGKILL if it is still there after `timeout`; always reaped."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

"""A lab on this machine: one `labvolt router` on loopback and daemons behind it, each a Zenoh
client of the router (docs/security.md: behind a router everything runs in client mode).

`labvolt demo --arms N` and bench/fleet.py start their labs with these: the router's and the
clients' configs, the router up and listening before any daemon connects (a Zenoh client
with nothing to connect to fails at once), and stopping all of it, daemons first.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cli.launch import ARM, FakeSetting, daemon_argv, fake_robot_argv, labvolt_argv

# nothing found by surprise: every session is told where the router is
LOOPBACK_ONLY = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
# how long the router, the fake robots or the planner host may take to say they are up
# (imports on a loaded two-core machine)
STARTUP_S = 30.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def router_config(endpoint: str, extra: Mapping[str, Any] | None = None) -> str:
    """A router listening on `endpoint` only; `extra`: more of its sections (authentication,
    access control), as Zenoh's JSON."""
    conf = {"mode": "router", "listen": {"endpoints": [endpoint]}, "scouting": LOOPBACK_ONLY}
    return json.dumps(conf | dict(extra or {}))


def client_config(router: str, user: str | None = None, password: str | None = None) -> str:
    """A Zenoh client of the router at `router`, logging in as `user` when given."""
    conf: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": [router]},
        "scouting": LOOPBACK_ONLY,
    }
    if user is not None:
        conf["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
    return json.dumps(conf)


def die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the parent dies, however it dies (Linux).
    The kernel's "parent" is the thread that started the child: start them from one that
    lives as long as they should."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def start_router(
    config: Path, output: Path, endpoint: str, *, own_group: bool = False
) -> subprocess.Popen[bytes]:
    """`labvolt router --config CONFIG`, its output in `output`, once it says it listens on
    `endpoint`. `own_group`: in a session of its own, dying with this process (the demo's:
    a terminal's signals reach the TUI only, and the demo stops it)."""
    proc = _start(labvolt_argv("router", "--config", str(config)), output, own_group)
    _said(proc, output, lambda x: "listening" in x and endpoint in x, "the router")
    return proc


def start_planner_host(
    socket_path: Path, output: Path, *, own_group: bool = False
) -> subprocess.Popen[bytes]:
    """`labvolt planner-host` on `socket_path`, its output in `output`, once it serves: the
    lab's daemons (`LABVOLT_PLANNER__HOST_SOCKET`) then fork their planner workers from it.
    `own_group` as start_router's."""
    proc = _start(labvolt_argv("planner-host", "--socket", str(socket_path)), output, own_group)
    _said(proc, output, lambda x: "forking workers" in x, "the planner host")
    return proc


def start_emulator(
    folder: Path,
    arms: int,
    scene: Path | None,
    *,
    controller_json: str | None = None,
    baud: int = 9600,
    record: bool = False,
    settings: Mapping[str, FakeSetting] | None = None,
    own_group: bool = False,
) -> subprocess.Popen[bytes]:
    """One `labvolt fake-robot --arms N` for every arm of a lab, each arm's pty at
    `folder/armK/lv5250` (its control socket, and with `record` its record, beside it; the
    folders must exist), its output in `folder/fake-robot.out`, once it says every pty is
    up. One process for all: each arm's emulator then costs a few MiB, not an interpreter
    with numpy and pydantic of its own. `controller_json`: the controller the daemons assume
    (cli/fake_child.py gives `daemon --fake`'s its own the same way); `own_group` as
    start_router's."""
    per_arm = folder / ARM
    argv = fake_robot_argv(
        per_arm / "lv5250",
        baud=baud,
        control=per_arm / "control.sock",
        scene=scene,
        record=per_arm / "record.jsonl" if record else None,
        settings=settings,
        controller_json=controller_json,
        arms=arms,
    )
    proc = _start(argv, folder / "fake-robot.out", own_group)
    _said(proc, folder / "fake-robot.out", lambda x: "ready at" in x, "the fake robots")
    return proc


def emulated_link(folder: Path, robot: str) -> Path:
    """Where start_emulator's pty of `robot` is."""
    return folder / robot / "lv5250"


def _start(argv: list[str], output: Path, own_group: bool) -> subprocess.Popen[bytes]:
    with open(output, "wb") as out:
        return subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=own_group,
            preexec_fn=die_with_parent if own_group else None,
        )


def _said(
    proc: subprocess.Popen[bytes], output: Path, ready: Callable[[str], bool], what: str
) -> None:
    """Wait until `proc` says (a line of `output`) it is ready; if it ends or takes longer
    than STARTUP_S, it is stopped and RuntimeError says its last lines."""
    end = time.monotonic() + STARTUP_S
    while not any(ready(x) for x in output.read_text(errors="replace").splitlines()):
        if proc.poll() is not None or time.monotonic() > end:
            stop_all([proc])
            said = output.read_text(errors="replace").strip().splitlines()[-3:]
            raise RuntimeError(f"{what} did not start: " + " / ".join(said or ["?"]))
        time.sleep(0.05)


def start_daemon(
    robot: str,
    scene: Path,
    folder: Path,
    *,
    port: Path | None = None,
    listen: str | None = None,
    zenoh_config: Path | None = None,
    planner_host: Path | None = None,
) -> subprocess.Popen[bytes]:
    """`labvolt daemon` for `robot` on the serial `port`, else (`--fake`) on a fake robot of
    its own; its journal, log and output in `folder`, in a session of its own (a terminal's
    signals reach the TUI only: we stop it ourselves), and dying with this process.
    `planner_host`: the socket of the planner host its worker is forked by."""
    cmd = daemon_argv(
        port=port,
        fake=port is None,
        listen=listen,
        robot=robot,
        zenoh_config=zenoh_config,
        scene=scene,
        journal=folder / "journal.jsonl",
        log_file=folder / "daemon.log",
    )
    env = None
    if planner_host is not None:
        env = {**os.environ, "LABVOLT_PLANNER__HOST_SOCKET": str(planner_host)}
    with open(folder / "daemon.out", "wb") as out:
        return subprocess.Popen(
            cmd,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=die_with_parent,
        )


@dataclass(frozen=True)
class Daemon:
    proc: subprocess.Popen[bytes]
    folder: Path  # its journal, log and output


@dataclass
class Lab:
    """What was started for a lab, and so is to be stopped: the daemons by robot, the
    fake robots' one process (none where each daemon runs its own: `--fake`), the planner
    host (none where each daemon spawns its worker), the router (none for one daemon that
    listens itself)."""

    folder: Path
    daemons: dict[str, Daemon] = field(default_factory=dict)
    emulator: subprocess.Popen[bytes] | None = None
    planner_host: subprocess.Popen[bytes] | None = None
    router: subprocess.Popen[bytes] | None = None

    def procs(self) -> list[subprocess.Popen[bytes]]:
        own = [d.proc for d in self.daemons.values()]
        shared = (self.emulator, self.planner_host, self.router)
        return own + [p for p in shared if p is not None]

    def stop(self) -> None:
        """The daemons all at once (SIGINT: each lets go of its arm, and stops its fake
        robot if it runs one), then the fake robots (removing every pty's link), the planner
        host (its workers ended with their daemons), then the router; nothing of their
        process groups is left."""
        stop_all([d.proc for d in self.daemons.values()], 15.0, signal.SIGINT)
        for p in (self.emulator, self.planner_host, self.router):
            if p is not None:
                stop_all([p])

    def exited_early(self) -> list[str]:
        """What ended by itself (not stopped here), each with the last lines it said."""
        out = []
        for robot, d in self.daemons.items():
            if d.proc.poll() is not None and d.proc.returncode not in (0, -signal.SIGINT):
                who = "the daemon" if len(self.daemons) == 1 else f"{robot}'s daemon"
                out.append(f"{who} exited early:\n  " + "\n  ".join(_tail(d.folder / "daemon.out")))
        for p, who, said in ((self.emulator, "the fake robots", "fake-robot.out"),
                             (self.router, "the router", "router.out")):  # fmt: skip
            if p is not None and p.poll() is not None and p.returncode not in (0, -signal.SIGTERM):
                out.append(f"{who} exited early:\n  " + "\n  ".join(_tail(self.folder / said)))
        return out


def _tail(path: Path) -> list[str]:
    try:
        return path.read_text(errors="replace").strip().splitlines()[-5:]
    except OSError:
        return []


def stop_all(
    procs: Sequence[subprocess.Popen[Any]], timeout_s: float = 15.0, sig: int = signal.SIGTERM
) -> None:
    """`sig` to all at once, SIGKILL to whoever is left after `timeout_s`; all reaped, and
    then whatever is left in the process group each one leads (a daemon's fake robot and
    planner workers, where it was started in a session of its own)."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(sig)
    end = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)
            p.kill()
            p.wait()
    for p in procs:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.pid, signal.SIGKILL)

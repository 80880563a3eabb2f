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

from cli.launch import daemon_argv, labvolt_argv

# nothing found by surprise: every session is told where the router is
LOOPBACK_ONLY = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
STARTUP_S = 30.0  # a router or planner host not up by then has failed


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
    return _start_until(
        labvolt_argv("router", "--config", str(config)), output, "the router", own_group,
        lambda said: any("listening" in x and endpoint in x for x in said.splitlines()),
    )  # fmt: skip


def start_planner_host(
    socket_path: Path, output: Path, *, own_group: bool = False
) -> subprocess.Popen[bytes]:
    """`labvolt planner-host` on `socket_path`, its output in `output`, once it serves: the
    lab's daemons (`LABVOLT_PLANNER__HOST_SOCKET`) then fork their planner workers from it.
    `own_group` as for start_router."""
    return _start_until(
        labvolt_argv("planner-host", "--socket", str(socket_path)), output,
        "the planner host", own_group, lambda said: "forking workers" in said,
    )  # fmt: skip


def _start_until(
    argv: list[str], output: Path, name: str, own_group: bool, up: Callable[[str], bool]
) -> subprocess.Popen[bytes]:
    """A lab's service, once `up` holds of what it said (its output, in `output`)."""
    with open(output, "wb") as out:
        proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=own_group,
            preexec_fn=die_with_parent if own_group else None,
        )
    end = time.monotonic() + STARTUP_S
    while not up(output.read_text(errors="replace")):
        if proc.poll() is not None or time.monotonic() > end:
            stop_all([proc])
            said = output.read_text(errors="replace").strip().splitlines()[-3:]
            raise RuntimeError(f"{name} did not start: " + " / ".join(said or ["?"]))
        time.sleep(0.05)
    return proc


def start_fake_daemon(
    robot: str,
    scene: Path,
    folder: Path,
    *,
    listen: str | None = None,
    zenoh_config: Path | None = None,
) -> subprocess.Popen[bytes]:
    """`labvolt daemon --fake` for `robot`, its journal, log and output in `folder`, in a
    session of its own (a terminal's signals reach the TUI only: we stop it ourselves), and
    dying with this process."""
    cmd = daemon_argv(
        fake=True,
        listen=listen,
        robot=robot,
        zenoh_config=zenoh_config,
        scene=scene,
        journal=folder / "journal.jsonl",
        log_file=folder / "daemon.log",
    )
    with open(folder / "daemon.out", "wb") as out:
        return subprocess.Popen(
            cmd,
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
    router (none for one daemon that listens itself)."""

    folder: Path
    daemons: dict[str, Daemon] = field(default_factory=dict)
    router: subprocess.Popen[bytes] | None = None

    def procs(self) -> list[subprocess.Popen[bytes]]:
        own = [d.proc for d in self.daemons.values()]
        return own + ([self.router] if self.router is not None else [])

    def stop(self) -> None:
        """The daemons all at once (SIGINT: each stops its fake robot and removes its
        pty), then the router; nothing of their process groups is left."""
        stop_all([d.proc for d in self.daemons.values()], 15.0, signal.SIGINT)
        if self.router is not None:
            stop_all([self.router])

    def exited_early(self) -> list[str]:
        """What ended by itself (not stopped here), each with the last lines it said."""
        out = []
        for robot, d in self.daemons.items():
            if d.proc.poll() is not None and d.proc.returncode not in (0, -signal.SIGINT):
                who = "the daemon" if len(self.daemons) == 1 else f"{robot}'s daemon"
                out.append(f"{who} exited early:\n  " + "\n  ".join(_tail(d.folder / "daemon.out")))
        r = self.router
        if r is not None and r.poll() is not None and r.returncode not in (0, -signal.SIGTERM):
            said = _tail(self.folder / "router.out")
            out.append("the router exited early:\n  " + "\n  ".join(said))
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

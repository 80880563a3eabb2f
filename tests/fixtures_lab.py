"""A lab behind Zenoh routers, for the access-control and multi-robot tests: `labvolt router`
processes made from the configs in deploy/ (only their endpoints, files and passwords
changed), daemons that log in to a router with their own credentials, clients in Zenoh
`client` mode with theirs. Everything on loopback, on free ports, started and stopped here.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from cli.lab import client_config as client_mode_config
from cli.lab import router_config as open_router_config
from cli.launch import daemon_argv, labvolt_argv, stop_process
from daemon.wire.client import Client
from tests.conftest import REPO, STARTUP_S, Rig, Watch, free_port, wait_for

DEPLOY = REPO / "deploy"
# every login of the tests' dictionaries (the names deploy/router*.json5 give roles to)
PASSWORDS = {
    "arm1": "arm1-pw",
    "arm2": "arm2-pw",
    "alice": "alice-pw",  # operator at lab 1
    "olga": "olga-pw",  # observer at lab 1
    "lab2": "lab2-pw",  # lab 2's router, logging in at lab 1
    "bob": "bob-pw",  # operator at lab 2
    "oscar": "oscar-pw",  # observer at lab 2
    "student1": "student1-pw",  # the classroom's (deploy/router-classroom.json5)
    "student2": "student2-pw",
    "instructor": "instructor-pw",
}
LAB1_USERS = ("arm1", "arm2", "alice", "olga", "lab2")
CLASSROOM_USERS = ("arm1", "arm2", "student1", "student2", "instructor")
LAB2_USERS = ("bob", "oscar")


def derived(template: Path, changes: dict[str, Any]) -> str:
    """`template` (a deploy/ JSON5 file) with `changes` ({"listen/endpoints": [...]}), as
    the JSON Zenoh itself writes: the shipped file's rules are the ones tested."""
    conf = zenoh.Config.from_file(str(template))
    for key, value in changes.items():
        conf.insert_json5(key, json.dumps(value))
    return str(conf)


def write_dictionary(path: Path, users: tuple[str, ...], **wrong: str) -> Path:
    """A usrpwd dictionary: one `user:password` line a user (docs/security.md)."""
    lines = [f"{u}:{wrong.get(u, PASSWORDS[u])}" for u in users]
    path.write_text("\n".join(lines) + "\n")
    path.chmod(0o600)
    return path


def endpoint(port: int, proto: str = "tcp") -> str:
    return f"{proto}/127.0.0.1:{port}"


def client_config(
    tmp: Path, name: str, connect: str, password: str | None = None, **changes: Any
) -> Path:
    """A client's Zenoh config file from deploy/operator.json5: client mode, its own login
    (`name` None or a password of "": no credentials at all)."""
    base: dict[str, Any] = {"connect/endpoints": [connect]}
    if password != "":
        base["transport/auth/usrpwd/user"] = name
        base["transport/auth/usrpwd/password"] = PASSWORDS[name] if password is None else password
    text = derived(DEPLOY / "operator.json5", base | changes)
    if password == "":
        conf = json.loads(text)
        conf["transport"]["auth"]["usrpwd"] = {"user": None, "password": None}
        text = json.dumps(conf)
    path = tmp / f"{name}-{connect.rsplit(':', 1)[1]}.json5"
    path.write_text(text)
    return path


def open_client(config: Path, robot: str = "arm1") -> Client:
    return Client(robot, config_file=config)


@dataclass
class Router:
    proc: subprocess.Popen[str]
    endpoint: str
    output: list[str] = field(default_factory=list)

    def stop(self) -> None:
        stop_process(self.proc, 10)


@contextlib.contextmanager
def router(tmp: Path, name: str, config_text: str, endpoint: str, *args: str) -> Iterator[Router]:
    """`labvolt router --config FILE [args]` as a person starts it, until it prints its
    endpoints; its output (stdout and stderr) collected in `output`."""
    path = tmp / f"{name}.json5"
    path.write_text(config_text)
    proc = subprocess.Popen(
        labvolt_argv("router", "--config", str(path), *args),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    r = Router(proc, endpoint)

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            r.output.append(line.rstrip("\n"))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        wait_for(
            lambda: (
                any(endpoint in line and "listening" in line for line in r.output)
                or proc.poll() is not None
            ),
            STARTUP_S,
            f"router {name} to listen",
        )
        assert proc.poll() is None, "\n".join(r.output)
        yield r
    finally:
        r.stop()
        reader.join(5)


class LabRig(Rig):
    """A fake robot and a daemon for `robot` that logs in to a router with its own config."""

    robot: str = "arm1"
    zenoh_config: Path | None = None

    def start_daemon(self, env: dict[str, str] | None = None) -> None:
        assert self.zenoh_config is not None
        self.daemon = subprocess.Popen(
            daemon_argv(
                port=self.link,
                robot=self.robot,
                zenoh_config=self.zenoh_config,
                journal=self.journal,
                log_file=self.tmp / "daemon.log",
                scene=self.scene,
            ),
            env={**os.environ, "XDG_STATE_HOME": str(self.tmp / "state"), **(env or {})},
        )


@contextlib.contextmanager
def lab_rig(
    tmp: Path,
    robot: str,
    router_endpoint: str,
    config_text: str | None = None,
    env: dict[str, str] | None = None,
) -> Iterator[LabRig]:
    """Robot `robot`'s fake robot and daemon, the daemon logging in to the router as `robot`
    (deploy/daemon-arm1.json5 with this robot's name and password), or with `config_text`;
    `env`: the daemon's extra LABVOLT_* settings."""
    d = tmp / robot
    d.mkdir()
    conf = d / "daemon.json5"
    if config_text is None:
        config_text = derived(
            DEPLOY / "daemon-arm1.json5",
            {
                "connect/endpoints": [router_endpoint],
                "transport/auth/usrpwd/user": robot,
                "transport/auth/usrpwd/password": PASSWORDS[robot],
            },
        )
    conf.write_text(config_text)
    r = LabRig(
        d, router_endpoint, d / "lv5250", d / "ctl.sock", d / "record.jsonl",
        d / "journal.jsonl", REPO / "scenes" / "paper_case1.toml",
    )  # fmt: skip
    r.robot, r.zenoh_config = robot, conf
    try:
        r.start_fake()
        r.start_daemon(env)
        yield r
    finally:
        r.stop()


@dataclass
class Lab:
    """Lab 1's router with arm1 (and arm2); optionally lab 2's router linked to it."""

    tmp: Path
    router1: Router
    rigs: dict[str, LabRig]
    router2: Router | None = None
    clients: list[Client] = field(default_factory=list)

    def client(self, user: str, robot: str = "arm1", password: str | None = None) -> Client:
        """A client of `user` at its own lab's router, waiting for `robot`'s daemon."""
        at = self.router2 if user in LAB2_USERS and self.router2 is not None else self.router1
        c = open_client(client_config(self.tmp, user, at.endpoint, password), robot)
        self.clients.append(c)
        assert c.wait_alive(STARTUP_S), f"{user} never saw {robot}'s daemon"
        return c

    def config(self, user: str, password: str | None = None) -> Path:
        at = self.router2 if user in LAB2_USERS and self.router2 is not None else self.router1
        return client_config(self.tmp, user, at.endpoint, password)


@contextlib.contextmanager
def make_lab(
    tmp: Path,
    robots: tuple[str, ...] = ("arm1",),
    far: bool = False,
    template: str = "router.json5",
    users: tuple[str, ...] = LAB1_USERS,
) -> Iterator[Lab]:
    """Router 1 (deploy/router.json5, or `template` there, with `users`' logins) with a
    daemon per robot behind it; with `far`, router 2 (deploy/router-lab2.json5) linked to
    router 1, logging in there as lab2."""
    e1 = endpoint(free_port())
    conf1 = derived(
        DEPLOY / template,
        {
            "listen/endpoints": [e1],
            "transport/auth/usrpwd/dictionary_file": str(
                write_dictionary(tmp / "users.txt", users)
            ),
        },
    )
    with contextlib.ExitStack() as stack:
        r1 = stack.enter_context(router(tmp, "router1", conf1, e1, "--acl-log"))
        r2 = None
        if far:
            e2 = endpoint(free_port())
            conf2 = derived(
                DEPLOY / "router-lab2.json5",
                {
                    "listen/endpoints": [e2],
                    "connect/endpoints": [e1],
                    "transport/auth/usrpwd/password": PASSWORDS["lab2"],
                    "transport/auth/usrpwd/dictionary_file": str(
                        write_dictionary(tmp / "users-lab2.txt", LAB2_USERS)
                    ),
                },
            )
            r2 = stack.enter_context(router(tmp, "router2", conf2, e2))
        rigs = {robot: stack.enter_context(lab_rig(tmp, robot, e1)) for robot in robots}
        lab = Lab(tmp, r1, rigs, r2)
        try:
            yield lab
        finally:
            for c in lab.clients:
                c.close()


def ready(operator: Client, watch: Watch) -> None:
    """The arm homed and idle (whatever an earlier test left: an e-stop is reset)."""
    wait_for(lambda: watch.mode() not in (None, "disconnected"), 15, "the controller")
    if watch.mode() in ("estop", "fault"):
        assert operator.request_json("cmd/reset")["ok"]
        wait_for(lambda: watch.mode() in ("idle", "unhomed"), 5, "reset")
    if watch.mode() == "unhomed":
        assert operator.request_json("cmd/home")["ok"]
    watch.wait_mode("idle", 15)


@dataclass
class OpenLab:
    """A router with no logins and no access control, a daemon per robot behind it, and a
    client's config file for it (client mode, no credentials)."""

    router: Router
    rigs: dict[str, LabRig]
    client_config: Path


@contextlib.contextmanager
def open_lab(
    tmp: Path, robots: tuple[str, ...], env: dict[str, str] | None = None
) -> Iterator[OpenLab]:
    """A lab where every login may command every arm (cli/lab.py's router and client
    configs): each daemon a Zenoh client of the router, with `env` (QUICK_MOTIONS, say)."""
    e = endpoint(free_port())
    conf = tmp / "client.json5"
    conf.write_text(client_mode_config(e))
    with contextlib.ExitStack() as stack:
        r = stack.enter_context(router(tmp, "router", open_router_config(e), e))
        rigs = {
            robot: stack.enter_context(lab_rig(tmp, robot, e, conf.read_text(), env))
            for robot in robots
        }
        yield OpenLab(r, rigs, conf)

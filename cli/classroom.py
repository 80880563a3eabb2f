"""A classroom's access control (docs/security.md, "A classroom"): arms arm1..armN, each
daemon logged in as its robot and pinned to its own keys; student K commands arm K only,
watches every arm and may e-stop any (anyone who can watch may stop an arm); the
instructor commands every arm. deploy/router-classroom.json5 is these rules for four arms,
written out with comments; tests/test_classroom.py holds the two equal.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cli.lab import (
    Daemon,
    Lab,
    client_config,
    emulated_link,
    router_config,
    start_daemon,
    start_emulator,
    start_planner_host,
    start_router,
)

INSTRUCTOR = "instructor"
# what every student and the instructor may do beyond commanding: watch, read the scene,
# see which daemons are there (deploy/router.json5's rules of the same names)
WATCHING = ("watch_in", "watch_out", "scene_in", "scene_out", "alive_in", "alive_out")
ESTOP = ("estop_in", "estop_out")
# a daemon's on its own robot's keys: queryables, publications, liveliness
EVERY_MESSAGE = [
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
]  # fmt: skip


def robot(k: int) -> str:
    return f"arm{k}"


def student(k: int) -> str:
    return f"student{k}"


def robot_of(login: str, arms: int) -> str | None:
    """The arm a student's login commands (student3: arm3); None for the instructor."""
    for k in range(1, arms + 1):
        if login == student(k):
            return robot(k)
    return None


def logins(arms: int) -> list[str]:
    """Every login of the classroom: the daemons, the students, the instructor."""
    ks = range(1, arms + 1)
    return [*map(robot, ks), *map(student, ks), INSTRUCTOR]


def _rule(id_: str, flows: list[str], messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": id_, "permission": "allow", "flows": flows, "messages": messages,
            "key_exprs": keys}  # fmt: skip


def _commands(id_: str, keys: str) -> list[dict[str, Any]]:
    """A command's query coming in to the router, and the daemon's reply going out."""
    return [
        _rule(f"{id_}_in", ["ingress"], ["query"], [keys]),
        _rule(f"{id_}_out", ["egress"], ["reply"], [keys]),
    ]


def access_control(arms: int) -> dict[str, Any]:
    """Zenoh's `access_control` section for a classroom of `arms` arms."""
    watched = ["labvolt/*/state", "labvolt/*/events"]
    rules = [
        *(_rule(robot(k), ["ingress", "egress"], EVERY_MESSAGE, [f"labvolt/{robot(k)}/**"])
          for k in range(1, arms + 1)),
        *(r for k in range(1, arms + 1) for r in _commands(f"commands_{robot(k)}",
                                                            f"labvolt/{robot(k)}/cmd/*")),
        *_commands("commands", "labvolt/*/cmd/*"),
        *_commands("estop", "labvolt/*/cmd/estop"),
        _rule("watch_in", ["ingress"], ["declare_subscriber"], watched),
        _rule("watch_out", ["egress"], ["put"], watched),
        *_commands("scene", "labvolt/*/scene"),
        _rule("alive_in", ["ingress"], ["liveliness_query", "declare_liveliness_subscriber"],
              ["labvolt/*/alive"]),
        _rule("alive_out", ["egress"], ["liveliness_token", "reply"], ["labvolt/*/alive"]),
    ]  # fmt: skip
    subjects = [
        *({"id": robot(k), "usernames": [robot(k)]} for k in range(1, arms + 1)),
        *({"id": student(k), "usernames": [student(k)]} for k in range(1, arms + 1)),
        {"id": "instructors", "usernames": [INSTRUCTOR]},
    ]
    policies = [
        *({"id": f"daemon_{robot(k)}", "rules": [robot(k)], "subjects": [robot(k)]}
          for k in range(1, arms + 1)),
        *({"id": f"student_{robot(k)}",
           "rules": [f"commands_{robot(k)}_in", f"commands_{robot(k)}_out", *ESTOP, *WATCHING],
           "subjects": [student(k)]} for k in range(1, arms + 1)),
        {"id": "instructor", "rules": ["commands_in", "commands_out", *WATCHING],
         "subjects": ["instructors"]},
    ]  # fmt: skip
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def classroom_router_config(endpoint: str, dictionary: Path, arms: int) -> str:
    """The classroom's router: every session logs in (a line of `dictionary`), and the
    access control above decides what passes."""
    return router_config(
        endpoint,
        {
            "transport": {"auth": {"usrpwd": {"dictionary_file": str(dictionary)}}},
            "access_control": access_control(arms),
        },
    )


@dataclass(frozen=True)
class Logins:
    """What a classroom's logins are written to: the router's dictionary and one Zenoh
    client config a login, all readable by their owner only."""

    folder: Path
    dictionary: Path

    def config(self, login: str) -> Path:
        return self.folder / f"{login}.json5"


def write_logins(folder: Path, router: str, arms: int) -> Logins:
    """A random password a login: the dictionary and each login's client config of the
    router at `router`, mode 0600."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    passwords = {login: secrets.token_urlsafe(18) for login in logins(arms)}
    out = Logins(folder, folder / "users.txt")
    _private(out.dictionary, "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    for login, password in passwords.items():
        _private(out.config(login), client_config(router, login, password))
    return out


def _private(path: Path, text: str) -> None:
    path.touch(mode=0o600)
    path.chmod(0o600)
    path.write_text(text)


@dataclass(frozen=True)
class Classroom:
    """A started classroom: where its router listens, and the configs to reach it."""

    endpoint: str
    arms: int
    logins: Logins | None  # None: nobody logs in (no --acl)
    anyone: Path  # a client config without a login (for a router without --acl)

    @property
    def robots(self) -> list[str]:
        return [robot(k) for k in range(1, self.arms + 1)]

    def config(self, login: str) -> Path:
        """The client config a login uses (without access control, everyone's the same)."""
        return self.anyone if self.logins is None else self.logins.config(login)


def start_classroom(lab: Lab, endpoint: str, arms: int, scene: Path, acl: bool) -> Classroom:
    """The router on `endpoint` (with `acl`: logins and access control), up before any
    daemon connects; one fake robot process for every arm (its ptys up before any daemon
    opens one); then every arm's daemon at once on its arm's pty, each logged in as its
    robot. What is started is added to `lab` as it starts, so that `lab.stop()` stops it
    whatever fails (RuntimeError: the router or the fake robots did not start)."""
    from daemon.config import ConfigError, load_config

    try:  # what each daemon will assume (its defaults and LABVOLT_* variables, no --config)
        assumed = load_config()
    except ConfigError as exc:
        raise RuntimeError(f"the daemons' settings: {exc}") from None
    logins = write_logins(lab.folder / "logins", endpoint, arms) if acl else None
    anyone = lab.folder / "client.json5"
    anyone.write_text(client_config(endpoint))
    room = Classroom(endpoint, arms, logins, anyone)
    conf = lab.folder / "router.json5"
    conf.write_text(
        router_config(endpoint)
        if logins is None
        else classroom_router_config(endpoint, logins.dictionary, arms)
    )
    lab.router = start_router(conf, lab.folder / "router.out", endpoint, own_group=True)
    for r in room.robots:
        (lab.folder / r).mkdir()
    lab.emulator = start_emulator(
        lab.folder,
        arms,
        scene,
        controller_json=assumed.controller.model_dump_json(),
        baud=assumed.serial.baud,
        own_group=True,
    )
    # every worker forked from one pre-loaded parent (a daemon spawns its own if it ends)
    host = lab.folder / "planner.sock"
    lab.planner_host = start_planner_host(host, lab.folder / "planner-host.out", own_group=True)
    for r in room.robots:
        folder = lab.folder / r
        proc = start_daemon(
            r, scene, folder, port=emulated_link(lab.folder, r), zenoh_config=room.config(r),
            planner_host=host,
        )  # fmt: skip
        lab.daemons[r] = Daemon(proc, folder)
    return room

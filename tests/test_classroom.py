"""A classroom's access control, against a real router: deploy/router-classroom.json5 (only
its endpoint and dictionary changed) with the daemons of arm1 and arm2 behind it, each
logged in as its robot. student1 commands arm1 only, watches and e-stops any arm; the
instructor commands every arm. What the fake robots record is what moved. The shipped
files are the ones `labvolt demo --arms 4 --acl` writes (cli/classroom.py).

    .venv/bin/python -m pytest tests/test_classroom.py -v
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from cli.classroom import access_control, logins, start_classroom, write_logins
from cli.lab import Lab as Started
from cli.lab import client_config, emulated_link
from cli.launch import labvolt_argv
from daemon.wire.client import Client, NoDaemon
from tests.conftest import REPO, STARTUP_S, Watch, free_port, runs, wait_for
from tests.fixtures_lab import CLASSROOM_USERS, DEPLOY, Lab, make_lab, ready
from tests.test_tui_demo import _descendants, _running
from tests.test_tui_pilot import until
from tui.app import LabvoltApp
from tui.feed import ZenohFeed
from tui.lab import LabScreen

CASE1_START = [22.26, -32.88, 25.56]
CASE1_GOAL = [54.521, 20.685, 15.028]
ROBOTS = ("arm1", "arm2")


def _zenoh_json(text: str) -> dict[str, object]:
    """A config as Zenoh reads it (its defaults filled in), whatever its spelling."""
    out: dict[str, object] = json.loads(str(zenoh.Config.from_json5(text)))
    return out


def test_the_shipped_router_has_the_rules_the_demo_writes() -> None:
    shipped = _zenoh_json((DEPLOY / "router-classroom.json5").read_text())
    written = _zenoh_json(json.dumps({"mode": "router", "access_control": access_control(4)}))
    assert shipped["access_control"] == written["access_control"]


def test_the_shipped_student_config_is_the_one_the_demo_writes(tmp_path: Path) -> None:
    router = "tcp/lab1.example.org:7447"
    shipped = _zenoh_json((DEPLOY / "student1.json5").read_text())
    assert shipped == _zenoh_json(client_config(router, "student1", "CHANGE-ME"))
    room = write_logins(tmp_path / "logins", router, 2)
    users = [line.split(":", 1)[0] for line in room.dictionary.read_text().splitlines()]
    assert users == logins(2) == ["arm1", "arm2", "student1", "student2", "instructor"]
    for path in [room.dictionary, *(room.config(u) for u in users)]:
        assert path.stat().st_mode & 0o777 == 0o600, path
    written = _zenoh_json(room.config("student1").read_text())
    password = written["transport"]["auth"]["usrpwd"].pop("password")  # type: ignore[index]
    shipped["transport"]["auth"]["usrpwd"].pop("password")  # type: ignore[index]
    assert written == shipped
    assert f"student1:{password}" in room.dictionary.read_text().splitlines()


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    tmp = tmp_path_factory.mktemp("classroom")
    with make_lab(tmp, ROBOTS, template="router-classroom.json5", users=CLASSROOM_USERS) as lab:
        yield lab


def _commands() -> dict[int, list[str]]:
    """Every process's command line, by pid."""
    out = {}
    for path in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            out[int(path.parent.name)] = path.read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
    return out


@pytest.mark.process
def test_the_demo_s_classroom_runs_one_fake_robot_process_for_every_arm(tmp_path: Path) -> None:
    """What `labvolt demo --arms 2 --acl` starts (cli/classroom.py): the router, one
    `labvolt fake-robot --arms 2`, one planner host forking both daemons' planner workers,
    and a daemon an arm on its arm's pty; the logins hold (student1 homes arm1, arm2 refuses
    them); stopped, nothing is left, nor a pty's link, nor the host's socket."""
    lab = Started(tmp_path / "lab")
    lab.folder.mkdir()
    scene = REPO / "scenes" / "paper_case1.toml"
    try:
        room = start_classroom(lab, f"tcp/127.0.0.1:{free_port()}", 2, scene, acl=True)
        theirs = {
            pid: argv for pid, argv in _commands().items() if str(lab.folder) in " ".join(argv)
        }
        emulators = [pid for pid, argv in theirs.items() if "fake-robot" in argv]
        daemons = [pid for pid, argv in theirs.items() if "daemon" in argv]
        assert lab.emulator is not None and emulators == [lab.emulator.pid], theirs
        hosts = [pid for pid, argv in theirs.items() if "planner-host" in argv]
        assert lab.planner_host is not None and hosts == [lab.planner_host.pid], theirs
        assert sorted(daemons) == sorted(d.proc.pid for d in lab.daemons.values()), theirs
        for pid in daemons:
            assert "--fake" not in theirs[pid] and "--port" in theirs[pid], theirs[pid]
        assert all(emulated_link(lab.folder, r).is_symlink() for r in room.robots)
        with Client("arm1", config_file=room.config("student1")) as student:
            assert student.wait_ready(STARTUP_S), "arm1 never came up"
            assert student.request_json("cmd/home")["ok"]
            arm2 = student.for_robot("arm2")
            with Client("arm2", config_file=room.config("instructor")) as teacher:
                assert teacher.wait_ready(STARTUP_S), "arm2 never came up"
            with pytest.raises(NoDaemon):
                arm2.request_json("cmd/home", timeout=2.0)
        # every daemon is up (its first worker ready): each worker is the host's child
        workers = _descendants(lab.planner_host.pid)
        assert len(workers) == 2, workers
        started = [*theirs, *workers, *(kid for p in daemons for kid in _descendants(p))]
    finally:
        lab.stop()
    wait_for(lambda: not any(map(_running, started)), 30, "every process it started to end")
    assert not any(emulated_link(lab.folder, r).is_symlink() for r in ("arm1", "arm2"))
    assert not (lab.folder / "planner.sock").exists()
    assert lab.exited_early() == []


def views(lab: Lab, user: str) -> dict[str, tuple[Client, Watch]]:
    """`user`'s one session, a view and a watch of each arm, every daemon seen."""
    c = lab.client(user, "arm1")
    out = {}
    for r in ROBOTS:
        v = c if r == "arm1" else c.for_robot(r)
        assert v.wait_alive(30), f"{user} never saw {r}"
        out[r] = (v, Watch(v))
    return out


@pytest.mark.process
def test_a_student_commands_their_own_arm_only_and_may_stop_any(room: Lab) -> None:
    student = views(room, "student1")
    teacher = views(room, "instructor")
    own, own_watch = student["arm1"]
    other, other_watch = student["arm2"]
    # their own arm: home, move, stop
    ready(own, own_watch)
    assert own.request_json("cmd/move", {"target": {"xyz_cm": CASE1_GOAL}})["ok"]
    n = len(runs(room.rigs["arm1"]))
    wait_for(lambda: len(runs(room.rigs["arm1"])) >= n + 3, 10, "arm1 streaming")
    assert own.request_json("cmd/stop")["ok"]
    own_watch.wait_mode("idle", 10)
    # the other arm, moving at the instructor's command: watched, never commanded
    ready(*teacher["arm2"])
    moving = teacher["arm2"][0].request_json("cmd/move", {"target": {"xyz_cm": CASE1_GOAL}})
    assert moving["ok"], moving
    other_watch.wait_mode("moving", 10)
    seq = other_watch.states[-1]["seq"]
    for key, body in (("cmd/move", {"target": {"xyz_cm": CASE1_START}}), ("cmd/stop", None),
                      ("cmd/home", None), ("cmd/scene", {"obstacles": []})):  # fmt: skip
        t0 = time.monotonic()
        with pytest.raises(NoDaemon):  # dropped at the router: no reply, at once
            other.request_json(key, body, timeout=2.0)
        assert time.monotonic() - t0 < 1.0, f"{key}: the denial took long"
        assert other_watch.mode() == "moving", f"arm2 is {other_watch.mode()} after {key}"
    wait_for(lambda: other_watch.states[-1]["seq"] > seq + 3, 5, "arm2's state at student1")
    assert other_watch.mode() == "moving"
    assert not any(e["kind"] == "motion_aborted" for e in other_watch.events), other_watch.events
    denied = subprocess.run(
        labvolt_argv("stop", "--robot", "arm2", "--zenoh-config", str(room.config("student1"))),
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert denied.returncode == 1 and "access control" in denied.stderr, denied.stderr
    assert other_watch.mode() == "moving"
    # any arm's e-stop, not its reset
    assert other.request_json("cmd/estop")["ok"]
    other_watch.wait_mode("estop", 2)
    with pytest.raises(NoDaemon):
        other.request_json("cmd/reset", timeout=2.0)
    assert other_watch.mode() == "estop"
    assert teacher["arm2"][0].request_json("cmd/reset")["ok"]
    teacher["arm2"][1].wait_mode("idle", 10)
    # of student1's requests arm2's daemon saw the e-stop only: the rest never passed
    journal = room.rigs["arm2"].journal_records()
    seen = [
        r.get("key")
        for r in journal
        if r.get("kind") == "request" and r["requester"]["zid"] == other.zid
    ]
    assert seen == ["cmd/estop"], seen


@pytest.mark.process
def test_the_instructor_commands_every_arm(room: Lab) -> None:
    teacher = views(room, "instructor")
    for r in ROBOTS:
        ready(*teacher[r])
    replies = {
        r: v.request_json("cmd/move", {"target": {"xyz_cm": CASE1_START}})
        for r, (v, _) in teacher.items()
    }
    for r, (v, w) in teacher.items():
        assert replies[r]["ok"], replies[r]
        w.wait_done(replies[r], 60)
        assert v.request_json("cmd/estop")["ok"]
        w.wait_mode("estop", 2)
        assert v.request_json("cmd/reset")["ok"]
        w.wait_mode("idle", 10)


@pytest.mark.process
async def test_stop_all_in_a_student_s_lab_view_stops_their_own_arm_only(room: Lab) -> None:
    """The lab view at student1's login: both arms moving at the instructor's command, `S`
    stops arm1 (answered) and not arm2 (no reply: the router drops it), which moves on."""
    teacher = views(room, "instructor")
    for r in ROBOTS:
        ready(*teacher[r])
    aborted_before = {r: teacher[r][1].kinds().count("motion_aborted") for r in ROBOTS}
    for r, (view, _) in teacher.items():
        body = {"target": {"xyz_cm": CASE1_GOAL}, "options": {"speed_scale": 0.3}}
        assert view.request_json("cmd/move", body)["ok"], r
    app = LabvoltApp(ZenohFeed("arm1", config_file=room.config("student1")), start_in_lab=True)
    async with app.run_test(size=(120, 30)) as pilot:
        await until(
            pilot, lambda: [lab_cell(app, r, "mode") for r in ROBOTS] == ["moving"] * 2, 30,
            "both arms moving in student1's lab view",
        )  # fmt: skip
        await pilot.press("S")
        await until(
            pilot,
            lambda: (
                lab_cell(app, "arm1", "stop").startswith("stopped")
                and lab_cell(app, "arm2", "stop") == "not yours (no reply)"
            ),
            10,
            "stop all's answers",
        )
        teacher["arm1"][1].wait_mode("idle", 10)  # stopped long before the slow move's end
        assert teacher["arm2"][1].mode() == "moving"
        await pilot.pause(1.0)
        assert teacher["arm2"][1].mode() == "moving"
        assert lab_cell(app, "arm2", "mode") == "moving"  # still watched
    kinds = {r: teacher[r][1].kinds().count("motion_aborted") for r in ROBOTS}
    assert kinds == {"arm1": aborted_before["arm1"] + 1, "arm2": aborted_before["arm2"]}
    assert teacher["arm2"][0].request_json("cmd/stop")["ok"]  # the instructor may
    teacher["arm2"][1].wait_mode("idle", 10)


def lab_cell(app: LabvoltApp, robot: str, column: str) -> str:
    return (
        app.screen.cell(robot, column).strip().lower() if isinstance(app.screen, LabScreen) else ""
    )


@pytest.mark.process  # `labvolt demo`, refusing before it starts anything
@pytest.mark.parametrize(
    ("more", "said"),
    [(("--login", "student1"), "without it nobody logs in"),
     (("--arms", "2", "--acl", "--login", "student3"), "instructor or student1..student2"),
     (("--arms", "2", "--acl", "--login", "arm1"), "instructor or student1..student2"),
     (("--arms", "0"), "a number of arms from 1 to 64")],
    ids=["login-without-acl", "no-such-student", "a-daemons-login", "no-arms"],
)  # fmt: skip
def test_the_demo_refuses_a_login_or_a_classroom_it_cannot_have(
    more: tuple[str, ...], said: str
) -> None:
    done = subprocess.run(labvolt_argv("demo", *more), capture_output=True, text=True, timeout=30)
    assert done.returncode == 2 and said in done.stderr, done.stderr

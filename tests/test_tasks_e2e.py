"""Taught points and tasks against the real daemon and the fake robot on a pty: a point is
taught and moved to by name; a task is judged whole before anything moves, runs every leg
under one claim of the motion slot (nobody's move slips in between), and a stop ends it at
once, aborted at its leg, the arm still."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from cli.launch import labvolt_argv
from daemon.task_file import load_task
from daemon.wire.client import Client
from tests.conftest import QUICK_MOTIONS, REPO, Rig, Watch, wait_for

pytestmark = [pytest.mark.process, pytest.mark.rig_args(env=QUICK_MOTIONS)]


def task_json(text: str, tmp_path: Path) -> dict[str, Any]:
    path = tmp_path / "task.toml"
    path.write_text(text)
    task: dict[str, Any] = json.loads(load_task(path, taught=("here",)).model_dump_json())
    return task


def steps_of(watch: Watch, run_id: str) -> list[dict[str, Any]]:
    with watch.lock:
        return [
            e["details"]
            for e in watch.events
            if e["kind"] == "task_step" and e["details"]["run_id"] == run_id
        ]


def test_a_point_is_taught_listed_moved_to_and_forgotten(
    homed: tuple[Rig, Client, Watch],
) -> None:
    rig, client, watch = homed
    taught = client.request_json("cmd/teach", {"name": "here"})
    assert taught["ok"] and taught["point"]["name"] == "here", taught
    assert rig.tmp.joinpath("journal.points.json").exists()
    away = client.request_json("cmd/jog", {"joint": "base", "delta_deg": 8.0})
    watch.wait_done(away)
    back = client.request_json("cmd/move", {"target": {"point": "here"}})
    watch.wait_done(back)
    st = watch.states[-1]
    assert abs(st["joints_deg"]["base"] - taught["point"]["joints_deg"]["base"]) < 0.2, st
    listed = client.request_json("cmd/points")
    assert [p["name"] for p in listed["points"]] == ["here"]
    missing = client.request_json("cmd/move", {"target": {"point": "hre"}})
    assert missing["error"]["code"] == "invalid_request"
    assert "no taught point 'hre'" in missing["error"]["message"], missing
    assert "here" in missing["error"]["message"]  # did you mean
    # a sphere where the point's tool point is: the point is refused when used, by its name
    x, y, z = taught["point"]["xyz_cm"]
    blocked = {"obstacles": [{"center_cm": [x, y, z], "diameter_cm": 4.0}]}
    joints = {**taught["point"]["joints_deg"]}
    joints["base"] += 30.0  # well clear of the sphere about to be placed there
    watch.wait_done(client.request_json("cmd/move", {"target": {"joints_deg": joints}}))
    assert client.request_json("cmd/scene", blocked)["ok"]
    refused = client.request_json("cmd/move", {"target": {"point": "here"}})
    assert refused["error"]["code"] in ("collision", "no_path"), refused
    assert refused["error"]["message"].startswith("point 'here': "), refused
    assert client.request_json("cmd/forget", {"name": "here"})["ok"]
    assert client.request_json("cmd/points")["points"] == []
    assert any(r["kind"] == "point_taught" for r in rig.journal_records())


TASK = """
name = "shuttle"
scene = "{scenes}/paper_case1.toml"

[points.a]
xyz_cm = [30.0, 0.0, 40.0]
pitch_deg = -90

[points.b]
xyz_cm = [30.0, 12.0, 36.0]
pitch_deg = -90

[[steps]]
gripper = 30

[[steps]]
repeat = 2

[[steps.steps]]
move = "a"

[[steps.steps]]
move = "b"
approach_cm = 4

[[steps]]
wait_s = 0.3

[[steps]]
move = "here"
"""


def test_a_task_runs_every_leg_under_one_claim(
    homed: tuple[Rig, Client, Watch], tmp_path: Path
) -> None:
    rig, client, watch = homed
    assert client.request_json("cmd/teach", {"name": "here"})["ok"]
    task = task_json(TASK.format(scenes=REPO / "scenes"), tmp_path)
    reply = client.request_json("cmd/task", task, timeout=30)
    assert reply["ok"], reply
    run = reply["run_id"]
    # between two legs, nobody else's move, homing or scene change gets in
    wait_for(lambda: len(steps_of(watch, run)) >= 3, 30, "the first legs")
    for key, body in (
        ("cmd/jog", {"joint": "base", "delta_deg": 2.0}),
        ("cmd/home", {}),
        ("cmd/scene", {"obstacles": []}),
        ("cmd/task", task),
    ):
        refused = client.request_json(key, body)
        assert refused["error"]["code"] == "busy", (key, refused)
    ended = watch.wait_event("task_ended", 120, run_id=run)["details"]
    assert ended["outcome"] == "done" and ended["legs_done"] == ended["of"], ended
    legs = [s for s in steps_of(watch, run) if s["outcome"] == "done"]
    # gripper; (a, b via its approach: approach, in) twice with the retreat before a; the
    # wait; the retreat out of b before the last move; the move to the taught point
    assert [s["action"] for s in legs] == (
        ["gripper"] + ["move"] * 3 + ["move"] * 4 + ["wait", "move", "move"]
    ), legs
    assert [s["step"] for s in legs][:5] == ["1", "2.1", "2.2", "2.2", "2.2"]
    assert all(s["line"] is not None for s in legs)
    on_record = {"task_started", "task_ended", "motion_tick"}  # once the writer has them
    wait_for(lambda: on_record <= {r["kind"] for r in rig.journal_records()}, 5, "the records")
    watch.wait_mode("idle", 5)
    assert client.request_json("cmd/jog", {"joint": "base", "delta_deg": 2.0})["ok"]


def test_a_bad_task_is_refused_before_anything_moves(
    homed: tuple[Rig, Client, Watch], tmp_path: Path
) -> None:
    rig, client, _watch = homed
    bad = task_json(
        TASK.format(scenes=REPO / "scenes").replace("[30.0, 12.0, 36.0]", "[90.0, 80.0, 36.0]"),
        tmp_path,
    )
    n_runs = len(rig.records())
    reply = client.request_json("cmd/task", bad)
    assert reply["error"]["code"] == "unreachable", reply
    assert (
        "step 2.2 (line" in reply["error"]["message"] and "point 'b'" in reply["error"]["message"]
    )
    assert not any(r.get("rx", "").startswith("RUN") for r in rig.records()[n_runs:])


# how each stops the arm mid-task, what the task's end then says, and the mode it leaves
ENDINGS = {
    "stop": ("stop", "idle"),
    "estop": ("estop", "estop"),
    "fault": ("fault", "fault"),  # the fake robot's base stops following: a following error
}


@pytest.mark.parametrize("ending", sorted(ENDINGS))
def test_a_task_ended_mid_leg_is_aborted_at_it_and_the_arm_is_still(
    homed: tuple[Rig, Client, Watch], tmp_path: Path, ending: str
) -> None:
    rig, client, watch = homed
    assert client.request_json("cmd/teach", {"name": "here"})["ok"]
    reply = client.request_json(
        "cmd/task", task_json(TASK.format(scenes=REPO / "scenes"), tmp_path)
    )
    run = reply["run_id"]
    wait_for(
        lambda: any(
            s["action"] == "move" and s["outcome"] == "started" for s in steps_of(watch, run)
        ),
        30,
        "a move leg under way",
    )
    wait_for(lambda: watch.mode() == "moving", 10, "moving")
    match ending:
        case "stop":
            assert client.request_json("cmd/stop")["ok"]
        case "estop":
            assert client.request_json("cmd/estop")["ok"]
        case _:
            rig.inject("stuck:base")
    said, mode = ENDINGS[ending]
    ended = watch.wait_event("task_ended", 20, run_id=run)["details"]
    assert ended["outcome"] == "aborted" and ended["legs_done"] < ended["of"], ended
    assert said in ended["reason"], ended
    aborted = [s for s in steps_of(watch, run) if s["outcome"] == "aborted"]
    assert len(aborted) == 1 and aborted[0]["step"] == ended["step"], aborted
    watch.wait_mode(mode, 10)
    wait_for(lambda: rig.state()["moving"] is False, 10, "the fake robot at rest")
    counts = rig.state()["counts"]
    time.sleep(0.5)  # and it stays there: no leg of the task moves after its end
    assert rig.state()["counts"] == counts
    if ending == "stop":
        assert client.request_json("cmd/jog", {"joint": "base", "delta_deg": 2.0})["ok"]


def test_the_command_line_teaches_and_runs_a_task(
    homed: tuple[Rig, Client, Watch], tmp_path: Path
) -> None:
    """`labvolt teach`, `labvolt points`, `labvolt task FILE --json` (a JSON line a leg, then
    the end) and a bad file refused before anything is sent, with its step and line."""
    rig, _client, _watch = homed
    at = ["--connect", rig.endpoint]

    def labvolt(*args: str) -> subprocess.CompletedProcess[str]:
        argv = [*labvolt_argv(*args), *at]
        return subprocess.run(argv, capture_output=True, text=True, timeout=180, cwd=REPO)

    taught = labvolt("teach", "here")
    assert taught.returncode == 0 and taught.stdout.startswith("here: tool ("), taught
    assert labvolt("points").stdout.splitlines()[0].startswith("here: ")
    assert labvolt("teach", "9lives").returncode == 2  # not a name: a usage error
    path = tmp_path / "shuttle.toml"
    path.write_text(TASK.format(scenes=REPO / "scenes"))
    ran = labvolt("task", str(path), "--json")
    assert ran.returncode == 0, ran.stderr
    lines = [json.loads(line) for line in ran.stdout.splitlines()]
    assert lines[-1]["kind"] == "task_ended" and lines[-1]["details"]["outcome"] == "done"
    legs = lines[:-1]  # a line a leg, as it ended
    assert [x["outcome"] for x in legs] == ["done"] * 11 == ["done"] * lines[-1]["details"]["of"]
    assert [x["index"] for x in legs] == list(range(1, 12)), legs
    path.write_text(TASK.format(scenes=REPO / "scenes").replace("wait_s = 0.3", "wiat_s = 0.3"))
    bad = labvolt("task", str(path))
    assert bad.returncode == 2 and "step 3 (line" in bad.stderr and "wait_s" in bad.stderr, bad


def test_a_task_that_homes_first_runs_on_an_unhomed_arm(
    rig_client: tuple[Rig, Client],
) -> None:
    _rig, client = rig_client
    watch = Watch(client)
    watch.wait_mode("unhomed", 60)
    # the position read since the link came up (before it, nothing is reserved: "re-reading")
    wait_for(lambda: watch.states[-1]["counts"] is not None, 10, "a reading of the arm")
    moves = {"name": "m", "steps": [{"move": {"xyz_cm": [30.0, 0.0, 40.0]}}]}
    refused = client.request_json("cmd/task", moves)
    assert refused["error"]["code"] == "not_homed", refused
    homes = {"name": "h", "steps": [{"home": True}, {"move": {"xyz_cm": [30.0, 0.0, 40.0]}}]}
    reply = client.request_json("cmd/task", homes)
    assert reply["ok"], reply
    ended = watch.wait_event("task_ended", 60, run_id=reply["run_id"])["details"]
    assert ended["outcome"] == "done", ended
    assert [s["action"] for s in steps_of(watch, reply["run_id"]) if s["outcome"] == "done"] == [
        "home",
        "move",
    ]

"""Many robots and operators, the routers as the distributed layer: two daemons (arm1, arm2)
with two fake robots behind lab 1's router (deploy/router.json5), lab 2's router
(deploy/router-lab2.json5) linked to it, logging in there as `lab2`. One client commands
both arms at once; the CLI chooses the robot; a client on the far side, at lab 2's router,
sees and commands both arms, in the role lab 2's router gives it.

    .venv/bin/python -m pytest tests/test_multi_robot.py -v
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator

import pytest

from cli.launch import labvolt_argv
from daemon.wire.client import Client, NoDaemon
from tests.conftest import REPO, STARTUP_S, Watch, runs, wait_for
from tests.fixtures_lab import Lab, make_lab

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

ROBOTS = ("arm1", "arm2")
CASE1_START = [22.26, -32.88, 25.56]


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    with make_lab(tmp_path_factory.mktemp("labs"), ROBOTS, far=True) as lab:
        yield lab


def both(client: Client) -> dict[str, tuple[Client, Watch]]:
    """One session, one view (and one watch) a robot."""
    views = {r: client if r == client.robot else client.for_robot(r) for r in ROBOTS}
    for view in views.values():
        assert view.wait_alive(STARTUP_S), view.robot
    return {r: (v, Watch(v)) for r, v in views.items()}


def test_one_client_commands_both_arms_at_once(lab: Lab) -> None:
    arms = both(lab.client("alice"))
    for view, watch in arms.values():
        watch.wait_mode("unhomed", STARTUP_S)
        assert view.request_json("cmd/home")["ok"]  # both homing at once
    for _, watch in arms.values():
        watch.wait_mode("idle", 15)
    replies = {
        r: view.request_json("cmd/move", {"target": {"xyz_cm": CASE1_START}})
        for r, (view, _) in arms.items()
    }
    for r, (_, watch) in arms.items():
        watch.wait_done(replies[r], 40)
    # each fake robot's `t` counts from its own start: compared on the wall clock
    t0 = {r: float(lab.rigs[r].records()[0]["started_unix_s"]) for r in ROBOTS}
    spans = {r: (t0[r] + runs(lab.rigs[r])[0][0], t0[r] + runs(lab.rigs[r])[-1][0]) for r in ROBOTS}
    overlap = min(s[1] for s in spans.values()) - max(s[0] for s in spans.values())
    assert overlap > 1.0, f"the two arms did not stream at the same time: {spans}"
    zid = arms["arm1"][0].zid
    for r in ROBOTS:  # each daemon journalled the one session's requests
        moves = [
            j for j in lab.rigs[r].journal_records()
            if j.get("kind") == "request" and j.get("key") == "cmd/move"
        ]  # fmt: skip
        assert moves and moves[-1]["requester"] == {"user": None, "zid": zid}, moves


def _cli(lab: Lab, user: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        labvolt_argv(*args, "--zenoh-config", str(lab.config(user))),
        capture_output=True, text=True, timeout=30, cwd=REPO,
    )  # fmt: skip


def test_the_cli_chooses_the_robot(lab: Lab) -> None:
    arms = both(lab.client("alice"))
    for _, watch in arms.values():
        wait_for(lambda w=watch: w.mode() in ("idle", "unhomed"), 20, "both arms at rest")
    stopped = _cli(lab, "alice", "estop", "--robot", "arm2")
    assert stopped.returncode == 0, stopped.stderr
    arms["arm2"][1].wait_mode("estop", 2)
    assert arms["arm1"][1].mode() != "estop"
    reset = _cli(lab, "alice", "reset", "--robot", "arm2")
    assert reset.returncode == 0, reset.stderr
    wait_for(lambda: arms["arm2"][1].mode() != "estop", 5, "arm2 reset")


def test_a_client_at_the_far_router_sees_and_commands_both_arms(lab: Lab) -> None:
    far = both(lab.client("bob"))  # an operator at lab 2's router
    for r, (view, watch) in far.items():
        wait_for(lambda w=watch: len(w.states) >= 2, 5, f"{r}'s state across both routers")
        if watch.mode() == "unhomed":
            assert view.request_json("cmd/home")["ok"]
        watch.wait_mode("idle", 15)
    for r, (view, _) in far.items():
        n = len(runs(lab.rigs[r]))
        assert view.request_json("cmd/jog", {"joint": "base", "delta_deg": -2})["ok"]
        wait_for(lambda r=r, n=n: len(runs(lab.rigs[r])) > n, 5, f"{r} moving for bob")
    for _, watch in far.values():
        watch.wait_mode("idle", 10)
    # lab 2's observer: watching and e-stop yes, moving no, on either arm
    observer = both(lab.client("oscar"))
    for view, watch in observer.values():
        wait_for(lambda w=watch: len(w.states) >= 2, 5, "state at lab 2's observer")
        with pytest.raises(NoDaemon):
            view.request_json("cmd/jog", {"joint": "base", "delta_deg": 2}, timeout=2.0)
    assert observer["arm1"][0].request_json("cmd/estop")["ok"]
    far["arm1"][1].wait_mode("estop", 2)
    assert far["arm1"][0].request_json("cmd/reset")["ok"]
    far["arm1"][1].wait_mode("idle", 5)

"""Access control with Zenoh's own security, against a real router (`labvolt router` with
deploy/router.json5: user/password logins from a dictionary, default deny, the daemon,
operator and observer roles). A daemon for arm1 and its fake robot behind it, clients in
Zenoh `client` mode with their own credentials. What the fake robot records is the ground
truth of what moved.

    .venv/bin/python -m pytest tests/test_access.py -v
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from cli.launch import labvolt_argv
from daemon.wire.client import Client, NoDaemon
from tests.conftest import REPO, Watch, runs, wait_for
from tests.fixtures_lab import Lab, client_config, make_lab, open_client, ready

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

CASE1_START = [22.26, -32.88, 25.56]
CASE1_GOAL = [54.521, 20.685, 15.028]
DENIED_FOR_OBSERVERS = ("cmd/move", "cmd/plan", "cmd/home", "cmd/reset", "cmd/stop",
                        "cmd/gripper", "cmd/jog", "cmd/scene")  # fmt: skip


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    with make_lab(tmp_path_factory.mktemp("lab")) as lab:
        yield lab


@pytest.fixture(scope="module")
def operator(lab: Lab) -> Client:
    return lab.client("alice")


@pytest.fixture(scope="module")
def observer(lab: Lab) -> Client:
    return lab.client("olga")


@pytest.fixture(scope="module")
def watch(operator: Client) -> Watch:
    return Watch(operator)


def requests_of(lab: Lab, zid: str) -> list[dict[str, object]]:
    out = []
    for r in lab.rigs["arm1"].journal_records():
        who = r.get("requester")
        if isinstance(who, dict) and who.get("zid") == zid:
            out.append(r)
    return out


def test_observer_receives_state_sees_the_daemon_and_reads_the_scene(
    lab: Lab, observer: Client
) -> None:
    w = Watch(observer)
    wait_for(lambda: len(w.states) >= 3, 5, "state samples at the observer")
    assert w.states[-1]["seq"] > w.states[0]["seq"]
    reply = observer.request_json("scene")
    assert reply["ok"] and len(reply["scene"]["obstacles"]) == 3, reply  # paper case 1


def test_observer_commands_are_denied_and_change_nothing(
    lab: Lab, operator: Client, observer: Client, watch: Watch
) -> None:
    ready(operator, watch)
    rig = lab.rigs["arm1"]
    scene_before = operator.request_json("scene")
    n_runs, n_journal = len(runs(rig)), len(rig.journal_records())
    bodies: dict[str, object] = {
        "cmd/move": {"target": {"xyz_cm": CASE1_START}},
        "cmd/plan": {"target": {"xyz_cm": CASE1_START}},
        "cmd/scene": {"obstacles": []},  # an empty scene would let a move through obstacle 1
        "cmd/gripper": {"action": "close"},
        "cmd/jog": {"joint": "base", "delta_deg": 5},
    }
    for key in DENIED_FOR_OBSERVERS:
        t0 = time.monotonic()
        with pytest.raises(NoDaemon):  # dropped at the router: no reply, at once
            observer.request_json(key, bodies.get(key), timeout=2.0)
        assert time.monotonic() - t0 < 1.0, f"{key}: the denial took long"
    time.sleep(1.0)  # whatever a request could have started would show by now
    assert watch.mode() == "idle"
    assert operator.request_json("scene") == scene_before
    assert len(runs(rig)) == n_runs, "the fake robot received RUN lines after the denials"
    assert requests_of(lab, observer.zid) == []  # never reached the daemon
    assert len(rig.journal_records()) == n_journal
    # the router's access-control log has each, with the session's id and its login
    for key in DENIED_FOR_OBSERVERS:
        assert any(
            observer.zid in line and "Username(olga)" in line and "unauthorized" in line
            and line.rstrip().endswith(f"labvolt/arm1/{key}")
            for line in lab.router1.output
        ), key  # fmt: skip


def test_observer_estop_stops_a_moving_arm(
    lab: Lab, operator: Client, observer: Client, watch: Watch
) -> None:
    ready(operator, watch)
    rig = lab.rigs["arm1"]
    reply = operator.request_json("cmd/move", {"target": {"xyz_cm": CASE1_GOAL}})
    assert reply["ok"], reply
    n = len(runs(rig))
    wait_for(lambda: len(runs(rig)) >= n + 5, 10, "streaming")
    t_estop = rig.records()[-1]["t"]
    assert observer.request_json("cmd/estop")["ok"]
    watch.wait_mode("estop", 2)
    wait_for(lambda: rig.records()[-1]["t"] > t_estop + 1.5, 5, "the record to catch up")
    late = [t for t, _ in runs(rig) if t > t_estop + 0.3]
    assert late == [], f"RUN lines after the observer's e-stop: {late}"
    # the journal names the observer's session, from Zenoh's source info
    estops = [r for r in requests_of(lab, observer.zid) if r.get("key") == "cmd/estop"]
    assert estops, "the e-stop is not journalled with the observer's Zenoh id"
    with pytest.raises(NoDaemon):
        observer.request_json("cmd/reset", timeout=2.0)  # stopping yes, resuming no
    assert watch.mode() == "estop"
    assert operator.request_json("cmd/reset")["ok"]


def test_operator_can_do_everything(lab: Lab, operator: Client, watch: Watch) -> None:
    ready(operator, watch)
    rig = lab.rigs["arm1"]
    assert operator.request_json("cmd/plan", {"target": {"xyz_cm": CASE1_START}})["ok"]
    assert operator.request_json("cmd/move", {"target": {"xyz_cm": CASE1_START}})["ok"]
    n = len(runs(rig))
    wait_for(lambda: len(runs(rig)) >= n + 3, 10, "streaming")
    assert operator.request_json("cmd/stop")["ok"]
    watch.wait_mode("idle", 10)
    watch.wait_done(operator.request_json("cmd/jog", {"joint": "base", "delta_deg": 1}), 10)
    scene = operator.request_json("scene")["scene"]
    changed = operator.request_json("cmd/scene", scene)
    assert changed["ok"] and changed["scene_version"] >= 2, changed
    assert operator.request_json("cmd/gripper", {"action": "open"})["ok"]
    assert operator.request_json("cmd/estop")["ok"]
    watch.wait_mode("estop", 2)
    assert operator.request_json("cmd/reset")["ok"]
    watch.wait_mode("idle", 5)
    mine = requests_of(lab, operator.zid)
    keys = {r.get("key") for r in mine}
    assert {"cmd/move", "cmd/plan", "cmd/stop", "cmd/jog", "cmd/gripper", "cmd/scene",
            "cmd/estop", "cmd/reset"} <= keys, keys  # fmt: skip
    # behind the router the daemon knows the session, not the login (docs/security.md)
    assert all(r["requester"] == {"user": None, "zid": operator.zid} for r in mine)


@pytest.mark.parametrize("password", ["", "wrong"], ids=["no-credentials", "wrong-password"])
def test_no_credentials_or_a_wrong_password_cannot_connect(lab: Lab, password: str) -> None:
    config = client_config(lab.tmp, "alice", lab.router1.endpoint, password)
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        open_client(config)


def test_an_unknown_user_cannot_connect_nor_a_peer_see_anything(lab: Lab) -> None:
    config = client_config(lab.tmp, "alice", lab.router1.endpoint, "x")
    text = config.read_text().replace('"alice"', '"mallory"')
    config.write_text(text)
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        open_client(config)
    # a peer is never refused at open (it keeps trying): it still sees and reaches nothing
    anonymous = client_config(lab.tmp, "alice", lab.router1.endpoint, "", mode="peer")
    with open_client(anonymous) as peer:
        w = Watch(peer)
        assert not peer.wait_alive(1.0)
        with pytest.raises(NoDaemon):
            peer.request_json("cmd/estop", timeout=1.0)
        assert w.states == [] and w.events == []


def _cli(*args: str, config: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        labvolt_argv(*args, "--zenoh-config", str(config)),
        capture_output=True, text=True, timeout=30, cwd=REPO,
    )  # fmt: skip


def test_cli_with_each_role_config(lab: Lab, operator: Client, watch: Watch) -> None:
    ready(operator, watch)
    denied = _cli("home", config=lab.config("olga"))
    assert denied.returncode == 1 and "access control" in denied.stderr, denied.stderr
    seen = _cli("state", "--json", config=lab.config("olga"))
    assert seen.returncode == 0 and '"mode":"idle"' in seen.stdout.replace(" ", ""), seen
    wrong = _cli("stop", config=lab.config("alice", "wrong"))
    assert wrong.returncode == 3 and "refused this login" in wrong.stderr, wrong.stderr
    done = _cli("stop", config=lab.config("alice"))
    assert done.returncode == 0, done.stderr

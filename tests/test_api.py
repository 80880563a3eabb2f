"""The Zenoh API, request by request: every error code of docs/api.md produced by a real
request over a real Zenoh session (the daemon and the fake robot as processes, 9600 baud),
each answered, none moving the arm (the fake robot's record shows no RUN it caused); and
the requests that do move it: home from `fault`, jog, gripper; `scene` get/set, `plan`."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from daemon.wire.client import Client
from drivers.labvolt5250.model import ArmModel
from tests.conftest import STARTUP_S, Rig, Watch, home, runs, wait_for

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

ARM = ArmModel()
CASE1_GOAL = [54.521, 20.685, 15.028]
XYZ = {"target": {"xyz_cm": CASE1_GOAL}}


def refusal(rig: Rig, client: Client, key: str, body: Any) -> dict[str, str]:
    """Send a request that must be refused; prove it was answered and sent no RUN."""
    before = len(runs(rig))
    reply = client.request_json(key, body)
    assert reply["ok"] is False, reply
    assert reply["error"]["message"], reply
    time.sleep(0.15)  # a RUN it caused would be on the wire (and in the record) by now
    assert len(runs(rig)) == before, f"{key} {body!r} was refused but moved the arm"
    return dict(reply["error"])


def refuse(rig: Rig, client: Client, key: str, body: Any) -> str:
    return refusal(rig, client, key, body)["code"]


def test_invalid_requests_and_planning_refusals(rig: Rig, client: Client) -> None:
    watch = Watch(client)
    # before REMOTE is answered, the right answer is link_down
    watch.wait_mode("unhomed", STARTUP_S)
    assert refuse(rig, client, "cmd/move", XYZ) == "not_homed"
    home(client, watch)
    bad = [
        "{not json",
        '{"target": {"xyz_cm": [1, 2, NaN]}}',
        {"target": {"xyz_cm": CASE1_GOAL}, "optoins": {}},  # a misspelt field
        {"target": {"xyz_cm": CASE1_GOAL, "joints_deg": {"base": 0, "shoulder": 90,
                                                          "elbow": 0, "wrist_pitch": 0}}},
        {"target": {"xyz_cm": CASE1_GOAL}, "options": {"speed_scale": 0}},
    ]  # fmt: skip
    for body in bad:
        assert refuse(rig, client, "cmd/move", body) == "invalid_request", body
    assert refuse(rig, client, "cmd/jog", {"joint": "knee", "delta_deg": 1}) == "invalid_request"
    assert refuse(rig, client, "cmd/gripper", {"action": "wave"}) == "invalid_request"
    assert refuse(rig, client, "cmd/move", {"target": {"xyz_cm": [200, 0, 0]}}) == "unreachable"
    # refusals name the goal and what is wrong with it, for a person
    far = refusal(rig, client, "cmd/move", {"target": {"xyz_cm": [200, 0, 0], "pitch_deg": -90}})
    assert far["code"] == "unreachable", far
    assert "the goal (200, 0, 0) cm is out of reach" in far["message"]
    assert "beyond the" in far["message"]  # and by how far, in cm
    folded = refusal(rig, client, "cmd/plan", {"target": {"xyz_cm": [1, 2, 3], "pitch_deg": -90}})
    assert folded["code"] == "joint_limit", folded
    assert "the goal (1, 2, 3) cm with the tool pitched at -90 deg" in folded["message"]
    assert "wrist_pitch" in folded["message"] and "deg beyond" in folded["message"]
    near = refusal(rig, client, "cmd/plan", {"target": {"xyz_cm": [1, 2, 3]}})
    # folded in, some pitch reaches it within the limits: the goal is fine, no path is found
    assert near["code"] == "no_path" and "the goal (1, 2, 3) cm" in near["message"], near
    over = {"target": {"joints_deg": {"base": 0, "shoulder": 150, "elbow": 0, "wrist_pitch": 0}}}
    assert refuse(rig, client, "cmd/move", over) == "joint_limit"
    assert refuse(rig, client, "cmd/plan", over) == "joint_limit"
    inside = {"target": {"xyz_cm": [38.17, -23.75, 27.15]}}  # case 1's first sphere
    assert refuse(rig, client, "cmd/move", inside) == "collision"

    # a goal enclosed by six spheres: clear itself, but no path reaches it
    goal = np.array([30.0, 10.0, 20.0])
    cage = [
        {"center_cm": list(goal + s * 6.5 * e), "diameter_cm": 10.8}
        for e in np.eye(3)
        for s in (1.0, -1.0)
    ]
    assert client.request_json("cmd/scene", {"obstacles": cage})["ok"]
    assert client.request_json("scene")["scene"]["obstacles"][0]["diameter_cm"] == 10.8
    reply = client.request_json("cmd/move", {"target": {"xyz_cm": list(goal)}})
    assert reply["error"]["code"] == "no_path", reply
    assert refuse(rig, client, "cmd/scene", {"obstacles": [{"center_cm": [1, 2]}]}) == (
        "invalid_request"
    )
    assert client.request_json("cmd/scene", {"obstacles": []})["ok"]
    assert client.request_json("scene")["scene"]["obstacles"] == []

    # cmd/plan plans only: a plan comes back, nothing moves, the mode stays idle
    n = len(runs(rig))
    plan = client.request_json("cmd/plan", {"target": {"xyz_cm": list(goal)}})
    assert plan["ok"] and plan["plan"]["control_points_cm"][-1] == list(goal), plan
    assert plan["plan"]["length_cm"] > 0 and plan["plan"]["duration_s"] > 0
    time.sleep(0.2)
    assert len(runs(rig)) == n and watch.mode() == "idle"

    # busy, then estop_active, then link_down
    assert client.request_json("cmd/move", {"target": {"xyz_cm": list(goal)}})["ok"]
    watch.wait_mode("moving", 5)
    assert client.request_json("cmd/move", XYZ)["error"]["code"] == "busy"
    assert client.request_json("cmd/home")["error"]["code"] == "busy"
    assert client.request_json("cmd/estop")["ok"]
    watch.wait_mode("estop", 5)
    time.sleep(0.2)  # a RUN sent just before the e-stop may still be on the 9600-baud wire
    assert refuse(rig, client, "cmd/move", XYZ) == "estop_active"
    assert refuse(rig, client, "cmd/jog", {"joint": "base", "delta_deg": 2}) == "estop_active"
    assert client.request_json("cmd/reset")["ok"]
    watch.wait_mode("idle", 5)
    rig.inject("drop:3")
    wait_for(lambda: watch.mode() == "fault", 5, "link-loss fault")
    assert refuse(rig, client, "cmd/move", XYZ) == "link_down"
    assert refuse(rig, client, "cmd/gripper", {"action": "open"}) == "link_down"
    watch.wait_event("connected", 15, homing_kept=True)  # reconnected; the fault stays
    assert refuse(rig, client, "cmd/move", XYZ) == "fault"
    assert client.request_json("cmd/reset")["ok"]
    watch.wait_mode("idle", 5)  # re-synced to the measured counts


def test_following_error_faults_and_home_clears_it(rig: Rig, client: Client) -> None:
    watch = Watch(client)
    home(client, watch)
    fault_seen: list[float] = []
    client.subscribe_json(
        "events", lambda e: fault_seen.append(time.time()) if e["kind"] == "fault" else None
    )
    assert client.request_json("cmd/move", XYZ)["ok"]
    wait_for(lambda: len(runs(rig)) >= 3, 10, "streaming")
    rig.inject("stuck:base:2s")
    st = watch.wait_mode("fault", 5)
    assert st["fault"]["code"] == "following_error" and "base" in st["fault"]["message"]
    assert "following" in st["fault"]["message"]
    assert fault_seen
    wait_for(lambda: any("STOP" in r.get("rx", "").upper() for r in rig.records()), 3, "STOP")
    # the stream stopped within a tick: the record's clock vs ours, via the fake's own `t`
    t_fake, t_here = rig.state()["t"], time.time()
    offset = t_here - t_fake
    last_run = runs(rig)[-1][0] + offset
    assert last_run <= fault_seen[0] + 0.1 + 0.06, (last_run, fault_seen[0])
    assert "motion_aborted" in watch.kinds()
    assert refuse(rig, client, "cmd/move", XYZ) == "fault"
    time.sleep(2.0)  # the base follows again
    assert client.request_json("cmd/home")["ok"]
    watch.wait_mode("idle", 15)
    assert st["fault"] is not None and watch.states[-1]["fault"] is None

    # jog: one joint by a small angle, through the same checked stream
    before = watch.states[-1]["joints_deg"]
    assert client.request_json("cmd/jog", {"joint": "base", "delta_deg": 5})["ok"]
    wait_for(lambda: watch.kinds().count("motion_done") >= 1, 20, "jog done")
    after = watch.wait_mode("idle", 5)["joints_deg"]
    assert abs(after["base"] - before["base"] - 5) < 0.1
    assert abs(after["shoulder"] - before["shoulder"]) < 0.1
    assert client.request_json("cmd/jog", {"joint": "wrist_roll", "delta_deg": -8})["ok"]
    wait_for(lambda: watch.kinds().count("motion_done") >= 2, 20, "roll done")
    roll = watch.wait_mode("idle", 5)["joints_deg"]["wrist_roll"]
    assert abs(roll - (after["wrist_roll"] - 8)) < 0.1
    assert client.request_json("cmd/jog", {"joint": "base", "delta_deg": 50})["ok"] is False

    # gripper: to a width, then open; the fake robot's own counts agree
    lim = ARM.limits.gripper_mm
    assert client.request_json("cmd/gripper", {"mm": 20.0})["ok"]
    wait_for(lambda: watch.kinds().count("motion_done") >= 3, 20, "gripper done")
    assert abs(watch.wait_mode("idle", 5)["gripper_mm"] - 20.0) < 0.1
    assert client.request_json("cmd/gripper", {"action": "open"})["ok"]
    wait_for(lambda: watch.kinds().count("motion_done") >= 4, 20, "gripper open")
    assert abs(watch.wait_mode("idle", 5)["gripper_mm"] - lim.high) < 0.1
    wait_for(
        lambda: abs(ARM.from_counts(rig.state()["counts"]).gripper_mm - lim.high) < 0.1,
        3,
        "the fake robot's gripper open",
    )
    too_wide = {"mm": lim.high + 5}
    assert refuse(rig, client, "cmd/gripper", too_wide) == "joint_limit"


def test_each_client_subcommand_says_what_it_does(capsys: pytest.CaptureFixture[str]) -> None:
    """Its own description, its defaults, examples and the exit statuses, in --help."""
    from cli.commands.common import EXIT_STATUSES
    from cli.main import COMMANDS, main

    seen = set()
    for name in COMMANDS:
        with pytest.raises(SystemExit):
            main([name, "--help"])
        text = capsys.readouterr().out
        description = text.split("\n\n")[1]
        seen.add(description)
        assert "examples:" in text and f"labvolt {name}" in text.split("examples:")[1], name
        assert EXIT_STATUSES in text, name
        if name not in ("plan", "scene"):
            assert "(default:" in text, name
    assert len(seen) == len(COMMANDS)

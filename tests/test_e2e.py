"""End to end: real Zenoh sessions on loopback, the daemon and the fake robot as processes,
a real pty at 9600 baud. What the fake robot records is the ground truth."""

from __future__ import annotations

import time

import numpy as np
import pytest

from daemon.client import Client
from daemon.journal import read_records
from drivers.labvolt5250.model import ArmModel
from tests.conftest import Rig, Watch, home, runs, wait_for

ARM = ArmModel()
CASE1_GOAL = [54.521, 20.685, 15.028]
CASE2_GOAL = [21.62, -27.067, 20.614]


@pytest.mark.parametrize(
    ("rig", "goal"),
    [("paper_case1.toml", CASE1_GOAL), ("paper_case2.toml", CASE2_GOAL)],
    indirect=["rig"],
    ids=["case1", "case2"],
)
def test_paper_goal_is_reached_safely(rig: Rig, client: Client, goal: list[float]) -> None:
    watch = Watch(client)
    home(client, watch)
    reply = client.request("cmd/move", {"target": {"xyz_cm": goal}})
    assert reply["ok"], reply
    mid = reply["motion_id"]
    assert reply["plan"]["arm_clearance_cm"] >= 0
    wait_for(lambda: "motion_done" in watch.kinds(), 40, "motion_done")
    final = watch.wait_mode("idle", 5)
    assert np.linalg.norm(np.array(final["tcp_cm"]) - goal) < 0.05  # 0.5 mm

    # ground truth: the fake robot's own counts, collisions and every RUN on the wire
    def fake_tcp_error() -> float:
        counts = [r["counts"] for r in rig.records() if "counts" in r][-1]
        return float(np.linalg.norm(ARM.fk(ARM.from_counts(counts)) - goal))

    wait_for(lambda: fake_tcp_error() < 0.05, 5, "the fake robot's record at the goal")
    recs = rig.records()
    assert not [r for r in recs if "collision" in r]
    lo_hi = ARM.count_ranges()
    for _, counts in runs(rig):
        assert all(lo <= c <= hi for c, (lo, hi) in zip(counts, lo_hi, strict=True))
        ARM.check_limits(ARM.from_counts(counts))
    assert "motion_started" in watch.kinds()
    journal = list(read_records(rig.journal))
    kinds = {(r["kind"], r.get("motion_id")) for r in journal}
    assert ("plan", mid) in kinds and ("motion_done", mid) in kinds
    assert any(
        r["kind"] == "request" and r["key"] == "cmd/move" and r["requester"] for r in journal
    )


def test_estop_during_a_move_stops_the_stream(rig: Rig, client: Client) -> None:
    watch = Watch(client)
    home(client, watch)
    assert client.request("cmd/move", {"target": {"xyz_cm": CASE1_GOAL}})["ok"]
    wait_for(lambda: len(runs(rig)) >= 10, 10, "streaming")
    t_estop = rig.records()[-1]["t"]
    assert client.request("cmd/estop")["ok"]
    watch.wait_mode("estop", 2)
    period = 0.1

    def stop_seen() -> bool:  # the record is written in blocks: wait for it
        return any("STOP" in r.get("rx", "").upper() for r in rig.records())

    wait_for(stop_seen, 5, "STOP in the fake robot's record")
    time.sleep(1.0)
    wait_for(lambda: rig.records()[-1]["t"] > t_estop + 1.0, 5, "the record to catch up")
    late = [t for t, _ in runs(rig) if t > t_estop + 2 * period + 0.07]
    assert late == [], f"RUN lines after the e-stop: {late}"
    reply = client.request("cmd/move", {"target": {"xyz_cm": CASE2_GOAL}})
    assert reply["error"]["code"] == "estop_active"
    assert client.request("cmd/reset")["ok"]
    st = watch.wait_mode("idle", 5)
    assert st["setpoint_deg"] == st["joints_deg"]  # re-synced: no jump after the reset
    assert "motion_aborted" in watch.kinds() and "reset" in watch.kinds()

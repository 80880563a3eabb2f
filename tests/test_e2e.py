"""End to end: real Zenoh sessions on loopback, the daemon and the fake robot as processes,
a real pty at 9600 baud. What the fake robot records is the ground truth."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from daemon.client import Client
from daemon.journal import read_records
from drivers.labvolt5250.model import ArmModel
from tests.conftest import Rig, wait_for

ARM = ArmModel()
CASE1_GOAL = [54.521, 20.685, 15.028]
CASE2_GOAL = [21.62, -27.067, 20.614]


class Watch:
    """Everything the daemon publishes, collected from a Zenoh subscriber."""

    def __init__(self, client: Client) -> None:
        self.lock = threading.Lock()
        self.states: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        client.subscribe("state", self._state)
        client.subscribe("events", self._event)

    def _state(self, s: dict[str, Any]) -> None:
        with self.lock:
            self.states.append(s)

    def _event(self, e: dict[str, Any]) -> None:
        with self.lock:
            self.events.append(e)

    def mode(self) -> str | None:
        with self.lock:
            return self.states[-1]["mode"] if self.states else None

    def wait_mode(self, mode: str, timeout: float = 30) -> dict[str, Any]:
        wait_for(lambda: self.mode() == mode, timeout, f"mode {mode} (now {self.mode()})")
        return self.states[-1]

    def kinds(self) -> list[str]:
        with self.lock:
            return [e["kind"] for e in self.events]


@pytest.fixture
def client(rig: Rig) -> Iterator[Client]:
    c = Client(connect=[rig.endpoint])
    try:
        assert c.wait_alive(15), "the daemon's liveliness token never appeared"
        yield c
    finally:
        c.close()


def home(client: Client, watch: Watch) -> None:
    watch.wait_mode("unhomed", 15)
    assert client.request("cmd/home")["ok"]
    watch.wait_mode("idle", 15)


def runs(rig: Rig) -> list[tuple[float, list[int]]]:
    out = []
    for r in rig.records():
        rx = r.get("rx", "")
        if rx.upper().startswith("RUN"):
            f = rx.split()
            out.append((r["t"], [int(v) for v in f[3:9]]))
    return out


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


def test_every_refusal_is_answered_and_moves_nothing(rig: Rig, client: Client) -> None:
    watch = Watch(client)
    watch.wait_mode("unhomed", 15)

    def refused(key: str, body: Any) -> str:
        reply = client.request(key, body)
        assert reply["ok"] is False, reply
        assert reply["error"]["message"]
        return str(reply["error"]["code"])

    xyz = {"target": {"xyz_cm": CASE1_GOAL}}
    assert refused("cmd/move", xyz) == "not_homed"
    home(client, watch)
    assert refused("cmd/move", "{not json") == "invalid_request"
    assert refused("cmd/move", '{"target": {"xyz_cm": [1, 2, NaN]}}') == "invalid_request"
    assert refused("cmd/move", {"target": {"xyz_cm": [200, 0, 0]}}) == "unreachable"
    inside = {"target": {"xyz_cm": [38.17, -23.75, 27.15]}}  # case 1's first sphere
    assert refused("cmd/move", inside) == "collision"
    bad_joint = {"target": {"joints_deg": {"base": 0, "shoulder": 150, "elbow": 0,
                                           "wrist_pitch": 0}}}  # fmt: skip
    assert refused("cmd/move", bad_joint) == "joint_limit"
    n_runs = len(runs(rig))
    assert n_runs == 0  # nothing refused ever reached the wire
    assert client.request("cmd/move", xyz)["ok"]
    watch.wait_mode("moving", 5)
    assert refused("cmd/move", xyz) == "busy"
    assert client.request("cmd/estop")["ok"]
    watch.wait_mode("estop", 5)
    assert refused("cmd/move", xyz) == "estop_active"
    assert client.request("cmd/reset")["ok"]
    watch.wait_mode("idle", 5)
    rig.inject("drop:3")
    wait_for(lambda: watch.mode() == "fault", 5, "link-loss fault")
    assert refused("cmd/move", xyz) == "link_down"
    watch.wait_mode("idle", 15)  # reconnected, re-synced to the measured counts
    kinds = watch.kinds()
    assert "connected" in kinds[kinds.index("disconnected") :]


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

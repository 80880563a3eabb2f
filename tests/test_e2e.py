"""End to end: real Zenoh sessions on loopback, the daemon and the fake robot as processes,
a real pty at 9600 baud. What the fake robot records is the ground truth."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cli.launch import daemon_argv, stop_process
from daemon.journal import read_records
from daemon.wire.client import Client
from daemon.wire.schema import MoveRequest, Target
from drivers.labvolt5250.model import ArmModel
from tests.conftest import REPO, STARTUP_S, Rig, Watch, free_port, home, runs, wait_for

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

ARM = ArmModel()
CASE1_GOAL = [54.521, 20.685, 15.028]
CASE2_GOAL = [21.62, -27.067, 20.614]
CASE1_START = [22.26, -32.88, 25.56]
CASE2_START = [45.087, 16.498, 25.399]


def _move_and_arrive(client: Client, watch: Watch, xyz: list[float]) -> str:
    """Through the typed client: a MoveRequest in, a Reply out."""
    done = watch.kinds().count("motion_done")
    x, y, z = xyz
    reply = client.move(MoveRequest(target=Target(xyz_cm=(x, y, z))))
    assert reply.ok and reply.motion_id is not None and reply.plan is not None, reply
    assert reply.plan.arm_clearance_cm is not None and reply.plan.arm_clearance_cm >= 0
    wait_for(lambda: watch.kinds().count("motion_done") > done, 40, "motion_done")
    final = watch.wait_mode("idle", 5)
    assert np.linalg.norm(np.array(final["tcp_cm"]) - xyz) < 0.05  # 0.5 mm
    return reply.motion_id


@pytest.mark.parametrize(
    ("rig", "start", "goal"),
    [
        ("paper_case1.toml", CASE1_START, CASE1_GOAL),
        ("paper_case2.toml", CASE2_START, CASE2_GOAL),
    ],
    indirect=["rig"],
    ids=["case1", "case2"],
)
def test_paper_goal_is_reached_safely(
    rig: Rig, client: Client, start: list[float], goal: list[float]
) -> None:
    """From the home pose to the paper's start, then the paper's problem: start to goal
    through its obstacles (which the daemon plans with the whole arm)."""
    watch = Watch(client)
    home(client, watch)
    _move_and_arrive(client, watch, start)
    mid = _move_and_arrive(client, watch, goal)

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
    # (the journal's writer thread commits a moment after the event is published)
    wait_for(
        lambda: (
            ("motion_done", mid)
            in {(r["kind"], r.get("motion_id")) for r in read_records(rig.journal)}
        ),
        5,
        "motion_done in the journal",
    )
    journal = list(read_records(rig.journal))
    kinds = {(r["kind"], r.get("motion_id")) for r in journal}
    assert ("plan", mid) in kinds and ("motion_done", mid) in kinds
    assert any(
        r["kind"] == "request" and r["key"] == "cmd/move" and r["requester"] for r in journal
    )


def test_estop_during_a_move_stops_the_stream(rig: Rig, client: Client) -> None:
    watch = Watch(client)
    home(client, watch)
    assert client.request_json("cmd/move", {"target": {"xyz_cm": CASE1_GOAL}})["ok"]
    wait_for(lambda: len(runs(rig)) >= 10, 10, "streaming")
    t_estop = rig.records()[-1]["t"]
    assert client.request_json("cmd/estop")["ok"]
    watch.wait_mode("estop", 2)
    period = 0.1

    def stop_seen() -> bool:  # the record is written in blocks: wait for it
        return any("STOP" in r.get("rx", "").upper() for r in rig.records())

    wait_for(stop_seen, 5, "STOP in the fake robot's record")
    time.sleep(1.0)
    wait_for(lambda: rig.records()[-1]["t"] > t_estop + 1.0, 5, "the record to catch up")
    late = [t for t, _ in runs(rig) if t > t_estop + 2 * period + 0.07]
    assert late == [], f"RUN lines after the e-stop: {late}"
    reply = client.request_json("cmd/move", {"target": {"xyz_cm": CASE2_GOAL}})
    assert reply["error"]["code"] == "estop_active"
    assert client.request_json("cmd/reset")["ok"]
    st = watch.wait_mode("idle", 5)
    assert st["setpoint_deg"] == st["joints_deg"]  # re-synced: no jump after the reset
    # events travel apart from the reply and the state: on a loaded machine a moment later
    watch.wait_event("motion_aborted", 2)
    watch.wait_event("reset", 2)


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in path.read_text().split()] if path.exists() else []


def _fake_child(pid: int) -> tuple[int, Path] | None:
    """The child of `pid` that runs the fake robot and its `--link` (a child just forked,
    not yet exec'd, still has its parent's command line: it is passed over until it has)."""
    for child in _children(pid):
        with contextlib.suppress(OSError):
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
            if b"--link" in cmdline:
                return child, Path(cmdline[cmdline.index(b"--link") + 1].decode())
    return None


def test_daemon_fake_runs_its_own_fake_robot_and_cleans_up(tmp_path: Path) -> None:
    """`labvolt daemon --fake` as a user starts it: its child fake robot on a pty, emulating
    the controller of the daemon's config, a move to a paper goal seen in the child's record,
    and after SIGINT neither the child nor its pty's symlink is left."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    record = tmp_path / "record.jsonl"
    config = tmp_path / "labvolt.toml"
    config.write_text("[controller]\nhardhome_steps = 3\n", encoding="utf-8")  # default: 6
    daemon = subprocess.Popen(
        daemon_argv(
            fake=True,
            listen=endpoint,
            journal=tmp_path / "journal.jsonl",
            log_file=tmp_path / "log",
            scene=REPO / "scenes" / "paper_case2.toml",
            fake_record=record,
            config=config,
        ),
        env={**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")},
    )
    client = None
    try:
        fake_pid, link = wait_for(lambda: _fake_child(daemon.pid), STARTUP_S, "the fake robot")
        wait_for(link.exists, STARTUP_S, "the fake robot's pty link")
        client = Client(connect=[endpoint])
        assert client.wait_alive(STARTUP_S), "the daemon's liveliness token never appeared"
        watch = Watch(client)
        watch.wait_mode("unhomed", STARTUP_S)
        assert client.request_json("cmd/home")["ok"]
        watch.wait_mode("idle", 20)  # the fake's HARDHOME takes its default 3 s
        # the child sent as many >STEP lines as the daemon's config says, and the daemon
        # published them as steps of that many
        steps = [r["tx"] for r in _records(record) if r.get("tx", "").startswith(">STEP")]
        assert steps == [">STEP 1", ">STEP 2", ">STEP 3"]
        with watch.lock:
            totals = [e["details"]["total"] for e in watch.events if e["kind"] == "homing_progress"]
        assert totals == [3, 3, 3]
        reply = client.request_json("cmd/move", {"target": {"xyz_cm": CASE2_GOAL}})
        assert reply["ok"], reply
        wait_for(lambda: "motion_done" in watch.kinds(), 40, "motion_done")

        def at_goal() -> bool:
            counts = [r["counts"] for r in _records(record) if "counts" in r]
            tcp = ARM.fk(ARM.from_counts(counts[-1])) if counts else np.full(3, np.inf)
            return bool(np.linalg.norm(tcp - CASE2_GOAL) < 0.05)

        wait_for(at_goal, 5, "the child fake robot's record at the goal")
        assert not [r for r in _records(record) if "collision" in r]
    finally:
        if client is not None:
            client.close()
        daemon.send_signal(signal.SIGINT)
        try:
            code = daemon.wait(15)
        finally:
            stop_process(daemon)
    assert code == 0
    assert not Path(f"/proc/{fake_pid}").exists(), "the fake robot outlived the daemon"
    assert not link.exists() and not link.parent.exists(), "the fake robot's pty link is left"


def _records(path: Path) -> list[dict[str, Any]]:
    out = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out

"""The pick-and-place example end to end: scenes/pick_place_case1.toml run by the daemon
against the fake robot, whose scene holds the 2 cm cube at case 1's start. The fake robot's
record is the ground truth: the cube ends at case 1's goal within 2 mm, and neither the arm
nor the cube touched anything. The journal alone gives the report of every carrying move."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from cli.launch import labvolt_argv
from daemon.task_file import load_task
from tests.conftest import REPO, Watch, home, rig_with_client

pytestmark = pytest.mark.process
GOAL = np.array([54.521, 20.685, 15.028])  # case 1's goal: the place point


def test_the_cube_is_picked_carried_through_the_spheres_and_placed(tmp_path: Path) -> None:
    with rig_with_client(tmp_path, scene="paper_case1_cube.toml") as (rig, client):
        watch = Watch(client)
        home(client, watch)
        task = load_task(REPO / "scenes" / "pick_place_case1.toml")
        reply = client.request_json("cmd/task", json.loads(task.model_dump_json()), timeout=30)
        assert reply["ok"], reply
        ended = watch.wait_event("task_ended", 240, run_id=reply["run_id"])["details"]
        assert ended["outcome"] == "done", ended
        records = rig.records()
        journal = rig.journal_records()
    objects = [r["object"] for r in records if "object" in r]
    changes = [o["change"] for o in objects if o["change"] != "held"]
    assert changes == ["placed", "grasped", "released"], changes
    final = np.array(objects[-1]["center_cm"])
    error_mm = float(np.linalg.norm(final - GOAL)) * 10
    assert error_mm < 2.0, (final, error_mm)
    assert [r for r in records if "collision" in r] == []  # neither the arm nor the cube
    gripped = [r for r in journal if r["kind"] == "gripped"]
    assert len(gripped) == 1 and abs(gripped[0]["width_mm"] - 20.0) < 0.5, gripped
    argv = labvolt_argv(
        "report", "--journal", str(rig.journal), "--task", reply["run_id"], "--json"
    )
    out = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert out.returncode == 0, out.stderr
    lines = [json.loads(line) for line in out.stdout.splitlines()]
    moves = [x for x in lines if "motion_id" in x and x["planned"]["length_cm"] > 0]
    assert moves, lines
    for m in moves:  # executed as planned: the arm follows the streamed setpoints
        planned, executed = m["planned"], m["executed"]
        assert abs(executed["length_cm"] - planned["length_cm"]) < 0.01 * planned["length_cm"], m
    # the held cube's clearance from its 50 Hz samples: centre to each sphere's surface, less
    # its half-diagonal (a bound: the cube's nearest point is no nearer)
    held = np.array([o["center_cm"] for o in objects if o["change"] == "held"])
    scene = [r for r in journal if r["kind"] == "scene"][-1]["obstacles"]
    c = np.array([o["center_cm"] for o in scene])
    r = np.array([o["diameter_cm"] / 2 for o in scene])
    cube_gap = float((np.linalg.norm(held[:, None] - c[None], axis=2) - r).min()) - np.sqrt(3)
    assert cube_gap > 0, cube_gap
    arm_gap = min(p["arm_clearance_cm"] for p in journal if p["kind"] == "plan")
    print(
        f"pick and place: cube error {error_mm:.3f} mm, cube clearance >= {cube_gap:.2f} cm, "
        f"arm clearance (planned, whole arm) {arm_gap:.2f} cm"
    )
    for x in lines:
        print(json.dumps(x))

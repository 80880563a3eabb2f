"""docs/client.md's example program, run as it is written against a fake robot and a daemon
(the endpoint through LABVOLT_ENDPOINT, as the example reads it); and the Motion handle's
wait, cancel and refusal, the latest state and a subscription's `with` block, in process."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from daemon.wire.client import Client
from daemon.wire.events import Event, motion_id_of
from daemon.wire.schema import JogRequest, MoveRequest, Target
from tests.conftest import REPO, make_rig, rig_with_client

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

DOC = REPO / "docs" / "client.md"
GOAL = (54.521, 20.685, 15.028)


def example() -> str:
    """The code block under "A complete example"."""
    found = re.search(r"## A complete example.*?```python\n(.*?)```", DOC.read_text(), re.S)
    assert found is not None, "docs/client.md has no example block"
    return found.group(1)


def run_example(endpoint: str, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    program = tmp_path / "example.py"
    program.write_text(example())
    env = {**os.environ, "LABVOLT_ENDPOINT": endpoint, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, str(program)], cwd=tmp_path, env=env, capture_output=True, text=True,
        timeout=240,
    )  # fmt: skip


@pytest.mark.timeout(300)
def test_the_example_in_docs_client_md_runs(tmp_path: Path) -> None:
    with make_rig(tmp_path) as rig:
        r = run_example(rig.endpoint, tmp_path)
    print(r.stdout)  # what docs/client.md shows (pytest -s)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == "home: homed"
    moves = [line for line in lines if line.startswith("move to ")]
    assert [m.split(":")[0] for m in moves] == ["move to start", "move to goal"]
    for m in moves:
        assert re.search(r"tool point [\d.]+ cm from the measured pose \(whole arm clear", m)
    assert lines.count("  done") == 2
    assert "motion_started" in r.stdout and "motion_done" in r.stdout  # the subscription
    assert "refused as expected (unreachable)" in r.stdout
    assert "  its outcome: refused" in lines
    assert "state: mode idle" in r.stdout
    tool = next(line for line in lines if line.startswith("  tool point"))
    xyz = [float(v) for v in tool.split()[2:5]]
    assert all(abs(a - b) < 0.1 for a, b in zip(xyz, GOAL, strict=True)), tool  # at the goal


@pytest.mark.timeout(180)
def test_a_motion_handle_waits_cancels_and_says_a_refusal(tmp_path: Path) -> None:
    with rig_with_client(tmp_path) as (_, c):
        assert c.wait_ready(20)
        refused = c.move(MoveRequest(target=Target(xyz_cm=GOAL)))  # before homing
        assert not refused.ok and refused.error is not None
        outcome = refused.wait(0)
        assert (outcome.kind, outcome.code) == ("refused", "not_homed")
        assert outcome.message.startswith("refused (not_homed): ") and not outcome.ok

        homing = c.home()
        with pytest.raises(TimeoutError):
            homing.wait(0.01)  # homing takes longer than that
        assert homing.wait(60).ok and homing.done()

        state = c.latest_state()
        assert state is not None and state.mode == "idle"

        seen: list[Event] = []
        got = threading.Event()

        def on_event(e: Event) -> None:
            seen.append(e)
            got.set()

        with c.on_events(on_event) as sub:
            move = c.move(MoveRequest(target=Target(xyz_cm=GOAL)))
            assert move.ok and move.motion_id is not None and move.plan is not None
            time.sleep(1.0)
            assert move.cancel().ok
            ended = move.wait(20)
            assert (ended.kind, ended.code, str(ended)) == (
                "aborted",
                "stopped",
                "aborted: stop requested",
            ), ended
            assert ended.event is not None and motion_id_of(ended.event) == move.motion_id
            assert got.wait(5)
        assert sub not in c._subs  # closed by its `with` block
        n = len(seen)
        jog = c.jog(JogRequest(joint="base", delta_deg=3))
        assert jog.wait(20).ok
        assert len(seen) == n  # the closed subscription got nothing more
        assert move.cancel().ok  # an ended motion: nothing to stop, nothing sent


def test_a_client_with_no_daemon_is_not_ready() -> None:
    from tests.conftest import free_port

    with Client(connect=[f"tcp/127.0.0.1:{free_port()}"]) as c:
        t0 = time.monotonic()
        assert not c.wait_ready(0.5)
        assert time.monotonic() - t0 < 3

"""The daemon at rest, against the fake robot over a real pty: fewer ticks while nothing is
asked and the arm stands still (a GET POS and a `state` each), and a move from rest that
starts at once, streamed at the full rate."""

from __future__ import annotations

import time

import pytest

from daemon.wire.client import Client
from tests.conftest import QUICK_MOTIONS, Rig, Watch, wait_for

pytestmark = [
    pytest.mark.process,
    pytest.mark.rig_args(env={**QUICK_MOTIONS, "LABVOLT_CONTROL__REST_AFTER_S": "0.5"}),
]
CASE1_GOAL = [54.521, 20.685, 15.028]


def _rate_hz(watch: Watch, seconds: float) -> tuple[float, list[int]]:
    with watch.lock:
        n0 = len(watch.states)
    time.sleep(seconds)
    with watch.lock:
        got = watch.states[n0:]
    return len(got) / seconds, [s["seq"] for s in got]


def _get_pos_lines(rig: Rig, since_s: float) -> int:
    return sum(1 for r in rig.records() if r.get("rx") == "GET POS" and r["t"] >= since_s)


def test_at_rest_the_loop_ticks_slower_and_a_move_from_rest_runs_at_the_full_rate(
    homed: tuple[Rig, Client, Watch],
) -> None:
    rig, client, watch = homed
    time.sleep(1.0)  # rest_after_s = 0.5: at rest by now
    rest_hz, seqs = _rate_hz(watch, 3.0)
    assert rest_hz <= 3.0, rest_hz  # 2 Hz (rest_rate_hz), not the 10 Hz of the full rate
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # every tick published, no gap
    assert watch.mode() == "idle"
    t_fake = rig.records()[-1]["t"]
    time.sleep(2.0)
    assert _get_pos_lines(rig, t_fake) <= 6  # the controller is read at the rest rate too
    sent = time.monotonic()
    reply = client.request_json("cmd/move", {"target": {"xyz_cm": CASE1_GOAL}})
    assert reply["ok"], reply  # planned from the reading taken at rest: fresh enough
    started = watch.wait_event("motion_started", motion_id=reply["motion_id"])
    assert started
    assert time.monotonic() - sent < 5.0
    moving_hz, _ = _rate_hz(watch, 1.0)
    assert moving_hz >= 6.0, moving_hz  # the full rate while it moves
    watch.wait_done(reply)
    assert watch.kinds().count("motion_done") == 1
    wait_for(lambda: watch.mode() == "idle", 10, "idle after the move")

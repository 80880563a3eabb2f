"""The arm does only what the daemon says it does: replace, stop, home and e-stop under races,
against the real daemon and fake robot (processes, a real pty at 9600 baud, Zenoh on
loopback). Each test replays a finding of a hostile test of the daemon; the same findings are
shrunk examples of the loop core's state machine (tests/test_loop_core_states.py)."""

from __future__ import annotations

import os
import random
import signal
import threading
import time

import pytest

from daemon.wire.client import Client
from tests.conftest import Rig, Watch, wait_for
from tests.fixtures_races import (
    CASE1_GOAL,
    ask,
    code,
    move,
    replace_while_moving,
    rx_lines,
    settle,
    slot_is_free,
    stop_during_replacement_plan,
)

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions


# (each moment a trial of its own, on a daemon of its own: the suite's workers share them out)
@pytest.mark.parametrize("after_s", [1.0, 0.5, 1.5])
def test_a_replacement_while_moving_runs_only_if_answered_ok_and_leaks_nothing(
    homed: tuple[Rig, Client, Watch], after_s: float
) -> None:
    rig, client, watch = homed
    trial = replace_while_moving(rig, client, watch, after_s)
    assert trial.replies["move"] == "ok", trial
    assert trial.clean, trial
    assert "protocol" not in str(watch.events)


@pytest.mark.parametrize("stop_after_s", [0.1, 0.2, 0.3])
def test_a_stop_during_a_replacement_s_plan_lets_nothing_move_after_its_reply(
    homed: tuple[Rig, Client, Watch], stop_after_s: float
) -> None:
    rig, client, watch = homed
    other = Client(connect=[rig.endpoint])
    try:
        assert other.wait_alive(15)
        trial = stop_during_replacement_plan(rig, client, other, watch, stop_after_s)
        assert trial.replies["stop"] == "ok", trial
        assert trial.clean, trial
    finally:
        other.close()


def test_home_is_refused_during_a_motion_and_nothing_resumes_after_homing(
    homed: tuple[Rig, Client, Watch],
) -> None:
    rig, client, watch = homed
    r = ask(client, "cmd/move", move(CASE1_GOAL))
    assert r["ok"], r
    time.sleep(0.5)
    h = ask(client, "cmd/home")
    assert code(h) == "busy", h
    assert ask(client, "cmd/stop")["ok"]
    settle(client, watch, 30, r)
    t_home = time.time()
    assert ask(client, "cmd/home")["ok"]
    wait_for(lambda: watch.kinds().count("homed") == 2, 20, "the second homing")
    settle(client, watch)
    time.sleep(1.0)
    after = [line for _, line in rx_lines(rig, t_home) if line.startswith("RUN")]
    assert after == [], after  # no trajectory survives homing
    assert slot_is_free(client, watch) is None


def test_an_e_stop_storm_with_resets_never_publishes_idle_under_a_latch(
    homed: tuple[Rig, Client, Watch],
) -> None:
    rig, client, watch = homed
    rng = random.Random(5)
    clients = [Client(connect=[rig.endpoint]) for _ in range(6)]
    try:
        for c in clients:
            assert c.wait_alive(15)
        for _round in range(4):
            keys = ["cmd/estop"] * 10 + ["cmd/reset"] * 10
            rng.shuffle(keys)
            threads = [
                threading.Thread(target=ask, args=(clients[i % len(clients)], k, None, 5))
                for i, k in enumerate(keys)
            ]
            for th in threads:
                th.start()
                time.sleep(rng.uniform(0, 0.02))
            for th in threads:
                th.join(10)
            time.sleep(0.5)
            mode = watch.mode()
            jog = ask(client, "cmd/jog", {"joint": "base", "delta_deg": 1.0})
            if mode == "idle":  # published idle: nothing may still be latched
                assert jog["ok"], (mode, jog)
                watch.wait_event("motion_done", 20, motion_id=jog["motion_id"])
            else:
                assert code(jog) in ("estop_active", "busy"), (mode, jog)
            ask(client, "cmd/reset")
            settle(client, watch, 10)
        faults = [e for e in watch.events if e["kind"] == "fault"]
        assert faults == [], faults  # never "setpoint not sent: the emergency stop is latched"
    finally:
        for c in clients:
            c.close()


@pytest.mark.parametrize("pause_s", [0.6, 2.0])
def test_a_stalled_controller_gets_a_stop_behind_the_runs_already_sent(
    homed: tuple[Rig, Client, Watch], pause_s: float
) -> None:
    rig, client, watch = homed
    r = ask(client, "cmd/move", move(CASE1_GOAL))
    assert r["ok"], r
    time.sleep(1.0)
    assert rig.fake is not None
    os.kill(rig.fake.pid, signal.SIGSTOP)
    try:
        watch.wait_mode("fault", 5)
        time.sleep(max(0.0, pause_s - 0.5))
    finally:
        os.kill(rig.fake.pid, signal.SIGCONT)
    time.sleep(1.0)
    lines = [line for _, line in rx_lines(rig)]
    last_run = max(i for i, line in enumerate(lines) if line.startswith("RUN"))
    assert "STOP" in lines[last_run:], lines[last_run:]
    fault = watch.states[-1]["fault"]
    assert fault is not None and fault["code"] == "link_down", fault

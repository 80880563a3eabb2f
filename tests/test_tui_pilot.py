"""`labvolt tui` driven by keys (Textual's Pilot) against the real thing: a fake robot and a
daemon as processes, real Zenoh on loopback, the typed client underneath. What the fake
robot records is the ground truth for "the arm stopped"."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from textual.pilot import Pilot
from textual.widgets import Input, OptionList, ProgressBar, Static

from daemon.wire.client import Client
from daemon.wire.points import PointsReply
from tests.conftest import REPO, STARTUP_S, Rig, Watch, free_port, make_rig, runs, wait_for
from tui.app import LabvoltApp
from tui.feed import ZenohFeed
from tui.model import Task, in_keys
from tui.screens import DaemonsScreen, SceneScreen

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

CASE2 = REPO / "scenes" / "paper_case2.toml"
CASE2_GOAL = np.array([21.62, -27.067, 20.614])
PERIOD_S = 0.1


async def until(pilot: Pilot[None], ok: Callable[[], object], timeout: float, what: str) -> None:
    """Let the app run until `ok()`; generous timeouts (2 shared cores), never a timing claim."""
    end = time.monotonic() + timeout
    while not ok():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await pilot.pause(0.05)


def text(app: LabvoltApp, wid: str) -> str:
    return str(app.query_one(f"#{wid}", Static).render())


def logged(app: LabvoltApp, part: str) -> bool:
    return any(part in line.plain for line in app.model.log)


def make_app(rig: Rig, task: Task | None = None, **kw: object) -> LabvoltApp:
    return LabvoltApp(ZenohFeed(connect=[rig.endpoint], **kw), task)  # type: ignore[arg-type]


async def home(pilot: Pilot[None], app: LabvoltApp) -> None:
    await until(pilot, lambda: app.model.mode == "unhomed", 30, "unhomed")
    await pilot.press("h")
    await until(pilot, lambda: app.model.mode == "idle", 30, "homed and idle")


async def test_home_plan_and_run_paper_case2(tmp_path: Path) -> None:
    """h, p, enter: the whole job by keys. The progress bar is watched through each motion,
    the mode goes moving -> idle, the tool ends at the goal, the arm never touched a sphere."""
    with make_rig(tmp_path, "paper_case2.toml") as rig:
        app = make_app(rig, Task.load(CASE2))
        async with app.run_test(size=(120, 40)) as pilot:
            await home(pilot, app)
            assert logged(app, "homing step") and logged(app, "homed")
            await pilot.press("p")
            await until(pilot, lambda: app.model.plan is not None, 30, "a plan")
            assert app.model.plan is not None and app.model.plan.what == "plan to start"
            await pilot.press("enter")
            bar = app.query_one("#progress", ProgressBar)
            seen: dict[str, list[float]] = {}
            modes: set[str] = set()
            end = time.monotonic() + 90
            while not logged(app, "paper_case2: done"):
                assert time.monotonic() < end, "the run never finished"
                assert app.model.refusal is None, app.model.refusal
                st = app.model.state
                modes.add(str(app.model.mode))
                if st is not None and st.motion is not None:
                    seen.setdefault(st.motion.id, []).append(float(bar.progress or 0.0))
                await pilot.pause(0.05)
            await until(pilot, lambda: app.model.mode == "idle", 10, "idle at the goal")
            st = app.model.state
            assert st is not None and st.tcp_cm is not None
            assert np.linalg.norm(np.array(st.tcp_cm) - CASE2_GOAL) < 0.05
            assert "moving" in modes and len(seen) == 2, (modes, list(seen))
            for values in seen.values():  # each motion's bar: forwards only, to (near) the end
                assert values == sorted(values) and values[-1] >= 80, values
            plan = text(app, "plan")
            assert "move start → goal" in plan and "Table 3 unopt. 53.259" in plan, plan
            assert "cm whole arm, from measured pose" in plan, plan  # which length it is
    assert not [r for r in rig.records() if "collision" in r]


async def test_estop_key_mid_move_stops_the_arm_even_from_a_focused_input(
    tmp_path: Path,
) -> None:
    """`space` mid-move: the fake robot records no `RUN` after the next tick. Then, moving
    again with the cursor in a number field of the scene dialog: `e` and `space` still
    e-stop, and neither reaches the field. (One rig for both: a rig and a homing cost
    seconds.)"""
    with make_rig(tmp_path, "paper_case2.toml") as rig:
        app = make_app(rig, Task.load(CASE2))
        async with app.run_test(size=(120, 40)) as pilot:
            await home(pilot, app)
            await pilot.press("enter")
            await until(pilot, lambda: app.model.mode == "moving", 30, "moving")
            wait_for(lambda: len(runs(rig)) >= 5, 10, "streaming")
            t_key = rig.state()["t"]  # the fake robot's clock now (its record lags)
            await pilot.press("space")
            await until(pilot, lambda: app.model.mode == "estop", 5, "estop")
            assert "E-STOP LATCHED" in text(app, "banner")
            assert app.query_one("#banner").display
            assert logged(app, "aborted (estop)") or logged(app, "E-STOP (cmd/estop)")

            def stop_seen() -> bool:
                return any("STOP" in r.get("rx", "").upper() for r in rig.records())

            wait_for(stop_seen, 5, "STOP in the fake robot's record")
            await pilot.pause(1.0)
            wait_for(lambda: rig.records()[-1]["t"] > t_key + 1.0, 5, "the record to catch up")
            late = [t for t, _ in runs(rig) if t > t_key + 2 * PERIOD_S + 0.07]
            assert late == [], f"RUN lines after the e-stop key: {late}"
            await pilot.press("r")
            await until(pilot, lambda: app.model.mode == "idle", 10, "idle after reset")

            # moving again; the scene dialog open, the cursor in a number field
            await pilot.press("enter")
            await until(pilot, lambda: app.model.mode == "moving", 30, "moving again")
            await pilot.press("o")
            await until(pilot, lambda: isinstance(app.screen, SceneScreen), 5, "the dialog")
            field = app.screen.query_one("#start-x", Input)
            field.focus()
            await pilot.pause()
            before = field.value
            assert app.focused is field
            await pilot.press("e")
            await until(pilot, lambda: app.model.mode == "estop", 5, "estop from a focused input")
            assert field.value == before and isinstance(app.screen, SceneScreen)
            await pilot.press("end", "1")  # the field still takes what is not an e-stop key
            assert field.value == before + "1"
            await pilot.press("escape", "r")
            await until(pilot, lambda: app.model.mode == "idle", 10, "idle after reset")
            await pilot.press("o")
            await until(pilot, lambda: isinstance(app.screen, SceneScreen), 5, "the dialog")
            app.screen.query_one("#goal-z", Input).focus()
            await pilot.press("space")
            await until(pilot, lambda: app.model.mode == "estop", 5, "estop by space")
            assert " " not in app.screen.query_one("#goal-z", Input).value


async def test_a_refused_request_shows_its_message(tmp_path: Path) -> None:
    with make_rig(tmp_path, "paper_case2.toml") as rig:
        app = make_app(rig, Task.load(CASE2))
        client = Client(connect=[rig.endpoint])
        try:
            assert client.wait_alive(STARTUP_S)
            async with app.run_test(size=(80, 24)) as pilot:
                await until(pilot, lambda: app.model.mode == "unhomed", 30, "unhomed")
                # what the daemon itself says to the same request
                start = Task.load(CASE2).start_cm
                assert start is not None
                expected = await asyncio.to_thread(
                    client.move, app.runner.move_request(start, None)
                )
                assert not expected.ok and expected.error is not None
                await pilot.press("enter")
                await until(pilot, lambda: app.model.refusal is not None, 15, "the refusal")
                shown = text(app, "refusal")
                # the daemon's message, in the UI's words: the key to press, not the command
                said = in_keys("move to start", expected.error.message)
                assert "send home" in expected.error.message and "press h" in said
                assert "refused (not_homed)" in shown and said in shown, shown
                assert logged(app, said)
                await pilot.press("right")  # jog the base: refused too, with its own message
                await until(pilot, lambda: "jog base" in (app.model.refusal or ""), 15, "jog")
                assert "not_homed" in text(app, "refusal")
        finally:
            client.close()


async def test_no_daemon_then_killed_and_restarted(tmp_path: Path) -> None:
    """Started before any daemon: it says what it waits for and connects when the daemon
    appears; the daemon SIGKILLed and started again is followed without restarting the UI."""
    rig = Rig(
        tmp_path, f"tcp/127.0.0.1:{free_port()}", tmp_path / "lv5250", tmp_path / "ctl.sock",
        tmp_path / "record.jsonl", tmp_path / "journal.jsonl", CASE2,
    )  # fmt: skip
    try:
        rig.start_fake()
        app = make_app(rig, Task.load(CASE2))
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.pause(0.5)
            assert not app.model.alive
            assert "waiting for labvolt/arm1/alive" in text(app, "banner")
            rig.start_daemon()
            await home(pilot, app)
            assert rig.daemon is not None
            rig.daemon.kill()
            rig.daemon.wait()
            await until(pilot, lambda: not app.model.alive, 15, "the daemon's token to vanish")
            assert "waiting for labvolt/arm1/alive" in text(app, "banner")
            assert "NO DAEMON" in text(app, "topbar")
            rig.start_daemon()
            await until(pilot, lambda: app.model.state is not None, 30, "state again")
            await until(pilot, lambda: app.model.mode in ("idle", "unhomed"), 30, "ready again")
            if app.model.mode == "unhomed":
                await pilot.press("h")
            await until(pilot, lambda: app.model.mode == "idle", 30, "idle again")

            def joint(name: str) -> float:
                st = app.model.state
                assert st is not None and st.joints_deg is not None
                return float(getattr(st.joints_deg, name))

            # commands reach the new daemon: `down` selects the shoulder, `]` jogs it up a step
            shoulder = joint("shoulder")
            await pilot.press("down", "right_square_bracket")
            await until(pilot, lambda: logged(app, "jog shoulder +2°: ok"), 15, "jog reply ")
            await until(pilot, lambda: abs(joint("shoulder") - shoulder - 2.0) < 0.05, 15, "jog")
            await pilot.press("g")
            await until(pilot, lambda: logged(app, "gripper open: ok"), 15, "gripper reply")
    finally:
        rig.stop()


async def test_several_daemons_are_listed_and_switchable(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with (
        make_rig(tmp_path / "a", "paper_case2.toml") as one,
        make_rig(tmp_path / "b", "paper_case2.toml", env={"LABVOLT_ROBOT": "arm2"}) as two,
    ):
        app = LabvoltApp(ZenohFeed(connect=[one.endpoint, two.endpoint]), Task.load(CASE2))
        watch_client = Client(connect=[one.endpoint])
        try:
            watch1 = Watch(watch_client)
            async with app.run_test(size=(120, 40)) as pilot:
                await until(pilot, lambda: app.model.robots == {"arm1", "arm2"}, 30, "both")
                both = Client(connect=[one.endpoint, two.endpoint])
                try:  # the same through daemon.wire's one-shot listing
                    assert await asyncio.to_thread(both.robots, 2.0) == ["arm1", "arm2"]
                finally:
                    both.close()
                await until(pilot, lambda: app.model.mode == "unhomed", 30, "arm1 unhomed")
                assert "daemons: arm2" in text(app, "topbar")
                await pilot.press("d")
                await until(pilot, lambda: isinstance(app.screen, DaemonsScreen), 5, "the list")
                options = app.screen.query_one(OptionList)
                labels = [str(options.get_option_at_index(i).prompt) for i in range(2)]
                assert labels == ["arm1  (current)", "arm2"]
                options.highlighted = 1
                await pilot.press("enter")
                await until(pilot, lambda: app.model.robot == "arm2", 10, "switched")
                await until(pilot, lambda: app.model.mode == "unhomed", 30, "arm2's state")
                assert "labvolt/arm2" in text(app, "topbar")
                await pilot.press("h")
                await until(pilot, lambda: app.model.mode == "idle", 30, "arm2 homed")
                assert watch1.mode() == "unhomed", "the key went to the other arm"
        finally:
            watch_client.close()


async def test_t_teaches_the_pose_and_a_daemon_task_shows_its_leg(tmp_path: Path) -> None:
    """t, a bad name (refused on its field, nothing sent), a good one: the daemon stores the
    measured pose; a task the daemon runs shows its leg in the progress line."""
    with (
        make_rig(tmp_path, "paper_case2.toml") as rig,
        contextlib.closing(Client(connect=[rig.endpoint])) as client,
    ):
        app = make_app(rig, Task.load(CASE2))
        assert client.wait_alive(STARTUP_S)
        async with app.run_test(size=(120, 40)) as pilot:
            await home(pilot, app)
            await pilot.press("t")
            await until(pilot, lambda: bool(app.screen.query("#name")), 5, "the dialog")
            app.screen.query_one("#name", Input).value = "9bad"
            await pilot.press("enter")

            def why() -> str:
                return str(app.screen.query_one("#why", Static).render())

            await until(pilot, lambda: "not a name" in why(), 5, "why not")
            app.screen.query_one("#name", Input).value = "rest"
            await pilot.press("enter")
            await until(pilot, lambda: logged(app, "taught rest"), 15, "taught")
            listed = await asyncio.to_thread(client.request, "cmd/points")
            assert isinstance(listed, PointsReply) and listed.points is not None
            assert [p.name for p in listed.points] == ["rest"]
            task = {"name": "nod", "steps": [{"gripper": 30.0}, {"wait_s": 1.0}, {"move": "rest"}]}
            reply = await asyncio.to_thread(client.request_json, "cmd/task", task)
            assert reply["ok"], reply
            await until(
                pilot, lambda: "task leg 2/3 wait" in text(app, "progress-label"), 20, "the leg"
            )
            await until(pilot, lambda: logged(app, "task nod done"), 30, "the task's end")

"""The lab view (`labvolt tui --lab`) driven by keys against four real daemons with fake
robots behind one router with no access control: rows with their modes, homing and motion
progress, following a row, the selected arm's e-stop, stop all. An operator client of its
own moves the arms and watches what each daemon publishes (the ground truth).

    .venv/bin/python -m pytest tests/test_tui_lab.py -v
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator

import pytest
from textual.widgets import Static

from daemon.wire.client import Client
from daemon.wire.lab import stop_all
from tests.conftest import QUICK_MOTIONS, STARTUP_S, Watch
from tests.fixtures_lab import OpenLab, open_lab
from tests.test_tui_pilot import until
from tui.app import LabvoltApp
from tui.feed import ZenohFeed
from tui.lab import LabScreen

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

ROBOTS = ("arm1", "arm2", "arm3", "arm4")
CASE1_START = [22.26, -32.88, 25.56]
CASE1_GOAL = [54.521, 20.685, 15.028]


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[OpenLab]:
    with open_lab(tmp_path_factory.mktemp("lab4"), ROBOTS, QUICK_MOTIONS) as lab:
        yield lab


@pytest.fixture(scope="module")
def arms(lab: OpenLab) -> Iterator[dict[str, tuple[Client, Watch]]]:
    """The operator's own view and watch of each arm, over one session."""
    client = Client("arm1", config_file=lab.client_config)
    try:
        views = {r: client if r == "arm1" else client.for_robot(r) for r in ROBOTS}
        for view in views.values():
            assert view.wait_alive(STARTUP_S), view.robot
        yield {r: (v, Watch(v)) for r, v in views.items()}
    finally:
        client.close()


def lab_app(lab: OpenLab) -> LabvoltApp:
    return LabvoltApp(ZenohFeed("arm1", config_file=lab.client_config), start_in_lab=True)


def screen(app: LabvoltApp) -> LabScreen:
    assert isinstance(app.screen, LabScreen), app.screen
    return app.screen


def cell(app: LabvoltApp, robot: str, column: str) -> str:
    """What the lab's table shows in `robot`'s row, `column`."""
    return app.screen.cell(robot, column) if isinstance(app.screen, LabScreen) else ""


def modes(app: LabvoltApp) -> dict[str, str]:
    return {r: cell(app, r, "mode").strip().lower() for r in ROBOTS}


def move_all(arms: dict[str, tuple[Client, Watch]], xyz: list[float], scale: float) -> None:
    for robot, (view, _) in arms.items():
        body = {"target": {"xyz_cm": xyz}, "options": {"speed_scale": scale}}
        reply = view.request_json("cmd/move", body)
        assert reply["ok"], (robot, reply)


async def test_rows_modes_progress_following_and_the_selected_arms_estop(
    lab: OpenLab, arms: dict[str, tuple[Client, Watch]]
) -> None:
    app = lab_app(lab)
    async with app.run_test(size=(120, 30)) as pilot:
        await until(pilot, lambda: set(modes(app).values()) == {"unhomed"}, STARTUP_S, "4 rows")
        assert screen(app).robots() == list(ROBOTS)
        assert "4 arms" in str(screen(app).query_one("#lab-head", Static).render())
        assert cell(app, "arm1", "arm") == "arm1 ◀"  # the arm the single-arm view follows
        assert cell(app, "arm1", "daemon") == "alive" and "Hz" in cell(app, "arm1", "link")

        # enter on arm3's row follows it in the single-arm view; h homes it there; l is back
        await pilot.press("down", "down", "enter")
        await until(pilot, lambda: app.model.robot == "arm3", 10, "following arm3")
        assert not isinstance(app.screen, LabScreen)
        await until(pilot, lambda: app.model.mode == "unhomed", 20, "arm3's state")
        await pilot.press("h")
        await until(pilot, lambda: app.model.mode == "homing", 10, "arm3 homing")
        await until(pilot, lambda: app.model.mode == "idle", 30, "arm3 homed")
        await pilot.press("l")
        await until(pilot, lambda: cell(app, "arm3", "mode").strip() == "IDLE", 10, "the lab")
        # a homing the lab view follows from its start (one that began before the view was up
        # can end before its first row is drawn, on a loaded machine): its progress, then idle
        assert arms["arm3"][0].request_json("cmd/home")["ok"]
        seen: set[str] = set()

        def arm3_homing() -> bool:
            seen.add(cell(app, "arm3", "progress"))
            return any(s.startswith("homing") for s in seen)

        await until(pilot, arm3_homing, 10, "arm3's homing progress in the lab")
        await until(pilot, lambda: cell(app, "arm3", "mode").strip() == "IDLE", 30, "arm3 idle")
        assert cell(app, "arm3", "arm") == "arm3 ◀"
        assert arms["arm1"][1].mode() == "unhomed", "the h went to another arm"
        for robot in ("arm1", "arm2", "arm4"):  # the others homed by the operator
            assert arms[robot][0].request_json("cmd/home")["ok"]
        await until(pilot, lambda: set(modes(app).values()) == {"idle"}, 30, "all idle")

        # all four move: the lab says moving and each arm's percent climbs
        await asyncio.to_thread(move_all, arms, CASE1_START, 1.0)
        percents: dict[str, set[int]] = {r: set() for r in ROBOTS}

        def progressed() -> bool:
            for r in ROBOTS:
                p = cell(app, r, "progress")
                if p.endswith("%"):
                    percents[r].add(int(p[:-1]))
            return all(len(v) >= 2 for v in percents.values())

        await until(pilot, progressed, 30, "every arm's progress climbing")
        assert "moving" in modes(app).values()
        await until(pilot, lambda: set(modes(app).values()) == {"idle"}, 40, "all arrived")

        # moving again, slowly; the e-stop of the selected row (arm2) latches arm2 alone
        await asyncio.to_thread(move_all, arms, CASE1_GOAL, 0.3)
        await until(pilot, lambda: set(modes(app).values()) == {"moving"}, 20, "all moving")
        await pilot.press("up")  # from arm3 to arm2
        assert screen(app).selected() == "arm2"
        await pilot.press("space")
        await until(pilot, lambda: cell(app, "arm2", "estop") == "LATCHED", 5, "arm2 latched")
        arms["arm2"][1].wait_mode("estop", 5)
        await pilot.pause(0.5)
        for robot in ("arm1", "arm3", "arm4"):
            assert arms[robot][1].mode() != "estop", robot
            assert cell(app, robot, "estop") == "", robot
        assert app.model.robot == "arm3" and app.model.mode != "estop"
        assert arms["arm2"][0].request_json("cmd/reset")["ok"]
        await until(pilot, lambda: cell(app, "arm2", "estop") == "", 10, "arm2 reset")
        for robot in ("arm1", "arm3", "arm4"):
            arms[robot][1].wait_mode("idle", 60)


async def test_stop_all_stops_every_moving_arm(
    lab: OpenLab, arms: dict[str, tuple[Client, Watch]]
) -> None:
    app = lab_app(lab)
    async with app.run_test(size=(120, 30)) as pilot:
        await until(pilot, lambda: len([m for m in modes(app).values() if m]) == 4, 30, "rows")
        for view, watch in arms.values():
            if watch.mode() == "unhomed":
                assert view.request_json("cmd/home")["ok"]
            watch.wait_mode("idle", 30)
        n_aborted = {r: arms[r][1].kinds().count("motion_aborted") for r in ROBOTS}
        await asyncio.to_thread(move_all, arms, CASE1_START, 0.2)
        await until(pilot, lambda: set(modes(app).values()) == {"moving"}, 20, "all moving")
        t0 = time.monotonic()
        await pilot.press("S")
        await until(
            pilot,
            lambda: all(cell(app, r, "stop").startswith("stopped") for r in ROBOTS),
            10,
            "every arm's stop answered",
        )
        assert time.monotonic() - t0 < 5.0
        for robot, (_, watch) in arms.items():
            watch.wait_mode("idle", 10)  # stopped long before the slow move's end
            aborted = [e for e in watch.events if e["kind"] == "motion_aborted"]
            assert len(aborted) == n_aborted[robot] + 1, robot
            assert aborted[-1]["details"]["outcome"] == "stopped", aborted[-1]
        said = str(screen(app).query_one("#lab-said", Static).render())
        assert said == "stop all: 4 stopped", said
        # the same from Python, over the operator's session: one typed result per arm
        results = await asyncio.to_thread(stop_all, arms["arm1"][0])
        assert [(r.robot, r.kind) for r in results] == [(r, "stopped") for r in ROBOTS]
        silent = await asyncio.to_thread(stop_all, arms["arm1"][0], ["arm9"], 0.5)
        assert [(r.robot, r.kind) for r in silent] == [("arm9", "no_reply")]

"""Screen snapshots of `labvolt tui` (pytest-textual-snapshot): the main screen idle, moving
and in e-stop, at 80x24 and 120x40. The data is a real recording (tests/data/tui_case2.jsonl,
`labvolt tui --record` during the paper's case 2: a plan at the start, the move, an e-stop at
about 60 %), replayed at once, so every run draws the same screen. `--snapshot-update`
rewrites them after a deliberate change (look at the SVGs first)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from textual.pilot import Pilot

from tests.conftest import REPO
from tui.app import LabvoltApp
from tui.feed import RecordedFeed, read_items
from tui.model import Task

RECORDING = Path(__file__).parent / "data" / "tui_case2.jsonl"
# seconds into the recording: idle at the start with the plan shown; mid-motion; e-stopped
CUTS = {"idle": 5.0, "moving": 8.5, "estop": 1e9}


@pytest.fixture(autouse=True)
def utc(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """The log's clock times, the same on every machine."""
    monkeypatch.setenv("TZ", "UTC")
    time.tzset()
    yield
    monkeypatch.undo()
    time.tzset()


def app_at(cut: str) -> LabvoltApp:
    items = [i for i in read_items(RECORDING) if i.t <= CUTS[cut]]
    task = Task.load(REPO / "scenes" / "paper_case2.toml")
    return LabvoltApp(RecordedFeed(items, paced=False), task, live=False)


async def settle(pilot: Pilot[None]) -> None:
    await pilot.pause()
    await pilot.wait_for_scheduled_animations()


@pytest.mark.parametrize("size", [(80, 24), (120, 40)], ids=["80x24", "120x40"])
@pytest.mark.parametrize("cut", list(CUTS))
def test_main_screen(snap_compare: Callable[..., bool], cut: str, size: tuple[int, int]) -> None:
    assert snap_compare(app_at(cut), terminal_size=size, run_before=settle)


def test_the_recording_holds_what_the_snapshots_claim() -> None:
    """Guard on the data itself: idle with a plan, then moving, then an e-stop."""
    items = read_items(RECORDING)
    modes = [(i.t, i.data["mode"]) for i in items if i.kind == "state"]
    assert all(m == "idle" for t, m in modes if t <= CUTS["idle"])
    assert [m for t, m in modes if t <= CUTS["moving"]][-1] == "moving"
    assert modes[-1][1] == "estop"
    replies = [i.data["key"] for i in items if i.kind == "reply"]
    assert replies[:2] == ["cmd/plan", "cmd/move"] and "cmd/estop" in replies

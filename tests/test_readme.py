"""The README's "first ten minutes": near the top, short, says what a scene is before the
word is used anywhere else, and names only keys the terminal UI binds, to the actions it
says they do. Its key tables are the terminal UI's keys and its lab view's (tui/keys.py)."""

from __future__ import annotations

import re

from textual.app import App
from textual.binding import Binding
from textual.keys import _character_to_key

from tests.conftest import REPO
from tui.app import LabvoltApp
from tui.keys import KEYS, LAB_KEYS, PALETTE_DESCRIPTION, Key

README = (REPO / "README.md").read_text()
SAID = {  # what the section says each key does -> the app's action
    "h": "home",
    "p": "plan",
    "enter": "execute",
    "space": "estop",
    "e": "estop",
    "r": "reset",
    "s": "stop",
    "q": "quit",
}


def section() -> tuple[int, str]:
    found = re.search(r"^## Your first ten minutes\n(.*?)^## ", README, re.S | re.M)
    assert found is not None, "the README has no first-ten-minutes section"
    return README[: found.start()].count("\n") + 1, found.group(1)


def test_it_is_near_the_top_and_short() -> None:
    line, text = section()
    assert line < 30, line
    assert len(text.strip().splitlines()) <= 40
    assert "make demo" in text and "docs/scenes.md" in text


def test_a_scene_is_said_before_the_word_is_used() -> None:
    first_use = re.search(r"\bscenes?\b", README, re.I)
    definition = README.index("A **scene** is")
    assert first_use is not None and first_use.start() >= definition


def test_every_key_it_names_is_bound_to_what_it_says() -> None:
    _, text = section()
    named = set(re.findall(r"`([a-z]+)`", text))  # `h`, `enter`: the keys it names
    assert named == set(SAID), named
    bound = {b.key: b.action for b in LabvoltApp.BINDINGS if isinstance(b, Binding)}
    for key, action in SAID.items():
        assert bound.get(key) == action, (key, bound.get(key))


def key_table(head: str = "action") -> list[tuple[frozenset[str], str]]:
    """The rows of the README's table headed "| key | action |" (or `head`), wherever it is:
    (the keys named in the row's first cell, as Textual names them; its second cell)."""
    lines = README.splitlines()
    start = next(
        i for i, line in enumerate(lines) if re.fullmatch(rf"\|\s*key\s*\|\s*{head}\s*\|", line)
    )
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        keys, words = (cell.strip() for cell in line.strip("|").split("|", 1))
        named = re.findall(r"`([^`]+)`", keys)
        rows.append((frozenset(k if len(k) > 1 else _character_to_key(k) for k in named), words))
    return rows


def test_the_key_table_is_the_apps_keys() -> None:
    """Row by row, in the footer's order: the keys bound to each action and what the README
    says it does (consecutive actions with the same words share a row), then the palette's."""
    rows = table_rows(KEYS)
    rows.append((frozenset({App.COMMAND_PALETTE_BINDING}), PALETTE_DESCRIPTION))
    assert key_table() == rows


def table_rows(keys: tuple[Key, ...]) -> list[tuple[frozenset[str], str]]:
    rows: list[tuple[frozenset[str], str]] = []
    for k in keys:
        if rows and rows[-1][1] == k.description:
            rows[-1] = (rows[-1][0] | set(k.keys), k.description)
        else:
            rows.append((frozenset(k.keys), k.description))
    return rows


def test_the_lab_key_table_is_the_lab_views_keys() -> None:
    assert key_table("in the lab view") == table_rows(LAB_KEYS)

"""The packages import one way only: the command line at the top, the planner at the bottom.

A daemon that imported the TUI or the emulator would drag Textual or a pty server into the
process that owns the arm; every import counts here, those inside a function and under
TYPE_CHECKING too."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

# each product package -> the ones of ours it may import
MAY_IMPORT: dict[str, set[str]] = {
    "planner": set(),
    "drivers": {"planner"},  # the arm model is the planner's Arm
    "fake_robot": {"drivers", "planner"},
    "daemon": {"drivers", "planner"},
    "tui": {"daemon", "drivers", "planner"},
    "cli": {"daemon", "tui", "fake_robot", "drivers", "planner"},
}


def imported(path: Path) -> set[str]:
    """The top-level packages of ours that the module at `path` imports."""
    names: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
    return {name.split(".")[0] for name in names} & set(MAY_IMPORT)


def test_no_package_imports_one_above_it() -> None:
    backwards = [
        f"{path.relative_to(REPO)} imports {other}"
        for package, allowed in MAY_IMPORT.items()
        for path in sorted((REPO / package).rglob("*.py"))
        for other in sorted(imported(path) - allowed - {package})
    ]
    assert backwards == []


def test_every_package_is_placed() -> None:
    """A new top-level package gets its line in MAY_IMPORT (else it is not checked)."""
    packages = {p.parent.name for p in REPO.glob("*/__init__.py")}
    assert packages - {"tests", "bench"} == set(MAY_IMPORT)


@pytest.mark.process  # a fresh interpreter: what a daemon's imports load
def test_the_daemons_own_process_leaves_scipy_to_its_planner_worker() -> None:
    """scipy is about half of a planner worker's memory (~50 MiB); the daemon's own process
    reads plans but never makes one, so it never loads it (planner/spline.py, slsqp.py)."""
    code = (
        "import sys, cli.commands.daemon, daemon.service, daemon.api, daemon.executor\n"
        "print(sorted(m for m in sys.modules if m.partition('.')[0] == 'scipy'))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"

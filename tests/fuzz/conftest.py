"""The fuzz suites' daemon (one rig for the module, homed) and their counts, printed at the
end of any pytest run that includes them (`make test`, or `python -m pytest tests/fuzz`)."""

from __future__ import annotations

import pytest

from tests.fuzz import tally


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    lines = tally.table()
    if lines:
        terminalreporter.section("fuzz counts (tests/fuzz)")
        for line in lines:
            terminalreporter.write_line(line)

"""The campaign's one rig (module scope) and its table, printed at the end of any pytest run
that includes the campaign (`make test`, or `python -m pytest tests/faults` alone)."""

from __future__ import annotations

from collections.abc import Generator, Iterator

import pytest

from tests.faults.campaign import SCENARIOS, Campaign, Row

ROWS: list[Row] = []
ROW_KEY = pytest.StashKey[Row]()


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Campaign]:
    c = Campaign(tmp_path_factory.mktemp("faults"))
    try:
        yield c
    finally:
        c.close()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    report = yield
    row = item.stash.get(ROW_KEY, None)
    if row is not None and report.when == "call":
        if report.passed:
            row.result = "survived"
        else:
            text = str(report.longrepr).strip().splitlines()
            why = next((t for t in text if t.startswith("E ")), text[-1] if text else "")
            row.result = "FAILED: " + why.removeprefix("E").strip()[:120]
    return report


@pytest.fixture
def row(request: pytest.FixtureRequest) -> Row:
    sc = next(s for s in SCENARIOS if s.id == request.node.callspec.id)
    r = Row(sc)
    request.node.stash[ROW_KEY] = r
    ROWS.append(r)
    return r


def table(rows: list[Row]) -> list[str]:
    survived = sum(r.result == "survived" for r in rows)
    out = [
        f"fault campaign: {survived} of {len(rows)} scenarios survived",
        "",
        "| scenario | injected | detected as | after | RUNs after detection | link "
        "| until it moves again | s | result |",
        "|---|---|---|---:|---:|---|---|---:|---|",
    ]
    for r in rows:
        sc = r.scenario
        lat = "-" if r.latency_ms is None else f"{r.latency_ms:.0f} ms"
        runs = "-" if r.runs_after is None else str(r.runs_after)
        out.append(
            f"| {sc.title} | `{sc.inject}` | {r.detected} | {lat} | {runs} | {r.link} "
            f"| {r.recovery} | {r.seconds:.1f} | {'; '.join([r.result, *r.notes])} |"
        )
    return out


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    if ROWS:
        terminalreporter.section("fault campaign (tests/faults)")
        for line in table(ROWS):
            terminalreporter.write_line(line)

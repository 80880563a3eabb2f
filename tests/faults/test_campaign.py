"""The fault campaign: every fault the fake robot can inject, into one running daemon.

For each scenario (tests/faults/campaign.py: SCENARIOS), against the daemon and the fake
robot as processes on a real pty at 9600 baud: the fault is detected and published as a typed
`fault` event (or `estop`) and mode; no RUN reaches the controller after the tick that
detected it (the fake robot's record); the daemon reconnects where the link was lost (keeping
the homing only where the counts prove it); nothing moves until `reset` (and `home` where the
position may be lost); the setpoint is re-synced to the measured counts; the arm then moves
without a jump; no crash, no error in the daemon's log, no thread or process left behind.
"""

from __future__ import annotations

import pytest

from tests.faults.campaign import SCENARIOS, Campaign, Row, Scenario

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions


@pytest.mark.parametrize("scenario", SCENARIOS, ids=[s.id for s in SCENARIOS])
def test_fault(campaign: Campaign, scenario: Scenario, row: Row) -> None:
    campaign.run(scenario, row)

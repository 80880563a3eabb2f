"""The serial link over a real pty with pyserial: framing, writes, unplugging, reconnection.

The far end here is a bare pty the test writes bytes into (no controller logic): it checks
what the link itself does with bytes and with a device that vanishes and comes back.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import pytest
import serial

from drivers.labvolt5250.link import (
    LinkDownError,
    LinkEvent,
    LinkLost,
    LinkSettings,
    LinkUp,
    SerialLink,
)
from drivers.labvolt5250.protocol import (
    End,
    GetPos,
    Ok,
    Position,
    ProtocolError,
    Run,
    Step,
)
from tests.fixtures_fake_robot import PtyPeer

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions


class Recorder:
    """Collects link events from the reader thread; waits for one that matches."""

    def __init__(self) -> None:
        self.events: list[LinkEvent] = []
        self.cond = threading.Condition()

    def __call__(self, event: LinkEvent, t: float) -> None:
        with self.cond:
            self.events.append(event)
            self.cond.notify_all()

    def wait_for(self, kind: type, count: int = 1, timeout: float = 2.0) -> list[LinkEvent]:
        with self.cond:
            ok = self.cond.wait_for(
                lambda: sum(isinstance(e, kind) for e in self.events) >= count, timeout
            )
        assert ok, f"no {kind.__name__} event; got {self.events!r}"
        return [e for e in self.events if isinstance(e, kind)]


def settings(path: Path, **kw: Any) -> LinkSettings:
    base: dict[str, Any] = {
        "port": str(path),
        "reconnect_initial_s": 0.05,
        "reconnect_max_s": 0.2,
        "presence_check_s": 0.05,
    }
    return LinkSettings(**(base | kw))


@pytest.fixture
def peer(tmp_path: Path) -> Iterator[PtyPeer]:
    p = PtyPeer(tmp_path / "tty")
    yield p
    p.close()


@pytest.fixture
def link(peer: PtyPeer) -> Iterator[tuple[SerialLink, Recorder]]:
    rec = Recorder()
    lk = SerialLink(settings(peer.path), rec)
    lk.start()
    assert lk.wait_up(2.0)
    yield lk, rec
    lk.close()


def test_replies_in_any_case_and_ending_arrive_in_order(
    peer: PtyPeer, link: tuple[SerialLink, Recorder]
) -> None:
    _lk, rec = link
    wire = b">ok\n>End\r>STEP Base\r\nP 1 -2 3 4 5 6 0 0\r\n"
    for i in range(0, len(wire), 5):  # arrives in pieces, as on a slow line
        peer.write(wire[i : i + 5])
        time.sleep(0.005)
    rec.wait_for(Position)
    assert rec.events[1:] == [Ok(), End(), Step("Base"), Position((1, -2, 3, 4, 5, 6), (0, 0))]


def test_noise_is_an_event_and_the_next_line_still_parses(
    peer: PtyPeer, link: tuple[SerialLink, Recorder]
) -> None:
    lk, rec = link
    peer.write(bytes(range(0x80, 0x90)) + b"\r\nP 1 2 3 4 5 6 0 0\r\n")
    rec.wait_for(Position)
    assert isinstance(rec.events[1], ProtocolError)
    assert lk.protocol_errors == 1


@pytest.mark.parametrize(("ending", "eol"), [("CR", b"\r"), ("CRLF", b"\r\n")])
def test_send_writes_exact_bytes(peer: PtyPeer, ending: Literal["CR", "CRLF"], eol: bytes) -> None:
    rec = Recorder()
    with SerialLink(settings(peer.path, line_ending=ending), rec) as lk:
        assert lk.wait_up(2.0)
        n = lk.send([Run(50, (1, 2, 3, 4, 5, 6)), GetPos()])
        expected = b"RUN 50 0 1 2 3 4 5 6 0 1" + eol + b"GET POS" + eol
        assert n == len(expected)
        assert peer.read(len(expected)) == expected
        assert lk.bytes_sent == len(expected)


def test_unplug_is_link_lost_and_replug_reconnects(tmp_path: Path) -> None:
    path = tmp_path / "tty"
    peer = PtyPeer(path)
    rec = Recorder()
    with SerialLink(settings(path), rec) as lk:
        assert lk.wait_up(2.0)
        peer.close()  # the adapter is pulled
        rec.wait_for(LinkLost, timeout=1.0)
        with pytest.raises(LinkDownError):
            lk.send([GetPos()])
        peer = PtyPeer(path)  # plugged back (a new pty at the same path)
        try:
            rec.wait_for(LinkUp, count=2, timeout=2.0)
            lk.send([GetPos()])
            assert peer.read(8) == b"GET POS\r"
            peer.write(b">OK\r\n")
            rec.wait_for(Ok)
        finally:
            peer.close()
    assert lk.connects == 2


def test_vanished_device_path_is_link_lost(peer: PtyPeer) -> None:
    rec = Recorder()
    with SerialLink(settings(peer.path), rec) as lk:
        assert lk.wait_up(2.0)
        peer.path.unlink()  # the device node disappears, the fd still reads nothing
        (lost,) = rec.wait_for(LinkLost, timeout=1.0)
        assert isinstance(lost, LinkLost) and "vanished" in lost.reason
        assert not lk.is_up


def test_missing_device_retries_with_back_off_until_it_appears(tmp_path: Path) -> None:
    path = tmp_path / "tty"
    attempts: list[float] = []

    def factory(**kw: Any) -> serial.Serial:
        attempts.append(time.monotonic())
        return serial.Serial(**kw)

    rec = Recorder()
    with SerialLink(
        settings(path, reconnect_initial_s=0.02, reconnect_max_s=0.08), rec, serial_factory=factory
    ) as lk:
        time.sleep(0.4)
        assert not lk.is_up
        assert len([e for e in rec.events if isinstance(e, LinkLost)]) == 1  # reported once
        gaps = [b - a for a, b in itertools.pairwise(attempts)]
        assert len(gaps) >= 3
        assert gaps[0] >= 0.02 and gaps[1] >= 0.04
        assert all(g >= 0.08 for g in gaps[2:])  # capped at reconnect_max_s from there on
        peer = PtyPeer(path)
        try:
            rec.wait_for(LinkUp, timeout=1.0)
        finally:
            peer.close()


def test_send_returns_without_waiting_for_the_far_end(
    peer: PtyPeer, link: tuple[SerialLink, Recorder]
) -> None:
    lk, _rec = link
    t0 = time.monotonic()
    for _ in range(10):  # 10 ticks of traffic the far end has not read yet
        lk.send([Run(50, (115000, -100000, 100000, -100000, -91058, 102266)), GetPos()])
    assert time.monotonic() - t0 < 0.2

"""The serial parsers with random bytes: never an exception, whatever arrives.

Three consumers of the wire, each fed arbitrary bytes in arbitrary chunks, mixed with lines
that are nearly right (real commands and replies with bytes flipped, cut or doubled):
the driver's reply parser (drivers/labvolt5250/protocol.py), the session that consumes it
(drivers/labvolt5250/session.py, with requests outstanding), and the fake robot's command
parser feeding its controller (fake_robot/controller.py), as the fake robot's server does.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, given
from hypothesis import strategies as st

from drivers.labvolt5250 import protocol as p
from drivers.labvolt5250.errors import DriverError
from drivers.labvolt5250.events import LinkUp
from drivers.labvolt5250.model import JointPosition
from drivers.labvolt5250.session import Session
from fake_robot.controller import Controller
from tests.fixtures_fake_robot import FAST_CONTROLLER, FAST_DRIVER
from tests.fuzz.tally import SERIAL
from tests.profiles import fitted

pytestmark = pytest.mark.slow  # in memory, but 900 inputs of up to ~4 KB

# in memory, ~4 KB an input: 300 of each take a few seconds
FUZZ = fitted(300, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

COMMAND_LINES = (
    b"REMOTE", b"SET ESTOP 0", b"HARDHOME", b"GET POS", b"?", b"STOP", b"FREE", b"TORQUE",
    b"SHUTDOWN", b"RUN 50 0 100 -200 300 -400 500 -600 0 1", b"MOVE 30 5 1", b"MOVE 30 0 -1",
    b"run 99 0 0 0 0 0 0 0 0 1", b"get pos",
)  # fmt: skip
REPLY_LINES = (
    b">OK", b">END", b">STEP 3", b">ERR", b">ESTOP", b">LIMIT", b">GRIP_CLOSED",
    b">GRIP_OBJECT", b"P 1 -2 3 -4 5 -6 7 8",
    b"? 0 0 0 0 0 0 0 0 2 0 1 2 3 4 5 6 0 0 0 0 0 0",
)  # fmt: skip
ENDINGS = (b"\r", b"\n", b"\r\n", b"", b"\n\r")


@st.composite
def near_lines(draw: st.DrawFn, lines: tuple[bytes, ...]) -> bytes:
    """A real line, perhaps damaged: a byte flipped, cut short, doubled, or noise around it."""
    line = bytearray(draw(st.sampled_from(lines)))
    match draw(st.integers(0, 4)):
        case 1 if line:
            i = draw(st.integers(0, len(line) - 1))
            line[i] = draw(st.integers(0, 255))
        case 2:
            line = line[: draw(st.integers(0, len(line)))]
        case 3:
            line = line + b" " + line
        case 4:
            line = bytearray(draw(st.binary(max_size=8))) + line + draw(st.binary(max_size=8))
        case _:
            pass
    return bytes(line) + draw(st.sampled_from(ENDINGS))


def streams(lines: tuple[bytes, ...]) -> st.SearchStrategy[bytes]:
    """Random bytes, damaged lines, or both interleaved (up to ~4 KB, longer than a line)."""
    piece = st.one_of(st.binary(min_size=1, max_size=300), near_lines(lines))
    return st.lists(piece, min_size=1, max_size=60).map(b"".join)


@contextlib.contextmanager
def counted(name: str, data: bytes) -> Iterator[None]:
    """Count one input of `name`: parsed without raising, or not."""
    ok = False
    try:
        yield
        ok = True
    finally:
        SERIAL[name].add(ok, size=len(data))


def chunked(data: bytes, cut: int) -> list[bytes]:
    return [data[i : i + cut] for i in range(0, len(data), cut)] or [b""]


@FUZZ
@given(streams(REPLY_LINES), st.integers(1, 97))
def test_the_drivers_reply_parser_never_raises(data: bytes, cut: int) -> None:
    with counted("reply parser (driver)", data):
        parser = p.ReplyParser(max_line=80)
        for chunk in chunked(data, cut):
            for event in parser.feed(chunk):
                assert isinstance(event, p.ProtocolError) or p.reply_text(event)


@FUZZ
@given(streams(REPLY_LINES), st.integers(1, 97))
def test_the_session_takes_any_reply_bytes(data: bytes, cut: int) -> None:
    """What the daemon's driver does with each parsed line, with requests outstanding."""
    with counted("session (driver)", data):
        session = Session(settings=FAST_DRIVER)
        now = 0.0
        session.receive(LinkUp("fuzz"), now)
        session.homed = True  # so the ticks' RUNs go out too
        parser = p.ReplyParser()
        target = JointPosition(0.0, 100.0, 0.0, 0.0)
        for i, chunk in enumerate(chunked(data, cut)):
            now += 0.013
            with contextlib.suppress(DriverError):  # a typed refusal is an answer
                session.stream(target if i % 2 else None, 50, now, timeout_s=0.3)
            for event in parser.feed(chunk):
                session.receive(event, now)
            session.expire(now)
            session.take_outputs()


@FUZZ
@given(streams(COMMAND_LINES), st.integers(1, 97))
def test_the_fake_robots_command_parser_and_controller_never_raise(data: bytes, cut: int) -> None:
    with counted("command parser + controller (fake robot)", data):
        ctl = Controller(FAST_CONTROLLER)
        parser = p.CommandParser(max_line=80)
        now = 0.0
        for chunk in chunked(b"REMOTE\r" + data, cut):
            now += 0.011
            for cmd in parser.feed(chunk):
                for reply in ctl.handle(cmd, now):
                    assert p.encode_reply(reply).endswith(b"\r\n")
            ctl.advance(now)

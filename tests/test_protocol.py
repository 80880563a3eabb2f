"""Property and example tests of the sans-I/O wire format."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.labvolt5250 import protocol as p
from tests.profiles import fitted

count = st.integers(min_value=p.COUNT_MIN, max_value=p.COUNT_MAX)
counts6 = st.tuples(count, count, count, count, count, count)
speed = st.integers(min_value=p.SPEED_MIN, max_value=p.SPEED_MAX)
word = st.text(
    alphabet=st.characters(min_codepoint=0x21, max_codepoint=0x7E), min_size=1, max_size=8
)
free_text = st.lists(word, max_size=4).map(" ".join)
ending = st.sampled_from(p.LINE_ENDINGS)

commands = st.one_of(
    st.sampled_from(
        [
            p.Remote(),
            p.ClearEstop(),
            p.HardHome(),
            p.GetPos(),
            p.Status(),
            p.Stop(),
            p.Free(),
            p.Torque(),
            p.Shutdown(),
        ]
    ),
    st.builds(p.Run, speed, counts6, st.tuples(count, count, count)),
    st.builds(
        p.Move,
        speed,
        st.integers(min_value=0, max_value=5),
        st.sampled_from([1, -1]),
    ),
)

status_other = st.lists(
    st.one_of(count.map(str), word.filter(lambda w: w != "?")), min_size=23, max_size=23
)


@st.composite
def status_reports(draw: st.DrawFn) -> p.StatusReport:
    mask = draw(st.integers(min_value=0, max_value=63))
    cnts = draw(counts6)
    toks = draw(status_other)
    toks[0] = "?"
    toks[p.STATUS_MASK_INDEX] = str(mask)
    for i, c in enumerate(cnts):
        toks[p.STATUS_COUNTS_INDEX + i] = str(c)
    return p.StatusReport(mask, cnts, tuple(toks))


replies = st.one_of(
    st.sampled_from([p.Ok(), p.End(), p.EstopReply(), p.GripClosed(), p.GripObject()]),
    st.builds(p.Step, free_text),
    st.builds(p.Err, free_text),
    st.builds(p.LimitReply, free_text),
    st.builds(p.Position, counts6, st.tuples(count, count)),
    status_reports(),
    st.builds(p.StatusReport, st.integers(min_value=0, max_value=63), counts6),
)


def _case(data: bytes, upper: bool) -> bytes:
    return data.upper() if upper else data.lower()


def _pieces(data: bytes, size: int) -> list[bytes]:
    """`data` as reads of `size` bytes give it (the last one shorter)."""
    return [data[i : i + size] for i in range(0, len(data), size)]


@fitted(100)
@given(st.lists(commands, max_size=8), ending, st.booleans(), st.integers(1, 7))
def test_commands_round_trip_any_ending_case_and_chunking(
    cmds: list[p.Command], end: bytes, upper: bool, chunk: int
) -> None:
    wire = b"".join(_case(p.encode_command(c, line_ending=end), upper) for c in cmds)
    parser = p.CommandParser()
    assert [c for piece in _pieces(wire, chunk) for c in parser.feed(piece)] == cmds


@fitted(100)
@given(st.lists(replies, max_size=8), st.integers(1, 7))
def test_replies_round_trip_in_chunks(replies_in: list[p.Reply], chunk: int) -> None:
    wire = b"".join(p.encode_reply(r) for r in replies_in)
    assert wire.count(b"\r\n") == len(replies_in)
    parser = p.ReplyParser()
    assert [r for piece in _pieces(wire, chunk) for r in parser.feed(piece)] == replies_in


@fitted(300)
@given(st.binary(max_size=600), st.integers(1, 64))
def test_arbitrary_bytes_never_raise_nor_make_a_position(data: bytes, chunk: int) -> None:
    parser = p.ReplyParser(max_line=64)
    cparser = p.CommandParser(max_line=64)
    for piece in _pieces(data, chunk):
        for event in parser.feed(piece):
            assert not isinstance(event, p.Position | p.StatusReport)
        for c in cparser.feed(piece):
            assert isinstance(c, p.Command | p.UnknownCommand | p.ProtocolError)


@fitted(100)
@given(st.binary(max_size=200))
def test_noise_then_valid_line_resynchronises(noise: bytes) -> None:
    parser = p.ReplyParser(max_line=64)
    parser.feed(noise)
    events = parser.feed(b"\r\nP 1 2 3 4 5 6 7 8\r\n")
    assert events[-1] == p.Position((1, 2, 3, 4, 5, 6), (7, 8))


@fitted(300)
@given(
    st.lists(st.sampled_from([b"\r", b"\n", b" ", b"\t", b"a", b"GET POS"]), max_size=30),
    st.lists(st.sampled_from([b"\r", b"\n", b" ", b"a", b"xy"]), max_size=12),
    st.integers(4, 16),
)
def test_bytes_until_output_is_where_feeding_first_yields(
    before: list[bytes], data: list[bytes], max_line: int
) -> None:
    """What the paced fake robot waits for: the first byte whose feeding yields a line or an
    error, from any state the framer can be in (mid-line, discarding an overlong line)."""
    wire = b"".join(data)
    yields = [bool(_fed(max_line, before).feed(wire[:k])) for k in range(1, len(wire) + 1)]
    first = yields.index(True) + 1 if any(yields) else None
    assert _fed(max_line, before).bytes_until_output(wire) == first


def _fed(max_line: int, before: list[bytes]) -> p.LineFramer:
    framer = p.LineFramer(max_line)
    framer.feed(b"".join(before))
    return framer


@pytest.mark.parametrize(
    "line",
    [
        b"P 1 2 3 4 5 6 7",  # too few fields
        b"P 1 2 3 4 5 6 7 8 9",  # too many
        b"P 1 2 3 x 5 6 7 8",  # not an integer
        b"P 1 2 3 4.5 5 6 7 8",
        b"P 99999999999 2 3 4 5 6 7 8",  # out of int32
        b"P 1 2 3 \xb5 5 6 7 8",  # non-ASCII
        b"P 1 2 3 4\x00 5 6 7 8",  # control byte
    ],
)
def test_bad_position_lines_are_errors_never_positions(line: bytes) -> None:
    (event,) = p.ReplyParser().feed(line + b"\r\n")
    assert isinstance(event, p.ProtocolError)
    assert event.raw == line


def test_too_long_line_is_one_error_then_resync() -> None:
    parser = p.ReplyParser(max_line=32)
    events = parser.feed(b"P " + b"1 " * 40)
    assert len(events) == 1 and isinstance(events[0], p.ProtocolError)
    assert "longer" in events[0].reason
    assert parser.feed(b"2 3 4 5 6 7 8\r\n") == []  # the rest of the long line is discarded
    assert parser.feed(b">ok\r") == [p.Ok()]


def test_reply_examples_case_insensitive() -> None:
    events = p.ReplyParser().feed(
        b">ok\r\n>End\n>STEP homing base\r>estop\r\n>limit\r\n>grip_closed\r\n>ERR\r\n"
        b"p -1 +2 3 4 5 6 0 0\r\n"
    )
    assert events == [
        p.Ok(),
        p.End(),
        p.Step("homing base"),
        p.EstopReply(),
        p.LimitReply(),
        p.GripClosed(),
        p.Err(),
        p.Position((-1, 2, 3, 4, 5, 6), (0, 0)),
    ]


def test_status_line_decodes_mask_and_counts() -> None:
    toks = ["?", *[str(i) for i in range(1, 23)]]
    (event,) = p.ReplyParser().feed(" ".join(toks).encode() + b"\r\n")
    assert isinstance(event, p.StatusReport)
    assert event.limit_mask == 8
    assert event.counts == (10, 11, 12, 13, 14, 15)
    assert event.switch_closed(3) and not event.switch_closed(1)
    assert event.tokens == tuple(toks)


def test_status_line_with_wrong_token_count_is_error() -> None:
    (event,) = p.ReplyParser().feed(b"? 1 2 3\r\n")
    assert isinstance(event, p.ProtocolError)


def test_public_program_lines_parse() -> None:
    got = p.CommandParser().feed(
        b"remote\rset estop 0\rhardhome\rget pos\rrun 50 0 1000 0 0 0 0 0 0 1\r"
        b"MOVE 30 0 -1\r\nSTOP\r\n  free  \r\ntorque\r?\r"
    )
    assert got == [
        p.Remote(),
        p.ClearEstop(),
        p.HardHome(),
        p.GetPos(),
        p.Run(50, (1000, 0, 0, 0, 0, 0)),
        p.Move(30, 0, -1),
        p.Stop(),
        p.Free(),
        p.Torque(),
        p.Status(),
    ]


@pytest.mark.parametrize(
    "line",
    [b"RUN 0 0 0 0 0 0 0 0 0 1", b"RUN 50 0 1 2 3", b"MOVE 50 6 1", b"MOVE 50 0 2", b"RUN a"],
)
def test_malformed_known_commands_are_protocol_errors(line: bytes) -> None:
    (event,) = p.CommandParser().feed(line + b"\r")
    assert isinstance(event, p.ProtocolError)


def test_unknown_command_keeps_text() -> None:
    assert p.CommandParser().feed(b"fly away\r\n") == [p.UnknownCommand("fly away")]


def test_encode_exact_bytes() -> None:
    assert p.encode_command(p.Run(50, (1, 2, 3, 4, 5, 6))) == b"RUN 50 0 1 2 3 4 5 6 0 1\r"
    assert p.encode_command(p.GetPos(), line_ending=b"\r\n") == b"GET POS\r\n"
    assert p.encode_reply(p.Position((0,) * 6)) == b"P 0 0 0 0 0 0 0 0\r\n"
    assert p.encode_reply(p.Ok()) == b">OK\r\n"
    with pytest.raises(ValueError, match="line ending"):
        p.encode_command(p.Stop(), line_ending=b";")


@pytest.mark.parametrize(
    "make",
    [
        lambda: p.Run(100, (0,) * 6),
        lambda: p.Run(50, (0,) * 5),  # type: ignore[arg-type]
        lambda: p.Run(50, (0, 0, 0, 0, 0, 2**40)),
        lambda: p.Move(50, 0, 0),
        lambda: p.Move(50, -1, 1),
        lambda: p.Step(" padded"),
    ],
)
def test_invalid_commands_cannot_be_built(make: object) -> None:
    with pytest.raises(ValueError):
        make()  # type: ignore[operator]

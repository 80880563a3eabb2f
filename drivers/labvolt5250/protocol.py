"""The Lab-Volt 5250 wire format, sans I/O: commands to bytes, bytes to typed events.

Modelled on h11: nothing here touches a port, a thread or a clock, so the same
code runs in the driver (ReplyParser), in the fake robot (CommandParser,
encode_reply) and in property tests. The parsers never raise on input bytes:
anything that is not a valid line becomes a `ProtocolError` event, so noise on
the wire can never turn into a silently wrong position.

Facts are those of docs/protocol.md; the meaning of the fixed RUN fields and
of the two trailing integers of a `P` line are unknown there, so they are kept
verbatim rather than interpreted.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

AXIS_COUNT = 6
"""Axes in controller order: gripper, wrist roll, wrist pitch, elbow, shoulder, base."""

SPEED_MIN, SPEED_MAX = 1, 99
COUNT_MIN, COUNT_MAX = -(2**31), 2**31 - 1
"""Counts are bounded to int32 so a garbled line with a huge number is an error, not a target."""

STATUS_TOKENS = 23
STATUS_MASK_INDEX = 8
STATUS_COUNTS_INDEX = 10

DEFAULT_MAX_LINE = 256
"""Longest line accepted (a `?` status line is ~23 tokens of up to ~8 characters)."""

LINE_ENDINGS = (b"\r", b"\n", b"\r\n")
RUN_FIXED_FIELDS = (0, 0, 1)
"""RUN's 2nd, 9th and 10th fields as the public programs send them, meaning unknown (the
default of ControllerAssumptions.run_fixed_fields)."""

Counts = tuple[int, int, int, int, int, int]


def _check_int(name: str, value: object, low: int, high: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if not low <= value <= high:
        raise ValueError(f"{name} must be in {low}..{high}, got {value}")


def _check_counts(name: str, counts: object, size: int = AXIS_COUNT) -> None:
    if not isinstance(counts, tuple) or len(counts) != size:
        raise ValueError(f"{name} must be a tuple of {size} integers, got {counts!r}")
    for i, c in enumerate(counts):
        _check_int(f"{name}[{i}]", c, COUNT_MIN, COUNT_MAX)


def _check_text(name: str, text: str) -> None:
    if text != text.strip() or not all(0x20 <= ord(ch) < 0x7F for ch in text):
        raise ValueError(f"{name} must be printable ASCII without surrounding spaces: {text!r}")


# --------------------------------------------------------------------------- commands


@dataclass(frozen=True)
class Remote:
    """Put the controller under serial control (once per session)."""


@dataclass(frozen=True)
class ClearEstop:
    """`SET ESTOP 0`: clear a latched emergency stop."""


@dataclass(frozen=True)
class HardHome:
    """Home every axis on its switch; answered by `>STEP` lines then `>END`."""


@dataclass(frozen=True)
class GetPos:
    """`GET POS`: answered by a `P` line."""


@dataclass(frozen=True)
class Status:
    """`?`: answered by the 23-token status line."""


@dataclass(frozen=True)
class Run:
    """Absolute move of all six axes to encoder counts (controller order); `>END` on arrival."""

    speed: int
    counts: Counts
    fixed_fields: tuple[int, int, int] = RUN_FIXED_FIELDS

    def __post_init__(self) -> None:
        _check_int("RUN speed", self.speed, SPEED_MIN, SPEED_MAX)
        _check_counts("RUN counts", self.counts)
        _check_counts("RUN fixed fields", self.fixed_fields, 3)


@dataclass(frozen=True)
class Move:
    """Jog one axis until a limit switch or STOP (`>OK` at once, `>LIMIT` at the switch)."""

    speed: int
    axis: int
    direction: int

    def __post_init__(self) -> None:
        _check_int("MOVE speed", self.speed, SPEED_MIN, SPEED_MAX)
        _check_int("MOVE axis", self.axis, 0, AXIS_COUNT - 1)
        if self.direction not in (1, -1) or isinstance(self.direction, bool):
            raise ValueError(f"MOVE direction must be +1 or -1, got {self.direction!r}")


@dataclass(frozen=True)
class Stop:
    """Stop all motion."""


@dataclass(frozen=True)
class Free:
    """Servos off (the arm can be moved by hand)."""


@dataclass(frozen=True)
class Torque:
    """Servos on."""


@dataclass(frozen=True)
class Shutdown:
    """End the session."""


Command = (
    Remote | ClearEstop | HardHome | GetPos | Status | Run | Move | Stop | Free | Torque | Shutdown
)

_SIMPLE_COMMANDS: dict[type, str] = {
    Remote: "REMOTE",
    ClearEstop: "SET ESTOP 0",
    HardHome: "HARDHOME",
    GetPos: "GET POS",
    Status: "?",
    Stop: "STOP",
    Free: "FREE",
    Torque: "TORQUE",
    Shutdown: "SHUTDOWN",
}


def command_text(cmd: Command) -> str:
    """The command's line without its ending (uppercase), e.g. for logs and records."""
    if isinstance(cmd, Run):
        g, wr, wp, el, sh, ba = cmd.counts
        r2, r9, r10 = cmd.fixed_fields
        return f"RUN {cmd.speed} {r2} {g} {wr} {wp} {el} {sh} {ba} {r9} {r10}"
    if isinstance(cmd, Move):
        return f"MOVE {cmd.speed} {cmd.axis} {cmd.direction}"
    return _SIMPLE_COMMANDS[type(cmd)]


def encode_command(cmd: Command, *, line_ending: bytes = b"\r") -> bytes:
    """Bytes for the wire; the ending is the client's choice (CR or CR LF both work)."""
    if line_ending not in LINE_ENDINGS:
        raise ValueError(f"line ending must be one of {LINE_ENDINGS!r}, got {line_ending!r}")
    return command_text(cmd).encode("ascii") + line_ending


# --------------------------------------------------------------------------- replies


@dataclass(frozen=True)
class Ok:
    """`>OK`."""


@dataclass(frozen=True)
class End:
    """`>END`: a RUN or HARDHOME finished."""


@dataclass(frozen=True)
class Step:
    """`>STEP ...`: homing progress; the text is kept as sent."""

    text: str = ""

    def __post_init__(self) -> None:
        _check_text("STEP text", self.text)


@dataclass(frozen=True)
class Position:
    """`P g wr wp el sh ba a b`: six counts (controller order) and two undecoded integers."""

    counts: Counts
    extra: tuple[int, int] = (0, 0)

    def __post_init__(self) -> None:
        _check_counts("P counts", self.counts)
        _check_counts("P extra fields", self.extra, 2)


@dataclass(frozen=True)
class StatusReport:
    """The `?` line: limit-switch mask and counts decoded, all 23 tokens kept raw.

    Built without `tokens` (the fake robot's way) the raw line is synthesised
    with zeros in the undecoded places; built with `tokens` (the parser's way)
    they must agree with the decoded fields.
    """

    limit_mask: int
    counts: Counts
    tokens: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        _check_int("status limit mask", self.limit_mask, 0, COUNT_MAX)
        _check_counts("status counts", self.counts)
        if not self.tokens:
            toks = ["?"] + ["0"] * (STATUS_TOKENS - 1)
            toks[STATUS_MASK_INDEX] = str(self.limit_mask)
            for i, c in enumerate(self.counts):
                toks[STATUS_COUNTS_INDEX + i] = str(c)
            object.__setattr__(self, "tokens", tuple(toks))
            return
        if len(self.tokens) != STATUS_TOKENS or self.tokens[0] != "?":
            raise ValueError(f"status needs {STATUS_TOKENS} tokens starting with '?'")
        for tok in self.tokens:
            if not tok or not all(0x21 <= ord(ch) < 0x7F for ch in tok):
                raise ValueError(f"status token must be printable ASCII: {tok!r}")
        decoded = _int_or_none(self.tokens[STATUS_MASK_INDEX])
        got_counts = tuple(
            _int_or_none(t)
            for t in self.tokens[STATUS_COUNTS_INDEX : STATUS_COUNTS_INDEX + AXIS_COUNT]
        )
        if decoded != self.limit_mask or got_counts != self.counts:
            raise ValueError("status tokens disagree with the decoded mask/counts")

    def switch_closed(self, axis: int) -> bool:
        """Bit n of the mask is axis n's switch (bit 1: the wrist-roll centre switch)."""
        return bool(self.limit_mask >> axis & 1)


@dataclass(frozen=True)
class Err:
    """`>ERR`: command refused or malformed (any trailing text kept)."""

    text: str = ""

    def __post_init__(self) -> None:
        _check_text("ERR text", self.text)


@dataclass(frozen=True)
class EstopReply:
    """`>ESTOP`: the emergency stop is latched; motion refused until SET ESTOP 0."""


@dataclass(frozen=True)
class LimitReply:
    """`>LIMIT`: a limit switch tripped (any trailing text kept)."""

    text: str = ""

    def __post_init__(self) -> None:
        _check_text("LIMIT text", self.text)


@dataclass(frozen=True)
class GripClosed:
    """`>GRIP_CLOSED`: the gripper finished closing."""


@dataclass(frozen=True)
class GripObject:
    """`>GRIP_OBJECT`: the gripper closed on an object (reported unreliable)."""


@dataclass(frozen=True)
class ProtocolError:
    """Bytes that were not a valid line: reported, never raised, never guessed at."""

    reason: str
    raw: bytes


Reply = (
    Ok
    | End
    | Step
    | Position
    | StatusReport
    | Err
    | EstopReply
    | LimitReply
    | GripClosed
    | GripObject
)

_SIMPLE_REPLIES: dict[str, type] = {
    ">OK": Ok,
    ">END": End,
    ">ESTOP": EstopReply,
    ">GRIP_CLOSED": GripClosed,
    ">GRIP_OBJECT": GripObject,
}
_TEXT_REPLIES: dict[str, type[Step] | type[Err] | type[LimitReply]] = {
    ">STEP": Step,
    ">ERR": Err,
    ">LIMIT": LimitReply,
}


def _with_text(keyword: str, text: str) -> str:
    return f"{keyword} {text}" if text else keyword


def reply_text(reply: Reply) -> str:
    """The reply's line without its ending."""
    if isinstance(reply, Position):
        return " ".join(["P", *map(str, reply.counts), *map(str, reply.extra)])
    if isinstance(reply, StatusReport):
        return " ".join(reply.tokens)
    if isinstance(reply, Step):
        return _with_text(">STEP", reply.text)
    if isinstance(reply, Err):
        return _with_text(">ERR", reply.text)
    if isinstance(reply, LimitReply):
        return _with_text(">LIMIT", reply.text)
    for keyword, cls in _SIMPLE_REPLIES.items():
        if type(reply) is cls:
            return keyword
    raise TypeError(f"not a reply: {reply!r}")


def encode_reply(reply: Reply) -> bytes:
    """Bytes the controller sends: always CR LF terminated."""
    return reply_text(reply).encode("ascii") + b"\r\n"


# --------------------------------------------------------------------------- framing

_TERMINATOR = re.compile(rb"[\r\n]")
_TERMINATOR_BYTES = frozenset(b"\r\n")
_BLANK_BYTES = frozenset(b" \t")
_INT = re.compile(r"[+-]?[0-9]{1,10}")


def _int_or_none(token: str) -> int | None:
    if not _INT.fullmatch(token):
        return None
    value = int(token)
    return value if COUNT_MIN <= value <= COUNT_MAX else None


def _printable(line: bytes) -> bool:
    return all(0x20 <= b < 0x7F or b == 0x09 for b in line)


class LineFramer:
    """Splits a byte stream into lines on CR, LF or CR LF; bounds line length.

    Empty lines are skipped (so CR LF split across two reads is harmless). A line
    longer than `max_line` yields one ProtocolError and everything up to the next
    terminator is discarded: the stream resynchronises on the next line.
    """

    def __init__(self, max_line: int = DEFAULT_MAX_LINE) -> None:
        if max_line < 1:
            raise ValueError("max_line must be positive")
        self.max_line = max_line
        self._buf = bytearray()
        self._discarding = False

    @property
    def pending(self) -> bytes:
        """Bytes received after the last terminator (a partial line)."""
        return bytes(self._buf)

    def feed(self, data: bytes) -> list[bytes | ProtocolError]:
        out: list[bytes | ProtocolError] = []
        pos = 0
        for m in _TERMINATOR.finditer(data):
            self._take(data[pos : m.start()], out, terminated=True)
            pos = m.end()
        self._take(data[pos:], out, terminated=False)
        return out

    def bytes_until_output(self, data: bytes) -> int | None:
        """How many bytes of `data` `feed` must take before it yields anything (a line or a
        ProtocolError), None if all of them yield nothing; changes nothing. A paced reader
        waits for that byte alone: the bytes before it only fill the buffer."""
        size, discarding = len(self._buf), self._discarding
        content = bool(self._buf.strip(b" \t"))
        for i, byte in enumerate(data):
            if byte in _TERMINATOR_BYTES:
                if content and not discarding:
                    return i + 1
                size, content, discarding = 0, False, False
            elif not discarding:
                size += 1
                content = content or byte not in _BLANK_BYTES
                if size > self.max_line:
                    return i + 1
        return None

    def _take(self, chunk: bytes, out: list[bytes | ProtocolError], *, terminated: bool) -> None:
        if self._discarding:
            if terminated:
                self._discarding = False
            return
        self._buf += chunk
        if len(self._buf) > self.max_line:
            out.append(ProtocolError(f"line longer than {self.max_line} bytes", bytes(self._buf)))
            self._buf.clear()
            self._discarding = not terminated
            return
        if terminated:
            line = bytes(self._buf)
            self._buf.clear()
            if line.strip(b" \t"):
                out.append(line)


def _decode_line(line: bytes) -> str | ProtocolError:
    if not _printable(line):
        return ProtocolError("non-ASCII or control bytes in line", line)
    return line.decode("ascii").strip()


# --------------------------------------------------------------------------- reply parser


def parse_reply_line(line: bytes) -> Reply | ProtocolError:
    """One line (without terminator) from the controller to a typed reply."""
    text = _decode_line(line)
    if isinstance(text, ProtocolError):
        return text
    tokens = text.split()
    if not tokens:
        return ProtocolError("empty line", line)
    head = tokens[0].upper()
    if head == "P":
        return _parse_position(tokens, line)
    if head == "?":
        return _parse_status(tokens, line)
    simple = _SIMPLE_REPLIES.get(head)
    if simple is not None:
        if len(tokens) != 1:
            return ProtocolError(f"unexpected text after {head}", line)
        reply: Reply = simple()
        return reply
    text_cls = _TEXT_REPLIES.get(head)
    if text_cls is not None:
        return text_cls(" ".join(tokens[1:]))
    return ProtocolError("unrecognised reply", line)


def _parse_position(tokens: list[str], line: bytes) -> Position | ProtocolError:
    if len(tokens) != 1 + AXIS_COUNT + 2:
        return ProtocolError(f"P line needs {AXIS_COUNT + 2} integers, got {len(tokens) - 1}", line)
    values = [_int_or_none(t) for t in tokens[1:]]
    ints = [v for v in values if v is not None]
    if len(ints) != len(values):
        return ProtocolError("P line field is not an integer in range", line)
    g, wr, wp, el, sh, ba, a, b = ints
    return Position((g, wr, wp, el, sh, ba), (a, b))


def _parse_status(tokens: list[str], line: bytes) -> StatusReport | ProtocolError:
    if len(tokens) != STATUS_TOKENS or tokens[0] != "?":
        return ProtocolError(f"status line needs {STATUS_TOKENS} tokens, got {len(tokens)}", line)
    mask = _int_or_none(tokens[STATUS_MASK_INDEX])
    counts = [_int_or_none(t) for t in tokens[STATUS_COUNTS_INDEX : STATUS_COUNTS_INDEX + 6]]
    ints = [c for c in counts if c is not None]
    if mask is None or mask < 0 or len(ints) != AXIS_COUNT:
        return ProtocolError("status mask or counts are not integers", line)
    g, wr, wp, el, sh, ba = ints
    return StatusReport(mask, (g, wr, wp, el, sh, ba), tuple(tokens))


class ReplyParser:
    """Driver side: feed bytes as they arrive, get replies and protocol errors in order."""

    def __init__(self, max_line: int = DEFAULT_MAX_LINE) -> None:
        self._framer = LineFramer(max_line)

    def feed(self, data: bytes) -> list[Reply | ProtocolError]:
        out: list[Reply | ProtocolError] = []
        for item in self._framer.feed(data):
            out.append(item if isinstance(item, ProtocolError) else parse_reply_line(item))
        return out


# --------------------------------------------------------------------------- command parser


@dataclass(frozen=True)
class UnknownCommand:
    """A well-formed ASCII line naming no known command (the controller answers >ERR)."""

    text: str


def parse_command_line(line: bytes) -> Command | UnknownCommand | ProtocolError:
    """One line (without terminator) sent to the controller, any case, extra spaces allowed."""
    text = _decode_line(line)
    if isinstance(text, ProtocolError):
        return text
    tokens = text.upper().split()
    if not tokens:
        return ProtocolError("empty line", line)
    joined = " ".join(tokens)
    for cls, keyword in _SIMPLE_COMMANDS.items():
        if joined == keyword:
            cmd: Command = cls()
            return cmd
    verb, args = tokens[0], tokens[1:]
    if verb not in ("RUN", "MOVE"):
        return UnknownCommand(text)
    expected = 10 if verb == "RUN" else 3
    if len(args) != expected:
        return ProtocolError(f"{verb} needs {expected} integers, got {len(args)}", line)
    values = [_int_or_none(a) for a in args]
    ints = [v for v in values if v is not None]
    if len(ints) != len(values):
        return ProtocolError(f"{verb} argument is not an integer in range", line)
    try:
        if verb == "RUN":
            s, r2, g, wr, wp, el, sh, ba, r9, r10 = ints
            return Run(s, (g, wr, wp, el, sh, ba), (r2, r9, r10))
        s, axis, direction = ints
        return Move(s, axis, direction)
    except ValueError as exc:
        return ProtocolError(str(exc), line)


class CommandParser:
    """Controller side (the fake robot): feed received bytes, get commands in order."""

    def __init__(self, max_line: int = DEFAULT_MAX_LINE) -> None:
        self._framer = LineFramer(max_line)

    def feed(self, data: bytes) -> list[Command | UnknownCommand | ProtocolError]:
        out: list[Command | UnknownCommand | ProtocolError] = []
        for item in self._framer.feed(data):
            out.append(item if isinstance(item, ProtocolError) else parse_command_line(item))
        return out

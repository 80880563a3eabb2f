"""The controller session in memory: a simulated serial line between a Session and its peer.

h11's test_connection.py is the model: no port, thread or clock. `SimLine` plays the
driver's part in simulated time: it opens requests on the session, carries their bytes to
the peer (the emulated controller of fake_robot/controller.py, or a test's own script)
through the real protocol module (encode_command, CommandParser, encode_reply, ReplyParser)
one byte-time per byte at the line's rate, feeds every byte that comes back to the session,
fires the session's deadlines, and keeps every outcome and event. Faults are the fake
robot's, in its grammar (fake_robot/faults.py), times counted from now.
"""

from __future__ import annotations

import functools
import heapq
import itertools
import math
import random
from collections import deque
from collections.abc import Callable
from typing import Protocol, TypeVar, cast

from drivers.labvolt5250.errors import LinkDown, ProtocolViolation, Resyncing
from drivers.labvolt5250.events import DriverEvent, LinkLost, LinkUp, PositionReading
from drivers.labvolt5250.model import ArmModel, JointPosition
from drivers.labvolt5250.protocol import (
    Command,
    CommandParser,
    GetPos,
    ProtocolError,
    Remote,
    Reply,
    ReplyParser,
    UnknownCommand,
    encode_command,
    encode_reply,
)
from drivers.labvolt5250.session import (
    Completed,
    DriverSettings,
    Failed,
    PlainCommand,
    Progress,
    RequestId,
    Result,
    Session,
    Write,
)
from fake_robot.controller import Controller, FakeRobotSettings
from fake_robot.faults import Fault, parse_faults
from fake_robot.server import BITS_PER_BYTE
from tests.fixtures_fake_robot import FAST_CONTROLLER, FAST_DRIVER

Received = Command | UnknownCommand | ProtocolError
E = TypeVar("E", bound=DriverEvent)


class Peer(Protocol):
    """The far end of the line: answers commands, and sends lines of its own as time passes."""

    def handle(self, cmd: Received, now: float) -> list[Reply]: ...

    def advance(self, now: float) -> list[Reply]: ...

    @property
    def moving(self) -> bool:
        """Whether `advance` may have something to say soon (the line then steps finely)."""
        ...


class Script:
    """A peer that never answers on its own: the test writes its lines (`SimLine.reply`)."""

    moving = False

    def handle(self, cmd: Received, now: float) -> list[Reply]:
        return []

    def advance(self, now: float) -> list[Reply]:
        return []


class SimLine:
    """A Session, a peer and the 9600-baud line between them, in simulated time."""

    def __init__(
        self,
        *,
        baud: int = 9600,
        peer: Peer | None = None,
        controller: FakeRobotSettings = FAST_CONTROLLER,
        settings: DriverSettings = FAST_DRIVER,
        arm: ArmModel | None = None,
        line_ending: bytes = b"\r",
        step_s: float = 0.002,
        seed: int = 0,
    ) -> None:
        self.session = Session(arm, settings)
        self.peer: Peer = peer if peer is not None else Controller(controller, arm)
        self.byte_s = BITS_PER_BYTE / baud
        self.line_ending = line_ending
        self.step_s = step_s  # how finely time goes while the peer moves
        self.now = 0.0
        self.link_up = True
        self.sent = bytearray()  # every byte the session's side wrote
        self.received: list[tuple[float, Received]] = []  # every line that reached the peer
        self.outcomes: dict[RequestId, Completed | Failed] = {}
        self.events: list[tuple[float, DriverEvent]] = []
        self.progress: list[str] = []
        self._to_peer: deque[tuple[float, int]] = deque()  # (arrival time, byte)
        self._to_host: deque[tuple[float, int]] = deque()
        self._peer_clock = self._host_clock = 0.0
        self._commands = CommandParser()
        self._replies = ReplyParser()
        self._held: list[tuple[float, bytes]] = []  # replies held back by a delay fault
        self._timers: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._rng = random.Random(seed)
        self._silent_until = -math.inf
        self._paused_until = -math.inf  # a stopped controller: bytes wait in the line
        self._delay_by = 0.0
        self._drop_replies = 0
        self._drop_prefixed: dict[str, int] = {}

    @property
    def controller(self) -> Controller:
        assert isinstance(self.peer, Controller), "this line's peer is a script"
        return self.peer

    # ---- the driver's part ---------------------------------------------------------

    def open(self, build: Callable[[float], Write], *, blocking: bool = True) -> RequestId | None:
        """Ask the session for a request and write it, as the driver does: a blocking call
        waits out a resync (up to resync_max_wait_s), a non-blocking one gets Resyncing."""
        s = self.session.settings
        give_up = self.now + s.resync_max_wait_s
        while True:
            try:
                write = build(self.now)
                break
            except Resyncing:
                if not blocking:
                    raise
                if self.now >= give_up:
                    raise ProtocolViolation("the line never went quiet") from None
                self.run_until(self.now + min(0.01, s.resync_quiet_s))
        if not self.link_up:
            self.session.write_failed(write)
            raise LinkDown("simulated link is down")
        self._write(write.commands)
        self._settle()
        return write.request

    def wait(self, request: RequestId | None, timeout: float | None = None) -> Result:
        """Like Request.result(timeout): run the line until the request is decided; giving
        up at `timeout` abandons it."""
        if request is None:
            return None
        limit = math.inf if timeout is None else self.now + timeout
        self.run_until(limit, lambda: request in self.outcomes)
        if request not in self.outcomes:
            self.session.abandon(request, self.now)
            self._settle()
        return self.result(request)

    def result(self, request: RequestId) -> Result:
        """The request's value, or its error raised; AssertionError while undecided."""
        outcome = self.outcomes.get(request)
        assert outcome is not None, f"request {request} is still undecided"
        if isinstance(outcome, Failed):
            raise outcome.error
        return outcome.value

    def call(self, build: Callable[[float], Write], timeout: float | None = None) -> Result:
        """open + wait: one blocking driver call."""
        return self.wait(self.open(build), timeout)

    def ask_for(self, build: Callable[[float], Write]) -> RequestId:
        """open, for a request that awaits a reply: its id."""
        request = self.open(build)
        assert request is not None, "no reply awaited"
        return request

    def ask(self, cmd: PlainCommand) -> RequestId:
        """Send a plain command without waiting for it (blocking on a resync, as the driver)."""
        return self.ask_for(lambda now: self.session.request(cmd, now))

    def do(self, cmd: PlainCommand) -> Result:
        return self.wait(self.ask(cmd))

    def read_position(self) -> PositionReading:
        reading = self.do(GetPos())
        assert isinstance(reading, PositionReading)
        return reading

    def home(self) -> None:
        """REMOTE then HARDHOME: the start of every session that moves."""
        self.do(Remote())
        self.call(lambda now: self.session.hardhome(now))

    def run(
        self,
        target: JointPosition,
        speed: int,
        *,
        wait: bool = True,
        timeout: float | None = None,
    ) -> RequestId | None:
        """RUN to a checked setpoint; waited, until its outcome (raised if an error)."""
        counts = self.session.check_setpoint(target)
        request = self.open(
            lambda now: self.session.run(counts, target, speed, now, wait=wait, timeout_s=timeout)
        )
        if wait:
            self.wait(request)
        return request

    def stream(
        self, setpoint: JointPosition | None, speed: int, timeout: float | None = None
    ) -> RequestId:
        """One tick (never waits); its reading comes with `wait(request, budget)`."""
        request = self.open(
            lambda now: self.session.stream(setpoint, speed, now, timeout_s=timeout),
            blocking=False,
        )
        assert request is not None
        return request

    # ---- time ------------------------------------------------------------------------

    def run_for(self, seconds: float) -> None:
        self.run_until(self.now + seconds)

    def run_until(self, t_end: float, until: Callable[[], bool] | None = None) -> bool:
        """Let time pass to `t_end`, or until `until()` holds (True then)."""
        while True:
            if until is not None and until():
                return True
            if self.now >= t_end:
                return False
            t = min(self._next_time(), t_end)
            assert t < math.inf, "waiting for ever: nothing is left to happen on the line"
            assert t < self.now + 3600, "simulated an hour without an outcome"
            self._step_to(t)

    def _next_time(self) -> float:
        times = [self.session.next_deadline()]
        if self._to_peer:
            times.append(self._to_peer[0][0])
        if self._to_host:
            times.append(self._to_host[0][0])
        times += [t for t, _ in self._held]
        if self._timers:
            times.append(self._timers[0][0])
        if self.peer.moving:
            times.append(self.now + self.step_s)
        return max(self.now, min(times))

    def _step_to(self, t: float) -> None:
        self.now = max(self.now, t)
        while self._timers and self._timers[0][0] <= self.now:
            heapq.heappop(self._timers)[2]()
        while self._to_peer and self._to_peer[0][0] <= self.now:
            at, byte = self._to_peer.popleft()
            for cmd in self._commands.feed(bytes([byte])):
                self.received.append((at, cmd))
                self._peer_says(self.peer.handle(cmd, at), at)
        self._peer_says(self.peer.advance(self.now), self.now)
        for release, data in [h for h in self._held if h[0] <= self.now]:
            self._held.remove((release, data))
            self._to_host_bytes(data, self.now)
        while self._to_host and self._to_host[0][0] <= self.now:
            at, byte = self._to_host.popleft()
            self.session.heard(at)
            for event in self._replies.feed(bytes([byte])):
                self.session.receive(event, at)
            self._settle()
        self.session.expire(self.now)
        self._settle()

    def at(self, delay_s: float, action: Callable[[], None]) -> None:
        """Run `action` `delay_s` from now (simulated)."""
        heapq.heappush(self._timers, (self.now + delay_s, next(self._seq), action))

    # ---- the wire --------------------------------------------------------------------

    def _write(self, commands: tuple[Command, ...]) -> None:
        data = b"".join(encode_command(c, line_ending=self.line_ending) for c in commands)
        self.sent += data
        if self.now < self._silent_until:
            return  # a hung controller: what arrives now is lost
        self._peer_clock = max(self._peer_clock, self.now, self._paused_until)
        for byte in data:
            self._peer_clock += self.byte_s
            self._to_peer.append((self._peer_clock, byte))

    def _peer_says(self, replies: list[Reply], at: float) -> None:
        for reply in replies:
            if at < self._silent_until:
                continue
            text = encode_reply(reply).decode("ascii", "replace").upper()
            prefix = next(
                (p for p, n in self._drop_prefixed.items() if n and text.startswith(p)), None
            )
            if prefix is not None:
                self._drop_prefixed[prefix] -= 1
                continue
            if self._drop_replies > 0:
                self._drop_replies -= 1
                continue
            if self._delay_by > 0:
                self._held.append((at + self._delay_by, encode_reply(reply)))
            else:
                self._to_host_bytes(encode_reply(reply), at)

    def reply(self, data: bytes, *, last_at: float | None = None) -> None:
        """Bytes from the peer's side (a script's lines, noise), paced like any: from now,
        or so that the last one arrives exactly at `last_at`."""
        if last_at is None:
            self._to_host_bytes(data, self.now)
            return
        assert last_at - (len(data) - 1) * self.byte_s >= self.now
        for i, byte in enumerate(data):
            self._to_host.append((last_at - (len(data) - 1 - i) * self.byte_s, byte))
        self._host_clock = last_at

    def _to_host_bytes(self, data: bytes, at: float) -> None:
        if not self.link_up:
            return  # lost on the unplugged cable
        self._host_clock = max(self._host_clock, at)
        for byte in data:
            self._host_clock += self.byte_s
            self._to_host.append((self._host_clock, byte))

    def _settle(self) -> None:
        for out in self.session.take_outputs():
            match out:
                case Write(commands=commands):
                    if self.link_up:
                        self._write(commands)
                case Completed(request=rid) | Failed(request=rid):
                    assert rid not in self.outcomes, f"request {rid} decided twice"
                    self.outcomes[rid] = out
                case Progress(text=text):
                    self.progress.append(text)
                case _:
                    self.events.append((self.now, out))

    # ---- faults ----------------------------------------------------------------------

    def inject(self, spec: str) -> None:
        """The fake robot's faults (fake_robot/faults.py grammar), times from now."""
        for fault in parse_faults(spec):
            if fault.at == 0:
                self._start(fault)  # at once, as the fake robot's control channel does
            else:
                self.at(fault.at, functools.partial(self._start, fault))

    def _start(self, f: Fault) -> None:
        now = self.now
        match f.kind:
            case "drop" | "unplug":
                self.unplug()
                if math.isfinite(f.duration):
                    self.at(f.duration, self.plug)
            case "garbage":
                noise = bytes(self._rng.randrange(0x80, 0x100) for _ in range(f.count))
                self.reply(noise + b"\r\n")
            case "silence":
                self._silent_until = max(self._silent_until, now + f.duration)
            case "delay":
                self._delay_by = f.delay
                if math.isfinite(f.duration):
                    self.at(f.duration, lambda: setattr(self, "_delay_by", 0.0))
            case "dropreply":
                if f.text:
                    self._drop_prefixed[f.text] = self._drop_prefixed.get(f.text, 0) + f.count
                else:
                    self._drop_replies += f.count
            case "stuck":
                self._peer_says(self.controller.set_stuck(f.axis, True, now), now)
                if math.isfinite(f.duration):
                    self.at(f.duration, lambda: self._unstick(f.axis))
            case "estop":
                self._peer_says(self.controller.press_estop(now), now)
            case "limit":
                self._peer_says(self.controller.trip_limit(f.axis, now), now)
            case _:
                raise AssertionError(f"unknown fault {f.kind}")

    def _unstick(self, axis: int) -> None:
        self._peer_says(self.controller.set_stuck(axis, False, self.now), self.now)

    def pause(self, duration_s: float) -> None:
        """The controller stops reading for `duration_s` (a SIGSTOP'd emulator): what is sent
        meanwhile waits in the line and reaches it, in order, when it wakes."""
        self._paused_until = max(self._paused_until, self.now + duration_s)
        held = [b for _, b in self._to_peer]
        self._to_peer.clear()
        self._peer_clock = self._paused_until
        for byte in held:
            self._peer_clock += self.byte_s
            self._to_peer.append((self._peer_clock, byte))

    def unplug(self) -> None:
        """The adapter is pulled: bytes in flight are lost, the link reports LinkLost."""
        self.link_up = False
        self._to_peer.clear()
        self._to_host.clear()
        self._held.clear()
        self.session.receive(LinkLost("simulated unplug"), self.now)
        self._settle()

    def plug(self) -> None:
        """Plugged back: fresh parsers on both ends, the link reports LinkUp."""
        self.link_up = True
        self._commands, self._replies = CommandParser(), ReplyParser()
        self.session.receive(LinkUp("sim"), self.now)
        self._settle()

    # ---- looking ---------------------------------------------------------------------

    def seen(self, kind: type[E]) -> list[E]:
        """The events of `kind` so far."""
        return [cast(E, e) for _, e in self.events if isinstance(e, kind)]

    def lines_received(self) -> int:
        return len(self.received)

"""The fake robot's I/O shell: a raw pty behind a stable symlink, paced like a 9600-baud line.

Everything the controller decides lives in `controller.Controller`; this module only moves
bytes and time. One thread (`PacingLoop`) runs one `select` loop, for one arm or for every
arm of a `labvolt fake-robot --arms N` (`SharedThreads`: one wake serves every arm due at
it, and a record sample is due at the same moments for all), and for each arm it

* reads what the client wrote and releases it to the command parser one byte per byte-time
  (a command really takes ~1.04 ms a byte to arrive), on absolute deadlines;
* advances the controller's simulated time from the wall clock (t = seconds since start;
  the arms of one loop share its start);
* writes replies as the host's adapter hands them over: each packet (up to
  `adapter_packet_bytes`, never past a line's end) once its last byte has had its byte-time
  on the wire, on absolute deadlines (sleeping a fixed time per byte loses ~9 % of the rate
  here, deadlines lose ~0.1 %: measured on this project's machine);
* wakes only when something is due: a reply byte, the received byte that completes a line
  (the bytes before it only fill the parser's buffer), the controller's next event (an
  arrival, a switch, a homing step), a fault, a record sample; not on a fixed tick;
* fires the scheduled and injected faults, writes the record (its lines: docs/cli.md "The
  record") and serves the control socket.

`baud=0` turns pacing off (fast tests).
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import queue
import random
import select
import socket
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from drivers.labvolt5250.model import ArmModel
from drivers.labvolt5250.protocol import (
    LineFramer,
    ProtocolError,
    Reply,
    parse_command_line,
    reply_text,
)
from fake_robot.controller import Controller, FakeRobotSettings, SceneLike
from fake_robot.faults import Fault, FaultSpecError, parse_faults

BITS_PER_BYTE = 10  # 8N1: start + 8 data + stop
RECORD_PERIOD_S = 0.02  # counts in the record at 50 Hz
RECORD_FLUSH_S = 0.02  # the record's lines reach its file this often
IDLE_WAKE_S = 0.25  # a full turn at least this often (everything due has its own deadline)
# while the axes move the controller runs (and checks its collisions) at every command and
# event, and at least this often: what the record says of a collision is never later
ADVANCE_EVERY_S = 0.1


@dataclass
class _Pending:
    """A reply line waiting for its release time (delay fault)."""

    release: float
    data: bytes
    text: str


@dataclass(order=True)
class _Timed:
    t: float
    seq: int
    action: str = field(compare=False)
    fault: Fault = field(compare=False)


class FakeRobotServer:
    """The emulated controller on a pty at `link_path`; a context manager (thread inside).

    `inject(spec)` adds faults at run time (same grammar as `--faults`, times from now);
    `control_path` additionally opens a UNIX socket taking one JSON object per line:
    `{"inject": "estop"}`, `{"state": true}`; each answered with one JSON line.
    """

    def __init__(
        self,
        link_path: str | Path,
        baud: int = 9600,
        settings: FakeRobotSettings | None = None,
        scene: SceneLike | None = None,
        faults: str | list[Fault] = "",
        record: str | Path | None = None,
        control_path: str | Path | None = None,
        arm: ArmModel | None = None,
        seed: int = 0,
        thread_setup: Callable[[str], object] | None = None,
        on_end: Callable[[], object] | None = None,
        threads: SharedThreads | None = None,
    ) -> None:
        if baud < 0:
            raise ValueError(f"baud must be >= 0 (0 = no pacing), got {baud}")
        # run first on each of the server's threads, with its role ("pacing" or "record"):
        # e.g. its scheduling priority (shared threads: theirs, given to SharedThreads)
        self._thread_setup = thread_setup
        self._on_end = on_end  # called when the pacing thread ends, for whatever reason
        self._shared = threads  # None: a pacing thread and a record writer of its own
        self._loop: PacingLoop | None = None
        self._writer: RecordWriter | None = None
        self._poked = False  # woken from another thread: a full turn at the next wake
        self._wake_at_s = 0.0  # when the loop is next due to turn it (its own clock)
        self.link_path = Path(link_path)
        self.baud = baud
        self.byte_time = BITS_PER_BYTE / baud if baud else 0.0
        self.controller = Controller(settings, arm, scene)
        self._initial = parse_faults(faults) if isinstance(faults, str) else list(faults)
        self._record_path = Path(record) if record else None
        self._control_path = Path(control_path) if control_path else None
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self._inbox: queue.Queue[Fault] = queue.Queue()
        self._master = -1
        self._slave = -1
        self._t0 = 0.0
        self._seq = 0
        self._timers: list[_Timed] = []
        self._framer = LineFramer()
        self._rx: list[tuple[float, int]] = []  # (delivery time, byte) waiting for the parser
        self._rx_clock = 0.0
        self._rx_due = math.inf  # when the parser next has a whole line (or an overlong one)
        self._event_due = math.inf  # the controller's next event of its own (next_event_s)
        self._due = 0.0  # anything but a reply byte (_next_due): the first turn is a full one
        self._tx = bytearray()
        self._tx_clock = 0.0
        self._tx_blocked = False
        self._pending: list[_Pending] = []
        self._silent_until = -math.inf
        self._delay_by = 0.0
        self._drop_replies = 0
        self._drop_prefixed: dict[str, int] = {}  # dropreply with TEXT: lines left to drop
        self._spare: tuple[int, int] | None = None  # unplugged: the device it comes back as
        self._link_up = False
        self._record: RecordFile | None = None
        self._next_sample = 0.0
        self._advanced_at = 0.0  # when the pacing loop last ran the controller
        self._counts_logged: tuple[int, ...] | None = None  # the record's last counts line
        self._collisions_logged = 0
        self._object_events_logged = 0
        self._control: socket.socket | None = None
        self._clients: dict[int, tuple[socket.socket, bytearray]] = {}
        self.error: BaseException | None = None
        self.lines_rx = 0
        self.lines_tx = 0
        self.wakes = 0  # turns of the pacing loop: its own overhead, for tests and benchmarks

    # ---- life cycle -------------------------------------------------------------------

    def start(self) -> FakeRobotServer:
        """Open the pty and symlink (ready for clients on return), then join the pacing loop
        (its own thread, or the shared one)."""
        if self._loop is not None:
            raise RuntimeError("server already started")
        shared = self._shared
        self._loop = shared.loop if shared else PacingLoop(self._thread_setup)
        self._writer = shared.writer if shared else RecordWriter(self._thread_setup)
        # the loop's clock: the arms of one loop share it, and so the record's 50 Hz grid
        self._t0 = self._loop.t0
        started_s = self.now()
        # the link last: whoever waits for it to appear (`labvolt daemon --fake`) knows the
        # server has its record and control socket; one that fails leaves nothing behind
        try:
            if self._record_path is not None:
                self._record = self._writer.open(self._record_path)
                # the wall clock of t = 0, so a reader can place the record among its events
                self._log(0.0, started_unix_s=round(time.time() - (time.monotonic() - self._t0), 6))
            if self._control_path is not None:
                self._open_control()
            self._open_pty()
        except BaseException:
            self.stop()
            raise
        for f in self._initial:
            self._schedule(f, started_s + f.at)
        self._loop.add(self)
        return self

    def stop(self) -> None:
        """Leave the loop, close everything and remove the symlink (idempotent)."""
        if self._loop is not None:
            if self._shared is None:
                self._loop.stop()  # its thread ends: on_end, as for whatever reason it ends
            self._loop.remove(self)
            self._loop = None
        self._close_pty()
        if self._spare is not None:
            for fd in self._spare:
                os.close(fd)
            self._spare = None
        for sock, _ in list(self._clients.values()):
            sock.close()
        self._clients.clear()
        if self._control is not None:
            self._control.close()
            self._control = None
            with contextlib.suppress(FileNotFoundError):
                assert self._control_path is not None
                self._control_path.unlink()
        if self._record is not None:
            assert self._writer is not None
            self._writer.close(self._record)
            self._record = None
        if self._writer is not None and self._shared is None:
            self._writer.stop()
        self._writer = None

    def __enter__(self) -> FakeRobotServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- public API (any thread) ------------------------------------------------------

    def now(self) -> float:
        """Seconds since start: the controller's simulated time and the record's `t`."""
        return time.monotonic() - self._t0

    def inject(self, spec: str | Fault) -> None:
        """Add faults now (times in the spec count from now). Raises FaultSpecError."""
        faults = [spec] if isinstance(spec, Fault) else parse_faults(spec)
        for f in faults:
            self._inbox.put(f)
        self._wake()

    @property
    def link_up(self) -> bool:
        return self._link_up

    def state(self) -> dict[str, Any]:
        """A snapshot for tests and the control channel."""
        with self._lock:
            self._catch_up()
            c = self.controller
            return {
                "t": round(self.now(), 4),
                "link_up": self._link_up,
                "counts": list(c.counts),
                "homed": c.homed,
                "estop": c.estop,
                "remote": c.remote,
                "moving": c.moving,
                "torque": c.torque,
                "stuck": sorted(c.stuck),
                "limit_mask": c.limit_mask(),
                "collisions": len(c.collisions),
                "objects": [
                    {"name": o.name, "center_cm": list(o.center_cm), "held": o.held}
                    for o in c.objects()
                ],
                "lines_rx": self.lines_rx,
                "lines_tx": self.lines_tx,
            }

    def collisions(self) -> list[dict[str, Any]]:
        with self._lock:
            self._catch_up()
            return [{"t": e.t, **e.as_dict()} for e in self.controller.collisions]

    # ---- pty --------------------------------------------------------------------------

    @staticmethod
    def _new_pty() -> tuple[int, int]:
        master, slave = os.openpty()
        tty.setraw(slave)  # at once: else bytes written before the client opens come back echoed
        os.set_blocking(master, False)
        return master, slave

    def _open_pty(self, pair: tuple[int, int] | None = None) -> None:
        master, slave = pair or self._new_pty()
        self._master, self._slave = master, slave
        target = os.ttyname(slave)
        if self.link_path.exists() and not self.link_path.is_symlink():
            self._close_pty()
            raise FileExistsError(f"{self.link_path} exists and is not a symlink; not replacing it")
        tmp = self.link_path.with_name(f".{self.link_path.name}.{os.getpid()}.tmp")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(target, tmp)
        os.replace(tmp, self.link_path)
        self._framer = LineFramer()
        self._rx.clear()
        self._rx_due = math.inf
        self._tx.clear()
        self._tx_blocked = False
        self._pending.clear()
        self._link_up = True

    def _close_pty(self) -> None:
        if self._master >= 0:
            with contextlib.suppress(OSError):
                target = os.ttyname(self._slave)
                if os.readlink(self.link_path) == target:
                    self.link_path.unlink()
            os.close(self._master)
            os.close(self._slave)
        self._master = self._slave = -1
        self._link_up = False

    # ---- control socket ---------------------------------------------------------------

    def _open_control(self) -> None:
        assert self._control_path is not None
        with contextlib.suppress(FileNotFoundError):
            self._control_path.unlink()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.bind(str(self._control_path))
        sock.listen(4)
        sock.setblocking(False)
        self._control = sock

    def _serve_control(self, ready: list[int]) -> None:
        if self._control is not None and self._control.fileno() in ready:
            with contextlib.suppress(BlockingIOError):
                conn, _ = self._control.accept()
                conn.setblocking(False)
                self._clients[conn.fileno()] = (conn, bytearray())
        for fd in [fd for fd in ready if fd in self._clients]:
            conn, buf = self._clients[fd]
            try:
                data = conn.recv(4096)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                data = b""
            if not data:
                conn.close()
                del self._clients[fd]
                continue
            buf += data
            while b"\n" in buf:
                line, _, rest = bytes(buf).partition(b"\n")
                buf[:] = rest
                answer = self._control_request(line)
                with contextlib.suppress(OSError):
                    conn.setblocking(True)
                    conn.sendall(json.dumps(answer).encode() + b"\n")
                    conn.setblocking(False)

    def _control_request(self, line: bytes) -> dict[str, Any]:
        try:
            req = json.loads(line)
        except ValueError as exc:
            return {"ok": False, "error": f"not JSON: {exc}"}
        if not isinstance(req, dict) or not req.keys() <= {"inject", "state"} or not req:
            return {"ok": False, "error": 'expected {"inject": SPEC} or {"state": true}'}
        out: dict[str, Any] = {"ok": True}
        if "inject" in req:
            if not isinstance(req["inject"], str):
                return {"ok": False, "error": "inject takes a fault spec string"}
            try:
                for f in parse_faults(req["inject"]):
                    self._schedule(f, self.now() + f.at)
            except FaultSpecError as exc:
                return {"ok": False, "error": str(exc)}
            with self._lock:
                self._fire_timers(self.now())  # "at once" faults show in this answer's state
        if req.get("state"):
            with self._lock:  # the counts as of now, not as of the last event
                self._advance(self.now())
            out["state"] = self.state()
        return out

    # ---- loop -------------------------------------------------------------------------

    def _wake(self) -> None:
        """A full turn at the loop's next wake, which is now (from any thread)."""
        self._poked = True
        if self._loop is not None:
            self._loop.wake()

    def _watched(self) -> tuple[list[int], list[int]]:
        """What the loop selects on for this arm: read (its pty, its control socket and
        clients) and write (its pty, while a reply waits for a reader or is unpaced)."""
        fds = [self._master] if self._master >= 0 else []
        if self._control is not None:
            fds.append(self._control.fileno())
        fds += list(self._clients)
        want_write = self._tx and (self._tx_blocked or self.byte_time == 0)
        return fds, [self._master] if self._master >= 0 and want_write else []

    def _turn(self, ready: list[int], poked: bool) -> None:
        """One wake of this arm: `ready` its descriptors the select returned."""
        self.wakes += 1
        now = self.now()
        if not ready and not poked and now < self._due:
            self._write_tx(now)  # a reply byte's time, and nothing else's: the common wake
            return
        while not self._inbox.empty():
            f = self._inbox.get_nowait()
            self._schedule(f, now + f.at)
        if self._master >= 0 and self._master in ready:
            self._read_pty(now)
        self._serve_control(ready)
        with self._lock:
            self._fire_timers(now)
            self._deliver_rx(now)
            sample = self._record is not None and now >= self._next_sample
            if (
                now >= self._event_due
                or (sample and self.controller.holding)
                or (self.controller.moving and now >= self._advanced_at + ADVANCE_EVERY_S)
            ):
                self._advance(now)  # (a sample of the counts alone needs none: counts_at)
            self._release_pending(now)
            self._record_tick(now)
            self._due = self._next_due(now)
        self._write_tx(now)

    def _advance(self, now: float) -> None:
        """Run the controller up to `now` and send what it says on its own. Between its events
        nothing is due, so a wake for a byte alone leaves it (and its numpy) be."""
        self._emit(self.controller.advance(now), now)
        self._event_due = self.controller.next_event_s()
        self._advanced_at = now

    def _catch_up(self) -> None:
        """From another thread, under the lock: the controller run up to now (what it sends
        meanwhile is written by the pacing loop, woken for it)."""
        if self._loop is not None and self.controller.moving:
            self._advance(self.now())
            self._wake()

    def _next_due(self, now: float) -> float:
        """The next moment anything but a reply byte is due. It changes only in a full turn of
        the loop (what could change it from outside, an injection or a control request, makes
        one), so the wakes between only write bytes."""
        due = min(now + IDLE_WAKE_S, self._rx_due, self._event_due)
        if self.controller.moving:
            due = min(due, self._advanced_at + ADVANCE_EVERY_S)
        if self._pending:
            due = min(due, min(p.release for p in self._pending))
        if self._timers:
            due = min(due, self._timers[0].t)
        if self._record is not None and (
            self.controller.moving or self.controller.counts != self._counts_logged
        ):  # at rest with the counts on record, no sample is due
            due = min(due, self._next_sample)
        return due

    def _wake_at(self) -> float:
        """When this arm is next due (its own clock): anything but a reply byte, or the
        reply's next packet."""
        wake = self._due
        if self._tx and not self._tx_blocked:
            wake = min(wake, self._tx_clock + self._packet_bytes() * self.byte_time)
        return wake

    def _read_pty(self, now: float) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return  # no client has the port open; nothing to read
        if now < self._silent_until:
            return  # a hung controller: what arrives now is lost
        if self.byte_time == 0:
            self._feed(data, now)
            return
        self._rx_clock = max(self._rx_clock, now)
        for b in data:
            self._rx_clock += self.byte_time
            self._rx.append((self._rx_clock, b))
        self._update_rx_due()

    def _deliver_rx(self, now: float) -> None:
        if now < self._rx_due:
            return  # the bytes due by now complete no line: the parser would only buffer them
        n = 0
        while n < len(self._rx) and self._rx[n][0] <= now:
            n += 1
        if n:
            data = bytes(b for _, b in self._rx[:n])
            del self._rx[:n]
            self._feed(data, now)
        self._update_rx_due()

    def _update_rx_due(self) -> None:
        k = self._framer.bytes_until_output(bytes(b for _, b in self._rx))
        self._rx_due = math.inf if k is None else self._rx[k - 1][0]

    def _feed(self, data: bytes, now: float) -> None:
        for item in self._framer.feed(data):
            if isinstance(item, ProtocolError):
                cmd: Any = item
                self._log(now, rx=item.raw.decode("ascii", "backslashreplace"))
            else:
                cmd = parse_command_line(item)
                self._log(now, rx=item.decode("ascii", "backslashreplace"))
            self.lines_rx += 1
            self._emit(self.controller.handle(cmd, now), now)
            self._event_due = self.controller.next_event_s()

    def _emit(self, replies: list[Reply], now: float) -> None:
        for reply in replies:
            text = reply_text(reply)
            if now < self._silent_until:
                continue
            prefix = next(
                (p for p, n in self._drop_prefixed.items() if n and text.upper().startswith(p)),
                None,
            )
            if prefix is not None or self._drop_replies > 0:
                if prefix is not None:
                    self._drop_prefixed[prefix] -= 1
                else:
                    self._drop_replies -= 1
                self._log(now, fault={"kind": "dropreply", "line": text})
                continue
            data = text.encode("ascii") + b"\r\n"
            if self._delay_by > 0:
                self._pending.append(_Pending(now + self._delay_by, data, text))
            else:
                self._queue_tx(data, text, now)

    def _release_pending(self, now: float) -> None:
        due = [p for p in self._pending if p.release <= now]
        if due:
            self._pending = [p for p in self._pending if p.release > now]
            for p in due:
                self._queue_tx(p.data, p.text, now)

    def _queue_tx(self, data: bytes, text: str | None, now: float) -> None:
        if self._master < 0:
            return  # link down: the line is lost on the unplugged cable
        if not self._tx:
            self._tx_clock = max(self._tx_clock, now)
        self._tx += data
        if text is not None:
            self.lines_tx += 1
            self._log(now, tx=text)

    def _write_tx(self, now: float) -> None:
        if self._master < 0 or not self._tx:
            return
        if self.byte_time == 0:
            n = len(self._tx)
        else:
            # a packet is written once its last byte would have fully arrived over the wire
            arrived = min(len(self._tx), int((now - self._tx_clock) / self.byte_time + 1e-9))
            n = 0
            while n < arrived and n + self._packet_bytes(n) <= arrived:
                n += self._packet_bytes(n)
        if n <= 0:
            return
        try:
            written = os.write(self._master, bytes(self._tx[:n]))
        except (BlockingIOError, InterruptedError):
            self._tx_blocked = True  # the client is not reading: wait until it drains
            return
        except OSError:
            written = n  # nobody reading: bytes fall off the end of the wire
        self._tx_blocked = False
        del self._tx[:written]
        self._tx_clock += written * self.byte_time

    def _packet_bytes(self, start: int = 0) -> int:
        """The size of the packet that begins `start` bytes into the reply queue: up to the
        adapter's packet, ended early by a line feed (or by the queue's end, as the adapter's
        latency timer would hand over the rest)."""
        end = min(len(self._tx), start + self.controller.settings.adapter_packet_bytes)
        line_end = self._tx.find(b"\n", start, end)
        return (line_end + 1 if line_end >= 0 else end) - start

    # ---- faults -----------------------------------------------------------------------

    def _schedule(self, f: Fault, t: float, action: str = "start") -> None:
        self._seq += 1
        self._timers.append(_Timed(t, self._seq, action, f))
        self._timers.sort()

    def _fire_timers(self, now: float) -> None:
        while self._timers and self._timers[0].t <= now:
            timed = self._timers.pop(0)
            self._apply(timed, now)
            self._event_due = self.controller.next_event_s()

    def _apply(self, timed: _Timed, now: float) -> None:
        f, ctl = timed.fault, self.controller
        if timed.action == "start":
            self._log(now, fault={"kind": f.kind, "axis": f.axis, "count": f.count})
        end = now + f.duration
        if f.kind == "drop":
            if timed.action == "start":
                self._close_pty()
                if math.isfinite(end):
                    self._schedule(f, end, "end")
            elif self._master < 0:
                self._open_pty()
        elif f.kind == "unplug":
            if timed.action == "start" and self._master >= 0:
                # the device it comes back as is allocated while the old one still exists,
                # so it gets another /dev/pts number: only the stable path stays the same
                self._spare = self._new_pty()
                self._close_pty()
                if math.isfinite(end):
                    self._schedule(f, end, "end")
            elif timed.action == "end" and self._spare is not None:
                spare, self._spare = self._spare, None
                self._open_pty(spare)
        elif f.kind == "garbage":
            noise = bytes(self._rng.randrange(0x80, 0x100) for _ in range(f.count))
            self._queue_tx(noise + b"\r\n", None, now)
        elif f.kind == "silence":
            self._silent_until = max(self._silent_until, end)
        elif f.kind == "delay":
            self._delay_by = f.delay if timed.action == "start" else 0.0
            if timed.action == "start" and math.isfinite(end):
                self._schedule(f, end, "end")
        elif f.kind == "dropreply":
            if f.text:
                self._drop_prefixed[f.text] = self._drop_prefixed.get(f.text, 0) + f.count
            else:
                self._drop_replies += f.count
        elif f.kind == "stuck":
            stuck = timed.action == "start"
            self._emit(ctl.set_stuck(f.axis, stuck, now), now)
            if stuck and math.isfinite(end):
                self._schedule(f, end, "end")
        elif f.kind == "estop":
            self._emit(ctl.press_estop(now), now)
        elif f.kind == "limit":
            self._emit(ctl.trip_limit(f.axis, now), now)

    # ---- record -----------------------------------------------------------------------

    def _log(self, now: float, **entry: Any) -> None:
        if self._record is not None:
            self._record.put(json.dumps({"t": round(now, 4), **entry}))

    def _record_tick(self, now: float) -> None:
        if self._record is None:
            return
        coll = self.controller.collisions
        for e in coll[self._collisions_logged :]:
            self._record.put(json.dumps({"t": round(e.t, 4), "collision": e.as_dict()}))
        self._collisions_logged = len(coll)
        changes = self.controller.object_events
        for o in changes[self._object_events_logged :]:
            self._record.put(json.dumps({"t": round(o.t, 4), "object": o.as_dict()}))
        self._object_events_logged = len(changes)
        if now >= self._next_sample:
            # at 50 Hz while the axes move, and once more at rest: a motion's end, a fault
            counts = self.controller.counts_at(now)
            if self.controller.moving or counts != self._counts_logged:
                self._counts_logged = counts
                self._log(now, counts=list(counts))
            held = self.controller.held_sample()
            if held is not None:
                self._log(now, object=held.as_dict())
            self._next_sample += RECORD_PERIOD_S
            if self._next_sample <= now:  # fell behind (a stalled machine): skip, don't burst
                self._next_sample = now + RECORD_PERIOD_S


class PacingLoop:
    """The pacing thread: one `select` over every pty, control socket and client of its
    arms, waking at the earliest moment any arm is due (each arm's turn is what a loop of
    its own would do at that wake). One arm's loop is its own; `labvolt fake-robot --arms
    N`'s N arms share one, with one clock, so the 50 Hz record grid is common to all and
    one wake serves every arm's sample. An arm that raises in its turn ends the loop (its
    `error` says why) and every arm's `on_end` is called."""

    def __init__(self, thread_setup: Callable[[str], object] | None = None) -> None:
        self.t0 = time.monotonic()
        self._thread_setup = thread_setup
        self._arms: list[FakeRobotServer] = []
        self._failed: list[FakeRobotServer] = []  # the arm whose turn raised, ending the loop
        # held while the loop turns its arms and while an arm joins or leaves: an arm that
        # has left is never turned again, so its files may be closed then
        self._members = threading.Lock()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._running = True
        self._thread = threading.Thread(target=self._run, name="fake-robot", daemon=True)
        self._thread.start()

    def add(self, arm: FakeRobotServer) -> None:
        with self._members:
            self._arms.append(arm)
        self.wake()

    def remove(self, arm: FakeRobotServer) -> None:
        with self._members:
            if arm in self._arms:
                self._arms.remove(arm)
        self.wake()

    def wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def stop(self) -> None:
        """End the thread (idempotent)."""
        if self._running:
            self._running = False
            self.wake()
            self._thread.join(timeout=5)
            for fd in (self._wake_r, self._wake_w):
                os.close(fd)

    def _run(self) -> None:
        if self._thread_setup is not None:
            self._thread_setup("pacing")
        try:
            while self._running:
                self._step()
        finally:  # for whatever reason: a stop, or an arm's turn raised
            with self._members:
                ended = [*self._failed, *self._arms]
            for arm in ended:
                if arm._on_end is not None:
                    arm._on_end()

    def _step(self) -> None:
        """One wake: every arm whose moment, descriptor or poke it is, turned."""
        with self._members:
            arms = list(self._arms)
        rfds, wfds, wake_at = [self._wake_r], [], math.inf
        for arm in arms:
            r, w = arm._watched()
            rfds += r
            wfds += w
            arm._wake_at_s = arm._wake_at()
            wake_at = min(wake_at, self.t0 + arm._wake_at_s)
        timeout = max(0.0, wake_at - time.monotonic()) if arms else None
        try:
            ready, writable, _ = select.select(rfds, wfds, [], timeout)
        except OSError as exc:  # an arm left and closed a descriptor meanwhile: look again
            if exc.errno == errno.EBADF:
                return
            raise
        if self._wake_r in ready:
            with contextlib.suppress(BlockingIOError):
                os.read(self._wake_r, 4096)
        hit = set(ready) | set(writable)
        with self._members:
            for arm in [a for a in arms if a in self._arms]:
                own, out = arm._watched()
                mine = [fd for fd in own if fd in hit]
                poked, arm._poked = arm._poked, False
                if not (mine or poked or any(fd in hit for fd in out)) and (
                    time.monotonic() - self.t0 < arm._wake_at_s
                ):
                    continue
                try:
                    arm._turn(mine, poked)
                except BaseException as exc:  # the loop must not die silently
                    arm.error = exc
                    self._arms.remove(arm)
                    self._failed.append(arm)
                    raise


class RecordFile:
    """One arm's record, written by a RecordWriter."""

    def __init__(self, path: Path, writer: RecordWriter) -> None:
        self.file: IO[str] = path.open("w", encoding="utf-8")
        self._writer = writer

    def put(self, line: str) -> None:
        self._writer.put(self, line)


class RecordWriter:
    """The records' thread: the pacing loop hands it lines and never waits for the disk
    (a real controller does not stall while its host's disk is busy: on this machine a
    write() to a file sometimes blocked for 100-300 ms while other processes fsync'd).
    It writes what was handed over every RECORD_FLUSH_S, flushed, so live readers see the
    record within tens of milliseconds; a hand-over wakes nobody (a wake-up per line, with
    the GIL handed back and forth each time, cost the pacing loop more than the lines).
    One arm's writer is its own; the arms of one PacingLoop share one (started with the
    first record opened)."""

    def __init__(self, thread_setup: Callable[[str], object] | None = None) -> None:
        self._thread_setup = thread_setup
        # appended by the pacing thread, taken by this one: a line, or a close's signal
        self._lines: deque[tuple[RecordFile, str | threading.Event]] = deque()
        self._closing = threading.Event()
        self._handed = threading.Event()  # a line was handed over since the last batch
        self._thread: threading.Thread | None = None

    def open(self, path: Path) -> RecordFile:
        record = RecordFile(path, self)
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="fake-robot-record", daemon=True)
            self._thread.start()
        return record

    def put(self, record: RecordFile, line: str) -> None:
        self._lines.append((record, line))
        self._handed.set()  # no waiter while the writer gathers a batch: no wake-up then

    def close(self, record: RecordFile) -> None:
        """Write everything handed over for `record`, then close it."""
        written = threading.Event()
        self._lines.append((record, written))
        self._handed.set()
        if self._thread is not None and self._thread.is_alive():
            written.wait(timeout=10)
        record.file.close()

    def stop(self) -> None:
        """Write everything handed over, then end the thread."""
        self._closing.set()
        self._handed.set()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def _run(self) -> None:
        if self._thread_setup is not None:
            self._thread_setup("record")
        while True:
            self._handed.wait()  # nothing handed over: asleep (an arm at rest writes nothing)
            closing = self._closing.wait(RECORD_FLUSH_S)
            self._handed.clear()  # before taking the lines: one handed over after is kept
            batch: dict[RecordFile, list[str]] = {}
            closed: list[threading.Event] = []
            with contextlib.suppress(IndexError):
                while True:
                    record, item = self._lines.popleft()
                    if isinstance(item, str):
                        batch.setdefault(record, []).append(item)
                    else:
                        closed.append(item)
            for record, lines in batch.items():
                record.file.write("".join(f"{line}\n" for line in lines))
                record.file.flush()
            for written in closed:
                written.set()
            if closing:
                return


@dataclass(frozen=True)
class SharedThreads:
    """The threads several arms' servers share (`FakeRobotServer(threads=...)`): one pacing
    loop and one record writer, each started with `thread_setup` run first on it."""

    loop: PacingLoop
    writer: RecordWriter

    @classmethod
    def start(cls, thread_setup: Callable[[str], object] | None = None) -> SharedThreads:
        return cls(PacingLoop(thread_setup), RecordWriter(thread_setup))

    def stop(self) -> None:
        """After every arm's server has stopped."""
        self.loop.stop()
        self.writer.stop()

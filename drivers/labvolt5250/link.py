"""The serial transport to the controller: open, write lines, read replies, survive unplugging.

A thin I/O shell around the sans-I/O protocol module. One reader thread owns the
port's lifetime: it reads whatever bytes arrived, feeds them to a ReplyParser
and hands every event to a callback, so callers never block on the line. When
the adapter disappears (SerialException, errno 5, the device path vanishing) the
thread reports `LinkLost`, closes the port and reopens it with exponential
back-off, reporting `LinkUp` when it is back. Writes happen in the caller's
thread: a line of ~60 bytes fits the OS buffer, so they return at once.

Matching replies to commands is the driver's job, not the link's: the link only
knows lines.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable, Sequence
from typing import Literal

import serial
from pydantic import BaseModel, ConfigDict, Field

from drivers.labvolt5250.events import LinkEvent, LinkLost, LinkUp
from drivers.labvolt5250.protocol import (
    DEFAULT_MAX_LINE,
    Command,
    ProtocolError,
    ReplyParser,
    encode_command,
)

__all__ = ["LinkDownError", "LinkEvent", "LinkLost", "LinkSettings", "LinkUp", "SerialLink"]

_ENDINGS = {"CR": b"\r", "CRLF": b"\r\n"}
_PARITY = {
    "N": serial.PARITY_NONE,
    "E": serial.PARITY_EVEN,
    "O": serial.PARITY_ODD,
    "M": serial.PARITY_MARK,
    "S": serial.PARITY_SPACE,
}


class LinkSettings(BaseModel):
    """Serial line settings; field names match the daemon's `[serial]` section.

    9600 8N1 without flow control is *sure* (docs/protocol.md); the line ending is
    the client's choice (the controller accepts CR and CR LF).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    port: str
    baud: int = Field(9600, gt=0)
    bytesize: Literal[5, 6, 7, 8] = 8
    parity: Literal["N", "E", "O", "M", "S"] = "N"
    stopbits: Literal[1, 2] = 1
    xonxoff: bool = False
    rtscts: bool = False
    dsrdtr: bool = False
    line_ending: Literal["CR", "CRLF"] = "CR"
    max_line_bytes: int = Field(DEFAULT_MAX_LINE, ge=16)
    # how long one read waits for a first byte; a close or a failed write wakes it at once
    # (pyserial's cancel_read), and an unplugged adapter fails the read itself, so this only
    # paces the presence check of an idle line
    poll_s: float = Field(0.25, gt=0, le=1.0)
    # a write that cannot complete in this time means the line is dead (flow stuck, adapter gone)
    write_timeout_s: float = Field(1.0, gt=0)
    # a device path that no longer exists is an unplugged adapter, even before a read fails
    presence_check_s: float = Field(0.25, gt=0)
    reconnect_initial_s: float = Field(0.2, gt=0)
    reconnect_max_s: float = Field(5.0, gt=0)
    reconnect_factor: float = Field(2.0, ge=1.0)


EventCallback = Callable[[LinkEvent, float], None]
"""Called from the reader thread with each event and its time.monotonic() stamp; keep it short."""


class LinkDownError(Exception):
    """Raised to a writer when the port is not open."""


class SerialLink:
    """One serial port, reopened on failure until `close()`."""

    def __init__(
        self,
        settings: LinkSettings,
        on_event: EventCallback,
        *,
        serial_factory: Callable[..., serial.Serial] = serial.Serial,
        thread_setup: Callable[[], object] | None = None,
    ) -> None:
        self.settings = settings
        self._on_event = on_event
        self._factory = serial_factory
        self._thread_setup = thread_setup  # run first on the reader thread (e.g. its priority)
        self._ending = _ENDINGS[settings.line_ending]
        self._port: serial.Serial | None = None
        self._write_lock = threading.Lock()
        self._up = threading.Event()
        self._stopping = threading.Event()
        self._broken: str | None = None
        self._thread: threading.Thread | None = None
        self.bytes_sent = 0
        self.bytes_received = 0
        self.protocol_errors = 0
        self.connects = 0
        self.last_rx_monotonic = 0.0

    # ---- lifecycle -----------------------------------------------------------------

    def start(self) -> None:
        """Start the reader thread; it opens the port (retrying with back-off)."""
        if self._thread is not None:
            raise RuntimeError("link already started")
        self._thread = threading.Thread(
            target=self._run, name=f"labvolt-link {self.settings.port}", daemon=True
        )
        self._thread.start()

    @property
    def started(self) -> bool:
        return self._thread is not None

    def wait_up(self, timeout: float) -> bool:
        return self._up.wait(timeout)

    @property
    def is_up(self) -> bool:
        return self._up.is_set()

    def close(self) -> None:
        """Stop the thread and close the port; safe to call twice."""
        self._stopping.set()
        self._wake_reader()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._close_port()

    def __enter__(self) -> SerialLink:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- writing -------------------------------------------------------------------

    def encode(self, commands: Sequence[Command]) -> bytes:
        return b"".join(encode_command(c, line_ending=self._ending) for c in commands)

    def send(self, commands: Sequence[Command]) -> int:
        """Write the commands in one write; returns the bytes written.

        The bytes go to the kernel's buffer (a few KB), which sends them at the line's
        rate, in one non-blocking write: never tcdrain (`flush()`), which holds the caller
        for the wire time (62 ms for a tick at 9600 baud), nor pyserial's `write()`, which
        after writing waits in select() until the device side is ready again (on a pty:
        until the other end has read; a starved emulator then stalls the control loop).
        A full kernel buffer (seconds of traffic the device has not taken) is a dead link.
        Raises LinkDownError when the port is not open or the write fails (the
        reader thread then reports LinkLost and reconnects).
        """
        data = self.encode(commands)
        with self._write_lock:
            port = self._port
            if port is None or not self._up.is_set():
                raise LinkDownError(f"serial link {self.settings.port} is down")
            try:
                written = _write_now(port, data)
            except BlockingIOError:
                raise self._break(
                    "the serial line does not drain (the kernel's buffer is full)"
                ) from None
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                # TypeError/AttributeError: pyserial's fd vanished under a concurrent close
                raise self._break(f"write failed: {exc}") from exc
            if written != len(data):
                raise self._break(f"short write ({written} of {len(data)} bytes)")
        self.bytes_sent += len(data)
        return len(data)

    def _break(self, reason: str) -> LinkDownError:
        """The line is dead (under the write lock): the reader, woken now, reports it."""
        self._broken = reason
        self._wake_reader()
        return LinkDownError(reason)

    def _wake_reader(self) -> None:
        """End the reader's wait for a byte now (pyserial's abort pipe)."""
        port = self._port
        if port is not None:
            with contextlib.suppress(AttributeError, OSError, serial.SerialException):
                port.cancel_read()

    # ---- the reader thread ---------------------------------------------------------

    def _emit(self, event: LinkEvent) -> None:
        self._on_event(event, time.monotonic())

    def _open(self) -> serial.Serial:
        s = self.settings
        return self._factory(
            port=s.port,
            baudrate=s.baud,
            bytesize=s.bytesize,
            parity=_PARITY[s.parity],
            stopbits=s.stopbits,
            xonxoff=s.xonxoff,
            rtscts=s.rtscts,
            dsrdtr=s.dsrdtr,
            timeout=s.poll_s,
            write_timeout=s.write_timeout_s,
            exclusive=True,  # one program on the controller's line: a second open fails
        )

    def _close_port(self) -> None:
        with self._write_lock:
            port, self._port = self._port, None
            self._up.clear()
        if port is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                port.close()

    def _run(self) -> None:
        if self._thread_setup is not None:
            self._thread_setup()
        backoff = self.settings.reconnect_initial_s
        reported_down = False
        while not self._stopping.is_set():
            if self._port is None:
                try:
                    port = self._open()
                except (serial.SerialException, OSError, ValueError) as exc:
                    if not reported_down:
                        self._emit(LinkLost(f"cannot open {self.settings.port}: {exc}"))
                        reported_down = True
                    self._stopping.wait(backoff)
                    backoff = min(
                        backoff * self.settings.reconnect_factor, self.settings.reconnect_max_s
                    )
                    continue
                parser = ReplyParser(self.settings.max_line_bytes)
                with self._write_lock:
                    self._port = port
                    self._broken = None
                    self._up.set()
                self.connects += 1
                backoff = self.settings.reconnect_initial_s
                reported_down = False
                next_presence = time.monotonic() + self.settings.presence_check_s
                self._emit(LinkUp(self.settings.port))
            reason = self._read_once(parser)
            if reason is None and time.monotonic() >= next_presence:
                next_presence = time.monotonic() + self.settings.presence_check_s
                if not os.path.exists(self.settings.port):
                    reason = f"device {self.settings.port} vanished"
            if reason is not None and not self._stopping.is_set():
                self._close_port()
                self._emit(LinkLost(reason))
                reported_down = True
                self._stopping.wait(backoff)

    def _read_once(self, parser: ReplyParser) -> str | None:
        """Read what is there (waiting at most poll_s); return a reason if the link died."""
        if self._broken is not None:
            return self._broken
        port = self._port
        if port is None:
            return "port closed"
        try:
            waiting = port.in_waiting
            data = port.read(waiting if waiting > 0 else 1)
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            return f"read failed: {exc}"
        if not data:
            return None
        self.last_rx_monotonic = time.monotonic()
        self.bytes_received += len(data)
        for event in parser.feed(data):
            if isinstance(event, ProtocolError):
                self.protocol_errors += 1
            self._emit(event)
        return None


def _write_now(port: serial.Serial, data: bytes) -> int:
    """One write of `data` to the port's descriptor (opened non-blocking by pyserial)."""
    try:
        fd = port.fileno()
    except (AttributeError, ValueError, OSError, NotImplementedError):
        return int(port.write(data) or 0)  # a port without a descriptor (tests' fakes)
    return os.write(fd, data)

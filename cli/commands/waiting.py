"""Waiting for what a command started, as `ros2 action send_goal` does: progress while it
runs, the outcome as the exit status, Ctrl-C cancels it (cmd/stop) and says so.

The events are collected from before the request is sent, so an outcome that arrives right
after the reply cannot be missed. On a terminal the progress is a bar (rich, installed with
Textual); piped, it is plain lines: at most one a second, or at every tenth of the way.
"""

from __future__ import annotations

import contextlib
import math
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING

from cli.commands.common import EXIT_FAILED, EXIT_NO_DAEMON, EXIT_OK

if TYPE_CHECKING:
    from rich.progress import Progress as RichProgress
    from rich.progress import TaskID

    from daemon.wire.client import Client
    from daemon.wire.events import Event
    from daemon.wire.schema import State


@dataclass(frozen=True)
class Outcome:
    status: int
    message: str


if TYPE_CHECKING:
    Judge = Callable[[Event], Outcome | None]
    """An event's outcome for the command waiting, or None: not over yet."""
    ShowProgress = Callable[[Event | None, State | None], None]


@contextlib.contextmanager
def _ctrl_c_as_flag() -> Iterator[threading.Event]:
    """Inside, Ctrl-C sets the flag yielded instead of raising KeyboardInterrupt."""
    interrupted = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: interrupted.set())
    try:
        yield interrupted
    finally:
        signal.signal(signal.SIGINT, previous)


class Watcher:
    """A daemon's events (queued) and its latest state."""

    def __init__(self, client: Client) -> None:
        self.client = client
        self.events: queue.Queue[Event] = queue.Queue(1000)
        self.state: State | None = None
        client.on_events(self._event)
        client.on_state(self._state)

    def _event(self, e: Event) -> None:
        with contextlib.suppress(queue.Full):  # not read: the state still tells the mode
            self.events.put_nowait(e)

    def _state(self, s: State) -> None:
        self.state = s

    def wait(self, judge: Judge, progress: ShowProgress, timeout_s: float, name: str) -> Outcome:
        """Until `judge` gives an outcome; Ctrl-C sends cmd/stop and waits for the end.

        Ctrl-C sets a flag rather than raising KeyboardInterrupt: raised wherever the main
        thread happens to be, it can land in a Zenoh callback that runs there, and Zenoh
        swallows a callback's exception (the move then ran to its end, Ctrl-C unheard)."""
        with _ctrl_c_as_flag() as interrupted:
            return self._wait(judge, progress, timeout_s, name, interrupted)

    def _wait(
        self,
        judge: Judge,
        progress: ShowProgress,
        timeout_s: float,
        name: str,
        interrupted: threading.Event,
    ) -> Outcome:
        end = time.monotonic() + timeout_s
        stopping: float | None = None
        while True:
            outcome = self._next(judge, progress, end, interrupted)
            if interrupted.is_set():
                interrupted.clear()
                if stopping is not None:
                    return Outcome(EXIT_FAILED, "interrupted again: left without waiting")
                print(f"labvolt {name}: Ctrl-C: sending cmd/stop", file=sys.stderr, flush=True)
                reply = self.client.stop(timeout=5.0)
                if not reply.ok:
                    return Outcome(EXIT_FAILED, f"Ctrl-C, and cmd/stop was refused: {reply.error}")
                stopping = time.monotonic()
                end = stopping + 10.0
                continue
            if outcome is None and not self.client.wait_alive(0.5):
                outcome = Outcome(EXIT_NO_DAEMON, "the daemon went away")
            if outcome is not None:
                return outcome if stopping is None else self._at_rest(outcome, end)
            if time.monotonic() >= end:
                return Outcome(EXIT_FAILED, f"no outcome within {timeout_s:g} s")

    def _at_rest(self, outcome: Outcome, end: float) -> Outcome:
        """After Ctrl-C's stop, the outcome once the arm is still: the motion's end is
        published when its last setpoint is dropped, while the STOP may still be on its way
        and the arm slowing down; the command returns only when the state says neither."""
        while (s := self.state) is not None and s.mode in ("moving", "stopping"):
            if time.monotonic() >= end:
                return Outcome(EXIT_FAILED, f"{outcome.message}; the arm is still {s.mode}")
            time.sleep(0.02)
        return outcome

    def _next(
        self,
        judge: Callable[[Event], Outcome | None],
        progress: Callable[[Event | None, State | None], None],
        end: float,
        interrupted: threading.Event,
    ) -> Outcome | None:
        """Events for up to a second (or to `end`, or Ctrl-C); an outcome if one came."""
        until = min(end, time.monotonic() + 1.0)
        while (left := until - time.monotonic()) > 0 and not interrupted.is_set():
            try:
                e = self.events.get(timeout=min(left, 0.1))
            except queue.Empty:
                progress(None, self.state)
                continue
            outcome = judge(e)
            if outcome is not None:
                return outcome
            progress(e, self.state)
        return None


class Bar:
    """Progress for a person: a bar on a terminal, plain lines when piped."""

    def __init__(self, title: str, plain: bool | None = None) -> None:
        self.title = title
        self.plain = (not sys.stdout.isatty()) if plain is None else plain
        self._last_line = (-math.inf, -1.0)  # (time, tenth) of the last plain line
        self._rich: RichProgress | None = None
        self._task: TaskID | None = None

    def __enter__(self) -> Bar:
        if not self.plain:
            from rich.progress import BarColumn, Progress, TextColumn

            self._rich = Progress(
                TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[text]}")
            )
            self._rich.start()
            self._task = self._rich.add_task(self.title, total=1.0, text="")
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._rich is not None:
            self._rich.stop()

    def update(self, fraction: float | None, text: str) -> None:
        if self._rich is not None and self._task is not None:
            self._rich.update(self._task, completed=fraction or 0.0, text=text)
            return
        now = time.monotonic()
        tenth = -1.0 if fraction is None else math.floor(fraction * 10)
        last_t, last_tenth = self._last_line
        if tenth != last_tenth or now - last_t >= 1.0:
            self._last_line = (now, tenth)
            pct = "" if fraction is None else f"{fraction:4.0%} "
            print(f"{self.title}: {pct}{text}".rstrip(), flush=True)


def outcome_line(name: str, outcome: Outcome) -> int:
    stream = sys.stdout if outcome.status == EXIT_OK else sys.stderr
    prefix = "" if outcome.status == EXIT_OK else f"labvolt {name}: "
    print(f"{prefix}{outcome.message}", file=stream, flush=True)
    return outcome.status

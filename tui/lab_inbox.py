"""Where every arm's messages wait for the lab view: filled on Zenoh's threads, emptied on the
app's loop a few times a second.

Sixteen arms at 10 Hz are 160 states a second; handing each to the loop would wake it 160
times a second for a table that changes a few times. So the inbox keeps each arm's latest
state (and when it came) and every event since the last `take()`, and nothing else reaches
the loop: the lab screen takes them all at once, on its own timer.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

from daemon.wire.events import Event
from daemon.wire.schema import State

MAX_EVENTS = 2000  # kept between two takes, the oldest dropped (the states still tell the mode)


@dataclass(frozen=True)
class Mail:
    """What came since the last take: each arm's latest state and when it came (monotonic
    seconds), and the events in the order they came."""

    states: dict[str, tuple[State, float]]
    events: tuple[tuple[str, Event], ...]


class LabInbox:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._states: dict[str, tuple[State, float]] = {}
        self._events: deque[tuple[str, Event]] = deque(maxlen=MAX_EVENTS)

    def put_state(self, robot: str, state: State) -> None:
        at = time.monotonic()
        with self._lock:
            self._states[robot] = (state, at)

    def put_event(self, robot: str, event: Event) -> None:
        with self._lock:
            self._events.append((robot, event))

    def take(self) -> Mail:
        with self._lock:
            states, self._states = self._states, {}
            events = tuple(self._events)
            self._events.clear()
        return Mail(states, events)

"""Where the TUI's messages come from: a live daemon over Zenoh, or a recorded/fixed list.

Zenoh calls block and its callbacks run on Zenoh's threads, so nothing here runs on the
app's event loop: callbacks hand each message to the loop with `call_soon_threadsafe`
(never waiting for it), requests run in worker threads (`run_in_executor`), and the e-stop
has a thread of its own so a slow plan can never queue ahead of it.

A feed delivers to a `Sink` (the app): `feed_state`, `feed_event`, `feed_alive`,
`feed_reply`, all called on the app's loop. The lab view's messages, every arm's, go to a
LabInbox instead (tui/lab_inbox.py), which the lab screen empties on its own timer. A
`RecordedFeed` replays a JSON-lines file (as `ZenohFeed(record=...)` writes it) or a fixed
list: the same messages in the same order, hence the same screen (snapshot tests, demos
without a daemon).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol

from pydantic import BaseModel

from daemon.wire.api_table import ESTOP
from daemon.wire.client import Client, NoDaemon, Subscription
from daemon.wire.events import Event, parse_event
from daemon.wire.keys import default_endpoint
from daemon.wire.lab import StopResult, stop_all
from daemon.wire.schema import Reply, State
from tui.lab_inbox import LabInbox


class Sink(Protocol):
    def feed_state(self, state: State) -> None: ...
    def feed_event(self, event: Event) -> None: ...
    def feed_alive(self, robot: str, alive: bool, stamp: float) -> None: ...
    def feed_reply(self, what: str, reply: Reply, stamp: float) -> None: ...


class Feed(Protocol):
    robot: str
    where: str

    async def start(self, sink: Sink) -> None: ...
    async def request(
        self, key: str, body: BaseModel | None = None, timeout: float = 10.0, what: str = ""
    ) -> Reply: ...
    async def estop(self, robot: str | None = None) -> Reply: ...
    async def stop_all(self, robots: Sequence[str], timeout_s: float) -> tuple[StopResult, ...]: ...
    async def switch(self, robot: str) -> None: ...
    async def follow_lab(self, inbox: LabInbox) -> None: ...
    async def leave_lab(self, inbox: LabInbox) -> None: ...
    def close(self) -> None: ...


# ---------------------------------------------------------------- live


class ZenohFeed:
    """The daemon of `robot`, through daemon.wire's typed client."""

    def __init__(
        self,
        robot: str = "arm1",
        connect: list[str] | None = None,
        listen: list[str] | None = None,
        config_file: Path | None = None,
        record: Path | None = None,
    ) -> None:
        self.robot = robot
        self._connect, self._listen, self._config = connect, listen, config_file
        self.where = ", ".join(connect or listen or [str(config_file or default_endpoint())])
        self._client: Client | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sink: Sink | None = None
        self._pool = ThreadPoolExecutor(4, thread_name_prefix="labvolt-tui-req")
        self._estop_pool = ThreadPoolExecutor(1, thread_name_prefix="labvolt-tui-estop")
        self._record: IO[str] | None = record.open("a", encoding="utf-8") if record else None
        self._record_lock = threading.Lock()
        self._t0 = time.monotonic()
        self._closed = False
        # the lab view's inbox and its subscriptions (every arm's state and events), on the
        # session of the moment: declared again on the new one when the UI switches robot
        self._lab_lock = threading.Lock()
        self._lab: LabInbox | None = None
        self._lab_subs: list[Subscription] = []

    def _client_for(self, robot: str) -> Client:
        return Client(robot, self._connect, self._listen, self._config)

    async def start(self, sink: Sink) -> None:
        self._loop = asyncio.get_running_loop()
        self._sink = sink
        # zenoh.open takes a while (and blocks): off the loop
        self._client = await self._loop.run_in_executor(self._pool, self._open, self.robot)

    def _open(self, robot: str) -> Client:
        client = self._client_for(robot)
        client.on_state(self._on_state)
        client.on_events(self._on_event)
        client.on_alive(self._on_alive)
        with self._lab_lock:
            self._client = client
            self._lab_subs = self._lab_subscriptions(client, self._lab)
        return client

    @staticmethod
    def _lab_subscriptions(client: Client | None, inbox: LabInbox | None) -> list[Subscription]:
        if client is None or inbox is None:
            return []
        return [client.on_every_state(inbox.put_state), client.on_every_event(inbox.put_event)]

    def _follow_lab(self, inbox: LabInbox, follow: bool) -> None:
        with self._lab_lock:
            if not follow and inbox is not self._lab:
                return  # another inbox's turn already (a lab view left and entered again)
            old, self._lab_subs, self._lab = self._lab_subs, [], inbox if follow else None
            for sub in old:
                sub.close()
            self._lab_subs = self._lab_subscriptions(self._client, self._lab)

    async def follow_lab(self, inbox: LabInbox) -> None:
        """Every arm's `state` and `events` into `inbox`, one subscription each for the
        whole network (`labvolt/*/state`), until `leave_lab(inbox)`."""
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self._pool, self._follow_lab, inbox, True)

    async def leave_lab(self, inbox: LabInbox) -> None:
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self._pool, self._follow_lab, inbox, False)

    async def switch(self, robot: str) -> None:
        """Follow another daemon: a new session for it (rare, and simplest to get right)."""
        assert self._loop is not None
        old, self._client = self._client, None  # its lab subscriptions close with it
        self.robot = robot
        if old is not None:
            await self._loop.run_in_executor(self._pool, old.close)
        self._client = await self._loop.run_in_executor(self._pool, self._open, robot)

    # ---- Zenoh threads -> the loop ------------------------------------------------

    def _post(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is None or self._closed:
            return
        with contextlib.suppress(RuntimeError):  # the loop has closed: the app is gone
            loop.call_soon_threadsafe(fn, *args)

    def _write(self, item: dict[str, Any]) -> None:
        if self._record is not None:
            with self._record_lock:
                if not self._record.closed:
                    t = round(time.monotonic() - self._t0, 4)
                    self._record.write(json.dumps({"t": t, **item}) + "\n")

    def _on_state(self, st: State) -> None:
        if self._sink is not None and st is not None:
            self._write({"state": st.model_dump(mode="json")})
            self._post(self._sink.feed_state, st)

    def _on_event(self, ev: Event) -> None:
        if self._sink is not None:
            self._write({"event": ev.model_dump(mode="json")})
            self._post(self._sink.feed_event, ev)

    def _on_alive(self, robot: str, alive: bool) -> None:
        if self._sink is not None:
            now = time.time()
            self._write({"alive": {"robot": robot, "alive": alive, "stamp": now}})
            self._post(self._sink.feed_alive, robot, alive, now)

    # ---- requests -------------------------------------------------------------------

    def _connected(self) -> Client:
        client = self._client
        if client is None:
            raise NoDaemon("not connected to Zenoh yet")
        return client

    def _request(
        self, key: str, body: BaseModel | None, timeout: float, what: str, robot: str | None = None
    ) -> Reply:
        client = self._connected()
        if robot is not None and robot != client.robot:
            with client.for_robot(robot) as other:
                return other.request(key, body, timeout)  # the lab's: not this UI's recording
        reply = client.request(key, body, timeout)
        if what:  # what the operator sees (a reply shown on the screen): replayable
            rec = {"key": key, "what": what, "stamp": time.time()}
            self._write({"reply": {**rec, "reply": reply.model_dump(mode="json")}})
        return reply

    async def request(
        self, key: str, body: BaseModel | None = None, timeout: float = 10.0, what: str = ""
    ) -> Reply:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._pool, self._request, key, body, timeout, what)

    async def estop(self, robot: str | None = None) -> Reply:
        """cmd/estop to the robot followed (or to `robot`, over the same session), on the
        e-stop's own thread: never queued behind a plan."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(
            self._estop_pool, self._request, ESTOP.key, None, 2.0, "e-stop", robot
        )

    async def stop_all(self, robots: Sequence[str], timeout_s: float) -> tuple[StopResult, ...]:
        """A controlled stop of every arm in `robots` at once (daemon/wire/lab.py), off the
        loop and off the request threads (a stop is never queued behind a plan either)."""
        return await asyncio.to_thread(lambda: stop_all(self._connected(), robots, timeout_s))

    def close(self) -> None:
        self._closed = True
        with self._lab_lock:
            self._lab, self._lab_subs = None, []  # closed with the client
        if self._client is not None:
            self._client.close()
        self._client = None
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._estop_pool.shutdown(wait=False, cancel_futures=True)
        if self._record is not None:
            with self._record_lock:
                self._record.close()


# ---------------------------------------------------------------- recorded


@dataclass(frozen=True)
class Item:
    """One recorded message: `t` seconds after the recording began."""

    t: float
    kind: str  # state, event, alive, reply
    data: dict[str, Any]


def read_items(path: Path) -> list[Item]:
    """A recording written by `ZenohFeed(record=...)` (`labvolt tui --record FILE`)."""
    items: list[Item] = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        raw = json.loads(line)
        t = float(raw.pop("t", 0.0))
        ((kind, data),) = raw.items()
        items.append(Item(t, kind, data))
    return items


def deliver(sink: Sink, item: Item) -> None:
    """Hand one recorded message to the sink, as the live feed would."""
    d = item.data
    match item.kind:
        case "state":
            sink.feed_state(State.model_validate(d))
        case "event":
            sink.feed_event(parse_event(d))
        case "alive":
            sink.feed_alive(str(d["robot"]), bool(d["alive"]), float(d["stamp"]))
        case "reply":
            reply = Reply.model_validate(d["reply"])
            sink.feed_reply(str(d.get("what") or d["key"]), reply, float(d.get("stamp", 0.0)))
        case _:
            raise ValueError(f"unknown recorded item {item.kind!r}")


class RecordedFeed:
    """Messages from a recording, at once (`paced=False`: a fixed screen) or at their pace.

    Requests are refused `link_down` with a message saying so: there is no daemon to ask."""

    def __init__(self, items: Iterable[Item], robot: str = "arm1", paced: bool = False) -> None:
        self.items = list(items)
        self.robot = robot
        self.where = "a recording"
        self.paced = paced
        self._task: asyncio.Task[None] | None = None
        self.requests: list[str] = []

    @classmethod
    def from_file(cls, path: Path, robot: str = "arm1", paced: bool = True) -> RecordedFeed:
        return cls(read_items(path), robot, paced)

    async def start(self, sink: Sink) -> None:
        if not self.paced:
            for item in self.items:
                deliver(sink, item)
            return
        self._task = asyncio.get_running_loop().create_task(self._play(sink))

    async def _play(self, sink: Sink) -> None:
        t0 = time.monotonic()
        for item in self.items:
            delay = item.t - (time.monotonic() - t0)
            if delay > 0:
                await asyncio.sleep(delay)
            deliver(sink, item)

    async def request(
        self, key: str, body: BaseModel | None = None, timeout: float = 10.0, what: str = ""
    ) -> Reply:
        self.requests.append(key)
        return Reply.refuse("link_down", "a recording is playing: there is no daemon to ask")

    async def estop(self, robot: str | None = None) -> Reply:
        return await self.request(ESTOP.key)

    async def stop_all(self, robots: Sequence[str], timeout_s: float) -> tuple[StopResult, ...]:
        said = "a recording is playing: there is no daemon to ask"
        self.requests += ["cmd/stop"] * len(robots)
        return tuple(StopResult(r, "refused", "link_down", said) for r in sorted(robots))

    async def switch(self, robot: str) -> None:
        self.robot = robot

    async def follow_lab(self, inbox: LabInbox) -> None:
        """A recording holds one arm's messages, delivered to the app: the lab stays empty."""

    async def leave_lab(self, inbox: LabInbox) -> None:
        pass

    def close(self) -> None:
        if self._task is not None:
            self._task.cancel()

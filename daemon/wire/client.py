"""A small typed client of the daemon, for the command line, the TUI and any Python program.

Requests and replies are the wire schema's models (daemon/wire/schema.py). What starts
something on the arm (`home()`, `move()`, `jog()`, `gripper()`) returns a Motion, as a ROS 2
action client's goal handle does: the daemon's reply (`ok`, `error`, `motion_id`, `plan`),
`wait(timeout)` for its Outcome (done, aborted and why, a fault, an e-stop, refused) and
`cancel()` (cmd/stop). `latest_state()` is the last `state` received; `on_state()` and
`on_events()` deliver State and Event to a callback, through a Subscription that closes
when its `with` block ends; `on_every_state()` and `on_every_event()` every daemon's on the
network, through one wildcard subscription (a lab: daemon/wire/lab.py stops them all).
`request_json()` and `subscribe_json()` speak raw JSON, for tools (and tests) that must send
what a model would refuse. docs/client.md has an example.

It waits for the daemon's `alive` token before the first request (a peer that has just
connected may not have learnt the daemon's queryables yet), attaches its timeout (the
daemon drops work it could not answer in time), stamps each request with Zenoh's source
info (its session's id: what the daemon journals as the requester), and turns silence into
NoDaemon.

Credentials, TLS and the router to go through are the Zenoh config file's business
(`config_file`, the CLI's --zenoh-config; deploy/ has examples): behind an access-control
router a client runs in `client` mode.
"""

from __future__ import annotations

import copy
import itertools
import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, assert_never

import zenoh
from pydantic import BaseModel

from daemon.wire.api_table import (
    ALIVE,
    ESTOP,
    EVENTS,
    GRIPPER,
    HOME,
    JOG,
    MOVE,
    PLAN,
    RESET,
    SCENE,
    SET_SCENE,
    STATE,
    STOP,
    query,
)
from daemon.wire.events import (
    ConnectedEvent,
    DisconnectedEvent,
    EstopEvent,
    Event,
    FaultEvent,
    HomedEvent,
    HomingProgressEvent,
    HomingStoppedEvent,
    MotionAbortedEvent,
    MotionDoneEvent,
    MotionStartedEvent,
    ResetEvent,
    TaskEndedEvent,
    TaskStepEvent,
)
from daemon.wire.keys import (
    ALIVE_PATTERN,
    default_endpoint,
    every_robot,
    make_zenoh_config,
    prefix,
    request_attachment,
    robot_of,
    robot_of_alive_key,
)
from daemon.wire.schema import (
    ErrorInfo,
    GripperRequest,
    JogRequest,
    MoveRequest,
    PlanSummary,
    Reply,
    SceneMessage,
    State,
)


class NoDaemon(RuntimeError):
    """No daemon answered (not running, wrong endpoint or robot id)."""


OutcomeKind = Literal["done", "aborted", "fault", "estop", "link_down", "refused", "no_daemon"]


@dataclass(frozen=True)
class Outcome:
    """How something started on the arm ended.

    `kind`: done; aborted (a motion stopped before its end: `code` is the daemon's `stopped`,
    `estop` or `fault`; a homing stopped or failed); fault (`code` the fault's kind, e.g.
    following_error); estop (`code` its source); link_down (the controller's link went
    down); refused (nothing moved: `code` the refusal's, e.g. not_homed); no_daemon (the
    daemon went away). `message` says it in one line; `event` is the event that ended it."""

    kind: OutcomeKind
    message: str
    code: str | None = None
    event: Event | None = None

    @property
    def ok(self) -> bool:
        return self.kind == "done"

    def __str__(self) -> str:
        return self.message


def motion_outcome(e: Event, motion_id: str) -> Outcome | None:
    """What `e` says of the end of the motion `motion_id`, or None (not its end)."""
    return _outcome(e, motion_id)


def homing_outcome(e: Event) -> Outcome | None:
    """What `e` says of the end of a homing, or None (not its end)."""
    return _outcome(e, None)


def _outcome(e: Event, motion_id: str | None) -> Outcome | None:
    """What `e` says of the end of what runs: the motion `motion_id`, or (None) a homing. A
    fault, an e-stop or the link going down ends either."""
    match e:
        case MotionDoneEvent(details=d):
            return Outcome("done", "done", None, e) if d.motion_id == motion_id else None
        case MotionAbortedEvent(details=d):
            if d.motion_id != motion_id:
                return None  # another motion's
            return Outcome("aborted", f"aborted: {d.reason}", d.outcome, e)
        case HomedEvent():
            return Outcome("done", "homed", None, e) if motion_id is None else None
        case HomingStoppedEvent(details=d):
            if motion_id is not None:
                return None
            return Outcome("aborted", d.message, "stopped" if d.stopped else "failed", e)
        case FaultEvent(details=d):
            return Outcome("fault", f"fault ({d.code}): {d.message}", d.code, e)
        case EstopEvent(details=d):
            return Outcome("estop", f"emergency stop ({d.source})", d.source, e)
        case DisconnectedEvent(details=d):
            return Outcome("link_down", f"the controller's link went down: {d.message}", None, e)
        case (
            ConnectedEvent()
            | HomingProgressEvent()
            | MotionStartedEvent()
            | ResetEvent()
            | TaskStepEvent()
            | TaskEndedEvent()
        ):
            return None  # a task's motions end with their own events
        case _:
            assert_never(e)


class Subscription:
    """A callback's subscription; `close()` (or the end of a `with` block) undeclares it."""

    def __init__(self, client: Client, subscriber: zenoh.Subscriber[Any]) -> None:
        self._client = client
        self._subscriber: zenoh.Subscriber[Any] | None = subscriber

    def close(self) -> None:
        sub, self._subscriber = self._subscriber, None
        if sub is not None:
            self._client._forget(self)
            sub.undeclare()  # type: ignore[no-untyped-call]

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Motion:
    """A homing, move, jog or gripper motion as the daemon answered it (`reply`, and its
    `ok`, `error`, `motion_id` and `plan`), with `wait()` for its end and `cancel()`.

    Its events are collected from before the request was sent, so an end that arrives
    with the reply is not missed. A refused request's outcome is `refused` at once."""

    def __init__(self, client: Client, key: str) -> None:
        self._client = client
        self.key = key
        self.reply = Reply(ok=False)
        self._early: list[Event] | None = []  # events before the reply said which motion
        self._judge: Callable[[Event], Outcome | None] | None = None
        self._outcome: Outcome | None = None

    @property
    def ok(self) -> bool:
        """The daemon accepted it: it has started (its first setpoint has left)."""
        return self.reply.ok

    @property
    def error(self) -> ErrorInfo | None:
        return self.reply.error

    @property
    def motion_id(self) -> str | None:
        return self.reply.motion_id

    @property
    def plan(self) -> PlanSummary | None:
        return self.reply.plan

    def wait(self, timeout: float | None = None) -> Outcome:
        """Until it has ended and the arm is at rest (at most `timeout` s: TimeoutError
        after it); its Outcome."""
        return self._client._feed().wait_for(self, timeout)

    def done(self) -> bool:
        """True once it has ended and the arm has come to rest (wait() then returns at once)."""
        return self._client._feed().ended(self)

    def cancel(self, timeout: float = 10.0) -> Reply:
        """Stop it (cmd/stop: a controlled stop of whatever runs; an ended motion is left
        alone); wait() then says how it ended (`aborted`, code `stopped`)."""
        if self._outcome is not None:
            return Reply(ok=True)
        return self._client.stop(timeout)

    # ---- fed by the client's _Feed, under its lock --------------------------------

    def _answered(self, reply: Reply) -> None:
        self.reply = reply
        if not reply.ok:
            code = reply.error.code if reply.error else None
            words = reply.error.message if reply.error else "no reason given"
            self._outcome = Outcome("refused", f"refused ({code}): {words}", code)
        elif reply.motion_id is not None:
            mid = reply.motion_id
            self._judge = lambda e: motion_outcome(e, mid)
        else:
            self._judge = homing_outcome
        early, self._early = self._early or [], None
        for e in early:
            self._offer(e)

    def _offer(self, e: Event) -> None:
        if self._outcome is not None:
            return
        if self._early is not None:
            self._early.append(e)
        elif self._judge is not None:
            self._outcome = self._judge(e)

    def _lost(self) -> None:
        if self._outcome is None:
            self._outcome = Outcome("no_daemon", "the daemon went away")


class _Feed:
    """The client's own subscriptions to `state`, `events` and its daemon's `alive` token,
    declared the first time they are needed: the latest state, and every event handed to
    the motions not yet ended."""

    def __init__(self, client: Client) -> None:
        self._cond = threading.Condition()
        self.state: State | None = None
        self._running: list[Motion] = []
        self._robot = client.robot
        self._subs = [
            client.on_state(self._on_state),
            client.on_events(self._on_event),
            client.on_alive(self._on_alive),
        ]

    def _on_state(self, s: State) -> None:
        with self._cond:
            self.state = s
            self._cond.notify_all()

    def _on_event(self, e: Event) -> None:
        with self._cond:
            for m in self._running:
                m._offer(e)
            self._settle()

    def _on_alive(self, robot: str, alive: bool) -> None:
        if robot == self._robot and not alive:
            with self._cond:
                for m in self._running:
                    m._lost()
                self._settle()

    def _settle(self) -> None:
        self._running = [m for m in self._running if m._outcome is None]
        self._cond.notify_all()

    def _ended(self, m: Motion) -> bool:
        """Its end is known and a `state` since says the arm has come to rest from it (a
        motion is aborted when its stop is sent, while the arm is still `stopping`)."""
        o, s = m._outcome, self.state
        if o is None or o.event is None:  # not ended; or refused, or no daemon
            return o is not None
        if s is None or s.stamp < o.event.stamp:
            return False
        if m.motion_id is None:
            return s.mode != "homing"
        return s.mode != "stopping" and (s.motion is None or s.motion.id != m.motion_id)

    def ended(self, m: Motion) -> bool:
        with self._cond:
            return self._ended(m)

    def watch(self, m: Motion) -> None:
        with self._cond:
            self._running.append(m)

    def forget(self, m: Motion) -> None:
        with self._cond:
            if m in self._running:
                self._running.remove(m)

    def answered(self, m: Motion, reply: Reply) -> None:
        with self._cond:
            m._answered(reply)
            self._settle()

    def wait_for(self, m: Motion, timeout: float | None) -> Outcome:
        with self._cond:
            if not self._cond.wait_for(lambda: self._ended(m), timeout):
                raise TimeoutError(f"{m.key} {m.motion_id or ''}: no outcome within {timeout} s")
            assert m._outcome is not None
            return m._outcome

    def latest(self, timeout: float) -> State | None:
        with self._cond:
            self._cond.wait_for(lambda: self.state is not None, timeout)
            return self.state

    def connected(self, timeout: float) -> bool:
        """A `state` says the daemon has reached its controller, within `timeout` s."""
        with self._cond:
            return self._cond.wait_for(
                lambda: self.state is not None and self.state.mode != "disconnected", timeout
            )

    def close(self) -> None:
        for s in self._subs:
            s.close()


class Client:
    def __init__(
        self,
        robot: str = "arm1",
        connect: list[str] | None = None,
        listen: list[str] | None = None,
        config_file: Path | None = None,
        mode: str = "peer",
    ) -> None:
        endpoints = connect if connect or listen or config_file else [default_endpoint()]
        conf = make_zenoh_config(mode, listen=listen, connect=endpoints, config_file=config_file)
        self.session = zenoh.open(conf)
        self.robot = robot
        self.prefix = prefix(robot)
        self.zid = str(self.session.zid())
        self._subs: list[Subscription] = []
        self._lock = threading.RLock()
        self._own_feed: _Feed | None = None
        self._sn = itertools.count(1)
        self._owns_session = True

    def for_robot(self, robot: str) -> Client:
        """Another robot's keys over this client's session (one operator, several arms behind
        one router). Closing it undeclares its own subscriptions only; the session closes
        with this client."""
        other = copy.copy(self)
        other.robot, other.prefix = robot, prefix(robot)
        other._subs, other._owns_session = [], False
        other._lock, other._own_feed = threading.RLock(), None
        return other

    def wait_alive(self, timeout: float = 5.0) -> bool:
        """True once the daemon's liveliness token is visible."""
        end = time.monotonic() + timeout
        while True:
            replies = self.session.liveliness().get(self.prefix + ALIVE.key, timeout=0.5)
            if any(r.ok is not None for r in replies):
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.05)

    def wait_ready(self, timeout: float = 10.0) -> bool:
        """True once the daemon is there and has reached its controller (a `state` whose
        mode is not `disconnected`): what to wait for before commanding a daemon that has
        just started (its `alive` token comes before its serial link is up)."""
        end = time.monotonic() + timeout
        if not self.wait_alive(timeout):
            return False
        return self._feed().connected(max(end - time.monotonic(), 0.0))

    # ---- requests, typed ----------------------------------------------------------

    def request(self, key: str, body: BaseModel | None = None, timeout: float = 10.0) -> Reply:
        """One request; the daemon's Reply (ok, or a refusal with its code). `body` is the
        model daemon/wire/api_table.py gives `key` (None: an empty request)."""
        q = query(key)
        if body is not None and not isinstance(body, q.request):
            raise TypeError(f"{key} takes a {q.request.__name__}, not a {type(body).__name__}")
        payload = body.model_dump_json(exclude_none=True) if body is not None else "{}"
        return q.reply.model_validate_json(self._get(key, payload, timeout))

    def start(self, key: str, body: BaseModel | None = None, timeout: float = 10.0) -> Motion:
        """A request that starts something on the arm (cmd/home, cmd/move, cmd/jog,
        cmd/gripper): its Motion, whose events are watched from before it is sent."""
        feed = self._feed()
        m = Motion(self, key)
        feed.watch(m)
        try:
            reply = self.request(key, body, timeout)
        except BaseException:
            feed.forget(m)
            raise
        feed.answered(m, reply)
        return m

    def move(self, request: MoveRequest, timeout: float = 10.0) -> Motion:
        return self.start(MOVE.key, request, timeout)

    def plan(self, request: MoveRequest, timeout: float = 10.0) -> Reply:
        return self.request(PLAN.key, request, timeout)

    def home(self, timeout: float = 10.0) -> Motion:
        return self.start(HOME.key, None, timeout)

    def stop(self, timeout: float = 10.0) -> Reply:
        return self.request(STOP.key, None, timeout)

    def estop(self, timeout: float = 10.0) -> Reply:
        return self.request(ESTOP.key, None, timeout)

    def reset(self, timeout: float = 10.0) -> Reply:
        return self.request(RESET.key, None, timeout)

    def gripper(self, request: GripperRequest, timeout: float = 10.0) -> Motion:
        return self.start(GRIPPER.key, request, timeout)

    def jog(self, request: JogRequest, timeout: float = 10.0) -> Motion:
        return self.start(JOG.key, request, timeout)

    def scene(self, timeout: float = 10.0) -> Reply:
        return self.request(SCENE.key, None, timeout)

    def set_scene(self, scene: SceneMessage, timeout: float = 10.0) -> Reply:
        return self.request(SET_SCENE.key, scene, timeout)

    # ---- publications, typed ------------------------------------------------------

    def latest_state(self, timeout: float = 1.0) -> State | None:
        """The last `state` received (published every control tick). The first call
        subscribes and waits up to `timeout` s for one; None if none came."""
        return self._feed().latest(timeout)

    def on_state(self, callback: Callable[[State], None]) -> Subscription:
        """Call `callback` (on a Zenoh thread) with every `state`, until the Subscription
        is closed (or its `with` block ends, or the client closes)."""
        return self._subscribe(STATE.key, lambda data: callback(STATE.parse(data)))

    def on_events(self, callback: Callable[[Event], None]) -> Subscription:
        """Call `callback` (on a Zenoh thread) with every event, until the Subscription is
        closed."""
        return self._subscribe(EVENTS.key, lambda data: callback(EVENTS.parse(data)))

    def on_every_state(self, callback: Callable[[str, State], None]) -> Subscription:
        """Call `callback(robot, state)` (on a Zenoh thread) with every daemon's `state` on
        the network: one subscription for a whole lab, whichever robot this client is of."""
        return self._subscribe_every(STATE.key, lambda r, data: callback(r, STATE.parse(data)))

    def on_every_event(self, callback: Callable[[str, Event], None]) -> Subscription:
        """Call `callback(robot, event)` (on a Zenoh thread) with every daemon's events."""
        return self._subscribe_every(EVENTS.key, lambda r, data: callback(r, EVENTS.parse(data)))

    # ---- which daemons are there -------------------------------------------------

    def robots(self, timeout: float = 1.0) -> list[str]:
        """The robot ids whose daemon's `alive` token is visible now, sorted."""
        found = {
            robot_of_alive_key(str(r.ok.key_expr))
            for r in self.session.liveliness().get(ALIVE_PATTERN, timeout=timeout)
            if r.ok is not None
        }
        return sorted(r for r in found if r is not None)

    def on_alive(self, callback: Callable[[str, bool], None]) -> Subscription:
        """Call `callback(robot, alive)` (on a Zenoh thread) for every daemon's `alive` token
        that appears or vanishes on the network, and at once for those already there: how a
        client that starts first, or outlives a daemon, learns when one (re)appears."""

        def on_sample(sample: zenoh.Sample) -> None:
            robot = robot_of_alive_key(str(sample.key_expr))
            if robot is not None:
                callback(robot, sample.kind == zenoh.SampleKind.PUT)

        liveliness = self.session.liveliness()
        return self._keep(liveliness.declare_subscriber(ALIVE_PATTERN, on_sample, history=True))

    # ---- raw JSON -----------------------------------------------------------------

    def request_json(self, key: str, body: Any = None, timeout: float = 10.0) -> dict[str, Any]:
        """Send a dict (as JSON) or bytes/str as they are; the reply as a dict."""
        if isinstance(body, bytes | str):
            payload: bytes | str = body
        else:
            payload = json.dumps(body if body is not None else {})
        data: dict[str, Any] = json.loads(self._get(key, payload, timeout))
        return data

    def subscribe_json(self, key: str, callback: Callable[[dict[str, Any]], None]) -> Subscription:
        """Call `callback` with every `state` or `events` message as a dict."""
        return self._subscribe(key, lambda data: callback(json.loads(data)))

    # ---- plumbing -----------------------------------------------------------------

    def _get(self, key: str, payload: bytes | str, timeout: float) -> bytes:
        replies = self.session.get(
            self.prefix + key,
            payload=payload,
            attachment=request_attachment(timeout),
            timeout=timeout,
            source_info=zenoh.SourceInfo(self.session.id, next(self._sn)),
        )
        for r in replies:
            if r.ok is not None:
                data: bytes = r.ok.payload.to_bytes()
                return data
            if r.err is not None:
                raise NoDaemon(f"{key}: error reply {r.err.payload.to_string()}")
        raise NoDaemon(f"no reply from the daemon on {self.prefix}{key}")

    def _subscribe(self, key: str, deliver: Callable[[bytes], None]) -> Subscription:
        def on_sample(sample: zenoh.Sample) -> None:
            deliver(sample.payload.to_bytes())

        return self._keep(self.session.declare_subscriber(self.prefix + key, on_sample))

    def _subscribe_every(self, key: str, deliver: Callable[[str, bytes], None]) -> Subscription:
        def on_sample(sample: zenoh.Sample) -> None:
            robot = robot_of(str(sample.key_expr), key)
            if robot is not None:
                deliver(robot, sample.payload.to_bytes())

        return self._keep(self.session.declare_subscriber(every_robot(key), on_sample))

    def _keep(self, subscriber: zenoh.Subscriber[Any]) -> Subscription:
        sub = Subscription(self, subscriber)
        with self._lock:
            self._subs.append(sub)
        return sub

    def _forget(self, sub: Subscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def _feed(self) -> _Feed:
        with self._lock:
            if self._own_feed is None:
                self._own_feed = _Feed(self)
            return self._own_feed

    def close(self) -> None:
        with self._lock:
            subs, self._subs, self._own_feed = list(self._subs), [], None
        for s in subs:
            s.close()
        if self._owns_session and not self.session.is_closed():
            self.session.close()  # type: ignore[no-untyped-call]

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""Every `cmd/*` key and the `scene` key fuzzed with hypothesis, against the real
daemon and fake robot (processes, a real pty at 9600 baud, real Zenoh on loopback).

What is sent: random JSON of any shape; valid requests with one field made wrong (wrong
types, NaN and infinities, huge arrays, deep nesting, unicode, unknown fields); random bytes;
megabyte payloads; and requests that are well formed but out of range or unreachable (far
targets, targets below the table, joints beyond their limits, a scene of too many spheres).
Each one must be answered within 1 s with the right code, move nothing (the fake robot
neither moves nor changes its counts; its record has no RUN, MOVE or HARDHOME), and leave
the daemon streaming `state`. `cmd/estop` is never refused, whatever its payload: it must
answer `ok` and latch (then it is reset).

The expected code of a malformed request is the wire contract's own verdict
(daemon/wire/schema.py: `parse_request`, the parser the daemon uses); a request that the
contract accepts and that would move the arm or change the scene is never sent. The
semantic refusals are known by construction (a target 150 cm away is `unreachable`).
"""

from __future__ import annotations

import itertools
import json
import math
import random
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from daemon.config import load_config
from daemon.wire.api_table import COMMAND_KEYS, COMMANDS, ESTOP
from daemon.wire.client import Client
from daemon.wire.schema import (
    RequestError,
    parse_request,
)
from tests.conftest import STARTUP_S, Rig, Watch, home, make_rig, wait_for
from tests.fuzz.tally import API, MEGABYTES, RECORD_MOTIONS, STALL_RETRIES
from tests.profiles import fitted

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

CFG = load_config()
MAX_PAYLOAD = CFG.api.max_payload_bytes
ANSWER_WITHIN_S = 1.0
KEYS = (*COMMAND_KEYS, "scene")
NOT_ESTOP = tuple(k for k in KEYS if k != "cmd/estop")
MODELS: dict[str, type[BaseModel]] = {q.key: q.request for q in COMMANDS if q is not ESTOP}
TEMPLATES: dict[str, Any] = {  # one valid request per key, for mutation
    "cmd/move": {
        "target": {"xyz_cm": [30.0, 0.0, 40.0], "pitch_deg": -90.0},
        "options": {"preset": "default", "speed_scale": 0.5, "replace": False},
    },
    "cmd/plan": {"target": {"joints_deg": {"base": 0.0, "shoulder": 90.0, "elbow": 0.0,
                                           "wrist_pitch": -45.0, "wrist_roll": 0.0}}},
    "cmd/home": {},
    "cmd/stop": {},
    "cmd/estop": {},
    "cmd/reset": {},
    "cmd/gripper": {"mm": 20.0},
    "cmd/jog": {"joint": "base", "delta_deg": 2.0},
    "cmd/scene": {"obstacles": [{"center_cm": [30.0, 0.0, 30.0], "diameter_cm": 5.0}]},
    "cmd/teach": {"name": "fuzz"},
    "cmd/points": {},
    "cmd/forget": {"name": "fuzz"},
    "cmd/task": {"name": "fuzz", "points": {"p": {"xyz_cm": [30.0, 0.0, 40.0]}},
                 "steps": [{"move": "p", "approach_cm": 3.0}, {"repeat": 2,
                            "steps": [{"gripper": "open"}, {"wait_s": 0.5}]}]},
    "scene": {},
}  # fmt: skip
SPLICE = "\x00splice\x00"  # a JSON string replaced by raw text (NaN, 1e999, deep nesting)

# real I/O, one request an example: the 1 s bound is asserted by `ask` itself, and the
# strategies are large by design (megabytes, deep nesting, hundreds of spheres)
SLOW_AND_LARGE = [
    HealthCheck.too_slow,
    HealthCheck.data_too_large,
    HealthCheck.filter_too_much,
    HealthCheck.large_base_example,
]


def fuzz(max_examples: int) -> settings:
    return fitted(max_examples, suppress_health_check=SLOW_AND_LARGE)


# ---------------------------------------------------------------- the daemon under fuzz


@dataclass
class Fuzzed:
    rig: Rig
    client: Client
    watch: Watch
    counts: list[int]
    scene_version: int
    t0_wall: float


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fuzzed]:
    with make_rig(tmp_path_factory.mktemp("fuzz")) as rig:
        client = Client(connect=[rig.endpoint])
        try:
            assert client.wait_alive(STARTUP_S), "the daemon's liveliness token never appeared"
            watch = Watch(client)
            home(client, watch)
            version = client.request_json("scene")["scene_version"]
            time.sleep(0.3)  # at rest, the counts the whole fuzz must leave as they are
            fz = Fuzzed(rig, client, watch, rig.state()["counts"], version, time.time())
            yield fz
            RECORD_MOTIONS.append(len(motions_on_the_wire(fz)))
        finally:
            client.close()


def motions_on_the_wire(fz: Fuzzed) -> list[str]:
    """Every line that moves the arm the controller received since the fuzz began."""
    recs = fz.rig.records()
    start = float(recs[0]["started_unix_s"])
    verbs = ("RUN", "MOVE", "HARDHOME")
    return [
        r["rx"]
        for r in recs
        if start + r["t"] >= fz.t0_wall and r.get("rx", "").upper().startswith(verbs)
    ]


def ask(fz: Fuzzed, key: str, payload: bytes, expected: frozenset[str], what: str) -> None:
    """Send one request; check its answer, its time, the arm at rest and `state` alive, and
    that it caused no fault. One allowance: a fault while the fake robot itself was stalled
    (its own 50 Hz samples show the gap: a starved emulator on a loaded machine stops
    answering, and the daemon rightly says `link_down`) is reset and the request sent again;
    the table counts those retries."""
    recover_from_a_stalled_emulator(fz)
    for attempt in (1, 2):
        n, t0 = len(fz.watch.events), time.time()
        t = time.monotonic()
        reply = fz.client.request_json(key, payload, timeout=5.0)
        dt = time.monotonic() - t
        got = "ok" if reply.get("ok") else str(reply.get("error", {}).get("code"))
        if key == "scene" and got == "ok":
            got = "ok" if reply.get("scene_version") == fz.scene_version else "scene changed"
        if key == "cmd/estop" and got == "ok":
            fz.watch.wait_mode("estop", ANSWER_WITHIN_S)
        with fz.watch.lock:
            last = fz.watch.states[-1] if fz.watch.states else None
            faults = [e for e in fz.watch.events[n:] if e["kind"] in ("fault", "disconnected")]
        if faults and attempt == 1 and emulator_stalled(fz, t0 - 2.0):
            STALL_RETRIES.append(f"{key} {what}")
            recover_from_a_stalled_emulator(fz, force=True)
            continue
        break
    age = time.time() - float(last["stamp"]) if last is not None else math.inf
    streaming = age < 0.5
    robot = fz.rig.state()
    moved = bool(robot["moving"]) or robot["counts"] != fz.counts
    good = got in expected and dt < ANSWER_WITHIN_S and streaming and not moved and not faults
    API[key].add(good, dt, moved)
    shown = payload[:160] + (b"..." if len(payload) > 160 else b"")
    assert got in expected, f"{key} {what}: {got} not in {sorted(expected)}: {reply} for {shown!r}"
    assert dt < ANSWER_WITHIN_S, f"{key} {what}: answered in {dt:.2f} s"
    assert streaming, f"{key} {what}: no state for {age:.2f} s"
    assert not moved, f"{key} {what}: the arm moved: {robot}"
    assert not faults, f"{key} {what}: {faults}"
    if key == "cmd/estop":
        assert fz.client.request_json("cmd/reset")["ok"]
        fz.watch.wait_mode("idle", 5)


def emulator_stalled(fz: Fuzzed, since_wall: float) -> bool:
    """Whether the fake robot's own loop stopped for a while since `since_wall` (a gap in the
    counts it records at 50 Hz): then it, not the daemon, stopped answering."""
    time.sleep(0.1)  # the record is written in blocks
    recs = fz.rig.records()
    start = float(recs[0]["started_unix_s"])
    ts = [start + r["t"] for r in recs if "counts" in r and start + r["t"] >= since_wall]
    return any(b - a > 0.25 for a, b in itertools.pairwise(ts))


def recover_from_a_stalled_emulator(fz: Fuzzed, force: bool = False) -> None:
    """Back to `idle` after a stall's false fault; anything else left behind fails."""
    if fz.watch.mode() == "idle":
        return
    assert force or emulator_stalled(fz, time.time() - 5.0), (
        f"the daemon is in {fz.watch.mode()} after the previous request: {fz.watch.events[-3:]}"
    )
    wait_for(lambda: fz.client.request_json("cmd/reset")["ok"], 10, "a reset after a stall")
    fz.watch.wait_mode("idle", 10)


def verdict(key: str, payload: bytes) -> frozenset[str] | None:
    """The right answer to a request by the wire contract, or None: it is valid and would
    move the arm or change something, so it is not a bad input and is not sent."""
    if key in ("scene", "cmd/estop"):
        return frozenset({"ok"})  # read-only; never refused
    if len(payload) > MAX_PAYLOAD:
        return frozenset({"invalid_request"})
    try:
        parse_request(MODELS[key], payload)
    except RequestError:
        return frozenset({"invalid_request"})
    if key in ("cmd/stop", "cmd/reset"):
        return frozenset({"ok"})  # nothing moving, nothing latched: ok, and still nothing moves
    return None


def send(fz: Fuzzed, key: str, payload: bytes, what: str) -> None:
    expected = verdict(key, payload)
    assume(expected is not None)
    assert expected is not None
    ask(fz, key, payload, expected, what)


def dumps(value: Any, raw: str = "") -> bytes:
    """JSON with NaN/Infinity tokens as Python writes them; SPLICE replaced by `raw`."""
    text = json.dumps(value, allow_nan=True, ensure_ascii=False)
    return text.replace(json.dumps(SPLICE), raw).encode("utf-8", "surrogatepass")


# ---------------------------------------------------------------- strategies

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
)
json_values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=12), inner, max_size=6)
    ),
    max_leaves=25,
)
# what replaces one field of a valid request: each is wrong somewhere in the contract
bad_values = st.one_of(
    st.sampled_from(["12", "", "base", None, True, False, [], {}, [1, 2], {"x": 1}, 0, -1]),
    st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", "-1e999"]).map(lambda r: (SPLICE, r)),
    st.integers(1_000, 8_000).map(lambda n: [0.0] * n),  # a huge array (still under 64 KiB)
    st.integers(50, 60_000).map(lambda d: (SPLICE, "[" * d + "]" * d)),  # deep nesting
    st.text(st.characters(codec="utf-8"), min_size=1, max_size=40),  # unicode
    st.floats(allow_nan=False, allow_infinity=False, min_value=1e200),
)  # fmt: skip


def paths(value: Any, here: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every place in a JSON value: the whole, each dict value, each list item."""
    out = [here]
    if isinstance(value, dict):
        for k, v in value.items():
            out += paths(v, (*here, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += paths(v, (*here, i))
    return out


def replaced(value: Any, path: tuple[Any, ...], new: Any) -> Any:
    if not path:
        return new
    copy = json.loads(json.dumps(value))
    node = copy
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = new
    return copy


@st.composite
def mutated(draw: st.DrawFn, key: str) -> tuple[bytes, str]:
    """A valid request of `key` with one place made wrong, or an unknown field added."""
    template = TEMPLATES[key]
    bad = draw(bad_values)
    raw = ""
    if isinstance(bad, tuple):
        bad, raw = bad
    if draw(st.booleans()) and isinstance(template, dict):
        name = draw(st.text(st.characters(codec="utf-8"), min_size=1, max_size=12))
        assume(name not in template)
        return dumps({**template, name: bad}, raw), f"unknown field {name!r}"
    path = draw(st.sampled_from(paths(template)))
    return dumps(replaced(template, path, bad), raw), f"{'.'.join(map(str, path)) or 'root'}"


MEGABYTE_KINDS = ("random bytes", "a huge array", "a huge string")


def megabyte_payload(kind: str, size: int, seed: int) -> bytes:
    """About `size` bytes (1-2 MiB) of one kind (the string: `size // 2` two-byte UTF-8
    characters). Random bytes come from `seed`, whole: were
    they drawn from hypothesis byte by byte, each would be one of its choices (minutes for a
    megabyte, and a replay that draws differently fails as flaky)."""
    if kind == "random bytes":
        return random.Random(seed).randbytes(size)
    if kind == "a huge array":
        return b'{"target": {"xyz_cm": [' + b"1.0, " * (size // 5) + b"1.0]}}"
    return json.dumps({"obstacles": "\u00e9" * (size // 2)}, ensure_ascii=False).encode()


sizes = st.integers(1 << 20, 2 << 20)
seeds = st.integers(0, 2**64 - 1)


@st.composite
def megabyte(draw: st.DrawFn) -> bytes:
    kind = draw(st.sampled_from(MEGABYTE_KINDS))
    return megabyte_payload(kind, draw(sizes), draw(seeds))


far = st.floats(150.0, 1e6)
sign = st.sampled_from([1.0, -1.0])


@st.composite
def out_of_reach(draw: st.DrawFn) -> tuple[str, Any, frozenset[str], str]:
    """A request the contract accepts and the daemon must refuse, with its code."""
    kind = draw(st.integers(0, 7))
    key = draw(st.sampled_from(["cmd/move", "cmd/plan"]))
    if kind == 0:  # far away: out of the arm's reach, any direction above the table
        r, az, z = draw(far), draw(st.floats(-math.pi, math.pi)), draw(st.floats(3.0, 1e5))
        xyz = [r * math.cos(az), r * math.sin(az), z]
        pitch = draw(st.none() | st.floats(-180, 180))
        target: dict[str, Any] = {"xyz_cm": xyz} | ({} if pitch is None else {"pitch_deg": pitch})
        preset = draw(st.sampled_from(["default", "paper"]))
        far_body: dict[str, Any] = {"target": target, "options": {"preset": preset}}
        return key, far_body, frozenset({"unreachable"}), "far"
    if kind == 1:  # below the table, within reach
        xyz = [draw(st.floats(15, 40)), draw(st.floats(-20, 20)), draw(st.floats(-10, -0.5))]
        return key, {"target": {"xyz_cm": xyz}}, frozenset({"collision"}), "below the table"
    if kind == 2:  # the base beyond its limit
        base = draw(sign) * draw(st.floats(155.5, 1e300))
        joints = {"base": base, "shoulder": 90.0, "elbow": 0.0, "wrist_pitch": -45.0}
        return key, {"target": {"joints_deg": joints}}, frozenset({"joint_limit"}), "base limit"
    if kind == 3:  # the shoulder beyond its limit
        shoulder = draw(st.floats(120.5, 1e300) | st.floats(-1e300, -30.5))
        joints = {"base": 0.0, "shoulder": shoulder, "elbow": 0.0, "wrist_pitch": 0.0}
        return key, {"target": {"joints_deg": joints}}, frozenset({"joint_limit"}), "shoulder"
    if kind == 4:  # the gripper wider than it opens
        mm = draw(st.floats(CFG.arm.limits.gripper_mm.high + 0.5, 1e300))
        return "cmd/gripper", {"mm": mm}, frozenset({"joint_limit"}), "gripper width"
    if kind == 5:  # a jog larger than control.jog_max_deg
        delta = draw(sign) * draw(st.floats(CFG.control.jog_max_deg + 0.01, 1e300))
        joint = draw(st.sampled_from(["base", "shoulder", "elbow", "wrist_pitch", "wrist_roll"]))
        jog: dict[str, Any] = {"joint": joint, "delta_deg": delta}
        return "cmd/jog", jog, frozenset({"invalid_request"}), "jog too far"
    if kind == 6:  # options out of range
        options: dict[str, Any] = {}
        if draw(st.booleans()):
            options = {"speed_scale": draw(st.floats(1.0001, 1e300) | st.floats(-1e300, 0.0099))}
        else:
            presets = st.text(max_size=10).filter(lambda t: t not in ("default", "paper"))
            options = {"preset": draw(presets)}
        body = {"target": {"xyz_cm": [30.0, 0.0, 40.0]}, "options": options}
        return key, body, frozenset({"invalid_request"}), "options out of range"
    n = draw(st.integers(CFG.api.max_obstacles + 1, 600))  # too many spheres (under 64 KiB)
    spheres = [{"center_cm": [500.0 + i, 0.0, 0.0], "diameter_cm": 1.0} for i in range(n)]
    return "cmd/scene", {"obstacles": spheres}, frozenset({"invalid_request"}), "too many spheres"


# ---------------------------------------------------------------- the fuzz


@fuzz(60)
@given(key=st.sampled_from(NOT_ESTOP), value=json_values)
def test_random_json(fuzzed: Fuzzed, key: str, value: Any) -> None:
    send(fuzzed, key, dumps(value), "random JSON")


@fuzz(90)
@given(data=st.data(), key=st.sampled_from(NOT_ESTOP))
def test_one_field_wrong(fuzzed: Fuzzed, data: st.DataObject, key: str) -> None:
    payload, where = data.draw(mutated(key))
    send(fuzzed, key, payload, f"wrong at {where}")


@fuzz(30)
@given(key=st.sampled_from(NOT_ESTOP), payload=st.binary(max_size=400))
def test_random_bytes(fuzzed: Fuzzed, key: str, payload: bytes) -> None:
    send(fuzzed, key, payload, "random bytes")


@pytest.mark.parametrize("kind", MEGABYTE_KINDS)
@fuzz(4)
@given(key=st.sampled_from(NOT_ESTOP), size=sizes, seed=seeds)
def test_megabyte_payloads(fuzzed: Fuzzed, kind: str, key: str, size: int, seed: int) -> None:
    """Each kind of 1-2 MiB payload to keys drawn among all but `cmd/estop` (the e-stop test
    below gets them too): over api.max_payload_bytes, so `invalid_request` (`scene`, a read,
    answers as ever)."""
    payload = megabyte_payload(kind, size, seed)
    assert 1 << 20 <= len(payload) <= (2 << 20) + 64
    MEGABYTES[kind].append(len(payload))
    send(fuzzed, key, payload, f"{kind} of {len(payload) / (1 << 20):.2f} MiB")


@fuzz(60)
@given(case=out_of_reach())
def test_out_of_range_and_unreachable(
    fuzzed: Fuzzed, case: tuple[str, Any, frozenset[str], str]
) -> None:
    key, body, expected, what = case
    ask(fuzzed, key, json.dumps(body).encode(), expected, what)


@fuzz(12)
@given(
    payload=st.one_of(
        json_values.map(dumps),
        st.binary(max_size=200),
        megabyte(),
        st.integers(1000, 100_000).map(lambda d: b"[" * d),
    )
)
def test_estop_is_never_refused(fuzzed: Fuzzed, payload: bytes) -> None:
    ask(fuzzed, "cmd/estop", payload, frozenset({"ok"}), "e-stop with any payload")


def test_nothing_reached_the_wire_while_fuzzed(fuzzed: Fuzzed) -> None:
    """Last in this module: the fake robot's own record, over the whole fuzz."""
    time.sleep(0.2)  # the record is written in blocks
    assert motions_on_the_wire(fuzzed) == []
    assert sum(t.motions for t in API.values()) == 0

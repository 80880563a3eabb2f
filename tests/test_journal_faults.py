"""A journal that cannot silently stop, against the real daemon and the fake robot (processes,
a real pty at 9600 baud, real Zenoh sessions).

The daemon's journal is put on a 64 KiB tmpfs, most of it taken by a filler file, and the arm is
jogged over and over until the journal's disk is full. From then on nothing may move: every
motion request is refused `journal_unavailable`, a `journal` fault is published, and the control
loop keeps its 10 Hz. Once the filler is deleted the journal writes again (a `journal_gap`
record first, then what it kept in memory), and every motion that ran is on record: its plan,
its start and its outcome.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from daemon.journal import read_records
from daemon.wire.client import Client
from tests.conftest import Rig, Watch, fill, home, rig_with_client, runs, wait_for
from tests.fixtures_races import code

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

JOGS = 140
JOG_BUDGET_S = 25.0  # the jogs that run take ~1 s each, the refused ones ms
FREE_BYTES = 8 * 1024  # left for the journal once the filler is written
OUTCOMES = ("motion_done", "motion_aborted", "motion_interrupted")


@pytest.fixture
def disk_rig(tmp_path: Path, small_disk: Path) -> Iterator[tuple[Rig, Client]]:
    with rig_with_client(tmp_path, journal=small_disk / "journal.jsonl") as rc:
        yield rc


def jog_and_wait(client: Client, watch: Watch, delta: float) -> dict[str, Any]:
    """One base jog; if it ran, wait for its outcome and for the arm to be at rest."""
    reply = client.request_json("cmd/jog", {"joint": "base", "delta_deg": delta}, timeout=10)
    if reply.get("ok"):
        mid = reply["motion_id"]
        wait_for(lambda: watch.motion_ended(mid), 10, f"the outcome of motion {mid}")
        wait_for(lambda: watch.mode() in ("idle", "fault"), 10, "the arm at rest")
    return reply


def wire_motions(rig: Rig) -> int:
    """How many motions the controller was sent: runs of RUN lines that turn the base one way
    (the test's jogs alternate direction, one motion each)."""
    base = [c[5] for _, c in runs(rig)]
    steps = [b - a for a, b in itertools.pairwise(base) if b != a]
    return (1 if base else 0) + sum(1 for a, b in itertools.pairwise(steps) if a * b < 0)


@pytest.mark.parametrize("small_disk", ["256k"], indirect=True)  # room for what is held
def test_a_full_disk_stops_motion_and_every_motion_that_ran_is_journalled(
    disk_rig: tuple[Rig, Client], small_disk: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    rig, client = disk_rig
    watch = Watch(client)
    home(client, watch)
    t_fill = time.time()
    filler = fill(small_disk, FREE_BYTES)

    replies: list[dict[str, Any]] = []
    sign = 1.0  # each motion that runs turns the other way (see wire_motions)
    end = time.monotonic() + JOG_BUDGET_S
    while len(replies) < JOGS and time.monotonic() < end:
        replies.append(jog_and_wait(client, watch, 3.0 * sign))
        sign = -sign if replies[-1].get("ok") else sign

    def journal_fault_state() -> bool:
        with watch.lock:
            return bool(watch.states) and (watch.states[-1]["fault"] or {}).get("code") == "journal"

    # (the refusals can all come within the tick that publishes the fault: wait for its state)
    wait_for(journal_fault_state, 5, "a state with the journal fault")
    t_full_end = time.time()
    codes = [code(r) for r in replies]
    ran = [r["motion_id"] for r in replies if r.get("ok")]
    refused = [r for r in replies if not r.get("ok")]

    # the fault is published; nothing moves from then on; the loop keeps its rate
    fault = watch.wait_event("fault", 5, code="journal")
    assert ran and refused, codes
    assert {code(r) for r in refused} == {"journal_unavailable"}, codes
    first_refused = codes.index("journal_unavailable")
    assert "ok" not in codes[first_refused:], codes
    with watch.lock:
        window = [s for s in watch.states if t_fill <= s["stamp"] <= t_full_end]
    assert window[-1]["fault"]["code"] == "journal"
    # ticks over wall time (`seq` counts the loop's ticks: a late or skipped one shows)
    tick_hz = (window[-1]["seq"] - window[0]["seq"]) / (window[-1]["stamp"] - window[0]["stamp"])
    assert abs(tick_hz - 10.0) < 0.02, tick_hz
    link_hz = [s["link"]["rate_hz"] for s in window]  # the loop's own, over its last 3 s
    assert min(link_hz) > 9.9, min(link_hz)

    # space again: the journal writes what it kept, after a gap record
    filler.unlink()
    gaps = wait_for(
        lambda: [r for r in rig.journal_records() if r["kind"] == "journal_gap"], 5, "journal_gap"
    )
    gap = gaps[0]
    assert gap["failed_at"] <= gap["recovered_at"] and "No space" in gap["reason"], gap
    # (the reset is refused `journal_unavailable` until the daemon has heard that it writes)
    wait_for(lambda: code(client.request_json("cmd/reset")) == "ok", 5, "reset", step=0.1)
    watch.wait_mode("idle", 10)
    after = [jog_and_wait(client, watch, d) for d in (3.0 * sign, -3.0 * sign)]
    assert [code(r) for r in after] == ["ok", "ok"], after
    ran += [r["motion_id"] for r in after]

    # every motion that ran is on record: plan, start, outcome
    client.close()
    rig.stop()
    records = rig.journal_records()
    by_motion: dict[str, set[str]] = {}
    for r in records:
        if isinstance(r.get("motion_id"), str):
            by_motion.setdefault(r["motion_id"], set()).add(r["kind"])
    missing = {
        mid: by_motion.get(mid, set())
        for mid in ran
        if not {"plan", "motion_started"} <= by_motion.get(mid, set())
        or not by_motion[mid] & set(OUTCOMES)
    }
    assert not missing, missing
    started = [r["motion_id"] for r in records if r["kind"] == "motion_started"]
    assert sorted(started) == sorted(ran), "a motion started that no reply said ok to"
    assert records[-1]["kind"] == "daemon_stopped"
    assert wire_motions(rig) == len(ran), "the controller ran a motion no reply said ok to"
    assert "Traceback" not in capfd.readouterr().err
    loop = records[-1]["loop"]
    print(
        f"\ndisk-full run: {len(replies)} jogs sent, {first_refused} ran, "
        f"{len([m for m in ran[:first_refused] if m not in missing])} journalled, "
        f"{len(refused)} refused journal_unavailable (journal fault "
        f"{fault['stamp'] - t_fill:.1f} s after the fill); ticks {tick_hz:.3f} Hz over those "
        f"{t_full_end - t_fill:.1f} s, state.link.rate_hz {min(link_hz):.3f}-{max(link_hz):.3f}; "
        f"the loop's own report at stop: {loop['rate_hz']:.3f} Hz, {loop['overruns']} overruns "
        f"in {loop['ticks']} ticks, jitter p99 {loop['jitter_p99_ms']:.2f} ms; gap record: "
        f"{gap['held']} records held, {gap['dropped']} dropped, "
        f"{gap['recovered_at'] - gap['failed_at']:.1f} s"
    )


def test_a_renamed_or_deleted_journal_is_created_again_and_keeps_everything_after(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """Renamed while the daemon runs, then deleted: each time a `journal` fault, and the
    journal created anew at its path holds every motion after it and `daemon_stopped`."""
    journal = tmp_path / "journal.jsonl"
    with rig_with_client(tmp_path, journal=journal) as (_, client):
        watch = Watch(client)
        home(client, watch)

        def journal_faults() -> int:
            with watch.lock:
                return sum(
                    e["kind"] == "fault" and e["details"]["code"] == "journal" for e in watch.events
                )

        ran: list[list[str]] = []  # the motions that ran, after each outage
        sign = 3.0
        for n, outage in enumerate(("rename", "delete"), 1):
            if outage == "rename":
                journal.rename(tmp_path / "journal.jsonl.1")
            else:
                journal.unlink()
            ran.append([])
            # this jog's records find the file gone: it is refused, or (if it was quicker
            # than the writer's next batch) stopped, and journalled like any other
            first = jog_and_wait(client, watch, sign)
            assert code(first) in ("journal_unavailable", "fault", "ok"), first
            if first.get("ok"):
                ran[-1].append(first["motion_id"])
                sign = -sign

            wait_for(lambda: journal_faults() == len(ran), 5, f"journal fault {n}")
            wait_for(lambda: code(client.request_json("cmd/reset")) == "ok", 5, "reset", 0.1)
            watch.wait_mode("idle", 10)
            reply = jog_and_wait(client, watch, sign)
            assert code(reply) == "ok", reply
            ran[-1].append(reply["motion_id"])
            sign = -sign
    old = [r["kind"] for r in read_records(tmp_path / "journal.jsonl.1")]
    assert "journal_gap" not in old and "plan" not in old  # nothing after the rename
    records = list(read_records(journal))
    gap = records[0]
    assert gap["kind"] == "journal_gap" and gap["reopened"], gap
    assert "renamed or deleted" in gap["reason"]
    for mid in ran[1]:  # those after the deletion (those before went with the deleted file)
        kinds = {r["kind"] for r in records if r.get("motion_id") == mid}
        assert {"plan", "motion_started", "motion_done"} <= kinds, (mid, kinds)
    assert records[-1]["kind"] == "daemon_stopped"
    assert "Traceback" not in capfd.readouterr().err

"""The journal: durable JSON lines, torn tails tolerated, open motions closed on start; a
journal that cannot be written (full disk, I/O error, renamed or deleted) says so, keeps its
records and writes them once it can, after a gap record, and no thread dies of it."""

from __future__ import annotations

import errno
import json
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest

from daemon.journal import (
    Journal,
    JournalEvent,
    JournalFailed,
    JournalMoved,
    JournalRecovered,
    JournalWriter,
    RecordUnwritable,
    read_records,
)
from tests.conftest import fill, wait_for

T = TypeVar("T")


def test_records_are_on_disk_when_append_returns(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "j.jsonl"
    j = Journal(path, clock=lambda: 12.5)
    j.append("request", key="cmd/move", requester="abc", payload={"a": 1})
    # read through a separate handle without closing the writer
    lines = path.read_text().splitlines()
    assert json.loads(lines[-1]) == {
        "t": 12.5, "kind": "request", "key": "cmd/move", "requester": "abc", "payload": {"a": 1},
    }  # fmt: skip
    j.close()


def test_numpy_values_and_nan_refusal(tmp_path: Path) -> None:
    import numpy as np

    with Journal(tmp_path / "j.jsonl") as j:
        rec = j.append("plan", control_points_cm=np.zeros((2, 3)))
        assert rec["control_points_cm"].shape == (2, 3)
        with pytest.raises(ValueError):
            j.append("plan", length_cm=float("nan"))
    recs = list(read_records(tmp_path / "j.jsonl"))
    assert recs[0]["control_points_cm"] == [[0.0] * 3] * 2
    assert len(recs) == 1


def test_torn_last_line_is_skipped_and_fenced(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    with Journal(path) as j:
        j.append("mode", old="idle", new="moving")
    with open(path, "ab") as f:
        f.write(b'{"t": 1, "kind": "pla')  # crash in the middle of a record
    with Journal(path) as j:
        j.append("mode", old="moving", new="idle")
    kinds = [r["kind"] for r in read_records(path)]
    assert kinds == ["mode", "mode"]
    assert path.read_bytes().count(b"\n") == 3


def test_motion_without_outcome_is_recorded_interrupted(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    with Journal(path) as j:
        j.append("motion_started", motion_id="m1")
        j.append("motion_done", motion_id="m1")
        j.append("motion_started", motion_id="m2")
        j.append("motion_started", motion_id="m3")
        j.append("motion_aborted", motion_id="m3", reason="estop")
    with Journal(path) as j:
        assert j.recovered == ["m2"]
    outcomes = [r for r in read_records(path) if r["kind"] == "motion_interrupted"]
    assert [r["motion_id"] for r in outcomes] == ["m2"]
    with Journal(path) as j:  # nothing left open the second time
        assert j.recovered == []


# ---------------------------------------------------------------- a journal that cannot be written


class Events:
    """What a JournalWriter tells its owner, collected (from the writer's thread)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.seen: list[JournalEvent] = []

    def __call__(self, event: JournalEvent) -> None:
        with self.lock:
            self.seen.append(event)

    def of(self, kind: type[T]) -> list[T]:
        with self.lock:
            return [e for e in self.seen if isinstance(e, kind)]

    def wait(self, kind: type[T], n: int = 1, timeout: float = 5.0) -> T:
        found: list[T] = wait_for(lambda: self.of(kind)[n - 1 :], timeout, kind.__name__)
        return found[0]


@pytest.fixture
def no_thread_dies(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[Any]]:
    """Fails the test if any thread ends with an exception."""
    died: list[Any] = []
    monkeypatch.setattr(threading, "excepthook", died.append)
    yield died
    assert died == [], [f"{d.thread.name}: {d.exc_value!r}" for d in died]


def writer(path: Path, first: str = "", **settings: Any) -> tuple[JournalWriter, Events]:
    """A writer of a new journal at `path` (retrying every 50 ms) and what it tells; with a
    `first` record already committed."""
    events = Events()
    settings.setdefault("on_event", events)
    settings.setdefault("retry_s", 0.05)
    w = JournalWriter(Journal(path), **settings)
    if first:
        w.safety(first)
        wait_for(lambda: w.stats().written == 1, 5, "the first record committed")
    return w, events


def kinds(path: Path) -> list[str]:
    return [r["kind"] for r in read_records(path)]


def test_a_full_disk_is_said_and_nothing_kept_is_lost_once_there_is_room(
    small_disk: Path, no_thread_dies: list[Any]
) -> None:
    path = small_disk / "j.jsonl"
    w, events = writer(path, "before")
    filler = fill(small_disk)
    big = "x" * 3000  # more than is left: the batch is torn by the full disk
    for i in range(20):
        w.safety("motion_started", motion_id=f"m{i}", pad=big)
        w.routine("request", n=i)
    failed = events.wait(JournalFailed)
    assert "No space left" in failed.reason, failed
    assert not w.healthy and w.stats().held == 40
    time.sleep(0.3)  # a few retries fail too: still said once
    assert len(events.of(JournalFailed)) == 1 and not events.of(JournalRecovered)
    w.safety("motion_done", motion_id="m0")  # kept in memory meanwhile
    filler.unlink()
    gap = events.wait(JournalRecovered).gap
    assert w.healthy and w.stats().held == 0
    assert (gap.held, gap.dropped, gap.dropped_safety, gap.reopened) == (41, 0, 0, False)
    assert gap.failed_at == failed.since <= gap.recovered_at
    w.close()
    w.journal.close()
    # each once: the gap record, the safety records in order, then the routine ones
    got = kinds(path)
    assert (
        got == ["before", "journal_gap", *["motion_started"] * 20, "motion_done"] + ["request"] * 20
    ), got
    assert len(path.read_bytes().splitlines()) == len(got)  # no torn line left behind
    gap_rec = next(r for r in read_records(path) if r["kind"] == "journal_gap")
    assert gap_rec["reason"] == failed.reason and gap_rec["held"] == 41


def test_a_reader_following_the_journal_through_a_full_disk_only_sees_it_grow(
    small_disk: Path, no_thread_dies: list[Any]
) -> None:
    """A full disk refuses a commit before any of it is written, so what a reader has read
    is never written over (were a torn tail cut back and the gap record written in its
    place, a reader part way through the tail would join the two into one wrong record)."""
    path = small_disk / "j.jsonl"
    w, events = writer(path, "before")
    seen: list[bytes] = []
    done = threading.Event()

    def follow() -> None:
        while not done.is_set():
            seen.append(path.read_bytes())
            time.sleep(0.001)

    reader = threading.Thread(target=follow)
    reader.start()
    filler = fill(small_disk)
    for i in range(20):
        w.safety("motion_started", motion_id=f"m{i}", pad="x" * 3000)
        w.routine("request", n=i)
    events.wait(JournalFailed)
    time.sleep(0.3)  # retries
    filler.unlink()
    events.wait(JournalRecovered)
    w.close()
    w.journal.close()
    done.set()
    reader.join()
    final = path.read_bytes()
    assert len(seen) > 50 and all(final.startswith(s) for s in seen), next(
        s[-200:] for s in seen if not final.startswith(s)
    )
    assert kinds(path)[:2] == ["before", "journal_gap"]


def test_an_outage_keeps_every_safety_record_and_counts_the_routine_ones_dropped(
    small_disk: Path, no_thread_dies: list[Any]
) -> None:
    path = small_disk / "j.jsonl"
    w, events = writer(path, capacity=10)
    filler = fill(small_disk)
    w.safety("fault", pad="x" * 5000)
    events.wait(JournalFailed)
    for i in range(30):
        w.routine("request", n=i)
        w.safety("mode", n=i)
        time.sleep(0.002)
    filler.unlink()
    gap = events.wait(JournalRecovered).gap
    w.close()
    w.journal.close()
    got = kinds(path)
    assert got.count("mode") == 30 and got.count("fault") == 1
    assert got.count("request") == 10 and gap.dropped == 20 == w.stats().dropped


def test_an_io_error_at_fsync_writes_the_batch_again_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, no_thread_dies: list[Any]
) -> None:
    path = tmp_path / "j.jsonl"
    w, events = writer(path)
    real_fsync, failing = os.fsync, [3]

    def fsync(fd: int) -> None:
        if failing[0] > 0:
            failing[0] -= 1
            raise OSError(errno.EIO, "Input/output error")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    w.safety("motion_started", motion_id="m1")
    assert "Input/output error" in events.wait(JournalFailed).reason
    gap = events.wait(JournalRecovered).gap
    w.close()
    w.journal.close()
    # the lines that reached the file before the failed fsync were cut off, then written once
    assert kinds(path) == ["journal_gap", "motion_started"]
    assert gap.held == 1


def test_a_renamed_journal_is_opened_anew_at_its_path(
    tmp_path: Path, no_thread_dies: list[Any]
) -> None:
    path, moved = tmp_path / "j.jsonl", tmp_path / "j.jsonl.1"
    w, events = writer(path, "one")
    path.rename(moved)
    w.safety("two")
    assert "renamed or deleted" in events.wait(JournalFailed).reason
    gap = events.wait(JournalRecovered).gap
    assert gap.reopened and gap.held == 1
    w.safety("three")
    w.close()
    w.journal.close()
    assert kinds(moved) == ["one"]  # nothing more went to the old name
    assert kinds(path) == ["journal_gap", "two", "three"]


def test_a_deleted_journal_is_created_again_and_loses_nothing(
    tmp_path: Path, no_thread_dies: list[Any]
) -> None:
    path = tmp_path / "j.jsonl"
    w, events = writer(path, "one")
    path.unlink()
    w.safety("motion_done", motion_id="m1")
    events.wait(JournalRecovered)
    w.safety("daemon_stopped")
    w.close()
    w.journal.close()
    assert kinds(path) == ["journal_gap", "motion_done", "daemon_stopped"]


def test_a_journal_deleted_while_a_batch_is_written_has_that_batch_written_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The path is checked after the fsync too: a batch that went to a deleted file is not
    on record, so it is written again in the new one."""
    path = tmp_path / "j.jsonl"
    j = Journal(path)
    real_fsync = os.fsync

    def fsync_then_delete(fd: int) -> None:
        real_fsync(fd)
        path.unlink(missing_ok=True)

    monkeypatch.setattr(os, "fsync", fsync_then_delete)
    _, line = j.encode("motion_done", {"motion_id": "m1"})
    with pytest.raises(JournalMoved):
        j.commit(line)
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert j.reopen_if_moved()
    j.commit(line)
    j.close()
    assert kinds(path) == ["motion_done"]


def test_closing_a_failing_journal_ends_at_once_and_says_what_is_lost(
    small_disk: Path, no_thread_dies: list[Any]
) -> None:
    path = small_disk / "j.jsonl"
    w, events = writer(path)
    fill(small_disk)
    w.safety("fault", pad="x" * 5000)
    events.wait(JournalFailed)
    w.safety("daemon_stopped")
    t0 = time.monotonic()
    w.close()
    w.journal.close()
    assert time.monotonic() - t0 < 2.0
    assert w.stats().held == 2 and not w.healthy


def test_a_receiver_that_raises_does_not_end_the_writer(
    tmp_path: Path, no_thread_dies: list[Any]
) -> None:
    path = tmp_path / "j.jsonl"
    calls: list[JournalEvent] = []

    def bad(event: JournalEvent) -> None:
        calls.append(event)
        raise RuntimeError("the receiver's bug")

    w, _ = writer(path, "one", on_event=bad)
    path.unlink()
    w.safety("two")
    wait_for(lambda: "two" in (kinds(path) if path.exists() else []), 5, "recovery")
    w.safety("plan", length_cm=float("nan"))  # not JSON: said, skipped
    w.safety("three")
    w.close()
    w.journal.close()
    assert [type(e) for e in calls] == [JournalFailed, JournalRecovered, RecordUnwritable]
    assert kinds(path) == ["journal_gap", "two", "three"]

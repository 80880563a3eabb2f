"""Append-only record of requests, plans, outcomes, faults and mode changes (JSON lines).

`Journal.append` flushes and fsyncs before it returns, so a crash loses at most the line
being written; such a torn last line is skipped when reading and fenced off with a newline
before the next record. On open, every motion that has a start but no outcome (the daemon
died during it) is given an `interrupted` outcome.

The daemon writes through a `JournalWriter`: one thread, two bounded queues. Safety records
(e-stops, faults, motions, mode changes) are always taken first; routine ones (requests,
refusals, plans) after them. Each batch is written and then fsync'd once (group commit, at
most one fsync per `sync_interval_s`), so at any load a record is on disk within one batch
of being queued, and no caller ever blocks on the disk. When routine records pile up past
their bound the daemon refuses new requests (`accepting()` is False) rather than accept
work it cannot record.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

OUTCOME_KINDS = ("motion_done", "motion_aborted", "motion_interrupted")


class Journal:
    """One file, one writer; not thread-safe (the daemon writes from a single worker)."""

    def __init__(self, path: Path | str, *, clock: Any = time.time) -> None:
        self.path = Path(path)
        self._clock = clock
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(self.path, "ab")  # noqa: SIM115 - kept open for the process
        self._fence_torn_tail()
        self.recovered: list[str] = self._close_open_motions()

    def append(self, kind: str, **fields: Any) -> dict[str, Any]:
        record = self.write(kind, fields)
        self.sync()
        return record

    def write(self, kind: str, fields: dict[str, Any], t: float | None = None) -> dict[str, Any]:
        """One record, buffered: durable after the next sync()."""
        stamp = self._clock() if t is None else t
        record = {"t": round(stamp, 6), "kind": kind, **fields}
        line = json.dumps(record, separators=(",", ":"), allow_nan=False, default=_jsonable)
        self._file.write(line.encode() + b"\n")
        return record

    def sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _fence_torn_tail(self) -> None:
        size = self.path.stat().st_size
        if size == 0:
            return
        with open(self.path, "rb") as f:
            f.seek(size - 1)
            if f.read(1) != b"\n":
                self._file.write(b"\n")
                self._file.flush()
                os.fsync(self._file.fileno())

    def _close_open_motions(self) -> list[str]:
        open_ids: dict[str, None] = {}
        for rec in read_records(self.path):
            mid = rec.get("motion_id")
            if not isinstance(mid, str):
                continue
            if rec.get("kind") == "motion_started":
                open_ids[mid] = None
            elif rec.get("kind") in OUTCOME_KINDS:
                open_ids.pop(mid, None)
        for mid in open_ids:
            self.append("motion_interrupted", motion_id=mid, reason="daemon stopped during motion")
        return list(open_ids)


def read_records(path: Path | str) -> Iterator[dict[str, Any]]:
    """Every whole record of a journal; torn or foreign lines are skipped, never fatal."""
    with open(path, "rb") as f:
        for raw in f:
            try:
                rec = json.loads(raw)
            except ValueError:
                continue
            if isinstance(rec, dict):
                yield rec


def _jsonable(obj: Any) -> Any:
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot journal {type(obj).__name__}")


@dataclass(frozen=True)
class JournalStats:
    written: int
    dropped: int  # routine records refused because their queue was full
    backlog: int
    lag_p99_s: float  # queued -> fsync'd, over the last 1000 records
    lag_max_s: float


class JournalWriter:
    """The journal's one writer thread (see the module docstring)."""

    def __init__(
        self,
        journal: Journal,
        capacity: int = 2000,
        on_error: Callable[[str, Exception], None] | None = None,
        sync_interval_s: float = 0.01,
    ) -> None:
        self.journal = journal
        self.capacity = capacity
        # at most one fsync per interval: under load a batch gathers what came meanwhile
        # instead of one fsync per record (each stalls every writer on the filesystem)
        self.sync_interval_s = sync_interval_s
        self._on_error = on_error
        self._cond = threading.Condition()
        self._safety: deque[tuple[float, str, dict[str, Any]]] = deque()
        self._routine: deque[tuple[float, str, dict[str, Any]]] = deque()
        self._closing = False
        self._written = 0
        self._dropped = 0
        self._lags: deque[float] = deque(maxlen=1000)
        self._thread = threading.Thread(target=self._run, name="labvolt-journal", daemon=True)
        self._thread.start()

    def safety(self, kind: str, /, **fields: Any) -> None:
        """Queue a record that must never be lost (e-stop, fault, motion, mode)."""
        with self._cond:
            self._safety.append((time.time(), kind, fields))
            self._cond.notify()

    def routine(self, kind: str, /, **fields: Any) -> bool:
        """Queue a request-level record; False (counted, not written) if the queue is full."""
        with self._cond:
            if len(self._routine) >= self.capacity:
                self._dropped += 1
                return False
            self._routine.append((time.time(), kind, fields))
            self._cond.notify()
        return True

    def accepting(self) -> bool:
        """Room for new requests' records (below 3/4 of the routine queue)."""
        return len(self._routine) < self.capacity * 3 // 4

    def stats(self) -> JournalStats:
        with self._cond:
            lags = sorted(self._lags)
            backlog = len(self._safety) + len(self._routine)
        p99 = lags[min(len(lags) - 1, int(0.99 * len(lags)))] if lags else 0.0
        return JournalStats(self._written, self._dropped, backlog, p99, lags[-1] if lags else 0.0)

    def close(self) -> None:
        """Write everything queued, then stop."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout=30.0)

    def _run(self) -> None:
        last_sync = 0.0
        while True:
            wait = last_sync + self.sync_interval_s - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            with self._cond:
                while not (self._safety or self._routine or self._closing):
                    self._cond.wait()
                batch = list(self._safety)
                self._safety.clear()
                take = min(len(self._routine), 500)
                batch += [self._routine.popleft() for _ in range(take)]
                done = self._closing and not batch
            if done:
                return
            self._write(batch)
            last_sync = time.monotonic()

    def _write(self, batch: list[tuple[float, str, dict[str, Any]]]) -> None:
        for t, kind, fields in batch:
            try:
                self.journal.write(kind, fields, t)
            except (ValueError, TypeError) as exc:  # a record that is not JSON: say so
                if self._on_error is not None:
                    self._on_error(kind, exc)
        try:
            self.journal.sync()
        except OSError as exc:
            if self._on_error is not None:
                self._on_error("sync", exc)
            return
        now = time.time()
        with self._cond:
            self._written += len(batch)
            self._lags.extend(now - t for t, _, _ in batch)

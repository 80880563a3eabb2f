"""Append-only record of requests, plans, outcomes, faults and mode changes (JSON lines).

`Journal.append` writes and fsyncs before it returns, so a crash loses at most the line
being written; such a torn last line is skipped when reading and fenced off with a newline
before the next record. Each commit first reserves the disk space it will write (Linux
`fallocate`, the file's size kept), so a full disk refuses a commit whole: the file only
grows, by whole lines, and a reader following it never reads bytes that are later written
over. A write that still fails midway (an I/O error, or a filesystem that cannot reserve)
leaves nothing behind either: the next commit first cuts the file back to its last
committed length. On open, every motion that has a start but no
outcome (the daemon died during it) is given an `interrupted` outcome.

The daemon writes through a `JournalWriter`: one thread, two bounded queues. Safety records
(e-stops, faults, motions, mode changes) are always taken first; routine ones (requests,
refusals, plans) after them. Each batch is written and then fsync'd once (group commit, at
most one fsync per `sync_interval_s`), so at any load a record is on disk within one batch
of being queued, and no caller ever blocks on the disk. When routine records pile up past
their bound the daemon refuses new requests (`accepting()` is False) rather than accept
work it cannot record.

A journal that cannot be written (a full disk, an I/O error, its file renamed or deleted)
never stops silently: the writer says so (`JournalFailed`, `healthy` False; the daemon then
refuses motion and stops the arm), keeps the records in memory and retries; the first
commit that works writes a `journal_gap` record and then the records it kept
(`JournalRecovered`).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import structlog

log = structlog.get_logger("journal")
OUTCOME_KINDS = ("motion_done", "motion_aborted", "motion_interrupted")
_FALLOC_FL_KEEP_SIZE = 1  # linux/falloc.h


def _libc_fallocate() -> Callable[[int, int, int, int], int] | None:
    """glibc's fallocate(2) (os has only posix_fallocate, which grows the file); None where
    there is none, and then commits are not reserved."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).fallocate
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int64, ctypes.c_int64]
    fn.restype = ctypes.c_int
    return fn


_fallocate = _libc_fallocate()


class JournalMoved(OSError):
    """The journal's path no longer names the file the journal has open (renamed or deleted)."""


class Journal:
    """One file, one writer; not thread-safe (the daemon writes from a single worker).

    Records are committed whole: `commit` reserves their space, writes its lines and fsyncs.
    A full disk fails the reservation, before anything is written. If the write or the fsync
    fails (an I/O error, the file renamed or deleted meanwhile), the next commit first cuts
    the file back to what was last committed, so a batch is on disk entirely or not at all,
    and written again it is not written twice.
    """

    def __init__(self, path: Path | str, *, clock: Any = time.time) -> None:
        self.path = Path(path)
        self._clock = clock
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = -1
        self._ident = (0, 0)  # (st_dev, st_ino) of the open file
        self._size = 0  # bytes committed
        self._dirty = False  # a commit failed after writing: cut back to _size first
        self._needs_fence = False  # the file ended in a torn line when opened
        self._can_reserve = True  # False once the filesystem says it cannot reserve
        self._open()
        self.recovered: list[str] = self._close_open_motions()

    def append(self, kind: str, **fields: Any) -> dict[str, Any]:
        """One record, on disk when this returns."""
        record, line = self.encode(kind, fields)
        self.commit(line)
        return record

    def encode(
        self, kind: str, fields: dict[str, Any], t: float | None = None
    ) -> tuple[dict[str, Any], bytes]:
        """A record and its line; ValueError or TypeError if it is not JSON."""
        stamp = self._clock() if t is None else t
        record = {"t": round(stamp, 6), "kind": kind, **fields}
        line = json.dumps(record, separators=(",", ":"), allow_nan=False, default=_jsonable)
        return record, line.encode() + b"\n"

    def commit(self, data: bytes) -> None:
        """Write whole lines and fsync them: on disk when this returns, or OSError (and then
        nothing of them is kept: see the class docstring)."""
        if self._fd < 0:
            raise OSError(errno.EBADF, "the journal is not open")
        if self._dirty and os.fstat(self._fd).st_size > self._size:
            os.ftruncate(self._fd, self._size)  # what a failed commit left: a torn line
        self._dirty = False
        self._check_path()
        if self._needs_fence:  # a torn last line from before we opened: end it first
            data = b"\n" + data
        self._reserve(len(data))
        self._dirty = True
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view) :]
        os.fsync(self._fd)
        self._check_path()  # renamed or deleted while written: those lines are not on record
        self._size += len(data)
        self._dirty = self._needs_fence = False

    def _reserve(self, nbytes: int) -> None:
        """Allocate the blocks the next `nbytes` will fill, keeping the file's size: OSError
        (ENOSPC) here, with nothing written, rather than a line torn by a full disk."""
        if _fallocate is None or not self._can_reserve or nbytes <= 0:
            return  # (fallocate refuses a length of 0 with EINVAL: never a reason to stop)
        if _fallocate(self._fd, _FALLOC_FL_KEEP_SIZE, self._size, nbytes) == 0:
            return
        err = ctypes.get_errno()
        if err in (errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
            self._can_reserve = False  # this filesystem cannot: a tear is cut back instead
            return
        raise OSError(err, os.strerror(err), str(self.path))

    def names_open_file(self) -> bool:
        """Whether the journal's path still names the file it has open."""
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return False
        return self._fd >= 0 and (st.st_dev, st.st_ino) == self._ident

    def reopen_if_moved(self) -> bool:
        """Open the journal's path anew (creating the file) if it no longer names the open
        file; True if it did. The old file keeps what was committed to it."""
        if self.names_open_file():
            return False
        if self._fd >= 0:
            old, self._fd = self._fd, -1
            with contextlib.suppress(OSError):
                if self._dirty:
                    os.ftruncate(old, self._size)  # those lines are written again, here
            with contextlib.suppress(OSError):
                os.close(old)
        self._open()
        return True

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _open(self) -> None:
        fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
        st = os.fstat(fd)
        self._fd, self._ident, self._size = fd, (st.st_dev, st.st_ino), st.st_size
        self._dirty = False
        self._can_reserve = _fallocate is not None
        self._needs_fence = st.st_size > 0 and os.pread(fd, 1, st.st_size - 1) != b"\n"

    def _check_path(self) -> None:
        if not self.names_open_file():
            raise JournalMoved(
                errno.ENOENT, "the journal file was renamed or deleted", str(self.path)
            )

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
    dropped: int  # routine records never written: their queue, or their bound in an outage, full
    backlog: int
    lag_p99_s: float  # queued -> fsync'd, over the last 1000 records
    lag_max_s: float
    held: int = 0  # records in memory that a failed commit has kept from the disk so far
    failures: int = 0  # outages since the start


@dataclass(frozen=True)
class JournalFailed:
    """Records cannot be written, since `since` (Unix s); `reason` says why."""

    reason: str
    since: float


@dataclass(frozen=True)
class JournalGap:
    """One outage of the journal, as its `journal_gap` record tells it."""

    failed_at: float
    recovered_at: float
    reason: str
    held: int  # records kept in memory through it, written right after the gap record
    dropped: int  # routine records given up meanwhile (their bound was full)
    dropped_safety: int  # safety records given up (only beyond `held_safety` of them)
    reopened: bool  # the path no longer named the open file: the journal was opened anew


@dataclass(frozen=True)
class JournalRecovered:
    """Records are written again; `gap` is the outage that ended."""

    gap: JournalGap


@dataclass(frozen=True)
class RecordUnwritable:
    """A record that is not JSON (its caller's bug): never written, said once."""

    kind: str
    error: str


JournalEvent = JournalFailed | JournalRecovered | RecordUnwritable
_Queued = tuple[float, str, dict[str, Any]]
_CHUNK = 1000  # records a commit at most: what is held through an outage goes out in parts


class JournalWriter:
    """The journal's one writer thread (see the module docstring).

    It never dies of its journal: when a batch cannot be committed (a full disk, an I/O
    error, the file renamed or deleted) it says so once (`JournalFailed` to `on_event`,
    `healthy` False), keeps that batch and what comes after it in memory (every safety
    record up to `held_safety`, routine ones up to `capacity`, the rest dropped and counted)
    and tries again, at first after 50 ms, then every `retry_s`. The first commit that works
    writes a `journal_gap` record (from when to when, why, how many records were dropped)
    and every safety record it kept, in order, and says `JournalRecovered`; the routine ones
    it kept follow (a disk that fills again with them is a new outage). If the path no longer
    names the open file, the journal is opened anew there (a new file) before that commit.
    """

    def __init__(
        self,
        journal: Journal,
        capacity: int = 2000,
        on_event: Callable[[JournalEvent], None] | None = None,
        sync_interval_s: float = 0.01,
        retry_s: float = 0.5,
        held_safety: int = 20_000,
    ) -> None:
        self.journal = journal
        self.capacity = capacity
        # at most one fsync per interval: under load a batch gathers what came meanwhile
        # instead of one fsync per record (each stalls every writer on the filesystem)
        self.sync_interval_s = sync_interval_s
        self.retry_s = retry_s
        self.held_safety = held_safety
        self._on_event = on_event
        self._cond = threading.Condition()
        self._safety: deque[_Queued] = deque()
        self._routine: deque[_Queued] = deque()
        self._closing = False
        self._written = 0
        self._dropped = 0
        self._lags: deque[float] = deque(maxlen=1000)
        # the writer thread's own: encoded records not yet on disk, oldest first
        self._pending: list[tuple[float, bool, bytes]] = []
        self._pending_safety = 0
        self._failure: JournalFailed | None = None
        self._failures = 0
        self._dropped_before = 0  # `_dropped` when the outage began
        self._dropped_safety = 0  # in this outage
        self._reopened = False  # in this outage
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

    @property
    def healthy(self) -> bool:
        """False from a failed commit until one works again."""
        with self._cond:
            return self._failure is None

    @property
    def failure(self) -> JournalFailed | None:
        """The outage going on, if any."""
        with self._cond:
            return self._failure

    def stats(self) -> JournalStats:
        with self._cond:
            lags = sorted(self._lags)
            backlog = len(self._safety) + len(self._routine)
            written, dropped, failures = self._written, self._dropped, self._failures
            held = len(self._pending)
        p99 = lags[min(len(lags) - 1, int(0.99 * len(lags)))] if lags else 0.0
        lag_max = lags[-1] if lags else 0.0
        return JournalStats(written, dropped, backlog, p99, lag_max, held, failures)

    def close(self) -> None:
        """Write everything queued (a few last tries if the journal is failing), then stop."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout=30.0)

    def _run(self) -> None:
        last_sync = retry_at = 0.0
        backoff = min(0.05, self.retry_s)
        last_tries = 3  # once closing, and failing
        while True:
            wait = last_sync + self.sync_interval_s - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            with self._cond:
                while not (self._safety or self._routine or self._closing):
                    if self._failure is None:
                        self._cond.wait()
                    elif (left := retry_at - time.monotonic()) > 0:
                        self._cond.wait(left)
                    else:
                        break
                batch = [(*q, True) for q in self._safety]
                self._safety.clear()
                take = min(len(self._routine), 500)
                batch += [(*self._routine.popleft(), False) for _ in range(take)]
                closing, more = self._closing, bool(self._safety or self._routine)
            try:
                self._hold(batch)
                if self._failure is None or closing or time.monotonic() >= retry_at:
                    self._commit()
            except Exception as exc:  # a bug of the writer's own must not end it unsaid
                self._fail(f"the journal writer failed: {exc!r}")
            if self._failure is None:
                backoff = min(0.05, self.retry_s)
            elif time.monotonic() >= retry_at:
                retry_at, backoff = time.monotonic() + backoff, min(backoff * 2, self.retry_s)
            last_sync = time.monotonic()
            if closing and not more:
                if self._failure is None and not self._pending:
                    return
                last_tries -= 1
                if last_tries <= 0:
                    return  # what is still held is lost: stats().held says how much

    def _hold(self, batch: list[tuple[float, str, dict[str, Any], bool]]) -> None:
        """Encode a batch onto the pending records (bounded while the journal is failing)."""
        failing = self._failure is not None
        for t, kind, fields, safety in batch:
            try:
                _, line = self.journal.encode(kind, fields, t)
            except (ValueError, TypeError) as exc:  # a record that is not JSON: say so
                self._emit(RecordUnwritable(kind, str(exc)))
                continue
            if failing and safety and self._pending_safety >= self.held_safety:
                self._dropped_safety += 1
                continue
            if (
                failing
                and not safety
                and len(self._pending) - self._pending_safety >= self.capacity
            ):
                with self._cond:
                    self._dropped += 1
                continue
            self._pending.append((t, safety, line))
            self._pending_safety += safety

    def _commit(self) -> None:
        """Write what is pending, at most `_CHUNK` records a commit; a failing journal first
        has to recover (see _recover)."""
        if self._failure is not None and not self._recover():
            return
        while self._pending:
            chunk = self._pending[:_CHUNK]
            try:
                self.journal.commit(b"".join(line for _, _, line in chunk))
            except OSError as exc:
                self._fail(f"cannot write the journal: {exc}")
                return
            del self._pending[:_CHUNK]
            self._pending_safety -= sum(safety for _, safety, _ in chunk)
            self._done(chunk)

    def _recover(self) -> bool:
        """One commit of the gap record and every safety record held (reopening the path
        first if it names another file, or none); the routine ones follow as usual."""
        failure = self._failure
        assert failure is not None
        safety = [p for p in self._pending if p[1]]
        try:
            self._reopened |= self.journal.reopen_if_moved()
            with self._cond:
                dropped = self._dropped - self._dropped_before
            gap = JournalGap(
                failure.since, time.time(), failure.reason, len(self._pending), dropped,
                self._dropped_safety, self._reopened,
            )  # fmt: skip
            _, head = self.journal.encode("journal_gap", asdict(gap), gap.recovered_at)
            self.journal.commit(head + b"".join(line for _, _, line in safety))
        except OSError as exc:
            self._fail(f"cannot write the journal: {exc}")
            return False
        self._pending = [p for p in self._pending if not p[1]]
        self._pending_safety = 0
        self._done([(gap.recovered_at, True, head), *safety], recovered=True)
        self._emit(JournalRecovered(gap))
        return True

    def _done(self, lines: list[tuple[float, bool, bytes]], recovered: bool = False) -> None:
        now = time.time()
        with self._cond:
            self._written += len(lines)
            self._lags.extend(now - t for t, _, _ in lines)
            if recovered:
                self._failure = None

    def _fail(self, reason: str) -> None:
        with self._cond:
            if self._failure is not None:
                return  # one outage, said once, with its first reason
            self._failure = failure = JournalFailed(reason, time.time())
            self._failures += 1
            self._dropped_before = self._dropped
        self._dropped_safety = 0
        self._reopened = False
        self._emit(failure)

    def _emit(self, event: JournalEvent) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(event)
        except Exception as exc:  # the receiver's bug: said, and the journal goes on
            with contextlib.suppress(Exception):
                log.error("journal_event_not_delivered", journal_event=repr(event), error=repr(exc))

"""Append-only record of requests, plans, outcomes, faults and mode changes (JSON lines).

Every record is flushed and fsync'd before `append` returns, so a crash loses at most the
line being written; such a torn last line is skipped when reading and fenced off with a
newline before the next record. On open, every motion that has a start but no outcome
(the daemon died during it) is given an `interrupted` outcome.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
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
        record = {"t": round(self._clock(), 6), "kind": kind, **fields}
        line = json.dumps(record, separators=(",", ":"), allow_nan=False, default=_jsonable)
        self._file.write(line.encode() + b"\n")
        self._file.flush()
        os.fsync(self._file.fileno())
        return record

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

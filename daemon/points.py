"""The taught points' file: one JSON document beside the journal, replaced whole on every
change so that a SIGKILL at any moment leaves either the old file or the new one.

The write goes to a temporary file in the same directory, is fsync'd, renamed over the old
one (atomic on POSIX) and the directory fsync'd, so the rename itself survives a power cut.
A file that cannot be read is never overwritten: the daemon refuses to start and says why,
because teaching a point over it would lose every point in it.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from pydantic import BaseModel, ConfigDict, TypeAdapter, ValidationError

from daemon.wire.points import MAX_POINTS, TaughtPoint
from planner.input_errors import first_problem


class PointsFileError(ValueError):
    """The points file cannot be read or written; the message names it and the problem."""


class _File(BaseModel):
    model_config = ConfigDict(extra="forbid")
    version: int = 1
    points: dict[str, TaughtPoint]


_FILE = TypeAdapter(_File)


class PointsFile:
    """Taught points by name, held in memory and on disk. One change at a time (the daemon's
    handlers make them one by one, off their loop); a change replaces the points whole, so a
    read meanwhile sees them before it or after it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._points = self._read()

    def get(self, name: str) -> TaughtPoint | None:
        return self._points.get(name)

    def all(self) -> list[TaughtPoint]:
        return [self._points[n] for n in sorted(self._points)]

    def teach(self, point: TaughtPoint) -> None:
        """Store `point` (replacing one of its name); on disk when this returns, or
        PointsFileError and nothing changed."""
        if point.name not in self._points and len(self._points) >= MAX_POINTS:
            raise PointsFileError(f"{self.path}: already {MAX_POINTS} points; forget one first")
        self._write({**self._points, point.name: point})

    def forget(self, name: str) -> TaughtPoint | None:
        """Remove a point (None: there was none of that name)."""
        point = self._points.get(name)
        if point is not None:
            self._write({n: p for n, p in self._points.items() if n != name})
        return point

    def _read(self) -> dict[str, TaughtPoint]:
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return {}
        except OSError as exc:
            raise PointsFileError(f"{self.path}: cannot read the taught points: {exc}") from None
        try:
            doc = _FILE.validate_json(data)
        except ValidationError as exc:
            p = first_problem(exc, _File)
            where = f"{p.path}: " if p.path else ""
            raise PointsFileError(
                f"{self.path}: not a points file ({where}{p.message}); it is left as it is"
            ) from None
        wrong = [k for k, v in doc.points.items() if k != v.name]
        if wrong:
            raise PointsFileError(f"{self.path}: point {wrong[0]!r} is stored under another name")
        return doc.points

    def _write(self, points: dict[str, TaughtPoint]) -> None:
        doc = _File(points=points).model_dump(mode="json")
        data = json.dumps(doc, indent=1, sort_keys=True).encode() + b"\n"
        directory = self.path.parent
        try:
            directory.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", dir=directory)
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, self.path)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
            dfd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError as exc:
            raise PointsFileError(f"{self.path}: cannot store the taught points: {exc}") from None
        self._points = points

"""The planner host: one pre-loaded parent that forks the planner workers of every daemon on a
machine, so a lab of N arms loads numpy, scipy and the planner once instead of N times.

A worker the daemon spawns imports numpy, scipy and the planner itself: 53 MiB of memory of
its own, 850 MiB for sixteen arms. A worker forked from a parent that imported them shares
those pages until it writes to them: in a lab of sixteen the host and its workers come to 16
MiB an arm (bench/fleet.py, docs/benchmarks.md). The host imports what a worker runs,
freezes the garbage collector's view of it (a collection then never writes the headers of
those objects, which would un-share their pages), and forks one worker for each request on
its UNIX socket.

Forking is only safe from a process with one thread: the host never starts another, and
checks before each fork that it has not. It runs no job itself. A request carries the
worker's end of the daemon's pipe (a descriptor passed with SCM_RIGHTS), a niceness and the
digest of the daemon's planner code (a host that loaded other code, before an upgrade,
refuses it, and the daemon spawns its own worker). Nothing is pickled: the daemon's jobs go
to its worker exactly as to one it spawned. The reply is the worker's pid and a pidfd,
opened before the host could reap the process, so the daemon signals and watches that
process and never one that reused its pid. When the worker ends the host reaps it and
writes its exit status on the request's connection.

Only this user's processes are served (SO_PEERCRED), the socket is made 0600, and the host
stops serving at SIGINT/SIGTERM while the workers it forked go on serving their daemons (each
ends when its daemon closes its pipe). A daemon that cannot reach the host spawns its own
worker (daemon/planning.py): the host saves memory, the arm never depends on it.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import hashlib
import json
import os
import select
import selectors
import signal
import socket
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

MAX_WORKERS = 64  # a lab of 16 arms runs 16; beyond this, a runaway client is refused
REQUEST_TIMEOUT_S = 2.0  # a request or its reply that takes longer: the peer is stuck
MAX_MESSAGE_BYTES = 256
WORKER_NAME = "labvolt-planner"  # the forked worker's name in ps and /proc/PID/comm
BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def exit_words(code: int | None) -> str:
    """A process's exit status for a person."""
    if code is None:
        return "still running"
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
        return f"killed by signal {-code}"
    return f"exited with status {code}"


@functools.cache
def code_version() -> str:
    """A digest of the code a worker runs (the planner, the arm's model, the worker and this
    module) as this process found it on disk: a host started before an upgrade keeps the old
    code loaded, and serves no daemon started after it."""
    root = Path(__file__).resolve().parents[1]
    packages = [
        *(root / "planner").rglob("*.py"),
        *(root / "drivers" / "labvolt5250").rglob("*.py"),
    ]
    files = [*sorted(packages), root / "daemon" / "plan_worker.py", Path(__file__).resolve()]
    digest = hashlib.sha256()
    for f in files:
        digest.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
    return digest.hexdigest()[:16]


class HostUnavailable(Exception):
    """No worker from the host: it is not there, refused, or did not answer; says which."""


# ---------------------------------------------------------------- the daemon's side


class HostedWorker:
    """A worker the host forked, watched by the daemon through its pidfd: what the daemon's
    planner needs of a process (daemon/planning.py's WorkerProcess)."""

    def __init__(self, pid: int, pidfd: int, conn: socket.socket, said: bytes = b"") -> None:
        self._pid = pid
        self._pidfd = pidfd
        self._conn = conn  # the host writes the exit status here once it has reaped it
        self._said = said  # what the host said after the pid, read with it
        self._ended = False
        self._code: int | None = None
        self._closed = False

    @property
    def pid(self) -> int:
        return self._pid

    @property
    def sentinel(self) -> int:
        """Readable once the process has ended (a pidfd polls readable at its exit)."""
        return self._pidfd

    def kill(self) -> None:
        if self._closed:
            return
        with contextlib.suppress(OSError):  # ProcessLookupError: it has ended already
            signal.pidfd_send_signal(self._pidfd, signal.SIGKILL)

    def join(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` for the process to end; True once it has."""
        if not self._ended and not self._closed:
            ready, _, _ = select.select([self._pidfd], [], [], timeout_s)
            if ready:
                self._ended = True
                self._code = self._exit_status()
        return self._ended

    def exit_words(self) -> str:
        if not self._ended:
            return "still running"
        if self._code is None:
            return "ended (its exit status was lost with the planner host)"
        return exit_words(self._code)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            os.close(self._pidfd)
            self._conn.close()

    def _exit_status(self) -> int | None:
        """The host's word on how it ended: it reaps the process as soon as it has ended."""
        try:
            self._conn.settimeout(1.0)
            said = self._said if self._said.endswith(b"\n") else self._said + _read_line(self._conn)
            code = json.loads(said)["exit"]
            return code if isinstance(code, int) else None
        except (OSError, ValueError, KeyError, TypeError):
            return None


def fork_worker(path: Path, job_fd: int, nice: int) -> HostedWorker:
    """Ask the host at `path` for a worker on `job_fd` (the worker's end of the daemon's pipe,
    which the caller closes after), starting at niceness `nice`."""
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        conn.settimeout(REQUEST_TIMEOUT_S)
        try:
            conn.connect(os.fspath(path))
        except OSError as exc:
            raise HostUnavailable(f"no planner host at {path}: {exc.strerror or exc}") from None
        try:
            request = {"nice": nice, "code": code_version()}
            socket.send_fds(conn, [json.dumps(request).encode() + b"\n"], [job_fd])
            msg, fds, _, _ = socket.recv_fds(conn, MAX_MESSAGE_BYTES, 1)
        except OSError as exc:
            raise HostUnavailable(f"the planner host at {path} did not answer: {exc}") from None
        first, _, rest = msg.partition(b"\n")  # a worker that ended at once: its exit too
        try:
            return HostedWorker(_worker_pid(first, fds), fds[0], conn, rest)
        except HostUnavailable:
            for fd in fds:
                os.close(fd)
            raise
    except BaseException:
        conn.close()
        raise


def _worker_pid(reply_line: bytes, fds: list[int]) -> int:
    """The pid the host's reply names, with its pidfd in `fds`; HostUnavailable saying what
    the host said instead."""
    try:
        reply: Any = json.loads(reply_line)
    except ValueError:
        reply = None
    if isinstance(reply, dict) and "error" in reply:
        raise HostUnavailable(f"the planner host refused: {reply['error']}")
    pid = reply.get("pid") if isinstance(reply, dict) else None
    if not isinstance(pid, int) or len(fds) != 1:
        raise HostUnavailable(f"the planner host said {reply_line[:80]!r}, not a worker")
    return pid


def _read_line(conn: socket.socket) -> bytes:
    buf = b""
    while not buf.endswith(b"\n") and len(buf) < MAX_MESSAGE_BYTES:
        chunk = conn.recv(MAX_MESSAGE_BYTES - len(buf))
        if not chunk:
            break
        buf += chunk
    return buf


# ---------------------------------------------------------------- the host's side


@dataclass
class _Child:
    pid: int
    pidfd: int
    conn: socket.socket  # the request's: the exit status goes back on it


def preload() -> None:
    """Import what a worker runs, once, and keep the collector off it. One BLAS thread: the
    planner runs with one, and a forked child would not have the threads of a pool anyway."""
    for var in BLAS_THREADS:
        os.environ.setdefault(var, "1")
    code_version()  # the code as it is loaded now
    import daemon.plan_worker  # noqa: F401
    from planner.plan import load_solvers

    load_solvers()
    gc.collect()
    gc.freeze()


def serve(path: Path, *, max_workers: int = MAX_WORKERS, ready: Callable[[], None]) -> None:
    """Listen on `path` and fork a worker for each request, until SIGINT or SIGTERM."""
    _replace_stale(path)  # a live host is refused at once, not after seconds of imports
    preload()
    wake_r, wake_w = os.pipe()
    for fd in (wake_r, wake_w):
        os.set_blocking(fd, False)
    stop = threading.Event()  # set by a signal handler; never waited on by a thread
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    signal.set_wakeup_fd(wake_w)
    listener = _listen(path)
    children: dict[int, _Child] = {}
    sel = selectors.DefaultSelector()
    sel.register(listener, selectors.EVENT_READ)
    sel.register(wake_r, selectors.EVENT_READ)
    try:
        ready()
        while not stop.is_set():
            for key, _ in sel.select():
                if key.fileobj is listener:
                    child = _answer(listener, children, max_workers)
                    if child is not None:
                        children[child.pidfd] = child
                        sel.register(child.pidfd, selectors.EVENT_READ)
                elif key.fileobj == wake_r:
                    with contextlib.suppress(OSError):
                        os.read(wake_r, 512)
                else:
                    ended = children.pop(int(key.fd))
                    sel.unregister(ended.pidfd)
                    _reap(ended)
    finally:
        signal.set_wakeup_fd(-1)
        sel.close()
        listener.close()
        with contextlib.suppress(OSError):
            path.unlink()
        for child in children.values():  # they serve on; init reaps them
            os.close(child.pidfd)
            child.conn.close()
        os.close(wake_r)
        os.close(wake_w)


def _replace_stale(path: Path) -> None:
    """A socket nobody listens on (a killed host's) is removed; OSError if one listens."""
    if path.exists():
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(os.fspath(path))
        except OSError:
            path.unlink()
        else:
            raise OSError(f"a planner host already listens at {path}")
        finally:
            probe.close()


def _listen(path: Path) -> socket.socket:
    """The socket, 0600 (what was stale at the start may have been replaced since)."""
    _replace_stale(path)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o177)
    try:
        listener.bind(os.fspath(path))
    except OSError:
        listener.close()
        raise
    finally:
        os.umask(old)
    listener.listen(16)
    listener.setblocking(False)
    return listener


def _answer(
    listener: socket.socket, children: dict[int, _Child], max_workers: int
) -> _Child | None:
    """One request: refused with an error line, or a worker forked and its pid sent back."""
    try:
        conn, _ = listener.accept()
    except BlockingIOError:
        return None
    fds: list[int] = []
    try:
        conn.settimeout(REQUEST_TIMEOUT_S)
        msg, fds, _, _ = socket.recv_fds(conn, MAX_MESSAGE_BYTES, 1)
        nice = _judge(conn, msg, fds, len(children), max_workers)
        if isinstance(nice, str):
            conn.sendall(json.dumps({"error": nice}).encode() + b"\n")
            conn.close()
            return None
        pid = os.fork()
        if pid == 0:
            _be_worker(fds[0], nice)
        try:
            pidfd = os.pidfd_open(pid)  # before any reaping: it names this process only
        except OSError:  # out of descriptors: no worker that nobody could watch
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            raise
        child = _Child(pid, pidfd, conn)
        with contextlib.suppress(OSError):  # the daemon gave up: the worker sees its pipe close
            socket.send_fds(conn, [json.dumps({"pid": pid}).encode() + b"\n"], [pidfd])
        return child
    except OSError:
        conn.close()
        return None
    finally:
        for fd in fds:
            os.close(fd)


def _judge(
    conn: socket.socket, msg: bytes, fds: list[int], workers: int, max_workers: int
) -> int | str:
    """The niceness this request's worker starts at, or why it gets none."""
    uid = struct.unpack("3i", conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, 12))[1]
    if uid != os.getuid():
        return f"uid {uid} is not this host's user"
    try:
        request: Any = json.loads(msg)
    except ValueError:
        return "a request is one JSON object with its pipe's descriptor"
    nice = request.get("nice") if isinstance(request, dict) else None
    if not isinstance(nice, int) or isinstance(nice, bool) or not -20 <= nice <= 19:
        return "a request names its niceness, an integer in [-20, 19]"
    if len(fds) != 1:
        return f"a request passes one descriptor (its pipe), not {len(fds)}"
    if request.get("code") != code_version():
        return (
            f"this host runs other planner code ({code_version()}) than the daemon's "
            f"({request.get('code')}): restart the planner host after an upgrade"
        )
    if workers >= max_workers:
        return f"{workers} workers already run (at most {max_workers})"
    if threading.active_count() != 1 or len(os.listdir("/proc/self/task")) != 1:
        return "the host has more than one thread: forking it would not be safe"
    return nice


def _be_worker(job_fd: int, nice: int) -> None:
    """In the forked child: only the job's pipe kept, default signals, the worker's loop."""
    code = 1
    try:
        signal.set_wakeup_fd(-1)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        os.closerange(3, job_fd)
        os.closerange(job_fd + 1, os.sysconf("SC_OPEN_MAX"))
        with contextlib.suppress(OSError):  # below the host's own needs CAP_SYS_NICE
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        with contextlib.suppress(OSError):
            Path("/proc/self/comm").write_text(WORKER_NAME)
        from multiprocessing.connection import Connection

        from daemon.plan_worker import worker_main

        worker_main(Connection(job_fd))
        code = 0
    finally:
        os._exit(code)


def _reap(child: _Child) -> None:
    _, status = os.waitpid(child.pid, 0)  # its pidfd is readable: it has ended, no wait
    code = os.waitstatus_to_exitcode(status)  # a signal is negative, as multiprocessing's
    with contextlib.suppress(OSError):
        child.conn.sendall(json.dumps({"exit": code}).encode() + b"\n")
    child.conn.close()
    os.close(child.pidfd)

"""The planner host: daemons' planner workers forked from one pre-loaded parent. A worker it
forks plans, dies, overruns and is killed exactly as one the daemon spawns (the same planner
code watches it, through a pidfd); a daemon that cannot reach the host spawns its own; the
host refuses what is not a request, one host to a socket, and stopping it leaves the arms'
workers serving."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import os
import random
import signal
import socket
import subprocess
import threading
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest

from cli.launch import labvolt_argv, stop_process
from daemon.planner_host import WORKER_NAME, code_version, fork_worker
from daemon.planning import Planner
from daemon.supervisor import Refused
from planner.results import Plan
from tests.test_planning import (
    FAST,
    KillAsItStarts,
    answer,
    job,
    kill,
    new_worker,
    shell_of_spheres,
)

pytestmark = pytest.mark.process


@dataclasses.dataclass
class Host:
    proc: subprocess.Popen[bytes]
    socket: Path

    def children(self) -> set[int]:
        out: set[int] = set()
        with contextlib.suppress(OSError):
            for task in Path(f"/proc/{self.proc.pid}/task").iterdir():
                out |= {int(c) for c in (task / "children").read_text().split()}
        return out


def start_host(sock: Path, *extra: str) -> Host:
    proc = subprocess.Popen(
        labvolt_argv("planner-host", "--socket", str(sock), *extra),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    assert proc.stdout is not None
    line = proc.stdout.readline().decode()
    assert "forking workers at" in line, line + proc.stdout.read().decode()
    return Host(proc, sock)


@pytest.fixture
def host(tmp_path: Path) -> Iterator[Host]:
    h = start_host(tmp_path / "planner.sock")
    try:
        yield h
    finally:
        stop_process(h.proc)


@pytest.fixture
async def planner(host: Host) -> AsyncIterator[Planner]:
    p = Planner(queue_size=2, kill_grace_s=0.3, nice=0, restart=FAST, host_socket=host.socket)
    await p.start()
    try:
        yield p
    finally:
        await p.close()


def parent_of(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


async def test_the_worker_is_forked_by_the_host_and_dies_and_overruns_as_a_spawned_one(
    host: Host, planner: Planner
) -> None:
    first = planner.worker_pid
    assert first is not None and parent_of(first) == host.proc.pid
    assert Path(f"/proc/{first}/comm").read_text().strip() == WORKER_NAME
    assert isinstance(await answer(planner, job(), 30), Plan)
    slow = asyncio.ensure_future(answer(planner, job(budget=5.0, preset="paper"), 30))
    await asyncio.sleep(0.5)  # the worker is planning it
    kill(first)
    out = await slow
    assert isinstance(out, Refused) and out.code == "fault", out
    assert "died during this plan (killed by SIGKILL)" in out.message  # the host's word
    second = await new_worker(planner, first)
    assert parent_of(second) == host.proc.pid and host.children() == {second}  # first reaped
    out = await answer(planner, job(shell_of_spheres(), 0.3), 30)  # overruns: killed
    assert isinstance(out, Refused) and "the planner was stopped" in out.message, out
    third = await new_worker(planner, second)
    assert planner.kills == 1 and planner.failures == 1
    assert isinstance(await answer(planner, job(), 30), Plan)
    deadline = time.monotonic() + 5
    while host.children() != {third}:
        assert time.monotonic() < deadline, host.children()
        await asyncio.sleep(0.02)
    await planner.close()
    deadline = time.monotonic() + 5
    while host.children():  # its pipe closed: the worker ends, the host reaps it
        assert time.monotonic() < deadline, host.children()
        await asyncio.sleep(0.02)


async def test_killed_again_and_again_every_request_is_answered_in_time(host: Host) -> None:
    """As the spawned worker's test of the same name: for 4 s the hosted worker is killed
    every 0.1-0.5 s and one in three as it starts, while two clients ask; every request is
    answered before its deadline, every kill is heard once, nothing is left of the workers."""
    rng = random.Random(11)
    hook = KillAsItStarts()
    p = Planner(queue_size=2, kill_grace_s=0.3, nice=0, spawned=hook, host_socket=host.socket,
                restart=dataclasses.replace(FAST, max_restarts=1000))  # fmt: skip
    await p.start()
    killed: set[int] = set()
    end = time.monotonic() + 4.0

    async def client(urgent: bool) -> None:
        while time.monotonic() < end:
            out = await answer(p, job(), 2.0, urgent=urgent)  # asserts: in time
            assert isinstance(out, Plan) or out.code in ("fault", "busy"), out
            await asyncio.sleep(rng.uniform(0.0, 0.1))

    async def killer() -> None:
        while time.monotonic() < end:
            await asyncio.sleep(rng.uniform(0.1, 0.5))
            pid = p.worker_pid
            if pid is not None:
                hook.n = int(rng.random() < 1 / 3)
                kill(pid)
                killed.add(pid)

    try:
        await asyncio.gather(client(True), client(False), killer())
        # the hook disarmed: the killer's last turn may have armed it for the next start, and
        # a forked worker can say it is ready before that kill lands (it is then heard dead,
        # and a plan sent to it meanwhile is answered `fault`, as any worker's death)
        hook.n = 0
        heard_by = time.monotonic() + 5.0
        while p.failures < len(killed | set(hook.killed)) and time.monotonic() < heard_by:
            await asyncio.sleep(0.05)
        assert killed and p.failures == len(killed | set(hook.killed))
        assert isinstance(await answer(p, job(), 30), Plan)
    finally:
        await p.close()
    deadline = time.monotonic() + 5
    while host.children():
        assert time.monotonic() < deadline, host.children()
        await asyncio.sleep(0.02)


async def test_without_the_host_the_daemon_spawns_its_own_and_uses_the_host_once_up(
    tmp_path: Path,
) -> None:
    sock = tmp_path / "planner.sock"
    p = Planner(queue_size=2, kill_grace_s=0.3, nice=0, restart=FAST, host_socket=sock)
    await p.start()
    h: Host | None = None
    try:
        own = p.worker_pid
        assert own is not None and parent_of(own) == os.getpid()
        assert isinstance(await answer(p, job(), 30), Plan)
        h = start_host(sock)
        kill(own)
        hosted = await new_worker(p, own)
        assert parent_of(hosted) == h.proc.pid
        assert isinstance(await answer(p, job(), 30), Plan)
        # the host stopped: its worker serves on; once that ends (its status went with the
        # host) the daemon spawns its own again
        h.proc.send_signal(signal.SIGTERM)
        assert h.proc.wait(10) == 0 and not sock.exists()
        assert isinstance(await answer(p, job(), 30), Plan)
        slow = asyncio.ensure_future(answer(p, job(budget=5.0, preset="paper"), 30))
        await asyncio.sleep(0.5)
        kill(hosted)
        out = await slow
        assert isinstance(out, Refused) and "lost with the planner host" in out.message, out
        again = await new_worker(p, hosted)
        assert parent_of(again) == os.getpid()
        assert isinstance(await answer(p, job(), 30), Plan)
    finally:
        await p.close()
        if h is not None:
            stop_process(h.proc)


def ask(sock: Path, payload: bytes, fds: list[int]) -> dict[str, object]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5)
        s.connect(str(sock))
        socket.send_fds(s, [payload], fds)
        msg, got, _, _ = socket.recv_fds(s, 256, 1)
        for fd in got:
            os.close(fd)
        reply = json.loads(msg)
        assert isinstance(reply, dict)
        return reply


def test_the_host_refuses_what_is_not_a_request_and_serves_on(tmp_path: Path) -> None:
    h = start_host(tmp_path / "planner.sock", "--max-workers", "1")
    r, w = os.pipe()
    try:
        good = json.dumps({"nice": 0, "code": code_version()}).encode() + b"\n"
        cases = [
            (b"not json\n", [r], "one JSON object"),
            (b'{"nice": "low"}\n', [r], "niceness"),
            (b'{"nice": 40}\n', [r], "niceness"),
            (good, [], "one descriptor"),
            (b'{"nice": 0, "code": "0123456789abcdef"}\n', [r], "other planner code"),
            (b'{"nice": 0}\n', [r], "restart the planner host after an upgrade"),
        ]
        for payload, fds, words in cases:
            reply = ask(h.socket, payload, fds)
            assert words in str(reply.get("error")), (payload, reply)
        assert h.children() == set()
        a, b = socket.socketpair()
        reply = ask(h.socket, good, [b.fileno()])
        assert isinstance(reply.get("pid"), int) and h.children() == {reply["pid"]}
        b.close()
        full = ask(h.socket, good, [r])  # --max-workers 1
        assert "at most 1" in str(full.get("error")), full
        a.close()  # its daemon gone: the worker ends and is reaped
        deadline = time.monotonic() + 5
        while h.children():
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert oct(h.socket.stat().st_mode & 0o777) == "0o600"
        second = subprocess.run(
            labvolt_argv("planner-host", "--socket", str(h.socket)),
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert second.returncode == 2 and "already listens" in second.stderr, second
    finally:
        os.close(r)
        os.close(w)
        stop_process(h.proc)
    stale = tmp_path / "stale.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.bind(str(stale))  # a socket file nobody listens on, as a killed host leaves
    stop_process(start_host(stale).proc)


def test_a_worker_that_ended_at_once_its_exit_read_with_its_pid(tmp_path: Path) -> None:
    """The host's reply and the worker's exit status can arrive in one read (a worker that
    died as it started): the pid is taken, and the exit status kept for the daemon's wait.
    A host that stands in for the real one, on a real socket, says both lines at once."""
    sock = tmp_path / "planner.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(sock))
    server.listen(1)
    r, w = os.pipe()
    os.close(w)  # its "process" has ended: a pidfd would poll readable, and so does this

    def host() -> None:
        conn, _ = server.accept()
        _, fds, _, _ = socket.recv_fds(conn, 256, 1)
        for fd in fds:
            os.close(fd)
        socket.send_fds(conn, [b'{"pid": 4242}\n{"exit": -9}\n'], [r])
        conn.close()

    t = threading.Thread(target=host)
    t.start()
    a, b = socket.socketpair()
    try:
        worker = fork_worker(sock, b.fileno(), 0)
        t.join(5)
        assert worker.pid == 4242
        assert worker.join(1.0) and worker.exit_words() == "killed by SIGKILL"
        worker.close()
    finally:
        for s in (a, b, server):
            s.close()
        os.close(r)

"""`labvolt demo` in a real terminal, as an operator runs it: tmux at 120x40, keys sent with
send-keys, the screen read with capture-pane. h homes, enter runs the paper's case 2, q quits
while the arm moves through the spheres (the Pilot tests watch a run to its end); then
nothing it started is left (no process, no pty link, no temporary folder). Each demo
gets a state directory of its own (XDG_STATE_HOME): a daemon for arm1 that another test run
on this machine holds must not stop ours (the daemon's one-per-robot lock lives there).

A classroom (`--arms 3 --acl`, ended by q; `--arms 2` open, ended by closing the terminal) is
started the same way, until a Zenoh client of its router (the instructor, with --acl) sees
every arm ready; then nothing below the demo's process is left, nor its folder. (Every arm
is a daemon and its planner worker, with one fake robot process for them all, starting on
two shared cores: the classroom of four is shown in docs/tui.md and measured in
bench/tui_lab.py.)

`LABVOLT_DEMO_CAPTURE=FILE` also writes the final screen there (the README's screenshot)."""

from __future__ import annotations

import fcntl
import glob
import os
import shlex
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from cli.launch import labvolt_argv
from daemon.wire.client import Client
from tests.conftest import REPO, free_port

TMUX = shutil.which("tmux")
pytestmark = [
    pytest.mark.process,
    pytest.mark.skipif(TMUX is None, reason="needs tmux (a real terminal)"),
]


class Tmux:
    """One tmux server of our own (its own socket), killed at the end whatever happens."""

    def __init__(self, socket: Path) -> None:
        self.base = [str(TMUX), "-S", str(socket)]  # not -L: its socket would stay in /tmp
        self.state = Path("/nonexistent")  # XDG_STATE_HOME of what runs in it

    def run(self, *args: str, check: bool = True) -> str:
        out = subprocess.run([*self.base, *args], capture_output=True, text=True, timeout=20)
        if check and out.returncode != 0:
            raise AssertionError(f"tmux {args}: {out.stderr}")
        return out.stdout

    def screen(self) -> str:
        return self.run("capture-pane", "-p", "-t", "demo", check=False)

    def alive(self) -> bool:
        done = subprocess.run([*self.base, "has-session", "-t", "demo"], capture_output=True)
        return done.returncode == 0

    def wait(self, part: str, timeout: float) -> str:
        end = time.monotonic() + timeout
        while True:
            s = self.screen()
            if part in s:
                return s
            if time.monotonic() > end:
                raise AssertionError(f"never saw {part!r} on the screen:\n{s}")
            time.sleep(0.2)


@pytest.fixture
def tmux(tmp_path: Path) -> Iterator[Tmux]:
    short = Path(tempfile.mkdtemp(prefix="lv-tmux-"))  # a socket's path is short (108 bytes)
    t = Tmux(short / "sock")
    t.state = tmp_path / "state"
    try:
        yield t
    finally:
        t.run("kill-server", check=False)
        shutil.rmtree(short, ignore_errors=True)


def _ours(marker: str) -> list[int]:
    """Processes whose command line holds `marker` (the demo's own endpoint)."""
    pids = []
    for cmdline in glob.glob("/proc/[0-9]*/cmdline"):
        try:
            if marker in Path(cmdline).read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                pids.append(int(cmdline.split("/")[2]))
        except OSError:
            continue
    return [p for p in pids if p != os.getpid()]


def _args(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


def _tree(pids: list[int]) -> list[int]:
    """The daemon processes (the demo itself excluded) and their children."""
    daemons = [p for p in pids if "daemon" in _args(p) and "demo" not in _args(p)]
    out = list(daemons)
    for p in daemons:
        kids = Path(f"/proc/{p}/task/{p}/children")
        out += [int(c) for c in kids.read_text().split()] if kids.exists() else []
    return out


def demo_command(tmux: Tmux, endpoint: str, *more: str) -> str:
    # COLUMNS/LINES (pytest's own) would win over the terminal's real size
    env = f"env -u COLUMNS -u LINES XDG_STATE_HOME={tmux.state}"
    return f"cd {REPO} && {env} {shlex.join(labvolt_argv('demo', '--endpoint', endpoint, *more))}"


def start_demo(tmux: Tmux) -> tuple[str, list[int], set[Path]]:
    """The demo in a 120x40 tmux window, up and following its daemon: its endpoint, the
    daemon and fake robot processes, and their folders (journal and logs; pty link)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = demo_command(tmux, endpoint).replace(" && ", " && exec ")
    tmux.run("new-session", "-d", "-x", "120", "-y", "40", "-s", "demo", cmd)
    tmux.wait("UNHOMED", 60)
    assert tmux.run("display", "-p", "-t", "demo", "#{window_width}x#{window_height}") == "120x40\n"
    started = _tree(_ours(endpoint))
    folders = {Path(a).parent for p in started for a in _args(p) if a.startswith("/tmp/labvolt-")}
    assert len(started) == 2 and len(folders) == 2, (started, folders)
    return endpoint, started, folders


def nothing_left(endpoint: str, started: list[int], folders: set[Path]) -> None:
    deadline = time.monotonic() + 30
    while _ours(endpoint) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _ours(endpoint) == [], "a process the demo started is still running"
    assert [p for p in started if Path(f"/proc/{p}").exists()] == [], "the fake robot is left"
    assert [f for f in folders if f.exists()] == [], "a pty link or temporary folder is left"


def test_labvolt_demo_in_a_real_terminal(tmux: Tmux) -> None:
    endpoint, started, folders = start_demo(tmux)
    screen = tmux.wait("scene paper_case2", 5)
    assert "h Home" in screen and "⏎ Run" in screen and "space/e E-STOP" in screen
    tmux.run("send-keys", "-t", "demo", "h")
    tmux.wait("homed", 60)
    tmux.wait(" IDLE ", 30)
    tmux.run("send-keys", "-t", "demo", "Enter")
    tmux.wait("leg 1/2", 60)
    screen = tmux.wait("leg 2/2", 60)  # through the spheres now: its plan is Table 3's
    screen = tmux.wait("Table 3 unopt. 53.259", 10)
    capture = os.environ.get("LABVOLT_DEMO_CAPTURE")
    if capture:  # the README's screenshot: the run to its end
        screen = tmux.wait("paper_case2: done", 120)
        Path(capture).write_text(tmux.screen(), encoding="utf-8")
    assert "refused" not in screen, screen
    tmux.run("send-keys", "-t", "demo", "q")  # mid-motion (unless capturing): all stops
    end = time.monotonic() + 40
    while tmux.alive():
        assert time.monotonic() < end, "the demo did not end after q:\n" + tmux.screen()
        time.sleep(0.2)
    nothing_left(endpoint, started, folders)


def test_a_closed_terminal_stops_the_demo_too(tmux: Tmux) -> None:
    """The window closed under it (tmux killed: SIGHUP, the pty gone): the same clean end."""
    endpoint, started, folders = start_demo(tmux)
    tmux.run("kill-server")
    nothing_left(endpoint, started, folders)


def test_a_daemon_that_will_not_start_ends_the_demo_with_its_reason(
    tmux: Tmux, tmp_path: Path
) -> None:
    """Another daemon for arm1 on this machine holds the robot's lock: the demo's daemon
    refuses to start, and the demo says why and ends (not a TUI waiting for ever)."""
    lock = tmux.state / "labvolt" / "arm1" / "daemon.lock"
    lock.parent.mkdir(parents=True)
    out = tmp_path / "out"
    with lock.open("ab") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        cmd = f"{demo_command(tmux, endpoint)} 2> {out}; echo $? >> {out}.rc"
        tmux.run("new-session", "-d", "-x", "120", "-y", "40", "-s", "demo", cmd)
        end = time.monotonic() + 40
        while not (tmp_path / "out.rc").exists():
            assert time.monotonic() < end, "the demo still runs:\n" + tmux.screen()
            time.sleep(0.2)
    assert (tmp_path / "out.rc").read_text().strip() == "1"
    said = out.read_text()
    assert "the daemon exited early" in said and "is already running" in said, said
    folder = [w for w in said.split() if w.startswith("/tmp/labvolt-demo-")]
    assert folder, said  # kept for the operator to read; this test's to remove
    shutil.rmtree(folder[0], ignore_errors=True)
    nothing_left(endpoint, [], set())


def _descendants(pid: int) -> list[int]:
    """Every process below `pid` now (children of children too, whatever their session)."""
    parent: dict[int, int] = {}
    for stat in glob.glob("/proc/[0-9]*/stat"):
        try:
            fields = Path(stat).read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parent[int(stat.split("/")[2])] = int(fields[1])
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def _running(pid: int) -> bool:
    """There, and not a zombie waiting for its new parent to reap it."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def start_classroom(tmux: Tmux, arms: int, *more: str) -> tuple[list[int], set[Path]]:
    """`labvolt demo --arms N [more]` in a 120x40 tmux window, up until a Zenoh client of
    its router (the instructor, with --acl) sees every arm ready: everything the demo
    started (N daemons on the ptys of one fake robot process), and its folder."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = demo_command(tmux, endpoint, "--arms", str(arms), *more).replace(" && ", " && exec ")
    t0 = time.monotonic()
    tmux.run("new-session", "-d", "-x", "120", "-y", "40", "-s", "demo", cmd)
    demo = int(tmux.run("display", "-p", "-t", "demo", "#{pane_pid}"))
    tmux.wait("UNHOMED", 90)
    kids = _descendants(demo)
    router = next(p for p in kids if "router" in _args(p))
    folder = Path(_args(router)[_args(router).index("--config") + 1]).parent
    login = folder / "logins" / "instructor.json5" if "--acl" in more else folder / "client.json5"
    robots = [f"arm{k}" for k in range(1, arms + 1)]
    with Client("arm1", config_file=login) as c:
        for robot in robots:
            assert c.for_robot(robot).wait_ready(120), f"{robot} never came up"
    print(f"labvolt demo --arms {arms} {' '.join(more)}: every arm ready in "
          f"{time.monotonic() - t0:.1f} s")  # fmt: skip
    started = _descendants(demo)
    emulators = [p for p in started if "fake-robot" in _args(p)]
    daemons = [p for p in started if "daemon" in _args(p)]
    assert len(daemons) == arms and len(emulators) == 1, started  # one for every arm
    assert "--port" in _args(daemons[0]) and "--fake" not in _args(daemons[0])
    return started, {folder}


def classroom_left(started: list[int], folders: set[Path]) -> None:
    deadline = time.monotonic() + 30
    while any(_running(p) for p in started) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [" ".join(_args(p)) for p in started if _running(p)]
    assert left == [], f"left running: {left}"
    assert [f for f in folders if f.exists()] == [], "a pty link or temporary folder is left"


def test_a_classroom_with_access_control_ends_at_q(tmux: Tmux) -> None:
    started, folders = start_classroom(tmux, 3, "--acl")
    tmux.run("send-keys", "-t", "demo", "q")
    end = time.monotonic() + 40
    while tmux.alive():
        assert time.monotonic() < end, "the demo did not end after q:\n" + tmux.screen()
        time.sleep(0.2)
    classroom_left(started, folders)


def test_a_closed_terminal_stops_the_classroom_too(tmux: Tmux) -> None:
    started, folders = start_classroom(tmux, 2)
    tmux.run("kill-server")
    classroom_left(started, folders)

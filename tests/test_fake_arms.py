"""`labvolt fake-robot --arms N`: N emulated arms in one process, over real ptys with pyserial.

Each arm is what a `labvolt fake-robot` of its own would be (its pty, controller, record and
control socket); the one process says it is ready once every pty is up, and SIGTERM, a bad
path or one arm's failing server ends all of them with nothing left behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from cli.launch import fake_robot_argv, stop_process
from fake_robot.control import fake_control
from tests.conftest import REPO, STARTUP_S
from tests.test_fake_server import ask

pytestmark = pytest.mark.process  # starts processes and ptys

ROBOTS = ("arm1", "arm2", "arm3")
SETTINGS = {"hardhome_duration_s": 0.2}
# each arm's own pose: a record holding another arm's counts is another arm's traffic
POSES = {
    "arm1": "1000 100 -100 200 -300 400",
    "arm2": "2000 200 -200 400 -600 800",
    "arm3": "3000 300 -300 600 -900 1200",
}


class Emulator:
    """`labvolt fake-robot --arms N` (or any argv) with its stderr read as it comes."""

    def __init__(self, argv: list[str]) -> None:
        self.proc = subprocess.Popen(
            argv, stderr=subprocess.PIPE, text=True, cwd=REPO,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )  # fmt: skip
        self.lines: list[str] = []
        self.ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))
            if "ready" in line:
                self.ready.set()
        self.ready.set()  # ended: whoever waits for it is told by the exit status

    def wait_ready(self) -> str:
        assert self.ready.wait(STARTUP_S), "no ready line"
        assert self.proc.poll() is None, self.lines
        return next(x for x in self.lines if "ready" in x)

    def wait(self, timeout: float = 10) -> int:
        code = self.proc.wait(timeout)
        self._reader.join(5)
        return code


@contextlib.contextmanager
def emulator(argv: list[str]) -> Iterator[Emulator]:
    e = Emulator(argv)
    try:
        yield e
    finally:
        stop_process(e.proc)


def arm_dirs(tmp: Path) -> dict[str, Path]:
    out = {r: tmp / r for r in ROBOTS}
    for d in out.values():
        d.mkdir()
    return out


def lab_argv(tmp: Path, **more: object) -> list[str]:
    return fake_robot_argv(
        tmp / "{arm}" / "lv5250",
        baud=9600,
        record=tmp / "{arm}" / "record.jsonl",
        control=tmp / "{arm}" / "control.sock",
        settings=SETTINGS,
        arms=len(ROBOTS),
        **more,  # type: ignore[arg-type]
    )


def gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def session(link: Path, pose: str, out: dict[str, list[bytes]], key: str) -> None:
    """The protocol at one arm: remote, home, a move to its own pose, where it is."""
    with serial.Serial(str(link), 9600, timeout=5) as port:
        got = ask(port, b"REMOTE\r")
        got += ask(port, b"HARDHOME\r", until=b">END")
        got += ask(port, f"RUN 99 0 {pose} 0 1\r".encode())
        got += ask(port, b"GET POS\r")
    out[key] = got


def test_three_arms_in_one_process_each_its_own(tmp_path: Path) -> None:
    dirs = arm_dirs(tmp_path)
    with emulator(lab_argv(tmp_path)) as emu:
        line = emu.wait_ready()
        assert line == f"fake-robot: arm1..arm3 at {tmp_path}/{{arm}}/lv5250 ready at 9600 baud"
        assert all((d / "lv5250").is_symlink() and (d / "control.sock").exists()
                   for d in dirs.values())  # fmt: skip
        replies: dict[str, list[bytes]] = {}
        clients = [
            threading.Thread(target=session, args=(d / "lv5250", POSES[r], replies, r))
            for r, d in dirs.items()
        ]
        for c in clients:  # all three at once
            c.start()
        for c in clients:
            c.join(30)
        for r in ROBOTS:
            assert replies[r][0] == b">OK" and replies[r][-2] == b">END", replies[r]
            assert replies[r][-1] == f"P {POSES[r]} 0 0".encode(), (r, replies[r])
            state = fake_control(dirs[r] / "control.sock", {"state": True})["state"]
            assert state["counts"] == [int(x) for x in POSES[r].split()], r
            assert state["lines_rx"] == 4, (r, state)
        emu.proc.send_signal(signal.SIGTERM)
        assert emu.wait() == 0, emu.lines
    assert gone(emu.proc.pid)
    for r, d in dirs.items():
        assert not (d / "lv5250").exists() and not (d / "lv5250").is_symlink(), r
        assert not (d / "control.sock").exists(), r
        lines = [json.loads(x) for x in (d / "record.jsonl").read_text().splitlines()]
        rx = [x["rx"] for x in lines if "rx" in x]
        assert rx == ["REMOTE", "HARDHOME", f"RUN 99 0 {POSES[r]} 0 1", "GET POS"], (r, rx)
        tx = [x["tx"] for x in lines if "tx" in x]
        assert tx[-1] == f"P {POSES[r]} 0 0", (r, tx)
        ends = [x["counts"] for x in lines if "counts" in x]
        assert ends[-1] == [int(x) for x in POSES[r].split()], r  # its own motion only
        assert all(
            other not in x.get("rx", "") for x in lines for o, other in POSES.items() if o != r
        )


@pytest.mark.parametrize("option", ["--link", "--record", "--control"])
def test_a_per_arm_path_without_arm_is_refused_naming_it(tmp_path: Path, option: str) -> None:
    dirs = arm_dirs(tmp_path)
    argv = lab_argv(tmp_path)
    shared = {"--link": "lv5250", "--record": "record.jsonl", "--control": "control.sock"}
    argv[argv.index(option) + 1] = str(tmp_path / shared[option])
    done = subprocess.run(argv, capture_output=True, text=True, timeout=30, cwd=REPO)
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith(f"labvolt fake-robot: {option} ") and "{arm}" in done.stderr
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
    assert sorted(tmp_path.iterdir()) == sorted(dirs.values())  # nothing made
    assert all(not any(d.iterdir()) for d in dirs.values())


@pytest.mark.parametrize(
    ("change", "said"),
    [("arm3-folder-a-file", "--link="), ("arms-65", "--arms: a number of arms from 1 to 64"),
     ("arms-0", "--arms: a number of arms from 1 to 64")],
)  # fmt: skip
def test_bad_input_is_refused_before_any_pty(tmp_path: Path, change: str, said: str) -> None:
    """arm3's folder a file: arm1 and arm2 get no pty either; a count beyond the bound."""
    dirs = arm_dirs(tmp_path)
    argv = lab_argv(tmp_path)
    if change == "arm3-folder-a-file":
        dirs.pop("arm3").rmdir()
        (tmp_path / "arm3").write_text("not a folder")
    else:
        argv[argv.index("--arms") + 1] = change.split("-")[1]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=30, cwd=REPO)
    assert done.returncode == 2 and said in done.stderr, done.stderr
    if change == "arm3-folder-a-file":
        assert f"{tmp_path}/arm3" in done.stderr, done.stderr
    assert all(not any(d.iterdir()) for d in dirs.values())


def test_each_arm_s_missing_folder_is_made_and_removed_when_left_empty(tmp_path: Path) -> None:
    """`{arm}` as a folder: made at start (their parent too), removed at the end unless
    something is kept in it (a record); a folder that cannot be made is refused."""
    lab = tmp_path / "lab"
    argv = fake_robot_argv(
        lab / "{arm}" / "lv5250", control=lab / "{arm}" / "control.sock", arms=2, baud=0
    )
    with emulator(argv) as emu:
        emu.wait_ready()
        assert all((lab / r / "lv5250").is_symlink() for r in ("arm1", "arm2"))
        emu.proc.send_signal(signal.SIGTERM)
        assert emu.wait() == 0, emu.lines
    assert not lab.exists()
    kept = fake_robot_argv(lab / "{arm}" / "lv5250", record=lab / "{arm}" / "r.jsonl", arms=2)
    with emulator(kept) as emu:
        emu.wait_ready()
        emu.proc.send_signal(signal.SIGINT)
        assert emu.wait() == 0, emu.lines
    assert sorted(p.name for p in lab.rglob("*")) == ["arm1", "arm2", "r.jsonl", "r.jsonl"]
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    if os.access(locked, os.W_OK):
        return  # root writes anywhere: nothing to refuse
    refused = fake_robot_argv(locked / "{arm}" / "lv5250", arms=2)
    done = subprocess.run(refused, capture_output=True, text=True, timeout=30, cwd=REPO)
    assert done.returncode == 2 and "cannot make its directory" in done.stderr, done.stderr


# a real process whose arm2 fails at run time: its turn of the pacing loop raises once the
# test says so
FAILING_ARM2 = """
import sys
from pathlib import Path
from fake_robot import server
turn = server.FakeRobotServer._turn
def failing(self, *args):
    if self.link_path.parent.name == "arm2" and Path(sys.argv[1]).exists():
        raise OSError(5, "the pty failed (the test's)")
    turn(self, *args)
server.FakeRobotServer._turn = failing
from cli.main import main
sys.exit(main(sys.argv[2:]))
"""


def test_an_arm_whose_server_fails_ends_every_arm_with_exit_1(tmp_path: Path) -> None:
    dirs = arm_dirs(tmp_path)
    flag = tmp_path / "fail-now"
    argv = lab_argv(tmp_path)
    assert argv[1:3] == ["-m", "cli"]
    with emulator([sys.executable, "-c", FAILING_ARM2, str(flag), *argv[3:]]) as emu:
        emu.wait_ready()
        with serial.Serial(str(dirs["arm1"] / "lv5250"), 9600, timeout=5) as port:
            assert ask(port, b"REMOTE\r") == [b">OK"]
        flag.touch()
        assert emu.wait(30) == 1, emu.lines
    said = [x for x in emu.lines if x.startswith("labvolt fake-robot:")]
    assert said == ["labvolt fake-robot: arm2's server failed: OSError(5, \"the pty failed "
                    "(the test's)\")"], emu.lines  # fmt: skip
    for d in dirs.values():
        assert not (d / "lv5250").is_symlink() and not (d / "control.sock").exists(), d


@pytest.mark.wire_timing
def test_arms_sharing_one_pacing_thread_each_take_their_wire_time(tmp_path: Path) -> None:
    """Three arms of one SharedThreads, each sent a 50-byte line at once: each reply comes
    after that arm's own bytes' wire time (not sooner because another arm's wake came
    first), and none waits for the others' (three lines' time)."""
    from fake_robot.server import FakeRobotServer, SharedThreads
    from tests.test_fake_server import FAST

    shared = SharedThreads.start()
    links = [tmp_path / f"lv{k}" for k in range(3)]
    servers = [FakeRobotServer(x, baud=9600, settings=FAST, threads=shared) for x in links]
    line = b"RUN 50 0 0 0 0 0 0 0 0 1 " + b"X" * 24 + b"\r"  # 50 bytes, an unknown command
    took: dict[int, float] = {}

    def one(k: int, port: serial.Serial) -> None:
        t = time.monotonic()
        port.write(line)
        assert port.readline() == b">ERR\r\n"
        took[k] = time.monotonic() - t

    try:
        for s in servers:
            s.start()
        ports = [serial.Serial(str(x), 9600, timeout=2.0) for x in links]
        for p in ports:
            p.write(b"REMOTE\r")
            assert p.readline() == b">OK\r\n"
        clients = [threading.Thread(target=one, args=(k, p)) for k, p in enumerate(ports)]
        for c in clients:
            c.start()
        for c in clients:
            c.join(5)
        for p in ports:
            p.close()
    finally:
        for s in servers:
            s.stop()
        shared.stop()
    wire_s = (50 + 6) * 10 / 9600
    assert all(wire_s <= took[k] < 3 * wire_s for k in range(3)), took
    assert all(s.error is None for s in servers)
    assert not any(x.exists() for x in links)

"""The fake robot over a real pty with pyserial: pacing, faults, record, control, subprocess."""

from __future__ import annotations

import itertools
import json
import os
import select
import signal
import socket
import statistics
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import serial

from cli.launch import fake_robot_argv
from drivers.labvolt5250.assumptions import ControllerAssumptions
from fake_robot.controller import FakeRobotSettings
from fake_robot.server import FakeRobotServer

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

FAST = FakeRobotSettings(
    controller=ControllerAssumptions(max_joint_speed_deg_s=200.0, max_gripper_speed_mm_s=200.0),
    hardhome_duration_s=0.2,
)


@pytest.fixture
def link(tmp_path: Path) -> Path:
    return tmp_path / "lv5250"


@pytest.fixture
def server(link: Path) -> Iterator[FakeRobotServer]:
    with FakeRobotServer(link, baud=0, settings=FAST) as srv:
        yield srv
    assert srv.error is None
    assert not link.exists()


def open_port(link: Path, timeout: float = 1.0) -> serial.Serial:
    return serial.Serial(str(link), 9600, timeout=timeout)


def ask(port: serial.Serial, line: bytes, until: bytes | None = None) -> list[bytes]:
    """Send one line; collect reply lines up to one starting with `until` (or just one)."""
    port.write(line)
    got: list[bytes] = []
    while True:
        reply = port.readline()
        assert reply.endswith(b"\r\n"), f"no complete reply to {line!r}: {[*got, reply]!r}"
        got.append(reply[:-2])
        if until is None or reply.startswith(until):
            return got


@pytest.mark.parametrize("ending,case", [(b"\r", str.lower), (b"\r\n", str.upper)])
def test_whole_session_both_endings_and_cases(
    server: FakeRobotServer, link: Path, ending: bytes, case: Callable[[str], str]
) -> None:
    def cmd(text: str) -> bytes:
        return case(text).encode() + ending

    with open_port(link) as port:
        assert ask(port, cmd("get pos")) == [b">ERR"]  # before REMOTE
        assert ask(port, cmd("remote")) == [b">OK"]
        homing = ask(port, cmd("hardhome"), until=b">END")
        assert homing[-1] == b">END" and all(x.startswith(b">STEP") for x in homing[:-1])
        assert ask(port, cmd("get pos")) == [b"P 0 0 0 0 0 0 0 0"]
        assert ask(port, cmd("run 50 0 20000 500 -1000 2000 -3000 4000 0 1")) == [b">END"]
        assert ask(port, cmd("get pos")) == [b"P 20000 500 -1000 2000 -3000 4000 0 0"]
        assert ask(port, cmd("move 50 0 -1"), until=b">GRIP_CLOSED") == [b">OK", b">GRIP_CLOSED"]
        assert ask(port, cmd("move 20 5 1")) == [b">OK"]
        assert ask(port, cmd("stop")) == [b">OK"]
        status = ask(port, cmd("?"))[0].split()
        assert len(status) == 23 and status[0] == b"?"
        assert [int(x) for x in status[10:16]][:5] == [0, 500, -1000, 2000, -3000]
        assert int(status[15]) > 4000  # the base jogged on until STOP
        assert ask(port, cmd("launch missiles")) == [b">ERR"]


@pytest.mark.wire_timing
def test_line_takes_its_wire_time_at_9600(link: Path) -> None:
    with FakeRobotServer(link, baud=9600, settings=FAST) as srv, open_port(link, 2.0) as port:
        line = b"RUN 50 0 0 0 0 0 0 0 0 1 " + b"X" * 24 + b"\r"  # 50 bytes, an unknown command
        assert len(line) == 50
        port.write(b"REMOTE\r")
        assert port.readline() == b">OK\r\n"
        t = time.monotonic()
        port.write(line)
        assert port.readline() == b">ERR\r\n"
        elapsed = time.monotonic() - t
        assert elapsed >= (50 + 6) * 10 / 9600  # 50 bytes in, 6 bytes out, 10 bits a byte
        assert srv.error is None


def test_link_drop_and_back_at_same_symlink(server: FakeRobotServer, link: Path) -> None:
    port = open_port(link, 0.5)
    assert ask(port, b"REMOTE\r") == [b">OK"]
    server.inject("drop:0.5s")
    deadline = time.monotonic() + 2
    with pytest.raises(serial.SerialException):
        while time.monotonic() < deadline:
            port.write(b"GET POS\r")
            port.readline()
            time.sleep(0.02)
    port.close()
    while not link.exists() and time.monotonic() < deadline + 2:
        time.sleep(0.02)
    with open_port(link) as again:
        assert ask(again, b"GET POS\r") == [b"P 0 0 0 0 0 0 0 0"]  # still in REMOTE: same box
    assert server.state()["link_up"]


def test_unplugged_adapter_comes_back_as_another_device_at_the_same_path(
    server: FakeRobotServer, link: Path
) -> None:
    before = os.path.realpath(link)
    port = open_port(link, 0.5)
    assert ask(port, b"REMOTE\r") == [b">OK"]
    server.inject("unplug:0.4s")
    time.sleep(0.1)
    assert not link.exists()  # the device is gone, not only silent
    with pytest.raises(serial.SerialException):
        port.write(b"GET POS\r")
        port.readline()
    port.close()
    deadline = time.monotonic() + 3
    while not link.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert os.path.realpath(link) != before  # another /dev/pts/N behind the stable path
    with open_port(link) as again:
        assert ask(again, b"GET POS\r") == [b"P 0 0 0 0 0 0 0 0"]  # the same controller


def test_dropreply_with_text_drops_only_those_lines(server: FakeRobotServer, link: Path) -> None:
    with open_port(link, 2.0) as port:
        ask(port, b"REMOTE\r")
        server.inject("dropreply:1:>END")
        port.write(b"HARDHOME\r")
        got = [port.readline() for _ in range(7)]
        assert got[:6] == [b">STEP %d\r\n" % i for i in range(1, 7)] and got[6] == b""
        assert ask(port, b"GET POS\r") == [b"P 0 0 0 0 0 0 0 0"]  # the P lines still come


def test_garbage_silence_delay_and_dropped_reply(server: FakeRobotServer, link: Path) -> None:
    with open_port(link, 1.0) as port:
        assert ask(port, b"REMOTE\r") == [b">OK"]
        server.inject("garbage:12")
        noise = port.readline()
        assert len(noise) == 14 and noise.endswith(b"\r\n")
        assert all(b >= 0x80 for b in noise[:-2])

        server.inject("silence:0.4s")
        time.sleep(0.05)
        port.write(b"GET POS\r")
        assert port.readline() == b""  # nothing within a second... (timeout 1 s > silence)
        assert ask(port, b"GET POS\r") == [b"P 0 0 0 0 0 0 0 0"]  # answers again after

        server.inject("delay:0.3s:1s")
        time.sleep(0.05)
        t = time.monotonic()
        assert ask(port, b"GET POS\r") == [b"P 0 0 0 0 0 0 0 0"]
        assert time.monotonic() - t >= 0.3

        time.sleep(1.0)
        server.inject("dropreply:1")
        time.sleep(0.05)
        port.write(b"GET POS\r")
        port.write(b"REMOTE\r")
        assert port.readline() == b">OK\r\n"  # the P line never came


def test_estop_limit_and_stuck_axis(server: FakeRobotServer, link: Path) -> None:
    with open_port(link, 2.0) as port:
        ask(port, b"REMOTE\r")
        ask(port, b"HARDHOME\r", until=b">END")
        server.inject("stuck:base")
        port.write(b"RUN 99 0 0 0 0 0 -3000 20000 0 1\r")
        time.sleep(0.5)
        assert ask(port, b"GET POS\r") == [b"P 0 0 0 0 -3000 0 0 0"]  # the base never follows
        server.inject("estop")
        assert ask(port, b"") == [b">ESTOP"]
        assert ask(port, b"RUN 50 0 0 0 0 0 0 0 0 1\r") == [b">ESTOP"]
        assert ask(port, b"SET ESTOP 0\r") == [b">OK"]
        server.inject("limit:elbow")
        assert ask(port, b"") == [b">LIMIT"]
        status = ask(port, b"?\r")[0].split()
        assert int(status[8]) & (1 << 3)
        assert server.state()["stuck"] == [5]


@pytest.mark.wire_timing
def test_moving_it_wakes_only_when_something_is_due(link: Path) -> None:
    """No fixed tick while the arm moves: a RUN of about a second with nothing else on the
    line costs its reply's bytes, the arrival and the idle wakes, not hundreds of turns."""
    with FakeRobotServer(link, baud=9600, settings=FAST) as srv, open_port(link, 5.0) as port:
        port.write(b"REMOTE\r")
        assert port.readline() == b">OK\r\n"
        port.write(b"RUN 20 0 0 0 0 0 0 30000 0 1\r")
        wakes, t = srv.wakes, time.monotonic()
        assert port.readline() == b">END\r\n"
        elapsed, wakes = time.monotonic() - t, srv.wakes - wakes
        assert srv.error is None
    assert elapsed > 0.5
    assert wakes <= 30 * elapsed + 40, (wakes, elapsed)  # runs, idle wakes, the reply, the line


def _reply_reads(port: serial.Serial, line: bytes) -> tuple[list[tuple[float, int]], float]:
    """Send `line`; each read of its one-line reply as (seconds after the send, bytes)."""
    port.write(line)
    t0, reads, got = time.monotonic(), [], b""
    while not got.endswith(b"\n"):
        assert select.select([port.fileno()], [], [], 2.0)[0], f"no more of the reply: {got!r}"
        chunk = os.read(port.fileno(), 256)
        if chunk:
            reads.append((time.monotonic() - t0, len(chunk)))
            got += chunk
    return reads, t0


@pytest.mark.wire_timing
@pytest.mark.parametrize("packet_bytes", [62, 8, 1])
def test_a_reply_reaches_the_host_in_the_adapters_packets_none_before_its_wire_time(
    link: Path, packet_bytes: int
) -> None:
    """A reply is handed over as the adapter would: in packets of up to its size, each once
    its last byte has had its wire time, a line's end at once. 1 is a byte at a time."""
    settings = FAST.model_copy(update={"adapter_packet_bytes": packet_bytes})
    with FakeRobotServer(link, baud=9600, settings=settings) as srv, open_port(link) as port:
        port.write(b"REMOTE\r")
        assert port.readline() == b">OK\r\n"
        time.sleep(0.05)
        reply = b"P 0 0 0 0 0 0 0 0\r\n"  # the answer to GET POS at power-on
        wakes = srv.wakes
        reads, _ = _reply_reads(port, b"GET POS\r")
        wakes = srv.wakes - wakes
        assert srv.error is None
    byte_s = 10 / 9600
    sizes = [n for _, n in reads]
    assert sum(sizes) == len(reply)
    if packet_bytes >= len(reply):
        assert sizes == [len(reply)]  # the whole line in one packet (a lagging reader: still one)
    # nothing before the wire brought it: the request's 8 bytes in, then the reply's bytes out
    total = 0
    for t, n in reads:
        total += n
        assert t >= (8 + total) * byte_s - 0.5e-3, (reads, total)
    # the fake robot's own cost: a wake a packet, not a byte
    if packet_bytes == 62:
        assert wakes <= 6, wakes


def test_record_has_rx_tx_counts_and_collisions(link: Path, tmp_path: Path) -> None:
    from drivers.labvolt5250.model import ArmModel, JointPosition
    from planner.scene import Obstacles, Scene

    arm = ArmModel()
    pose = JointPosition(base=30, shoulder=90, elbow=0, wrist_pitch=-90)
    obstacle = Obstacles.of_diameters(arm.fk(pose), [4.0])
    scene = Scene(start_cm=arm.fk(pose), goal_cm=arm.fk(pose), obstacles=obstacle)
    record = tmp_path / "rec.jsonl"
    with (
        FakeRobotServer(link, baud=0, settings=FAST, scene=scene, record=record),
        open_port(link) as port,
    ):
        ask(port, b"remote\r")
        ask(port, b"HARDHOME\r", until=b">END")
        counts = " ".join(map(str, arm.to_counts(pose))).encode()
        assert ask(port, b"RUN 99 0 " + counts + b" 0 1\r") == [b">END"]
        time.sleep(0.1)
    lines = [json.loads(x) for x in record.read_text().splitlines()]
    first = next(x for x in lines if "counts" in x)
    assert first == {"t": first["t"], "counts": [0] * 6}
    assert any(x.get("rx") == "remote" for x in lines)
    assert any(x.get("tx") == ">END" for x in lines)
    samples = [x["t"] for x in lines if "counts" in x]
    # 50 Hz on a grid, never in a burst: a starved process skips samples rather than catching
    # up, so a gap may be longer, but not the typical one; and a sample taken late (seen: 10 ms,
    # the first, on a loaded machine) is followed by one on time, a gap that much shorter. A
    # burst, samples caught up in one wake, would be well under a millisecond apart
    gaps = [b - a for a, b in itertools.pairwise(samples)]
    assert len(samples) >= 5 and min(gaps) > 0.005, gaps
    assert 0.015 < statistics.median(gaps) < 0.03, gaps
    hits = [x["collision"] for x in lines if "collision" in x]
    assert hits and hits[-1]["obstacle"] == 0 and hits[-1]["link"] == "gripper"
    assert all(x["t"] >= 0 for x in lines)


def test_refuses_to_replace_a_real_file(tmp_path: Path) -> None:
    path = tmp_path / "not_a_link"
    path.write_text("keep me")
    with pytest.raises(FileExistsError):
        FakeRobotServer(path, baud=0).start()
    assert path.read_text() == "keep me"


def test_subprocess_with_control_channel(tmp_path: Path) -> None:
    link, control = tmp_path / "dev", tmp_path / "ctl.sock"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        fake_robot_argv(
            link, baud=0, control=control, faults="garbage@30s", settings={"hardhome_duration_s": 0}
        ),
        stderr=subprocess.PIPE,
        env=env,
    )
    try:
        deadline = time.monotonic() + 20
        while not (link.exists() and control.exists()):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        with open_port(link) as port, socket.socket(socket.AF_UNIX) as ctl:
            ctl.connect(str(control))
            ask(port, b"REMOTE\r")
            ctl.sendall(b'{"inject": "estop", "state": true}\n')
            answer = json.loads(ctl.makefile().readline())
            assert answer["ok"] and answer["state"]["estop"] is True
            assert ask(port, b"") == [b">ESTOP"]
            ctl.sendall(b'{"inject": "stuck:knee"}\n')
            answer = json.loads(ctl.makefile().readline())
            assert not answer["ok"] and "knee" in answer["error"]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert not link.exists() and not control.exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_subprocess_bad_input_is_one_line(tmp_path: Path) -> None:
    link = tmp_path / "d"
    for argv in (
        fake_robot_argv(link, faults="drop@soon"),
        fake_robot_argv(link, settings={"nope": 1}),
        fake_robot_argv(link, baud=-5),
    ):
        out = subprocess.run(
            argv,
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert out.returncode == 2, out.stderr
        assert "Traceback" not in out.stderr and out.stderr.count("\n") == 1

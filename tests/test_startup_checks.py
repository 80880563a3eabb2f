"""`labvolt daemon` refuses bad start-up input in one line, before it starts anything.

Each test runs the daemon as a process with one bad input and wants exit status 2, one line
on stderr naming the problem, no traceback, and nothing started: no fake robot process, no
journal, no robot lock. A refusal takes no Zenoh session and no fake robot, so
each run ends in about the time Python takes to start.
"""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
from pathlib import Path

import pytest
import serial

from cli.fake_child import FakeChild, FakeStartError
from cli.launch import labvolt_argv
from daemon.wire.schema import RequestError, SceneMessage, parse_request
from planner.workspace import WORKSPACE_CM
from tests.conftest import REPO, free_port

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

CASE1 = REPO / "scenes" / "paper_case1.toml"
START_GOAL = "[start]\nxyz_cm = [22.26, -32.88, 25.56]\n[goal]\nxyz_cm = [54.521, 20.685, 15.028]\n"
REFUSE_WITHIN_S = 30  # a refusal takes ~2 s; a daemon that starts instead is killed by then


def daemon(tmp_path: Path, *args: str, env: dict[str, str] | None = None) -> tuple[int, str]:
    """Run `labvolt daemon ARGS` (its journal and state in tmp_path; with --fake, the fake
    robot's scene a copy in tmp_path, so its process is found by that path); its exit status
    and stderr. One that runs on instead of refusing is killed, with everything it started."""
    scene = tmp_path / "fake_scene.toml"
    scene.write_text(CASE1.read_text())
    fake = ["--fake-scene", str(scene)] if "--fake" in args and "--fake-scene" not in args else []
    journal = [] if "--journal" in args else ["--journal", str(tmp_path / "j" / "journal.jsonl")]
    proc = subprocess.Popen(
        labvolt_argv("daemon", *args, *fake, *journal),
        env={
            **os.environ,
            "XDG_STATE_HOME": str(tmp_path / "state"),
            "LABVOLT_ENDPOINT": f"tcp/127.0.0.1:{free_port()}",
            **(env or {}),
        },
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    try:
        _, err = proc.communicate(timeout=REFUSE_WITHIN_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGINT)  # the daemon stops its fake robot on SIGINT
        _, err = proc.communicate(timeout=20)
        return -1, f"still running after {REFUSE_WITHIN_S} s: {err}"
    return proc.returncode, err


def assert_refused(tmp_path: Path, status: int, err: str, *words: str) -> None:
    """Exit 2, one line naming the problem, and nothing started."""
    assert status == 2, err
    assert "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith("labvolt daemon: "), err
    for w in words:
        assert w in err, (w, err)
    assert not (tmp_path / "j" / "journal.jsonl").exists()
    assert not list(tmp_path.glob("state/**/daemon.lock")), "it took its lock before refusing"
    left = subprocess.run(["pgrep", "-f", str(tmp_path)], capture_output=True, text=True)
    assert left.returncode == 1, f"a process it started is still running: {left.stdout}"


@pytest.mark.parametrize(
    ("where", "words"),
    [
        ("dir", ("journal=", "is a directory")),
        ("/proc/labvolt/journal.jsonl", ("journal=/proc/labvolt/journal.jsonl", "cannot create")),
        ("/proc/journal.jsonl", ("journal=/proc/journal.jsonl", "no file can be made in /proc")),
    ],
)
def test_an_unwritable_journal_is_refused(tmp_path: Path, where: str, words: tuple[str]) -> None:
    path = tmp_path / "journal_dir" if where == "dir" else Path(where)
    if where == "dir":
        path.mkdir()
    status, err = daemon(tmp_path, "--fake", "--journal", str(path))
    assert_refused(tmp_path, status, err, *words)


def test_an_unwritable_log_file_is_refused(tmp_path: Path) -> None:
    status, err = daemon(tmp_path, "--fake", "--log-file", str(tmp_path))
    assert_refused(tmp_path, status, err, f"log_file={tmp_path}", "is a directory")


@pytest.mark.parametrize(
    ("rate", "words"),
    [
        ("1e-9", ("control.rate_hz=1e-09", "too slow", "control.start_timeout_s=0.5", "2 Hz")),
        ("20", ("control.rate_hz=20", "does not fit the link", "90%")),
        ("1e308", ("control.rate_hz=1e+308", "less than or equal to 1000")),
    ],
)
def test_a_rate_the_loop_or_the_link_cannot_keep_is_refused(
    tmp_path: Path, rate: str, words: tuple[str]
) -> None:
    status, err = daemon(tmp_path, "--fake", "--rate", rate)
    assert_refused(tmp_path, status, err, *words)


def test_a_scene_file_beyond_api_max_obstacles_is_refused_before_it_is_parsed(
    tmp_path: Path,
) -> None:
    big = tmp_path / "big.toml"
    sphere = "[[obstacles]]\ncenter_cm = [{x:.3f}, 0, 10]\ndiameter_cm = 1\n"
    big.write_text(START_GOAL + "".join(sphere.format(x=100 + i * 1e-3) for i in range(200_000)))
    status, err = daemon(tmp_path, "--fake", "--scene", str(big))
    assert_refused(tmp_path, status, err, "200000 obstacles", "at most 100", "api.max_obstacles")


def test_inline_obstacles_beyond_the_limit_are_refused_too(tmp_path: Path) -> None:
    scene = tmp_path / "inline.toml"
    spheres = ", ".join("{center_cm = [100, 0, 10], diameter_cm = 1}" for _ in range(101))
    scene.write_text(f"obstacles = [{spheres}]\n" + START_GOAL)
    status, err = daemon(tmp_path, "--fake", "--scene", str(scene))
    assert_refused(tmp_path, status, err, "101 obstacles", "at most 100")
    # and the fake robot's own scene is bounded alike
    status, err = daemon(tmp_path, "--fake", "--fake-scene", str(scene))
    assert_refused(tmp_path, status, err, "101 obstacles", "at most 100")


@pytest.mark.parametrize(
    ("obstacle", "words"),
    [
        ("center_cm = [1e308, 0, 10]\ndiameter_cm = 1", ("'center_cm'", "1000", "1e+308")),
        ("center_cm = [100, 0, 10]\ndiameter_cm = 1e308", ("'diameter_cm'", "2000", "1e+308")),
    ],
)
def test_scene_numbers_beyond_the_workspace_are_refused(
    tmp_path: Path, obstacle: str, words: tuple[str]
) -> None:
    scene = tmp_path / "far.toml"
    scene.write_text(START_GOAL + f"[[obstacles]]\n{obstacle}\n")
    status, err = daemon(tmp_path, "--fake", "--scene", str(scene))
    assert_refused(tmp_path, status, err, "obstacle 1", *words)
    assert "Warning" not in err and "overflow" not in err


def test_the_wire_bounds_a_scene_to_the_same_workspace() -> None:
    def scene(center: float, diameter: float) -> bytes:
        return (
            f'{{"obstacles": [{{"center_cm": [{center}, 0, 0], "diameter_cm": {diameter}}}]}}'
        ).encode()

    edge = parse_request(SceneMessage, scene(-WORKSPACE_CM, 2 * WORKSPACE_CM))
    assert edge.obstacles[0].center_cm[0] == -WORKSPACE_CM
    with pytest.raises(RequestError, match=r"obstacles\.0\.center_cm\.0: .*1000"):
        parse_request(SceneMessage, scene(1e308, 1))
    with pytest.raises(RequestError, match=r"obstacles\.0\.diameter_cm: .*2000"):
        parse_request(SceneMessage, scene(0, 1e308))


@pytest.mark.parametrize(
    ("port", "words"),
    [
        ("dir", ("is a directory, not a character device",)),
        ("file", ("is a regular file, not a character device",)),
        ("/dev/null", ("/dev/null", "not a serial port")),
        ("missing", ("does not exist",)),
    ],
)
def test_a_port_that_is_no_serial_device_is_refused(
    tmp_path: Path, port: str, words: tuple[str]
) -> None:
    path = {"dir": tmp_path, "file": tmp_path / "file", "missing": tmp_path / "nope"}.get(port)
    if port == "file":
        (tmp_path / "file").write_text("")
    status, err = daemon(tmp_path, "--port", str(path or port))
    assert_refused(tmp_path, status, err, f"{path or port}", *words)


def test_a_port_another_process_holds_is_refused(tmp_path: Path) -> None:
    """As the driver opens it (pyserial's `exclusive`, an flock): a second daemon on it would
    sit disconnected for ever."""
    master, slave = os.openpty()
    name = os.ttyname(slave)
    try:
        with serial.Serial(name, exclusive=True):
            status, err = daemon(tmp_path, "--port", name)
            assert_refused(tmp_path, status, err, name, "held by another process")
            assert f"pid {os.getpid()}" in err
        # once let go, the lock is free for the driver: the check tried it and let it go
        fd = os.open(name, os.O_RDWR | os.O_NOCTTY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(fd)
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize("where", ["dir", "/proc/labvolt/record.jsonl", "missing_dir"])
def test_an_unwritable_fake_record_is_refused_before_the_fake_starts(
    tmp_path: Path, where: str
) -> None:
    path = {"dir": tmp_path, "missing_dir": tmp_path / "no" / "record.jsonl"}.get(where)
    status, err = daemon(tmp_path, "--fake", "--fake-record", str(path or where))
    assert_refused(tmp_path, status, err, f"--fake-record={path or where}")


def test_a_fake_robot_that_dies_at_start_up_is_an_error(tmp_path: Path) -> None:
    """The fake robot creates its link last: one that cannot open its record ends before
    the link appears, and its start fails in one line instead of a daemon left without it."""
    child: FakeChild | None = None
    try:
        with pytest.raises(FakeStartError, match=r"the fake robot exited: .*Is a directory") as e:
            child = FakeChild.start(scene=None, record=tmp_path, baud=0)
        assert "\n" not in str(e.value)
    finally:
        if child is not None:
            child.stop()


@pytest.mark.parametrize(
    ("variable", "guess"),
    [
        ("LABVOLT_ROBOTT", "LABVOLT_ROBOT"),
        ("LABVOLT_CONTROL_RATE_HZ", "LABVOLT_CONTROL__RATE_HZ"),
        ("LABVOLT_CONTROL__RATE", "LABVOLT_CONTROL__RATE_HZ"),
        ("LABVOLT_SERIAL__BAUDRATE", "LABVOLT_SERIAL__BAUD"),
        ("LABVOLT_ENDPOIN", "LABVOLT_ENDPOINT"),
    ],
)
def test_a_mistyped_labvolt_variable_is_named_with_a_guess(
    tmp_path: Path, variable: str, guess: str
) -> None:
    status, err = daemon(tmp_path, "--fake", env={variable: "5"})
    assert_refused(tmp_path, status, err, variable, f"did you mean {guess}?")

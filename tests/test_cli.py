"""The command line as an operator uses it: the README's tour pasted into a terminal, every exit
status, the answer when there is no daemon, a second daemon refused, Ctrl-C during a waited
move, and the progress lines when the output is piped. Every command runs as a process
against a real daemon and fake robot."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cli.launch import labvolt_argv
from tests.conftest import REPO, Rig, free_port, runs, wait_for

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

LABVOLT = labvolt_argv()
CASE1_GOAL = ["54.521", "20.685", "15.028"]


def labvolt(
    *args: str, env: dict[str, str] | None = None, timeout: float = 60
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*LABVOLT, *args], capture_output=True, text=True, timeout=timeout,
        env={**os.environ, **(env or {})}, cwd=REPO,
    )  # fmt: skip


# a line of the daemon's log as structlog shows it on a terminal (anywhere in a line: a bar may
# precede it), or as JSON
LOG_LINE = re.compile(
    r"\d{4}-\d\d-\d\dT[\d:.]+Z? *\[(debug|info|warning|error|critical) *\]|\"event\": "
)
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def in_a_terminal(script: str, env: dict[str, str], timeout: float) -> tuple[int, str]:
    """Run `script` in bash on a pseudo-terminal of 120x50, with job control as in an
    interactive shell (`cmd &` is a background job: its own process group, not the
    terminal's foreground one), as a person who pastes it into a fresh terminal; the exit
    status and everything the terminal received, escape sequences removed, one line per
    line or carriage return (what a progress bar redraws)."""
    if shutil.which("script") is None:
        pytest.skip("util-linux's `script` is not installed")
    proc = subprocess.Popen(
        ["script", "-qefc", "bash -c " + shlex.quote(f"stty cols 120 rows 50\n{script}"),
         "/dev/null"],
        cwd=REPO, env=env, start_new_session=True,
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        raw, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    text = ANSI.sub("", raw.decode(errors="replace"))
    return proc.returncode, "\n".join(re.split(r"\r\n|\r|\n", text))


@pytest.mark.timeout(300)
def test_the_readme_tour_runs_to_the_end_and_reads_cleanly(tmp_path: Path) -> None:
    """Exactly the README's block, pasted into a terminal (bash with job control and
    `set -e`): every line must succeed, and the daemon it starts in the background shows
    its start-up block there but none of its log lines among the clients' progress bars
    (they go to its log file)."""
    text = (REPO / "README.md").read_text()
    block = re.search(r"## A tour.*?```sh\n(.*?)```", text, re.S)
    assert block is not None, "the README has no tour block"
    state = tmp_path / "state"
    env = {
        **os.environ,
        "LABVOLT_ENDPOINT": f"tcp/127.0.0.1:{free_port()}",  # not the default 7447: CI's own
        "XDG_STATE_HOME": str(state),
        # the tour's `labvolt` is the one of the venv these tests run in
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
    }
    status, out = in_a_terminal("set -m -euo pipefail\n" + block.group(1), env, 240)
    assert status == 0, out[-3000:]
    assert "homed" in out and out.count("done in") >= 4  # two moves, the gripper, the jog
    assert "emergency stop latched" in out and "reset" in out
    assert "planned by the daemon from the arm's pose (measured), whole arm: length" in out
    assert "labvolt daemon: robot 'arm1'" in out and "  journal    " in out  # start-up block
    logged = [line for line in out.splitlines() if LOG_LINE.search(line)]
    assert not logged, logged[:5]
    assert "daemon_started" in (state / "labvolt" / "arm1" / "daemon.log").read_text()
    # and the `kill $DAEMON` at its end left nothing behind
    time.sleep(1.0)
    assert not list(state.glob("**/*.sock"))
    left = subprocess.run(["pgrep", "-f", env["LABVOLT_ENDPOINT"]], capture_output=True)
    assert left.returncode == 1, "a process of the tour is still running"


def test_no_daemon_is_said_within_2_s_with_exit_3() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # the promise is about the wait, not the interpreter: what starting Python and importing
    # the CLI and Zenoh costs on this machine now is measured and left out
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-c", "import cli.main, daemon.wire.client, zenoh"],
                   check=True, cwd=REPO)  # fmt: skip
    start_s = time.monotonic() - t0
    for cmd in (["home"], ["move", "--xyz", *CASE1_GOAL], ["state"], ["scene", "show"]):
        t0 = time.monotonic()
        r = labvolt(*cmd, "--connect", endpoint)
        took = time.monotonic() - t0
        assert r.returncode == 3, (cmd, r.stderr)
        assert endpoint in r.stderr and "'arm1'" in r.stderr and "labvolt daemon --fake" in r.stderr
        assert "Traceback" not in r.stderr
        assert took - start_s < 2.5, (cmd, took, start_s)  # 2 s promised; 0.5 s headroom


def test_usage_errors_exit_2_in_the_flags_words() -> None:
    r = labvolt("move", "--xyz", "nan", "1", "2")
    assert r.returncode == 2 and "--xyz: nan is not a finite number" in r.stderr
    r = labvolt("move", "--xyz", "1", "2")
    assert r.returncode == 2 and "--xyz" in r.stderr
    r = labvolt("jog", "knee", "5")
    assert r.returncode == 2 and "knee" in r.stderr
    r = labvolt("scene", "set")
    assert r.returncode == 2 and "FILE" in r.stderr
    r = labvolt("move", "--joints", "1", "2", "3", "4", "--pitch", "-90")
    assert r.returncode == 2 and "--pitch goes with --xyz" in r.stderr
    r = labvolt("plan")
    assert r.returncode == 2 and "give a scene file, or a goal" in r.stderr
    r = labvolt("plan", "scenes/paper_case1.toml", "--xyz", *CASE1_GOAL)
    assert r.returncode == 2 and "give a scene file, or a goal" in r.stderr
    r = labvolt("plan", "--xyz", *CASE1_GOAL, "--plot", "x.png")
    assert r.returncode == 2 and "--plot" in r.stderr
    r = labvolt("--version")
    assert r.returncode == 0 and r.stdout.startswith("labvolt ")


def test_an_unknown_flag_is_named_in_the_commands_usage() -> None:
    """Not "one of the arguments --xyz --joints is required", not the top-level usage."""
    r = labvolt("move", "--xzy", "22", "-32", "25")
    assert r.returncode == 2
    assert "unknown option --xzy (did you mean --xyz?)" in r.stderr
    assert "usage: labvolt move" in r.stderr and "is required" not in r.stderr
    r = labvolt("move", "--xyz", "22", "-32", "25", "--pich", "-90")
    assert r.returncode == 2 and "usage: labvolt move" in r.stderr
    assert "unknown option --pich (did you mean --pitch?)" in r.stderr
    r = labvolt("jog", "wrist_roll", "--", "-10", "--robot", "nc2")
    assert r.returncode == 2 and "usage: labvolt jog" in r.stderr
    assert "unrecognized arguments: --robot nc2 (after `--`" in r.stderr


@pytest.mark.parametrize(
    "argv",
    [
        ["jog", "wrist_roll", "-10", "--robot", "nc2"],
        ["jog", "--robot", "nc2", "wrist_roll", "-10"],
        ["jog", "wrist_roll", "--robot", "nc2", "-10"],
        ["jog", "wrist_roll", "-1e1", "--robot", "nc2"],
        ["jog", "--no-wait", "wrist_roll", "-10.0", "--robot=nc2"],
    ],
)
def test_a_negative_number_is_a_value_with_options_anywhere(argv: list[str]) -> None:
    from cli.main import build_parser

    args = build_parser().parse_args(argv)
    assert (args.joint, args.delta_deg, args.robot) == ("wrist_roll", -10.0, "nc2")


def test_labvolt_robot_is_every_commands_robot(monkeypatch: pytest.MonkeyPatch) -> None:
    from cli.main import build_parser

    monkeypatch.setenv("LABVOLT_ROBOT", "nc2")
    for argv in (
        ["state"],
        ["jog", "base", "5"],
        ["tui"],
        ["demo"],
        ["move", "--xyz", "1", "2", "3"],
    ):
        assert build_parser().parse_args(argv).robot == "nc2", argv
    assert build_parser().parse_args(["state", "--robot", "arm3"]).robot == "arm3"
    assert build_parser().parse_args(["daemon", "--fake"]).robot is None  # its config decides
    r = labvolt("state", env={"LABVOLT_ROBOT": "two words"})
    assert r.returncode == 2 and "'two words' is not a robot id" in r.stderr


def test_make_demo_passes_the_robot_and_the_endpoint() -> None:
    make = ["make", "-n", "-o", ".venv/.installed", "demo"]  # -n: said, not run
    # run under `make test`, this make must not take the outer make's flags and jobserver
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL")}
    r = subprocess.run(
        [*make, "ROBOT=nc2", "ENDPOINT=tcp/127.0.0.1:7450"], capture_output=True, text=True,
        cwd=REPO, env=env,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("labvolt demo --robot nc2 --endpoint tcp/127.0.0.1:7450")


def test_the_shell_completes_commands_and_joints(tmp_path: Path) -> None:
    """What bash asks through argcomplete (`eval "$(register-python-argcomplete labvolt)"`)."""

    def complete(line: str) -> list[str]:
        out = tmp_path / "completions"
        env = {
            **os.environ, "_ARGCOMPLETE": "1", "COMP_LINE": line, "COMP_POINT": str(len(line)),
            "_ARGCOMPLETE_IFS": "\n", "_ARGCOMPLETE_STDOUT_FILENAME": str(out),
        }  # fmt: skip
        r = subprocess.run(LABVOLT, env=env, capture_output=True)
        assert r.returncode == 0, r.stderr
        return sorted(out.read_text().split())

    assert complete("labvolt mo") == ["move"]
    assert complete("labvolt jog wr") == ["wrist_pitch", "wrist_roll"]
    assert "--speed-scale" in complete("labvolt move --")


def test_exit_statuses_and_piped_progress(rig: Rig) -> None:
    c = ["--connect", rig.endpoint, "--wait-daemon", "15"]
    r = labvolt("move", "--xyz", *CASE1_GOAL, *c)
    assert r.returncode == 1 and "refused (not_homed)" in r.stderr  # before homing
    r = labvolt("home", *c)
    assert r.returncode == 0, r.stderr
    assert re.search(r"home: .*step 1 of 6", r.stdout) and r.stdout.rstrip().endswith("homed")
    r = labvolt("plan", "--xyz", *CASE1_GOAL, "--json", *c)  # the daemon plans; nothing moves
    assert r.returncode == 0, r.stderr
    planned = json.loads(r.stdout)
    assert planned["ok"] and planned["plan"]["length_cm"] > 0 and "motion_id" not in planned
    r = labvolt("plan", "--xyz", "200", "0", "30", *c)
    assert r.returncode == 1 and "refused (unreachable)" in r.stderr
    r = labvolt("move", "--xyz", *CASE1_GOAL, *c)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    progress = [line for line in lines if line.startswith("move:")]
    assert len(progress) >= 5, lines  # piped: plain lines, about one a tenth of the way
    assert re.search(r"move: +\d+% [\d.]+ cm to go, [\d.]+ s left", progress[0])
    assert lines[-1].startswith("done in")
    r = labvolt("move", "--xyz", "200", "0", "30", "--pitch", "-90", *c)
    assert r.returncode == 1 and "refused (unreachable)" in r.stderr
    r = labvolt("state", *c)
    assert r.returncode == 0 and " cm, pitch " in r.stdout and "Hz" in r.stdout
    r = labvolt("move", "--xyz", *CASE1_GOAL, "--no-wait", *c)  # already there: refused
    assert r.returncode in (0, 1)
    r = labvolt("reset", *c)  # nothing latched: said so, and done
    assert r.returncode == 0 and r.stdout.strip() == "nothing was latched: nothing to reset"
    assert labvolt("estop", *c).returncode == 0
    r = labvolt("reset", *c)
    assert r.returncode == 0 and r.stdout.strip() == "reset", r.stdout


def test_ctrl_c_during_a_waited_move_stops_the_arm(rig: Rig) -> None:
    c = ["--connect", rig.endpoint, "--wait-daemon", "15"]
    assert labvolt("home", *c).returncode == 0
    proc = subprocess.Popen(
        [*LABVOLT, "move", "--xyz", *CASE1_GOAL, *c], cwd=REPO,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    first = proc.stdout.readline()
    assert first.startswith("move:"), first
    time.sleep(1.0)
    t_sigint = time.time()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 1, (out, err)
    assert "Ctrl-C: sending cmd/stop" in err and "aborted" in err
    start = float(rig.records()[0]["started_unix_s"])
    stops = [r for r in rig.records() if r.get("rx", "").startswith("STOP")]
    assert any(start + r["t"] >= t_sigint for r in stops), "no STOP on the wire after Ctrl-C"
    last_run = max(t for t, _ in runs(rig))
    assert start + last_run < t_sigint + 0.5  # nothing streamed after the stop


def test_a_second_daemon_is_refused_in_one_line(rig: Rig) -> None:
    c = ["--connect", rig.endpoint, "--wait-daemon", "15"]
    assert labvolt("state", *c).returncode == 0  # the rig's daemon is up
    env = {"XDG_STATE_HOME": str(rig.tmp / "state")}
    other = f"tcp/127.0.0.1:{free_port()}"
    r = labvolt("daemon", "--fake", "--listen", other, env=env, timeout=30)
    assert r.returncode == 4, r.stderr  # its own status: not 3, which says "no daemon"
    assert "already running" in r.stderr and "'arm1'" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    r = labvolt(
        "daemon", "--fake", "--robot", "arm2", "--listen", rig.endpoint, env=env, timeout=30
    )
    assert r.returncode == 2, r.stderr
    assert "address is in use" in r.stderr and rig.endpoint in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    wait_for(lambda: labvolt("state", *c).returncode == 0, 5, "the first daemon still serving")

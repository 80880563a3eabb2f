"""Every example runs as written: each `labvolt ...` line of every `--help` (its examples),
of the README's and docs/'s code blocks, the `cmd/move` payloads of docs/api.md and the
README's Python client, against a daemon and the fake robot.

Each is run as a process in a shell, as a person would paste it, in a scratch directory that
has the clone's `scenes/`, `deploy/` and `labvolt.toml` (so what an example writes, a plot,
lands there), with `labvolt` (and `.venv/bin/labvolt`) on the PATH as this tree's CLI and
`LABVOLT_ENDPOINT` naming the test's daemon. A command that moves the arm gets a homed arm
in the daemon's own scene first; one that keeps printing (`--follow`) must print, then
stops at Ctrl-C with status 0; one that serves (a daemon, the fake robot) must come up, then
stops at Ctrl-C with status 0. Every other must exit 0.

`NOT_RUN` names the examples that cannot run here, and why; they are still parsed by the
CLI's own parser (a typo in one fails here too). Every extracted line is either run or named
there: a new example is run unless someone writes down why not.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from cli.launch import labvolt_argv
from daemon.wire.client import Client
from tests.conftest import (
    QUICK_MOTIONS,
    REPO,
    STARTUP_S,
    Rig,
    Watch,
    free_port,
    make_rig,
    wait_for,
)

# An example's text (a prefix of it) -> why it is not run here.
NOT_RUN = {
    "labvolt daemon --port /dev/ttyUSB0": "drives a real arm on a serial port",
    "labvolt router --config deploy/router.json5": "needs deploy/users.txt, the password "
    "dictionary docs/security.md makes first; tests/test_access.py runs this router with one",
    "labvolt home  --robot arm1 --zenoh-config ~/.config/": "a person's own login behind that "
    "router (tests/test_access.py logs in as each role)",
    "labvolt state --robot arm1 --follow --zenoh-config ~/.config/": "a person's own login "
    "behind that router (tests/test_access.py)",
    "labvolt tui": "the full-screen terminal UI: tests/test_tui_pilot.py runs it under Pilot",
    "labvolt demo": "the full-screen demo: tests/test_tui_demo.py runs it in tmux",
    "labvolt report": "reads a journal of motions with their ticks: tests/test_report.py "
    "writes such journals and runs it on them",
    "labvolt task ": "runs the pick-and-place example, half a minute each: "
    "tests/test_tasks_e2e.py runs `labvolt task FILE --json`, tests/test_pick_place_e2e.py "
    "the example",
}
NOT_RUN_ANYWHERE = {
    "--connect tcp/10.0.0.5:7447": "a daemon on another machine of the lab's network",
}
# The README's tour (its ```sh block) is one script: tests/test_cli.py runs it in bash.
TOUR = "## A tour"

ENV = {**QUICK_MOTIONS, "LABVOLT_CONTROL__SETTLE_TIMEOUT_S": "10"}  # nothing here is about speed
MOVES = ("move", "jog", "gripper", "teach", "task")
SERVERS = ("daemon", "fake-robot", "planner-host")


@dataclass(frozen=True)
class Example:
    source: str  # where it is written
    text: str  # the command line as written (continuations joined)
    exports: tuple[str, ...] = ()  # `export ...` lines before it in its block

    @property
    def words(self) -> list[str]:
        return shlex.split(self.text, comments=True)

    @property
    def command(self) -> str:
        words = self.words
        return words[1] if len(words) > 1 else ""

    def why_not(self) -> str | None:
        for prefix, why in NOT_RUN.items():
            if self.text.startswith(prefix):
                return why
        for part, why in NOT_RUN_ANYWHERE.items():
            if part in self.text:
                return why
        return None

    def __str__(self) -> str:
        return f"{self.source}: {self.text}"


# ---------------------------------------------------------------- where examples are


def help_examples() -> list[Example]:
    """The `examples:` of every subcommand's --help."""
    from cli.main import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = []
    for name, p in sub.choices.items():
        lines = (p.epilog or "").split("examples:", 1)[-1].splitlines()
        for line in lines:
            if line.strip().startswith("labvolt "):
                out.append(Example(f"labvolt {name} --help", line.strip()))
    return out


def _blocks(text: str) -> Iterator[tuple[str, str, str]]:
    """(language, body, the heading above) of each fenced or indented code block."""
    heading = ""
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            heading = line
        fence = re.match(r"^```(\w*)", line)
        if fence:
            end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
            yield fence.group(1), "\n".join(lines[i + 1 : end]), heading
            i = end + 1
            continue
        if line.startswith("    ") and (i == 0 or not lines[i - 1].strip()):
            end = i
            while end < len(lines) and (lines[end].startswith("    ") or not lines[end].strip()):
                end += 1
            yield "", "\n".join(row[4:] for row in lines[i:end]), heading
            i = end
            continue
        i += 1


def _command_lines(body: str) -> Iterator[tuple[str, tuple[str, ...]]]:
    """The `labvolt` command lines of a block (continuations joined) and the exports
    before each."""
    exports: list[str] = []
    joined = re.sub(r"\\\n\s*", " ", body)
    for line in joined.splitlines():
        stripped = line.strip()
        if stripped.startswith("export "):
            exports.append(stripped)
        if re.match(r"^(\S*/)?labvolt ", stripped):
            yield stripped, tuple(exports)


def doc_examples() -> tuple[list[Example], list[Example]]:
    """The README's and docs/'s `labvolt` command lines (outside the tour), and the tour's."""
    run: list[Example] = []
    tour: list[Example] = []
    for path in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        for lang, body, heading in _blocks(path.read_text()):
            if lang not in ("", "sh", "bash", "shell", "console"):
                continue
            for line, exports in _command_lines(body):
                ex = Example(path.relative_to(REPO).as_posix(), line, exports)
                (tour if heading.startswith(TOUR) and lang == "sh" else run).append(ex)
    return run, tour


def payload_examples() -> list[dict[str, Any]]:
    """docs/api.md's `cmd/move` payloads, as written (one block, objects one after another)."""
    text = (REPO / "docs" / "api.md").read_text()
    block = text.split("A move's payload, for example:", 1)[1].split("\n\n", 2)[1]
    decoder, out, at = json.JSONDecoder(), [], 0
    body = block.strip()
    while at < len(body):
        obj, end = decoder.raw_decode(body, at)
        out.append(obj)
        at = end
        while at < len(body) and body[at].isspace():
            at += 1
    return out


def python_examples() -> list[str]:
    """The README's Python blocks."""
    return [body for lang, body, _ in _blocks((REPO / "README.md").read_text()) if lang == "python"]


HELP = help_examples()
DOCS, IN_TOUR = doc_examples()
EVERY = HELP + DOCS
RUN = [e for e in EVERY if e.why_not() is None]


# ---------------------------------------------------------------- the daemon and the shell


@dataclass
class Bench:
    rig: Rig
    client: Client
    watch: Watch
    cwd: Path
    env: dict[str, str]
    scene: dict[str, Any]  # the daemon's own obstacles, as `cmd/scene` takes them

    def ready(self, example: Example) -> None:
        """No latched e-stop or fault; for a motion, a homed arm in the daemon's scene; for
        `forget NAME`, a point NAME to forget."""
        if self.watch.mode() in ("estop", "fault"):
            reply = self.client.request_json("cmd/reset")
            assert reply["ok"], reply
        wait_for(lambda: self.watch.mode() in ("idle", "unhomed"), 20, "the arm at rest")
        moves = example.command in MOVES or (example.command == "plan" and "--xyz" in example.text)
        if moves:
            reply = self.client.request_json("cmd/scene", self.scene)
            assert reply["ok"], reply
            homed = self.watch.kinds().count("homed")
            reply = self.client.request_json("cmd/home")  # a known pose: home
            assert reply["ok"], reply
            wait_for(lambda: self.watch.kinds().count("homed") > homed, 30, "homed")
            self.watch.wait_mode("idle", 10)
        if example.command == "forget":  # its point taught here, whichever example ran before
            reply = self.client.request_json("cmd/teach", {"name": example.words[2]})
            assert reply["ok"], reply

    def shell(self, example: Example, env: dict[str, str]) -> subprocess.Popen[str]:
        script = "\n".join([*example.exports, example.text])
        return subprocess.Popen(
            ["bash", "-c", script], cwd=self.cwd, env=env, text=True,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
        )  # fmt: skip


def _shim(where: Path) -> None:
    where.mkdir(parents=True, exist_ok=True)
    shim = where / "labvolt"
    shim.write_text(f'#!/bin/sh\nexec {shlex.join(labvolt_argv())} "$@"\n')
    shim.chmod(0o755)


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bench]:
    tmp = tmp_path_factory.mktemp("examples")
    cwd = tmp / "clone"
    cwd.mkdir()
    for name in ("scenes", "deploy", "labvolt.toml"):
        (cwd / name).symlink_to(REPO / name)
    _shim(tmp / "bin")
    _shim(cwd / ".venv" / "bin")
    with (
        make_rig(tmp, env=ENV) as rig,
        contextlib.closing(Client(connect=[rig.endpoint])) as client,
    ):
        assert client.wait_alive(STARTUP_S), "the daemon's liveliness token never appeared"
        watch = Watch(client)
        watch.wait_mode("unhomed", 30)
        env = {
            **os.environ,
            "PATH": f"{tmp / 'bin'}:{os.environ['PATH']}",
            "PYTHONPATH": str(REPO),
            "LABVOLT_ENDPOINT": rig.endpoint,
            "XDG_STATE_HOME": str(tmp / "state"),
        }
        env.pop("LABVOLT_ROBOT", None)
        yield Bench(rig, client, watch, cwd, env, client.request_json("scene")["scene"])


def _finish(proc: subprocess.Popen[str], timeout: float) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        raise AssertionError(f"did not end within {timeout:g} s:\n{out}\n{err}") from None
    return proc.returncode, out, err


def _interrupt(proc: subprocess.Popen[str]) -> tuple[int, str, str]:
    os.killpg(proc.pid, signal.SIGINT)
    return _finish(proc, 20)


def _until_it_prints(proc: subprocess.Popen[str], bench: Bench, trigger: bool) -> str:
    """The first line the process prints (within 30 s); `trigger`: home the arm now and
    then meanwhile, so that the daemon has events to tell. The rest of its output is left
    for `communicate`."""
    out = proc.stdout
    assert out is not None
    first: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: first.put(out.readline()), daemon=True).start()
    end = time.monotonic() + 30
    while time.monotonic() < end:
        if trigger:
            bench.client.request_json("cmd/home")
        try:
            return first.get(timeout=1.0)
        except queue.Empty:
            if proc.poll() is not None:
                break
    return ""


# ---------------------------------------------------------------- the tests


def test_examples_are_found() -> None:
    """The extraction itself: the help's, the docs' and the tour's, and each not run with a
    reason."""
    assert len(HELP) >= 30 and len(DOCS) >= 5 and len(IN_TOUR) >= 10
    assert any("move --joints" in e.text for e in HELP)
    # (the README's command lines are its tour; the rest of its old examples live in docs/cli.md)
    assert {e.source for e in DOCS} >= {"docs/security.md", "docs/cli.md"}
    assert len(payload_examples()) == 2 and len(python_examples()) == 1


@pytest.mark.parametrize("example", EVERY + IN_TOUR, ids=str)
def test_every_example_is_a_valid_command(example: Example) -> None:
    """Parsed by the CLI's own parser: no usage error, whether or not it is run here."""
    from cli.main import build_parser

    for part in example.text.split("&&"):
        words = shlex.split(part, comments=True)
        if words[-1] == "&":  # started in the background
            words.pop()
        assert Path(words[0]).name == "labvolt", example
        try:
            build_parser().parse_args(words[1:])
        except SystemExit as exc:
            raise AssertionError(f"{example}: usage error") from exc


@pytest.mark.process  # a fake robot and a daemon
@pytest.mark.parametrize("example", RUN, ids=str)
def test_every_example_runs_as_written(bench: Bench, example: Example, tmp_path: Path) -> None:
    bench.ready(example)
    env = bench.env
    if example.command in SERVERS:  # an endpoint and a state directory of its own
        env = {**env, "LABVOLT_ENDPOINT": f"tcp/127.0.0.1:{free_port()}"}
        env["XDG_STATE_HOME"] = str(tmp_path / "state")
        made = _made(example)
        if made is not None and made.exists():
            pytest.skip(f"{made} is in use on this machine")
    homed = bench.watch.kinds().count("homed")
    proc = bench.shell(example, env)
    if "--follow" in example.words:
        said = _until_it_prints(proc, bench, trigger=example.command == "events")
        code, out, err = _interrupt(proc)
        assert said.strip(), f"{example}: printed nothing\n{err}"
    elif example.command in SERVERS:
        code, out, err = _serves(example, proc, env)
    elif example.command == "events":
        _until_it_prints(proc, bench, trigger=True)
        code, out, err = _finish(proc, 30)
    else:
        code, out, err = _finish(proc, 240)
    assert code == 0, f"{example}: exit {code}\n{out[-2000:]}\n{err[-2000:]}"
    if example.command == "home" and "--no-wait" in example.words:  # the homing it started
        wait_for(lambda: bench.watch.kinds().count("homed") > homed, 30, "homed")


def _made(example: Example) -> Path | None:
    """What a server example makes, to see it up: a fake robot's link (its first arm's, with
    `--arms`), a planner host's socket; None for a daemon (its token says it)."""
    flag = {"fake-robot": "--link", "planner-host": "--socket"}.get(example.command)
    if flag is None or flag not in example.words:
        return None
    return Path(example.words[example.words.index(flag) + 1].replace("{arm}", "arm1"))


def _serves(
    example: Example, proc: subprocess.Popen[str], env: dict[str, str]
) -> tuple[int, str, str]:
    """A server example: it comes up (the fake robot's pty, the planner host's socket, the
    daemon's token), then Ctrl-C stops it with status 0."""
    made = _made(example)
    if made is not None:
        wait_for(lambda: made.exists() or proc.poll() is not None, 30, f"{made}")
    else:
        with contextlib.closing(Client(connect=[env["LABVOLT_ENDPOINT"]])) as c:
            wait_for(lambda: c.wait_alive(1) or proc.poll() is not None, STARTUP_S, "its daemon")
    assert proc.poll() is None, f"{example}: ended at once\n{proc.communicate()}"
    return _interrupt(proc)


@pytest.mark.process  # a fake robot and a daemon
def test_the_api_docs_move_payloads_run(bench: Bench) -> None:
    """docs/api.md's `cmd/move` payloads, as written: accepted, and the arm arrives."""
    for payload in payload_examples():
        bench.ready(Example("docs/api.md", "labvolt move"))
        reply = bench.client.request_json("cmd/move", payload, timeout=30)
        assert reply["ok"], (payload, reply)
        bench.watch.wait_event("motion_done", 60, motion_id=reply["motion_id"])


@pytest.mark.process  # a fake robot and a daemon
def test_the_readmes_python_client_runs(bench: Bench) -> None:
    """The README's Python example, its endpoint the test daemon's: the move is accepted."""
    for body in python_examples():
        bench.ready(Example("README.md", "labvolt move"))
        code = body.replace("tcp/127.0.0.1:7447", bench.rig.endpoint)
        r = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
            cwd=bench.cwd, env=bench.env,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        reply = json.loads(r.stdout.strip().splitlines()[-1])
        assert reply["ok"], reply
        bench.watch.wait_event("motion_done", 60, motion_id=reply["motion_id"])

"""Where the daemon's log lines go on a terminal (daemon/log_setup.py): shown while the process
is the terminal's foreground job, not while it is a background one (`labvolt daemon &`, whose
terminal the clients draw their progress bars on), always with `-v`; every line to the log
file whatever the terminal. A small program on a real pseudo-terminal (util-linux `script`),
no daemon."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

PROGRAM = """
import os, sys, structlog
from pathlib import Path
from daemon.log_setup import configure, in_foreground

log_file = Path(sys.argv[1])
configure(log_file, "info")
log = structlog.get_logger("t")
print("foreground:", in_foreground(sys.stderr), flush=True)
log.info("said_in_the_foreground")
child = os.fork()
if child == 0:
    os.setpgid(0, 0)  # its own process group, not the terminal's: what `cmd &` makes of it
    print("background:", in_foreground(sys.stderr), flush=True)
    log.info("said_in_the_background")
    configure(log_file, "info", terminal=True)  # -v
    log.info("said_in_the_background_with_v")
    sys.stderr.flush()
    os._exit(0)
os.waitpid(child, 0)
configure(log_file, "info")
log.info("said_in_the_foreground_again")
"""


def test_log_lines_reach_the_terminal_only_in_the_foreground_or_with_v(tmp_path: Path) -> None:
    if shutil.which("script") is None:
        pytest.skip("util-linux's `script` is not installed")
    prog = tmp_path / "prog.py"
    prog.write_text(PROGRAM)
    log_file = tmp_path / "daemon.log"
    cmd = f"{sys.executable} {prog} {log_file}"
    r = subprocess.run(
        ["script", "-qefc", cmd, "/dev/null"], cwd=REPO, capture_output=True, text=True,
        stdin=subprocess.DEVNULL, timeout=60,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "foreground: True" in out and "background: False" in out, out
    assert "said_in_the_foreground" in out and "said_in_the_foreground_again" in out
    assert "said_in_the_background_with_v" in out
    assert "said_in_the_background" not in out.replace("said_in_the_background_with_v", "")
    logged = [json.loads(line)["event"] for line in log_file.read_text().splitlines()]
    assert logged == [
        "said_in_the_foreground",
        "said_in_the_background",
        "said_in_the_background_with_v",
        "said_in_the_foreground_again",
    ]


@pytest.mark.process  # opens a pty
def test_not_a_terminal_is_not_the_foreground(tmp_path: Path) -> None:
    from daemon.log_setup import in_foreground

    with open(tmp_path / "f", "w") as f:
        assert not in_foreground(f)
    master, slave = os.openpty()  # a terminal, but not this process's controlling one
    try:
        with os.fdopen(os.dup(slave), "w") as t:
            assert not in_foreground(t)
    finally:
        os.close(master)
        os.close(slave)

"""The emulator speaks to the two public programs as they are written.

Read (not copied) from elemprod/lv5250 (lv5250/arm_manager.py, arm_uart.py) and
Moejoe90/LabVolt-5250-Library ("Robotic Arm Library/*.m"):

* lv5250 formats every command as "{command}\\r\\n", upper case ("GET POS", "RUN 50 0 ... 0 1",
  "MOVE 50 0 -1", "SET ESTOP 0", "?", ...); it reads with readline (LF), strips CR/LF and
  matches with startswith(">OK" / ">END" / ">GRIP_CLOSED" / ">LIMIT" / "P" / "?"); a P line
  must split into exactly 9 tokens, a status line into 23 (mask = token 8, counts 10..15).
* the MATLAB library opens the port with Terminator 'CR' and fprintf's lower-case lines,
  so each ends in CR only: 'remote', 'hardhome', 'get pos', 'set estop 0', 'stop', 'free',
  'torque', 'shutdown' and sprintf('run 50 0 %d %d %d %d %d %5d 0 1', ...) (the %5d pads the
  base with spaces). It reads whatever bytes are there: Pos_Robot drops the first character
  and str2num's the rest, taking six numbers; the others strfind '>END', '>ERR', '>ESTOP',
  '>LIMIT', '>GRIP_OBJECT', and Wait_Robot compares the first four characters with '>END'.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from drivers.labvolt5250.assumptions import ControllerAssumptions
from fake_robot.controller import FakeRobotSettings
from fake_robot.server import FakeRobotServer

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

SETTINGS = FakeRobotSettings(
    controller=ControllerAssumptions(max_joint_speed_deg_s=300.0, max_gripper_speed_mm_s=300.0),
    hardhome_duration_s=0.2,
)


@pytest.fixture
def port(tmp_path: Path) -> Iterator[serial.Serial]:
    link = tmp_path / "ttyLV"
    with (
        FakeRobotServer(link, baud=0, settings=SETTINGS),
        serial.Serial(str(link), 9600, timeout=2) as p,
    ):
        yield p


# ---- lv5250: upper case, CR LF, readline + startswith ---------------------------------


def lv5250_send(
    port: serial.Serial, command: str, resp: str | None, ignore: str | None = None
) -> str:
    """What ArmUART.tx_msg does: write, then take lines until one starts with `resp`."""
    port.write(f"{command}\r\n".encode("ascii"))
    while True:
        raw = port.readline()
        assert raw, f"lv5250 would time out on {command!r}"
        line = raw.replace(b"\n", b"").replace(b"\r", b"").strip().decode("ascii")
        if ignore and line.startswith(ignore):
            continue
        if resp is None or line.startswith(resp):
            return str(line)


def run_str(speed: int, counts: tuple[int, ...]) -> str:
    return "RUN {} 0 {} {} {} {} {} {} 0 1".format(speed, *counts)


def test_lv5250_session(port: serial.Serial) -> None:
    assert lv5250_send(port, "REMOTE", ">OK") == ">OK"
    assert lv5250_send(port, "SET ESTOP 0", ">OK") == ">OK"
    assert lv5250_send(port, "STOP", ">OK") == ">OK"
    assert lv5250_send(port, "HARDHOME", ">END") == ">END"
    target = (5000, 1000, -2000, 3000, -4000, 6000)
    assert lv5250_send(port, run_str(50, target), ">END") == ">END"
    pos = lv5250_send(port, "GET POS", "P").split()
    assert len(pos) == 9 and pos[0] == "P"  # _handle_position's test
    assert tuple(int(x) for x in pos[1:7]) == target
    status = lv5250_send(port, "?", "?").split()
    assert len(status) == 23 and status[0] == "?"  # _handle_status's test
    int(status[8])  # the limit mask must be an integer
    assert tuple(int(x) for x in status[10:16]) == target
    assert lv5250_send(port, "MOVE 60 0 -1", ">GRIP_CLOSED", ignore=">OK") == ">GRIP_CLOSED"
    assert lv5250_send(port, "MOVE 60 0 1", None, ignore=None) == ">OK"
    assert lv5250_send(port, "STOP", ">OK") == ">OK"
    # move_to_limit_cmd: MOVE then wait for >LIMIT, then GET POS
    assert lv5250_send(port, "MOVE 99 5 1", ">LIMIT") == ">LIMIT"
    assert int(lv5250_send(port, "GET POS", "P").split()[6]) > 100000
    assert lv5250_send(port, "MOVE 20 3 -1", ">OK") == ">OK"  # move_axis_cmd
    assert lv5250_send(port, "STOP", ">OK") == ">OK"
    assert lv5250_send(port, "FREE", ">OK") == ">OK"
    assert lv5250_send(port, "TORQUE", ">OK") == ">OK"
    assert lv5250_send(port, "SHUTDOWN", ">OK") == ">OK"


# ---- MATLAB: lower case, CR only, raw byte reads ---------------------------------------


def matlab_fprintf(port: serial.Serial, text: str) -> None:
    port.write(text.encode("ascii") + b"\r")  # Terminator 'CR'


def matlab_read_all(port: serial.Serial, settle: float = 0.15) -> str:
    """fscanf(obj, '%c', obj.BytesAvailable) after the program's pause."""
    deadline = time.monotonic() + 2
    while port.in_waiting == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(settle)
    data: bytes = port.read(port.in_waiting)
    return data.decode("ascii")


def matlab_sprintf_run(g: int, wr: int, wp: int, el: int, sh: int, ba: int) -> str:
    return f"run 50 0 {g} {wr} {wp} {el} {sh} {ba:5d} 0 1"


def test_matlab_session(port: serial.Serial) -> None:
    matlab_fprintf(port, "remote")  # Check_Robot_State
    state = matlab_read_all(port)
    assert ">ERR" not in state and ">ESTOP" not in state and state.startswith(">OK")
    matlab_fprintf(port, "set estop 0")  # Release_Emergency
    assert matlab_read_all(port).startswith(">OK")
    matlab_fprintf(port, "hardhome")  # Wait_Robot: waits until the read starts with >END
    text = ""
    while ">END" not in text:
        text += matlab_read_all(port)
    assert text.rstrip().endswith(">END")
    line = matlab_sprintf_run(0, 525, -5885, 0, -1000, 667)
    assert "    667" not in line and "  667" in line  # the %5d padding is really there
    matlab_fprintf(port, line)  # Go_Robot
    assert ">END" in matlab_read_all(port)
    matlab_fprintf(port, "get pos")  # Pos_Robot: drop the 'P', str2num, first six
    reply = matlab_read_all(port)
    numbers = [int(x) for x in re.findall(r"-?\d+", reply[1:])]
    assert numbers[:6] == [0, 525, -5885, 0, -1000, 667]
    # Wait_For_Robot: two equal 'get pos' answers in a row mean the arm stopped
    matlab_fprintf(port, "get pos")
    assert matlab_read_all(port) == reply
    for command in ("stop", "free", "torque", "shutdown"):  # Stop_/Free_/Troque_/Shutdown_Robot
        matlab_fprintf(port, command)
        assert matlab_read_all(port) == ">OK\r\n"


def test_matlab_sees_refusals_it_looks_for(port: serial.Serial) -> None:
    matlab_fprintf(port, "get pos")  # before remote
    assert ">ERR" in matlab_read_all(port)
    matlab_fprintf(port, "remote")
    matlab_read_all(port)
    matlab_fprintf(port, "run 50 0 0 0 0 0 0 999999 0 1")  # far past the base switch
    assert ">LIMIT" in matlab_read_all(port, settle=0.5)

"""The client end of the fake robot's control socket (`FakeRobotServer(control_path=...)`
serves it): what a test or a benchmark asks of the emulator while it runs."""

from __future__ import annotations

import json
import socket
from pathlib import Path
from typing import Any


def fake_control(path: Path, request: dict[str, Any]) -> dict[str, Any]:
    """One request on the fake robot's control socket (`{"inject": SPEC}`, `{"state": true}`)."""
    with socket.socket(socket.AF_UNIX) as s:
        s.connect(str(path))
        s.sendall(json.dumps(request).encode() + b"\n")
        data = b""
        while not data.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    return dict(json.loads(data))

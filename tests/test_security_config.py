"""What a Zenoh config exposes (daemon/zenoh_security.py), the deploy/ configs, and the rule
that nothing listens beyond loopback unauthenticated without --insecure. Nothing here binds
anything but loopback: a refused listener is refused before it is opened."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
import zenoh

from cli.commands.daemon import startup_block
from cli.launch import labvolt_argv
from daemon.config import load_config
from daemon.zenoh_security import exposure, is_loopback
from tests.conftest import REPO, free_port

DEPLOY = REPO / "deploy"


@pytest.mark.parametrize(
    ("endpoint", "loopback"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/127.0.0.2:7447", True),
        ("tcp/localhost:7447", True),
        ("tcp/[::1]:7447", True),
        ("tls/127.0.0.1:7447#iface=lo", True),
        ("unixsock-stream//tmp/z.sock", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:7447", False),
        ("tcp/192.168.1.5:7447", False),
        ("tcp/lab1.example.org:7447", False),
    ],
)
def test_loopback_endpoints(endpoint: str, loopback: bool) -> None:
    assert is_loopback(endpoint) is loopback


def _conf(text: str) -> zenoh.Config:
    return zenoh.Config.from_json5(text)


def test_what_a_config_exposes() -> None:
    open_peer = exposure(_conf('{mode: "peer"}'))  # Zenoh's default: every interface
    assert open_peer.unauthenticated_beyond_loopback() == ["tcp/[::]:0"]
    assert exposure(_conf('{mode: "client"}')).unauthenticated_beyond_loopback() == []
    local = exposure(_conf('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:7447"]}}'))
    assert local.unauthenticated_beyond_loopback() == []
    tls_only = exposure(
        _conf(
            '{mode: "peer", listen: {endpoints: ["tls/0.0.0.0:7447", "tcp/0.0.0.0:7448"]},'
            " transport: {link: {tls: {enable_mtls: true}}}}"
        )
    )
    assert tls_only.unauthenticated_beyond_loopback() == ["tcp/0.0.0.0:7448"]


def test_the_deploy_configs_load_and_say_what_they_should() -> None:
    for path in sorted(DEPLOY.glob("*.json5")):
        zenoh.Config.from_file(str(path))  # unknown keys would be refused here
    for name in ("router.json5", "router-lab2.json5", "router-tls.json5"):
        seen = exposure(zenoh.Config.from_file(str(DEPLOY / name)))
        assert seen.mode == "router" and seen.access_control, name
        assert seen.default_permission == "deny", name
        assert seen.unauthenticated_beyond_loopback() == [], name
    for name in ("daemon-arm1.json5", "operator.json5", "observer.json5", "operator-tls.json5"):
        seen = exposure(zenoh.Config.from_file(str(DEPLOY / name)))
        assert seen.mode == "client" and seen.listen == (), name
    conf = json.loads(str(zenoh.Config.from_file(str(DEPLOY / "router.json5"))))
    named = {u for s in conf["access_control"]["subjects"] for u in s["usernames"] or []}
    example = (DEPLOY / "users.txt.example").read_text().split()
    assert {line.split(":")[0] for line in example} == named


def _labvolt(*args: str, tmp: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        labvolt_argv(*args),
        capture_output=True, text=True, timeout=60, cwd=REPO,
        env={**os.environ, "XDG_STATE_HOME": str(tmp / "state")},
    )  # fmt: skip


@pytest.mark.process  # starts a process
def test_a_daemon_refuses_to_listen_beyond_loopback_unauthenticated(tmp_path: Path) -> None:
    out = _labvolt(
        "daemon", "--fake", "--listen", f"tcp/0.0.0.0:{free_port()}", "--journal",
        str(tmp_path / "j.jsonl"), "--log-file", str(tmp_path / "d.log"), tmp=tmp_path,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    assert "refusing to listen on tcp/0.0.0.0" in out.stderr and "--insecure" in out.stderr


@pytest.mark.process  # starts a process
def test_a_router_refuses_to_listen_beyond_loopback_unauthenticated(tmp_path: Path) -> None:
    conf = tmp_path / "open.json5"
    conf.write_text(
        json.dumps({"mode": "router", "listen": {"endpoints": [f"tcp/0.0.0.0:{free_port()}"]}})
    )
    out = _labvolt("router", "--config", str(conf), tmp=tmp_path)
    assert out.returncode == 2 and "refusing to listen" in out.stderr, out.stderr


def test_insecure_says_so_loudly() -> None:
    cfg = load_config(None, robot="arm1")
    seen = exposure(_conf('{mode: "peer", listen: {endpoints: ["tcp/0.0.0.0:7447"]}}'))
    block = startup_block(cfg, "/dev/null", True, 0, None, seen)
    assert "WARNING" in block and "tcp/0.0.0.0:7447" in block and "anyone" in block
    behind = exposure(zenoh.Config.from_file(str(DEPLOY / "daemon-arm1.json5")))
    block = startup_block(cfg, "/dev/null", True, 0, None, behind)
    assert "WARNING" not in block and "logs in as 'arm1'" in block and "client" in block

"""TLS on loopback with certificates the test makes (tests/certs.py): a router over mutual
TLS (deploy/router-tls.json5: every session shows a certificate of the lab's CA, its common
name is its role's login), and a daemon that takes mutual-TLS clients itself, whose journal
then names the certificate's holder.

    .venv/bin/python -m pytest tests/test_tls.py -v
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from daemon.wire.client import Client, NoDaemon
from tests.certs import make_ca, make_cert
from tests.conftest import STARTUP_S, Watch, free_port, wait_for
from tests.fixtures_lab import DEPLOY, LabRig, derived, endpoint, lab_rig, router

pytestmark = pytest.mark.process  # starts processes, ptys or Zenoh sessions

LOGINS = ("router", "arm1", "arm2", "alice", "olga")


@dataclass
class Pki:
    folder: Path
    ca: Path
    other_ca: Path  # a CA nobody here trusts, with its own "alice"

    def cert(self, name: str, folder: Path | None = None) -> tuple[str, str]:
        f = folder or self.folder
        return str(f / f"{name}.pem"), str(f / f"{name}.key")

    def client_config(self, tmp: Path, name: str | None, connect: str, **tls: object) -> Path:
        """deploy/operator-tls.json5 with `name`'s certificate (None: none at all)."""
        changes: dict[str, object] = {
            "connect/endpoints": [connect],
            "transport/link/tls/root_ca_certificate": str(self.ca),
        }
        pem, key = self.cert(name) if name else (None, None)
        changes["transport/link/tls/connect_certificate"] = pem
        changes["transport/link/tls/connect_private_key"] = key
        changes |= {f"transport/link/tls/{k}": v for k, v in tls.items()}
        path = tmp / f"{name}-tls-{connect.rsplit(':', 1)[1]}.json5"
        path.write_text(derived(DEPLOY / "operator-tls.json5", changes))
        return path


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    folder = tmp_path_factory.mktemp("pki")
    ca = make_ca(folder)
    for name in LOGINS:
        make_cert(ca, folder, name)
    other = make_ca(folder / "other", "another CA")
    make_cert(other, folder / "other", "alice")
    return Pki(folder, ca.pem, other.pem)


@pytest.fixture(scope="module")
def tls_lab(
    tmp_path_factory: pytest.TempPathFactory, pki: Pki
) -> Iterator[tuple[Path, str, LabRig]]:
    tmp = tmp_path_factory.mktemp("tls")
    at = endpoint(free_port(), "tls")
    pem, key = pki.cert("router")
    conf = derived(
        DEPLOY / "router-tls.json5",
        {
            "listen/endpoints": [at],
            "transport/link/tls/root_ca_certificate": str(pki.ca),
            "transport/link/tls/listen_certificate": pem,
            "transport/link/tls/listen_private_key": key,
        },
    )
    via = at.replace("127.0.0.1", "localhost")  # a name the router's certificate names
    daemon_conf = pki.client_config(tmp, "arm1", via).read_text()
    with router(tmp, "router-tls", conf, at), lab_rig(tmp, "arm1", via, daemon_conf) as rig:
        yield tmp, via, rig


def test_roles_from_certificates_behind_a_mutual_tls_router(
    tls_lab: tuple[Path, str, LabRig], pki: Pki
) -> None:
    tmp, via, _ = tls_lab
    with Client(config_file=pki.client_config(tmp, "alice", via)) as alice:
        assert alice.wait_alive(STARTUP_S)
        watch = Watch(alice)
        wait_for(lambda: watch.mode() not in (None, "disconnected"), 10, "the controller")
        assert alice.request_json("cmd/home")["ok"]
        watch.wait_mode("idle", 15)
        with Client(config_file=pki.client_config(tmp, "olga", via)) as olga:
            assert olga.wait_alive(5)
            with pytest.raises(NoDaemon):
                olga.request_json("cmd/jog", {"joint": "base", "delta_deg": 2}, timeout=2.0)
            assert olga.request_json("cmd/estop")["ok"]
            watch.wait_mode("estop", 2)
        assert alice.request_json("cmd/reset")["ok"]


def test_no_certificate_or_another_cas_cannot_connect(
    tls_lab: tuple[Path, str, LabRig], pki: Pki
) -> None:
    tmp, via, _ = tls_lab
    pem, key = pki.cert("alice", pki.folder / "other")
    for config in (
        pki.client_config(tmp, None, via),
        pki.client_config(tmp, "mallory", via, connect_certificate=pem, connect_private_key=key),
    ):
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            Client(config_file=config)


def test_a_daemon_taking_mutual_tls_clients_journals_the_certificates_name(
    tmp_path: Path, pki: Pki
) -> None:
    """Linked to the daemon directly, Zenoh tells it who the querier authenticated as: the
    journal's requester has the certificate's common name beside the session's Zenoh id."""
    at = endpoint(free_port(), "tls")
    pem, key = pki.cert("arm2")
    conf = derived(
        DEPLOY / "operator-tls.json5",
        {
            "mode": "peer",
            "connect/endpoints": [],
            "listen/endpoints": [at],
            "transport/link/tls/root_ca_certificate": str(pki.ca),
            "transport/link/tls/listen_certificate": pem,
            "transport/link/tls/listen_private_key": key,
            "transport/link/tls/connect_certificate": None,
            "transport/link/tls/connect_private_key": None,
        },
    )
    via = at.replace("127.0.0.1", "localhost")
    with lab_rig(tmp_path, "arm2", via, conf) as rig:
        config = pki.client_config(tmp_path, "alice", via)
        # a Zenoh client fails at once while nothing listens yet: until the daemon does
        alice = wait_for(lambda: _try_client("arm2", config), 20, "the daemon's tls listener")
        with alice:
            assert alice.wait_alive(STARTUP_S)
            assert alice.request_json("cmd/estop")["ok"]

            def estops() -> list[dict[str, object]]:
                return [
                    r for r in rig.journal_records()
                    if r.get("kind") == "request" and r.get("key") == "cmd/estop"
                ]  # fmt: skip

            found = wait_for(estops, 5, "the e-stop in the journal")
            assert found[0]["requester"] == {"user": "alice", "zid": alice.zid}, found


def _try_client(robot: str, config: Path) -> Client | None:
    try:
        return Client(robot, config_file=config)
    except zenoh.ZError:
        return None

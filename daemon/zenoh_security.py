"""What a Zenoh config exposes, read from the config itself (docs/security.md): the endpoints
it listens on, which of them reach beyond this machine, and whether Zenoh authenticates
whoever connects there. `labvolt daemon` and `labvolt router` refuse (or, with --insecure,
warn loudly about) a listener beyond loopback that lets anyone in.

Zenoh authenticates an incoming session with user/password (`transport.auth.usrpwd` with a
`dictionary_file`: a `user`/`password` alone are only the credentials this node presents)
or, on `tls/` and `quic/` endpoints, with a client certificate (`enable_mtls`). Nothing here
checks credentials itself: Zenoh does, this only reads whether it was asked to.
"""

from __future__ import annotations

import ipaddress
import json
from dataclasses import dataclass
from typing import Any

import zenoh

CERT_PROTOCOLS = ("tls", "quic")  # where enable_mtls authenticates the connecting side


@dataclass(frozen=True)
class Exposure:
    mode: str
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    usrpwd_dictionary: str | None  # incoming sessions must log in (user:password lines)
    mtls: bool  # tls/quic listeners ask for a certificate signed by root_ca_certificate
    access_control: bool
    default_permission: str | None
    login: str | None = None  # the user this node logs in as where it connects (usrpwd)
    certificate: bool = False  # it presents a client certificate where it connects (TLS)

    def unauthenticated_beyond_loopback(self) -> list[str]:
        """Listen endpoints that another machine can reach and where nobody must log in."""
        return [e for e in self.listen if not is_loopback(e) and not self.authenticates(e)]

    def authenticates(self, endpoint: str) -> bool:
        if self.usrpwd_dictionary:
            return True
        return self.mtls and protocol(endpoint) in CERT_PROTOCOLS

    def auth_words(self) -> str:
        """How incoming sessions are authenticated, for a start-up line."""
        ways = []
        if self.usrpwd_dictionary:
            ways.append(f"user/password ({self.usrpwd_dictionary})")
        if self.mtls:
            ways.append("client certificates (mutual TLS)")
        if self.listen and not ways:
            ways.append("nobody logs in here")
        if self.login:
            ways.append(f"logs in as {self.login!r}")
        if self.certificate:
            ways.append("presents a client certificate")
        return ", ".join(ways) if ways else "none"

    def acl_words(self) -> str:
        if not self.access_control:
            return "off: whoever connects may do everything"
        return f"on (default {self.default_permission or 'deny'})"


def exposure(conf: zenoh.Config) -> Exposure:
    """Read what `conf` listens on and how it authenticates (Zenoh's own defaults applied:
    a peer or router with no `listen` listens on every interface)."""
    mode = _get(conf, "mode") or "peer"
    tls = _get(conf, "transport/link/tls") or {}
    usrpwd = _get(conf, "transport/auth/usrpwd") or {}
    acl = _get(conf, "access_control") or {}
    return Exposure(
        mode=mode,
        listen=tuple(_for_mode(_get(conf, "listen/endpoints"), mode)) if mode != "client" else (),
        connect=tuple(_for_mode(_get(conf, "connect/endpoints"), mode)),
        usrpwd_dictionary=usrpwd.get("dictionary_file") or None,
        mtls=bool(tls.get("enable_mtls")),
        access_control=bool(acl.get("enabled")),
        default_permission=acl.get("default_permission"),
        login=usrpwd.get("user") or None,
        certificate=bool(tls.get("connect_certificate")),
    )


def protocol(endpoint: str) -> str:
    return endpoint.split("/", 1)[0].lower()


def is_loopback(endpoint: str) -> bool:
    """Whether only this machine can reach `endpoint` (a loopback address or a unix socket).

    A host name counts as reachable from outside (it may resolve to anything), and so do
    0.0.0.0 and [::], which listen on every interface."""
    proto, _, rest = endpoint.partition("/")
    if proto.lower().startswith("unixsock"):
        return True
    address = rest.split("#", 1)[0].split("?", 1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    host = host.strip("[]")
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _get(conf: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(conf.get_json(key))
    except (zenoh.ZError, ValueError, TypeError):
        return None


def _for_mode(value: Any, mode: str) -> list[str]:
    """Endpoint lists may be one list or one per mode ({router: [...], peer: [...]})."""
    if isinstance(value, dict):
        value = value.get(mode) or []
    return [str(v) for v in value] if isinstance(value, list) else []

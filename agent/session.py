"""The Zenoh session configuration of every process of the swarm, built in one place
(model: zenoh-python's ``examples/common``), and the wait for a router.

Configured explicitly, never left to Zenoh's defaults (which listen on every interface and
scout by UDP multicast): multicast scouting and gossip off, shared memory off (so that a
kernel impairment on the sockets is never bypassed), only the given endpoints. A client
connecting to a router waits for it (``timeout_ms = -1``) instead of failing at once.

Authentication and access control (``security``): a client gives its user name and password
(:mod:`agent.credentials`); a router checks them against its dictionary file and enforces
the run's access rules (:mod:`protocol.access`). Without them a session neither gives nor
asks for anything: the trusted bench of ``--insecure``. TLS (``security.tls``,
:mod:`agent.certificates`) is for the ``tls/`` endpoints of links that leave a host: a
session checks the other end's certificate against the run's authority, and a router shows
its own and asks for the other router's (mutual TLS).
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agent.certificates import TlsFiles
from agent.credentials import Credentials

MODES = ("peer", "client", "router")
ROUTER_TIMEOUT_HELP = "wait for the router's port to accept connections before failing [s]"


@dataclass(frozen=True)
class Security:
    """What a session proves and enforces: ``credentials`` (its own identity, for a client
    or a router that connects to another), ``users_file`` (a router's dictionary of
    accepted identities), ``access`` (a router's ``access_control`` block) and ``tls``
    (the authority, and a router's own certificate, for ``tls/`` links)."""

    credentials: Credentials | None = None
    users_file: Path | None = None
    access: dict[str, Any] | None = None
    tls: TlsFiles | None = None


def tls_block(tls: TlsFiles) -> dict[str, Any]:
    """Zenoh's ``transport.link.tls`` for ``tls``: the authority to check the other end
    by; with a certificate, the same one to listen and to connect with, and mutual TLS (the
    other end must show a certificate of the authority too)."""
    out: dict[str, Any] = {"root_ca_certificate": str(tls.ca), "verify_name_on_connect": True}
    if tls.cert is not None and tls.key is not None:
        out |= {
            "listen_certificate": str(tls.cert),
            "listen_private_key": str(tls.key),
            "connect_certificate": str(tls.cert),
            "connect_private_key": str(tls.key),
            "enable_mtls": True,
        }
    return out


def config_dict(
    mode: str,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    *,
    lease_ms: int | None = None,
    security: Security | None = None,
    connect_timeout_ms: int = -1,
) -> dict[str, Any]:
    """The session's whole configuration as a plain dict (JSON-serialisable).
    ``connect_timeout_ms``: how long opening the session waits for ``connect`` (-1: for
    ever; a router that refuses the credentials looks the same as one that is down)."""
    if mode not in MODES:
        raise ValueError(f"mode: must be peer, client or router, got {mode!r}")
    cfg: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}},
    }
    if connect or mode == "router":
        cfg["connect"] = {
            "endpoints": list(connect),
            "timeout_ms": int(connect_timeout_ms),
            "exit_on_failure": False,
        }
    if listen or mode != "client":
        cfg["listen"] = {"endpoints": list(listen)}
    if lease_ms is not None:
        cfg["transport"]["link"] = {"tx": {"lease": int(lease_ms)}}
    if security is not None:
        usrpwd: dict[str, str] = {}
        if security.credentials is not None:
            usrpwd |= security.credentials.usrpwd()
        if security.users_file is not None:
            if mode == "client":
                raise ValueError("security.users_file: only a router or a peer checks users")
            usrpwd["dictionary_file"] = str(security.users_file)
        if usrpwd:
            cfg["transport"]["auth"] = {"usrpwd": usrpwd}
        if security.access is not None:
            if mode == "client":
                raise ValueError("security.access: only a router or a peer enforces access")
            cfg["access_control"] = security.access
        if security.tls is not None:
            cfg["transport"].setdefault("link", {})["tls"] = tls_block(security.tls)
    return cfg


def zenoh_config(
    mode: str,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    *,
    lease_ms: int | None = None,
    security: Security | None = None,
    connect_timeout_ms: int = -1,
):  # -> zenoh.Config (imported here: the router's health check runs without zenoh)
    import zenoh

    cfg = config_dict(
        mode,
        connect,
        listen,
        lease_ms=lease_ms,
        security=security,
        connect_timeout_ms=connect_timeout_ms,
    )
    return zenoh.Config.from_json5(json.dumps(cfg))


class RouterUnreachableError(RuntimeError):
    """No endpoint to connect to answered in time; the message names the setting."""


#: Zenoh's link protocols that run over one TCP connection (a port a health check can try).
TCP_PROTOCOLS = ("tcp", "tls")


def tcp_address(endpoint: str) -> tuple[str, int]:
    """``tcp/HOST:PORT`` or ``tls/HOST:PORT`` (HOST may be ``[v6]``) -> (host, port);
    wildcards map to loopback. ValueError for anything else."""
    proto, sep, addr = endpoint.partition("/")
    if not sep or proto not in TCP_PROTOCOLS:
        raise ValueError(f"not a tcp or tls endpoint: {endpoint!r}")
    addr = addr.split("#", 1)[0].split("?", 1)[0]  # drop endpoint metadata/config
    host, sep, port = addr.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"endpoint has no port: {endpoint!r}")
    host = host.strip("[]")
    if host in ("", "0.0.0.0"):
        host = "127.0.0.1"
    elif host == "::":
        host = "::1"
    return host, int(port)


def wait_for_router(endpoints: Sequence[str], timeout_s: float, setting: str) -> None:
    """Return once one TCP endpoint of ``endpoints`` accepts a connection; raise
    RouterUnreachableError naming ``setting`` and the endpoints after ``timeout_s``.
    Endpoints of other protocols than tcp and tls are not checked (Zenoh will wait)."""
    where = setting if "=" in setting else f"{setting}={','.join(endpoints)!r}"
    tcp = []
    for ep in endpoints:
        if ep.partition("/")[0] not in TCP_PROTOCOLS:
            return
        try:
            tcp.append(tcp_address(ep))
        except ValueError:
            raise RouterUnreachableError(f"{where}: {ep!r} has no port") from None
    if not tcp:
        return
    deadline = time.monotonic() + timeout_s
    why = ""
    while True:
        for host, port in tcp:
            try:
                with socket.create_connection((host, port), timeout=2.0):
                    return
            except OSError as e:
                why = f"{host}:{port}: {e.strerror or e}"
        if time.monotonic() >= deadline:
            raise RouterUnreachableError(
                f"{where}: the router cannot be reached within {timeout_s:g} s ({why})"
            )
        time.sleep(0.5)

"""The Zenoh session configuration of every process of the swarm, built in one place
(model: zenoh-python's ``examples/common``), and the wait for a router.

Configured explicitly, never left to Zenoh's defaults (which listen on every interface and
scout by UDP multicast): multicast scouting and gossip off, shared memory off (so that a
kernel impairment on the sockets is never bypassed), only the given endpoints. A client
connecting to a router waits for it (``timeout_ms = -1``) instead of failing at once.
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Sequence
from typing import Any

MODES = ("peer", "client", "router")
ROUTER_TIMEOUT_HELP = "wait for the router's port to accept connections before failing [s]"


def config_dict(
    mode: str,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    *,
    lease_ms: int | None = None,
) -> dict[str, Any]:
    """The session's whole configuration as a plain dict (JSON-serialisable)."""
    if mode not in MODES:
        raise ValueError(f"mode: must be peer, client or router, got {mode!r}")
    cfg: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}},
    }
    if connect or mode == "router":
        cfg["connect"] = {"endpoints": list(connect), "timeout_ms": -1, "exit_on_failure": False}
    if listen or mode != "client":
        cfg["listen"] = {"endpoints": list(listen)}
    if lease_ms is not None:
        cfg["transport"]["link"] = {"tx": {"lease": int(lease_ms)}}
    return cfg


def zenoh_config(
    mode: str,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    *,
    lease_ms: int | None = None,
):  # -> zenoh.Config (imported here: the router's health check runs without zenoh)
    import zenoh

    return zenoh.Config.from_json5(
        json.dumps(config_dict(mode, connect, listen, lease_ms=lease_ms))
    )


class RouterUnreachableError(RuntimeError):
    """No endpoint to connect to answered in time; the message names the setting."""


def tcp_address(endpoint: str) -> tuple[str, int]:
    """``tcp/HOST:PORT`` (HOST may be ``[v6]``) -> (host, port); wildcards map to loopback.
    ValueError for anything else."""
    proto, sep, addr = endpoint.partition("/")
    if not sep or proto != "tcp":
        raise ValueError(f"not a tcp endpoint: {endpoint!r}")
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
    Endpoints of other protocols are not checked (Zenoh will wait for them)."""
    where = setting if "=" in setting else f"{setting}={','.join(endpoints)!r}"
    tcp = []
    for ep in endpoints:
        if ep.partition("/")[0] != "tcp":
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

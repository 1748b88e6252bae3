"""The swarm's Zenoh router, as its own process (compose's `router` service).

    python -m coordinator.runtime.router --listen tcp/0.0.0.0:7447 [--connect tcp/other:7447 ...]
        [--users USERS.txt --access ACCESS.json [--credentials ROUTER.json]]
        [--tls-ca CA.pem [--tls-cert ROUTER.pem --tls-key ROUTER.key]]
    python -m coordinator.runtime.router --health [--endpoint tcp/127.0.0.1:7447]

The configuration is the swarm's one session configuration (:mod:`agent.session`) in router
mode with the listen and connect endpoints given here; other routers given with --connect
are retried in the background until they answer.

With ``--users`` the router admits only the identities of that dictionary (Zenoh's
``user:password`` lines, :mod:`agent.credentials`); with ``--access`` it enforces that
``access_control`` block (:func:`protocol.access.access_control`, written by the launcher);
``--credentials`` is its own identity towards the routers it connects to. With ``--tls-*``
(:mod:`agent.certificates`) its ``tls/`` endpoints show that certificate and ask the other
end for one of the same authority (mutual TLS), on the links it listens on and those it
opens.

Logs are JSON lines on stdout in the swarm's one log schema (:mod:`agent.jsonlog`, source
``router``): ``router_up`` with the endpoints and the router's id, ``transport_opened`` /
``transport_closed`` per client/peer/router session, ``router_stopping`` and
``router_down`` (``router_failed``, ``transport_error`` at level error). The process runs
until SIGTERM or SIGINT, and closes its session on every way out.

With ``--log-denials`` every message the access rules refuse on its way in is logged once
per (user, kind, key) as ``access_denied`` (:mod:`coordinator.runtime.denials`), with
``access_denied_total`` (every one, counted) when the router stops.

--health checks, without Zenoh, that the listen port accepts TCP connections (exit 0) or
not (exit 1): cheap enough for a container health check every second.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from agent.certificates import TlsFiles
from agent.credentials import CredentialsError
from agent.credentials import load as load_credentials
from agent.envsettings import ArgumentParser, version
from agent.jsonlog import JsonLog
from agent.session import Security, tcp_address, zenoh_config
from coordinator.runtime.denials import DENIAL_FILTER, DenialLog

DEFAULT_ENDPOINT = "tcp/0.0.0.0:7447"
DEFAULT_HEALTH_ENDPOINT = "tcp/127.0.0.1:7447"


_LOCK = threading.Lock()
_OUT: list[Any] = []  # where log() writes instead of sys.stdout (--log-denials)


def log(event: str, **fields: Any) -> None:
    """Write one line of the log schema to stdout (the one at the time of the call)."""
    with _LOCK:
        JsonLog(None, "router", echo=_OUT[-1] if _OUT else sys.stdout).event(event, **fields)


def health(endpoint: str, timeout: float = 1.0) -> int:
    """0 if the endpoint accepts a TCP connection within `timeout`, else 1."""
    try:
        host, port = tcp_address(endpoint)
        with socket.create_connection((host, port), timeout=timeout):
            return 0
    except (OSError, ValueError) as exc:
        print(f"unhealthy: {endpoint}: {exc}", file=sys.stderr)
        return 1


def security_from_files(
    users: Path | None,
    access: Path | None,
    credentials: Path | None,
    tls: TlsFiles | None = None,
) -> Security | None:
    """The router's :class:`agent.session.Security` from its files (None: none given);
    ValueError naming the option and the file if one cannot be used."""
    if users is None and access is None and credentials is None and tls is None:
        return None
    if tls is not None:
        for option, path in (
            ("--tls-ca", tls.ca),
            ("--tls-cert", tls.cert),
            ("--tls-key", tls.key),
        ):
            if path is not None and not path.is_file():
                raise ValueError(f"{option} {path}: no such file")
    if access is not None and users is None:
        raise ValueError(f"--access {access}: needs --users (rules name authenticated users)")
    acl = None
    if access is not None:
        try:
            acl = json.loads(access.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"--access {access}: {e}") from None
        if not isinstance(acl, dict) or not isinstance(acl.get("rules"), list):
            raise ValueError(f"--access {access}: not an access_control block (no rules list)")
    if users is not None and not users.is_file():
        raise ValueError(f"--users {users}: no such file")
    cred = None
    if credentials is not None:
        try:
            cred = load_credentials(credentials)
        except CredentialsError as e:
            raise ValueError(f"--credentials: {e}") from None
    return Security(credentials=cred, users_file=users, access=acl, tls=tls)


def run(
    listen: Sequence[str],
    connect: Sequence[str],
    lease_ms: int | None = None,
    security: Security | None = None,
    log_denials: bool = False,
) -> int:
    import zenoh

    denials = None
    if log_denials:
        denials = DenialLog(
            lambda d: log("access_denied", user=d.user, action=d.action, key=d.key)
        ).start()
        _OUT.append(denials)  # Zenoh's log (stdout) goes through it, and so must ours
        os.environ["RUST_LOG"] = f"{os.environ.get('RUST_LOG') or 'warn'},{DENIAL_FILTER}"
    zenoh.init_log_from_env_or("warn")
    stop = threading.Event()
    got: list[str] = []

    def on_signal(signum: int, _frame: Any) -> None:
        got.append(signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    session = None
    try:
        conf = zenoh_config("router", connect, listen, lease_ms=lease_ms, security=security)
        session = zenoh.open(conf)

        def on_transport(event: Any) -> None:  # runs on a zenoh thread
            try:
                t = event.transport
                kind = str(event.kind).rsplit(".", 1)[-1].upper()  # SampleKind PUT/DELETE
                log(
                    "transport_" + ("closed" if kind == "DELETE" else "opened"),
                    zid=str(t.zid),
                    whatami=str(t.whatami).rsplit(".", 1)[-1].lower(),
                )
            except Exception as exc:  # never let logging break the router
                log("transport_error", error=repr(exc))

        # Keep the reference: the listener lives as long as this object.
        listener = session.info.declare_transport_events_listener(on_transport)
        log(
            "router_up",
            zid=str(session.info.zid()),
            listen=list(listen),
            connect=list(connect),
            lease_ms=lease_ms,
            authentication=security is not None and security.users_file is not None,
            access_control=security is not None and security.access is not None,
            tls=security is not None and security.tls is not None,
        )
        while not stop.wait(1.0):
            pass
        del listener
        if denials is not None:
            log("access_denied_total", refused=denials.totals())
        log("router_stopping", signal=got[0] if got else None)
        return 0
    except Exception as exc:
        log("router_failed", error=repr(exc))
        return 1
    finally:
        if session is not None:
            session.close()
            log("router_down")
        if denials is not None:
            denials.stop()
            _OUT.remove(denials)
        for s, handler in previous.items():
            signal.signal(s, handler)


def main(argv: Sequence[str] | None = None) -> int:
    p = ArgumentParser(
        prog="python -m coordinator.runtime.router",
        description="the swarm's Zenoh router (compose's router service)",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s (gbp-swarm) {version()}")
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default: {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to connect to, repeatable (retried until it answers)",
    )
    p.add_argument(
        "--lease-ms",
        type=int,
        default=None,
        help="transport lease [ms]: how fast a frozen peer is declared gone (default: none, "
        "zenoh's 10000)",
    )
    p.add_argument(
        "--users",
        type=Path,
        default=None,
        help="admit only these identities: a user:password dictionary, mode 600 (default: anyone)",
    )
    p.add_argument(
        "--access",
        type=Path,
        default=None,
        help="enforce this access_control block, a JSON file; needs --users (default: none)",
    )
    p.add_argument(
        "--credentials",
        type=Path,
        default=None,
        help="its own identity towards the routers of --connect (default: none)",
    )
    p.add_argument(
        "--tls-ca",
        type=Path,
        default=None,
        help="the run's certificate authority (PEM) that the other end of a tls/ link must "
        "show a certificate of (default: no tls/ links)",
    )
    p.add_argument("--tls-cert", type=Path, default=None, help="its own certificate (PEM)")
    p.add_argument("--tls-key", type=Path, default=None, help="its own private key (PEM)")
    p.add_argument(
        "--log-denials",
        action="store_true",
        help="log every kind of message the access rules refuse, per user and key (costs "
        "the router a trace line per message)",
    )
    p.add_argument(
        "--health",
        action="store_true",
        help="only check that the endpoint accepts TCP connections; exit 0 or 1",
    )
    p.add_argument(
        "--endpoint",
        default=None,
        help=f"endpoint for --health (default: the first --listen, else {DEFAULT_HEALTH_ENDPOINT})",
    )
    p.add_argument("--timeout", type=float, default=1.0, help="--health: wait at most [s]")
    args = p.parse_args(argv)
    listen = args.listen or [DEFAULT_ENDPOINT]
    if args.health:
        endpoint = args.endpoint or (args.listen[0] if args.listen else DEFAULT_HEALTH_ENDPOINT)
        return health(endpoint, args.timeout)
    try:
        tls = None
        if args.tls_ca is not None:
            tls = TlsFiles(args.tls_ca, args.tls_cert, args.tls_key)
        elif args.tls_cert is not None or args.tls_key is not None:
            raise ValueError("--tls-cert/--tls-key: need --tls-ca (the authority to check by)")
        security = security_from_files(args.users, args.access, args.credentials, tls)
    except ValueError as e:
        p.error(str(e))
    if args.log_denials and (security is None or security.access is None):
        p.error("--log-denials: needs --access (there is nothing to refuse without rules)")
    return run(listen, args.connect, args.lease_ms, security, log_denials=args.log_denials)


if __name__ == "__main__":
    sys.exit(main())

"""Two sites, live: two router processes (``python -m coordinator.runtime.router``) joined by
a mutual-TLS link (:mod:`agent.certificates`), each enforcing the run's access rules on its
own clients, relaying the other site's messages (:func:`protocol.access.router_rules`).

Real Zenoh on loopback: a robot at one site reaches a robot and the coordinator at the
other, a robot's forgery stops at its own router, a router whose certificate is not of the
run's authority is not let in, and a plain TCP session cannot open a TLS endpoint.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

import protocol as P
from agent import credentials as C
from agent.certificates import TlsFiles, common_name
from agent.session import Security, config_dict, zenoh_config
from coordinator.runtime.launcher import free_port
from protocol.access import access_control, router_user

RUN = "sites"


def start_router(
    listen: list[str], rc: C.RunCredentials, tls: TlsFiles, connect: str | None = None
) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "coordinator.runtime.router"]
    for ep in listen:
        cmd += ["--listen", ep]
    cmd += ["--users", str(rc.users_file), "--access", str(rc.access_file)]
    cmd += ["--tls-ca", str(tls.ca), "--tls-cert", str(tls.cert), "--tls-key", str(tls.key)]
    if connect is not None:
        cmd += ["--connect", connect, "--credentials", str(rc.router(1))]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    up = json.loads(proc.stdout.readline())
    assert up["event"] == "router_up", up
    assert up["fields"]["tls"] is True and up["fields"]["access_control"] is True
    return proc


class Sites:
    """Router A (site a: tcp for its clients, tls for the backbone) and router B (site b,
    connecting to A over tls), and the clients opened on them."""

    def __init__(self, tmp: Path, b_tls: TlsFiles | None = None) -> None:
        self.rc = C.make(tmp / "cred", 3, run=RUN, sites=2)
        self.a = f"tcp/127.0.0.1:{free_port()}"
        self.backbone = f"tls/localhost:{free_port()}"
        self.b = f"tcp/127.0.0.1:{free_port()}"
        self.procs = [start_router([self.a, self.backbone], self.rc, self.rc.tls(0))]
        self.procs.append(
            start_router([self.b], self.rc, b_tls or self.rc.tls(1), connect=self.backbone)
        )
        self.sessions: list[Any] = []

    def client(self, endpoint: str, who: Path) -> Any:
        sec = Security(credentials=C.load(who))
        s = zenoh.open(
            zenoh_config("client", (endpoint,), (), security=sec, connect_timeout_ms=5000)
        )
        self.sessions.append(s)
        return s

    def close(self) -> None:
        for s in self.sessions:
            s.close()
        for p in self.procs:
            p.terminate()
            p.wait(20)


@pytest.fixture
def sites(tmp_path: Path) -> Iterator[Callable[..., Sites]]:
    made: list[Sites] = []

    def make(**kw: Any) -> Sites:
        made.append(Sites(tmp_path, **kw))
        return made[-1]

    yield make
    for s in made:
        s.close()


def until(pred: Callable[[], bool], act: Callable[[], None], timeout: float) -> bool:
    """Repeat ``act`` every 0.2 s until ``pred`` holds (True) or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        act()
        time.sleep(0.2)
        if pred():
            return True
    return pred()


def test_certificates_name_each_router_and_are_private(tmp_path: Path) -> None:
    rc = C.make(tmp_path / "c", 2, run=RUN, sites=2)
    for site in (0, 1):
        t = rc.tls(site)
        assert common_name(t.cert) == router_user(site)
        for f in (t.ca, t.cert, t.key):
            assert f.stat().st_mode & 0o777 == 0o600
    users = rc.users_file.read_text().splitlines()
    assert {u.split(":")[0] for u in users} >= {"router-a", "router-b", "robot-0", "robot-1"}
    acl = access_control(RUN, 2, sites=2)
    by_cn = [s for s in acl["subjects"] if "cert_common_names" in s]
    assert [s["cert_common_names"] for s in by_cn] == [["router-a"], ["router-b"]]
    cfg = config_dict("router", (), ("tls/localhost:1",), security=Security(tls=rc.tls(0)))
    tls = cfg["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == str(rc.tls(0).ca)
    with pytest.raises(ValueError, match="cert and key go together"):
        TlsFiles(rc.tls(0).ca, rc.tls(0).cert, None)


def test_two_sites_relay_over_mutual_tls_and_keep_the_rules(sites) -> None:
    """Robot 1 at site b reaches robot 0's inbox and the coordinator at site a; its
    forgery of robot 2's state, and its eavesdropping on robot 0's inbox, go nowhere; the
    coordinator's control reaches site b."""
    s = sites()
    rc = s.rc
    coord, r0 = s.client(s.a, rc.coordinator), s.client(s.a, rc.robot(0))
    r1 = s.client(s.b, rc.robot(1))
    r2 = s.client(s.a, rc.robot(2))
    inbox0: list[str] = []
    states: list[str] = []
    ctl1: list[str] = []
    stolen: list[str] = []
    r0.declare_subscriber(P.gbp_inbox(RUN, 0), lambda m: inbox0.append(str(m.key_expr)))
    coord.declare_subscriber(P.state_wildcard(RUN), lambda m: states.append(str(m.key_expr)))
    r1.declare_subscriber(P.ctl_wildcard(RUN), lambda m: ctl1.append(str(m.key_expr)))
    r1.declare_subscriber(P.gbp_inbox(RUN, 0), lambda m: stolen.append(str(m.key_expr)))
    # The backbone comes up while B retries: wait until robot 1's batch crosses it.
    assert until(lambda: bool(inbox0), lambda: r1.put(P.gbp_key(RUN, 0, 1), b"b"), 20.0)
    assert until(lambda: bool(ctl1), lambda: coord.put(P.ctl_key(RUN, "stop"), b"s"), 10.0)
    r1.put(P.state_key(RUN, 1), b"mine")
    r1.put(P.state_key(RUN, 2), b"forged")
    r2.put(P.gbp_key(RUN, 0, 2), b"for robot 0 only")
    time.sleep(1.0)
    assert set(inbox0) == {P.gbp_key(RUN, 0, 1), P.gbp_key(RUN, 0, 2)}
    assert states == [P.state_key(RUN, 1)]
    assert set(ctl1) == {P.ctl_key(RUN, "stop")}
    # A session hears its own puts locally; robot 2's batch to robot 0 never reaches it.
    assert set(stolen) == {P.gbp_key(RUN, 0, 1)}


def test_a_router_of_another_authority_is_not_let_in(sites, tmp_path: Path) -> None:
    """Router B with a certificate named router-b but signed by an authority of its own:
    router A refuses the TLS link, so nothing of site b reaches site a."""
    other = C.make(tmp_path / "other", 3, run=RUN, sites=2)
    s = sites(b_tls=other.tls(1))
    r0 = s.client(s.a, s.rc.robot(0))
    r1 = s.client(s.b, s.rc.robot(1))
    inbox0: list[str] = []
    r0.declare_subscriber(P.gbp_inbox(RUN, 0), lambda m: inbox0.append(str(m.key_expr)))
    assert not until(lambda: bool(inbox0), lambda: r1.put(P.gbp_key(RUN, 0, 1), b"b"), 6.0)


def test_a_plain_session_cannot_open_a_tls_endpoint(sites) -> None:
    s = sites()
    plain_to_tls = "tcp/" + s.backbone.partition("/")[2]
    sec = Security(credentials=C.load(s.rc.robot(0)))
    with pytest.raises(zenoh.ZError):
        zenoh.open(
            zenoh_config("client", (plain_to_tls,), (), security=sec, connect_timeout_ms=3000)
        )

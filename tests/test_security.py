"""Authentication and access control: the credentials of a run, the router's rules, and a
live attack on a running swarm by a process that holds robot 5's credentials (and one
that holds none).

The attacks go through a real router (the launcher's, with the run's dictionary and
access rules) while the lockstep runs; the run's estimates must equal the in-process
run's exactly.
"""

from __future__ import annotations

import json
import os
import stat
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

import protocol as P
from agent import credentials as C
from agent.session import Security, config_dict, zenoh_config
from coordinator.runs.inproc import run_gbp
from coordinator.runtime.launcher import run_emulator
from protocol.access import access_control, robot_of_user, robot_user
from tests.test_emulator import assert_same_estimates, config


def test_credentials_are_fresh_private_files(tmp_path):
    rc = C.make(tmp_path / "cred", 3)
    assert stat.S_IMODE(os.stat(rc.folder).st_mode) == 0o700
    files = sorted(p.name for p in rc.folder.iterdir())
    assert files == [
        "coordinator.json", "operator.json", "robot-0.json", "robot-1.json", "robot-2.json",
        "users.txt",
    ]  # fmt: skip
    for p in rc.folder.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    creds = [C.load(rc.robot(i)) for i in range(3)]
    assert [c.user for c in creds] == ["robot-0", "robot-1", "robot-2"]
    assert [c.robot for c in creds] == [0, 1, 2]
    assert len({c.password for c in creds}) == 3 and all(len(c.password) >= 40 for c in creds)
    lines = rc.users_file.read_text().splitlines()
    assert f"robot-1:{creds[1].password}" in lines and len(lines) == 5
    again = C.make(tmp_path / "cred", 3)  # a new run: new passwords
    assert C.load(again.robot(1)).password != creds[1].password


@pytest.mark.parametrize(
    "content, mode, needle",
    [
        ('{"user": "robot-1", "password": "x"}', 0o644, "mode 644"),
        ("not json", 0o600, "not JSON"),
        ('{"user": "robot-1"}', 0o600, "password: expected a non-empty string"),
        ('{"user": "a:b", "password": "x"}', 0o600, "user: expected a non-empty string"),
        ("[1]", 0o600, "expected an object, got list"),
    ],
)
def test_bad_credentials_files_are_refused_by_name(tmp_path, content, mode, needle):
    p = tmp_path / "c.json"
    p.write_text(content)
    os.chmod(p, mode)
    with pytest.raises(C.CredentialsError, match=needle) as e:
        C.load(p)
    assert str(p) in str(e.value)


def test_agent_refuses_credentials_that_are_not_a_robots(tmp_path, capsys):
    from agent.node import parse_args

    rc = C.make(tmp_path / "cred", 2)
    with pytest.raises(SystemExit):
        parse_args(["--credentials", str(rc.operator)])
    assert "user 'operator' is not a robot's" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["--credentials", str(rc.robot(1)), "--want-id", "0"])
    assert "the credentials are robot 1's" in capsys.readouterr().err
    cfg = parse_args(["--credentials", str(rc.robot(1)), "--run", "x"])
    assert cfg.join_key == "swarm/x/ctl/join/1"
    assert cfg.credentials is not None and cfg.credentials.robot == 1


def test_user_names_and_rules():
    assert robot_user(12) == "robot-12" and robot_of_user("robot-12") == 12
    assert robot_of_user("robot-012") is None and robot_of_user("coordinator") is None
    acl = access_control("r", 3)
    assert acl["default_permission"] == "deny" and acl["enabled"]
    subjects = {s["id"]: s["usernames"] for s in acl["subjects"]}
    assert subjects == {
        u: [u] for u in ("coordinator", "operator", "robot-0", "robot-1", "robot-2")
    }
    rules = {r["id"]: r for r in acl["rules"]}
    put = rules["robot-1-put"]
    assert put["flows"] == ["ingress"] and put["key_exprs"] == [
        "swarm/r/robot/*/gbp/1",
        "swarm/r/robot/1/state",
    ]
    for pol in acl["policies"]:  # every policy names rules that exist
        assert all(r in rules for r in pol["rules"])
    cfg = config_dict("router", (), ("tcp/127.0.0.1:1",), security=Security(access=acl))
    assert cfg["access_control"] is acl
    with pytest.raises(ValueError, match="security.access: only a router"):
        config_dict("client", ("tcp/127.0.0.1:1",), security=Security(access=acl))


# ---------------------------------------------------------------------------- live
class RobotFiveAttack:
    """Robot 5's credentials in another process's hands, trying everything robot 5 may not
    do, for as long as the run goes on; and a process with no credentials trying to get in."""

    def __init__(self, out: Path, endpoint: str, run: str, n: int) -> None:
        self.out, self.endpoint, self.run, self.n = out, endpoint, run, n
        self.heard: list[str] = []  # keys of everything its subscriptions received
        self.replies: list[str] = []  # answers to its queries
        self.tried: dict[str, int] = {}
        self.anonymous: str | None = None  # what happened to the anonymous session
        self.wrong_password: str | None = None
        self.done = threading.Event()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._main, daemon=True)

    def _session(self, security: Security | None, timeout_ms: int) -> Any:
        return zenoh.open(
            zenoh_config(
                "client", (self.endpoint,), (), security=security, connect_timeout_ms=timeout_ms
            )
        )

    def _try_to_connect(self, security: Security | None) -> str:
        try:
            s = self._session(security, 1500)
        except zenoh.ZError as e:
            return f"refused: {e}"
        try:
            got = list(s.info.routers_zid())
            return f"connected to {got}" if got else "refused: no router"
        finally:
            s.close()

    def _main(self) -> None:
        run, rc = self.run, C.RunCredentials(self.out / "credentials")
        me = C.load(rc.robot(5))
        self.anonymous = self._try_to_connect(None)
        self.wrong_password = self._try_to_connect(
            Security(credentials=C.Credentials(me.user, me.password + "x"))
        )
        s = self._session(Security(credentials=me), 5000)
        # a second session listens and answers (a session hears its own puts and queries
        # without the router)
        ear = self._session(Security(credentials=me), 5000)
        on = zenoh.handlers.Callback(lambda smp: self.heard.append(str(smp.key_expr)))
        subs = [  # eavesdropping: robot 3's inbox, sensing and state, everything of the run
            ear.declare_subscriber(P.gbp_inbox(run, 3), on),
            ear.declare_subscriber(P.sense_key(run, 3), on),
            ear.declare_subscriber(P.state_wildcard(run), on),
            ear.declare_subscriber(P.run_wildcard(run), on),
            ear.declare_subscriber(P.sense_key(run, 5), on),  # allowed: the control case
        ]
        queryables = [  # answering joins and faults in the coordinator's place
            ear.declare_queryable(P.join_key(run, 3), lambda q: q.reply(q.key_expr, b"x")),
            ear.declare_queryable(P.fault_key(run), lambda q: q.reply(q.key_expr, b"x")),
        ]
        stop = P.encode(P.Stop(reason="forged"))
        stats = P.IterationStats(
            energy=0.0, max_lambda=0.0, n_factors=0, n_vars=0, sent_msgs=0, sent_bytes=0,
            recv_msgs=0, dropped_msgs=0,
        )  # fmt: skip
        report = P.encode(P.StateReport(robot=3, step=1, iteration=0, stats=stats))
        forged = {
            "robot 3's batch": (P.gbp_key(run, 0, 3), P.encode_gbp_batch(3, 0, 1, 0, [])),
            "robot 3's state": (P.state_key(run, 3), report),
            "stop": (P.ctl_key(run, "stop"), stop),
            "iterate": (P.ctl_key(run, "iterate"), stop),
            "links": (P.ctl_key(run, "links"), stop),
            "sense": (P.sense_key(run, 0), stop),
            "robot 3's token": (P.alive_key(run, 3), b""),
        }
        fault = P.encode(P.FaultRequest(spec={"kind": "kill", "robots": [0]}, requester="x"))
        token = None
        while not self.stop.is_set():
            for what, (key, data) in forged.items():
                if what == "robot 3's token":
                    if token is None:
                        token = s.liveliness().declare_token(key)
                else:
                    s.put(key, data)
                self.tried[what] = self.tried.get(what, 0) + 1
            for key, payload in (
                (P.fault_key(run), fault),
                (P.join_key(run, 3), P.encode(P.JoinRequest(hostname="x", pid=1, want_id=3))),
                (P.join_key(run), P.encode(P.JoinRequest(hostname="x", pid=1))),
            ):
                for reply in s.get(key, payload=payload, timeout=0.3):
                    self.replies.append(key if reply.ok is not None else f"error {key}")
                self.tried[key] = self.tried.get(key, 0) + 1
            self.done.set()
            time.sleep(0.05)
        for h in [*subs, *queryables]:
            h.undeclare()
        s.close()
        ear.close()


@pytest.mark.parametrize("n", [6])
def test_robot_five_cannot_speak_for_others_live(tmp_path, n):
    """Every forbidden publication, subscription, token, query and queryable of a process
    holding robot 5's credentials is refused at the router while a lockstep run goes on, a
    process without credentials (or with a wrong password) cannot connect, and the run's
    estimates equal the in-process run's exactly."""
    cfg = config(n=n, steps=5, iters=6)
    attack: list[RobotFiveAttack] = []

    def started(procs: list[Any]) -> None:
        args = list(procs[0].args)
        a = RobotFiveAttack(tmp_path, args[args.index("--connect") + 1], run, n)
        attack.append(a)
        a.thread.start()
        assert a.done.wait(60.0), "the attacker never got going"

    run = "attacked"
    res = run_emulator(
        cfg, tmp_path, run=run, on_started=started, router="process", log_denials=True
    )
    a = attack[0]
    a.stop.set()
    a.thread.join(10.0)
    ref = run_gbp(cfg)
    assert_same_estimates(ref.estimates, tmp_path)
    assert res.final == ref.final
    assert a.anonymous is not None and a.anonymous.startswith("refused"), a.anonymous
    assert a.wrong_password is not None and a.wrong_password.startswith("refused")
    assert min(a.tried.values()) >= 1 and len(a.tried) == 10, a.tried
    # robot 3's traffic, sensing and every state report stayed away; what robot 5 itself
    # may hear (control, its own sensing and inbox) did come
    others = [k for k in a.heard if "/robot/5/" not in k and "/ctl/" not in k]
    assert others == []
    assert any(k.endswith("/robot/5/sense") for k in a.heard)
    assert a.replies == []  # neither the coordinator's join of robot 3 nor faults answered
    log = [json.loads(line) for line in (tmp_path / "coordinator.jsonl").open()]
    events = {r["event"] for r in log}
    assert not events & {"fault_requested", "fault_refused", "join_refused", "bad_input"}
    joins = [r["fields"]["robot"] for r in log if r["event"] == "join"]
    assert sorted(joins) == list(range(n))  # one join per robot, each by its own key
    assert res.extra["security"]["access_control"] is True
    assert res.extra["refused"]["rejected"] == {}  # no forged batch got as far as a check
    # the router logged each refusal, by whom and where; nobody else was refused anything
    router_log = [
        json.loads(x) for x in (tmp_path / "logs" / "router.log").open() if x.startswith("{")
    ]
    denied = [r["fields"] for r in router_log if r["event"] == "access_denied"]
    assert {d["user"] for d in denied} == {"robot-5"}, denied
    refused_keys = {d["key"] for d in denied}
    expected = {
        P.gbp_key(run, 0, 3), P.state_key(run, 3), P.ctl_key(run, "stop"),
        P.ctl_key(run, "iterate"), P.ctl_key(run, "links"), P.sense_key(run, 0),
        P.alive_key(run, 3), P.fault_key(run), P.join_key(run, 3), P.join_key(run),
        P.gbp_inbox(run, 3), P.sense_key(run, 3), P.state_wildcard(run), P.run_wildcard(run),
    }  # fmt: skip
    assert expected <= refused_keys, expected - refused_keys
    assert P.sense_key(run, 5) not in refused_keys  # robot 5's own sensing: allowed
    (total,) = [r["fields"]["refused"] for r in router_log if r["event"] == "access_denied_total"]
    assert {(t["user"], t["key"]) for t in total} == {(d["user"], d["key"]) for d in denied}
    # each attempt counted (the last ones may come after the router stopped)
    counts = {t["key"]: t["count"] for t in total if t["action"] == "Put"}
    assert counts[P.ctl_key(run, "stop")] >= a.tried["stop"] // 2 >= 1, (counts, a.tried)
    for f in (tmp_path / "logs").glob("agent-*.jsonl"):
        bad = [json.loads(line) for line in f.open() if '"bad_input"' in line]
        assert bad == [], (f, bad)  # nothing forged reached an agent


def test_insecure_bench_lets_anyone_in(tmp_path):
    """``secure=False`` (``--insecure``): no credentials are made and a process without
    any joins the run's router (the trusted bench the flag is for)."""
    cfg = config(n=3, steps=2, iters=3)
    seen: list[str] = []

    def started(procs: list[Any]) -> None:
        args = list(procs[0].args)
        assert "--credentials" not in args
        s = zenoh.open(
            zenoh_config(
                "client", (args[args.index("--connect") + 1],), (), connect_timeout_ms=5000
            )
        )
        seen.append(str(list(s.info.routers_zid())))
        s.close()

    res = run_emulator(cfg, tmp_path, on_started=started, secure=False)
    assert not (tmp_path / "credentials").exists()
    assert seen and seen[0] != "[]"
    assert res.extra["security"]["access_control"] is False
    np.testing.assert_array_equal(np.asarray(res.estimates.T_WB), run_gbp(cfg).estimates.T_WB)


def test_router_process_enforces_the_runs_files(tmp_path):
    """``python -m coordinator.runtime.router --users --access`` (compose's router): the
    coordinator's client hears robot 1's own state and not robot 1's forgery of robot 2's,
    robot 1 hears control the coordinator puts, and an anonymous session is refused."""
    import subprocess
    import sys

    from coordinator.runtime.launcher import free_port

    run, rc = "r", C.make(tmp_path / "cred", 3, run="r")
    assert stat.S_IMODE(rc.access_file.stat().st_mode) == 0o600
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "coordinator.runtime.router", "--listen", endpoint]
    cmd += ["--users", str(rc.users_file), "--access", str(rc.access_file)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    sessions: list[Any] = []
    try:
        up = json.loads(proc.stdout.readline())
        assert up["event"] == "router_up" and up["fields"]["access_control"] is True

        def client(path: Path | None) -> Any:
            sec = Security(credentials=C.load(path)) if path is not None else None
            s = zenoh.open(
                zenoh_config("client", (endpoint,), (), security=sec, connect_timeout_ms=3000)
            )
            sessions.append(s)
            return s

        coord, robot = client(rc.coordinator), client(rc.robot(1))
        states: list[str] = []
        ctl: list[str] = []
        coord.declare_subscriber(P.state_wildcard(run), lambda s: states.append(str(s.key_expr)))
        robot.declare_subscriber(P.ctl_wildcard(run), lambda s: ctl.append(str(s.key_expr)))
        time.sleep(0.5)
        robot.put(P.state_key(run, 1), b"mine")
        robot.put(P.state_key(run, 2), b"forged")
        coord.put(P.ctl_key(run, "stop"), b"stop")
        time.sleep(1.0)
        assert states == [P.state_key(run, 1)]
        assert ctl == [P.ctl_key(run, "stop")]
        with pytest.raises(zenoh.ZError):
            client(None)
    finally:
        for s in sessions:
            s.close()
        proc.terminate()
        proc.wait(20)


def test_router_refuses_unusable_files_by_name(tmp_path):
    from coordinator.runtime.router import security_from_files

    bad = tmp_path / "access.json"
    bad.write_text("[]")
    users = tmp_path / "users.txt"
    users.write_text("a:b\n")
    with pytest.raises(ValueError, match=r"--access .*access.json: not an access_control block"):
        security_from_files(users, bad, None)
    with pytest.raises(ValueError, match="needs --users"):
        security_from_files(None, bad, None)
    with pytest.raises(ValueError, match="--users .*nope: no such file"):
        security_from_files(tmp_path / "nope", None, None)
    assert security_from_files(None, None, None) is None


def test_denial_reader_keeps_attempts_and_skips_tables():
    """Zenoh's trace lines (as the router writes them): a refused put, a key's table of
    decisions (not attempts), a cached refusal naming only the session id, a refused
    wildcard subscription, an egress refusal (routing, not an attempt), an allowed put."""
    from coordinator.runtime.denials import Denial, Reader

    zid = "f1e41f86777ad72c5086a711eb802759"
    who = f"{zid} on Interface(lo)+Username(robot-5)+Transport(Tcp)+{zid}"
    mod = "TRACE rx-1 ThreadId(09) zenoh::net::routing::interceptor::access_control:"
    lines = [
        f"{mod} {who} is unauthorized to Put (ingress) on swarm/r/ctl/stop",
        f"{mod} ACL (ingress): caching permissions for `swarm/r/robot/3/sense` ...",
        f"{mod} {who} is unauthorized to Put (ingress) on swarm/r/robot/3/sense",
        f"{mod} {who} is unauthorized to Declare/Undeclare Subscriber (ingress) on swarm/r/x",
        f"{mod} Using cached result: {zid} is unauthorized to Declare Subscriber (ingress) "
        "on swarm/r/robot/3/sense",
        f"{mod} {who} is unauthorized to Declare Subscriber (ingress) on swarm/r/**",
        f"{mod} {who} is unauthorized to Put (egress) on swarm/r/robot/3/gbp/0",
        f"{mod} {who} is authorized to Put (ingress) on swarm/r/robot/0/gbp/5",
        "TRACE rx-1 ThreadId(09) zenoh::net::routing::interceptor: Msg intercepted!",
    ]
    r = Reader()
    got = [d for d in (r.feed("\x1b[2m" + x + "\x1b[0m\n") for x in lines) if d is not None]
    assert got == [
        Denial("robot-5", "Put", "swarm/r/ctl/stop"),
        Denial("robot-5", "Declare Subscriber", "swarm/r/robot/3/sense"),
        Denial("robot-5", "Declare Subscriber", "swarm/r/**"),
    ]


def test_a_clean_run_is_refused_nothing(tmp_path):
    """The rules are the run's own: with nobody attacking, the router refuses no message
    any identity sends (the run's estimates are the in-process run's)."""
    cfg = config(n=4, steps=3, iters=5)
    run_emulator(cfg, tmp_path, run="clean", router="process", log_denials=True)
    assert_same_estimates(run_gbp(cfg).estimates, tmp_path)
    log = [json.loads(x) for x in (tmp_path / "logs" / "router.log").open() if x.startswith("{")]
    assert [r for r in log if r["event"] == "access_denied"] == []
    (total,) = [r["fields"]["refused"] for r in log if r["event"] == "access_denied_total"]
    assert total == []

"""Fault schedules, bad settings failing at start, and faults on a running `swarm run`.

No docker: the schedule and settings checks are pure, the runs use the process backend
(SIGSTOP/SIGCONT, SIGKILL, a new agent process on the old journal).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import protocol as P
from agent.gbp.keys import uniform
from agent.gbp.settings import GBPSettings
from agent.transport import LOSS_TAG, LinkView, link_loss
from coordinator.runs.config import RunConfig
from coordinator.runtime.faults import FaultError, FaultInjector, load_schedule, parse_schedule
from coordinator.runtime.launcher import run_emulator
from coordinator.world.channel import Channel, ChannelConfig
from coordinator.world.simulated import WorldConfig

N, STEPS = 8, 16


def bad(doc, match: str) -> None:
    with pytest.raises(FaultError, match=match):
        parse_schedule(doc, N, STEPS)


# ----------------------------------------------------------------------------- schedules


def test_schedule_parses_every_kind() -> None:
    fs = load_schedule(Path(__file__).parents[1] / "faults" / "example.yaml", N, STEPS)
    kinds = ["loss", "loss", "burst", "delay", "rate", "partition", "pause", "kill", "restart"]
    assert [f.kind for f in fs] == kinds
    loss, link, burst, delay, rate, part, pause, kill, restart = fs
    assert (loss.start, loss.end, loss.loss, loss.robots) == (2, 5, 0.3, (0, 1, 2))
    assert (link.frm, link.to, link.loss, link.layer) == ((5,), (6, 7), 0.8, "channel")
    assert (burst.burst, burst.bad_share, burst.frm, burst.to) == (4.0, 0.25, (7,), tuple(range(N)))
    assert (delay.delay_ms, delay.jitter_ms) == (40.0, 10.0)
    assert (rate.rate_bps, rate.robots, rate.layer, rate.end) == (2e5, (2,), "kernel", 6)
    assert part.groups == ((0, 1, 2, 3), (4, 5, 6, 7))
    assert (pause.start, pause.end, pause.robots) == (6, 8, (6,))
    assert (kill.end, restart.start, restart.wait) == (None, 12, True)
    assert load_schedule(Path(__file__).parents[1] / "faults" / "acceptance.yaml", N, STEPS)
    fs = parse_schedule([{"at": 1, "loss": 0.25}, {"at": 3, "delay": "0.05s", "for": 2}], N, STEPS)
    assert fs[0].loss == 0.25 and fs[0].robots == tuple(range(N)) and fs[0].end is None
    assert fs[1].delay_ms == 50.0


@pytest.mark.parametrize(
    "doc,match",
    [
        (
            [{"at": 2, "loss": 0.5, "color": "red"}],
            r"faults\[0\]\.color: unknown key \(value 'red'",
        ),
        ({"faults": [], "version": 2}, r"version: unknown key at the top"),
        (
            [{"at": 2, "for": -3, "loss": 0.5}],
            r"faults\[0\]\.for: must be a number of steps >= 1, got -3",
        ),
        ([{"at": 2, "for": 0, "pause": 1}], r"faults\[0\]\.for: .* got 0"),
        ([{"at": -1, "kill": 1}], r"faults\[0\]\.at: must be a step >= 1, got -1"),
        ([{"at": 99, "kill": 1}], r"faults\[0\]\.at: step 99 is after the run's last step \(16\)"),
        ([{"kill": 1}], r"faults\[0\]\.at: missing"),
        ([{"at": 2}, {"at": 8, "kill": 9}], r"faults\[0\]: needs exactly one action"),
        ([{"at": 8, "kill": 9}], r"faults\[0\]\.kill: robot 9 does not exist \(robots 0\.\.7\)"),
        (
            [{"at": 8, "loss": 0.1, "robots": [1, 12]}],
            r"faults\[0\]\.robots: robot 12 does not exist",
        ),
        (
            [{"at": 2, "partition": [[0, 1], [1, 2]]}],
            r"faults\[0\]\.partition\[1\]: robot 1 is in two groups",
        ),
        ([{"at": 2, "partition": "0,1|8"}], r"partition\[1\]: robot 8 does not exist"),
        # a loss is a fraction, as everywhere: a percentage is refused, naming the value
        (
            [{"at": 2, "loss": 50}],
            r"faults\[0\]\.loss: must be a fraction 0\.\.1, got 50 \(50 % is 0\.5\)",
        ),
        (
            [{"at": 2, "loss": "25%"}],
            r"faults\[0\]\.loss: '25%': a loss is a fraction 0\.\.1, not a",
        ),
        ([{"at": 2, "loss": 150}], r"faults\[0\]\.loss: must be a fraction 0\.\.1, got 150$"),
        ([{"at": 2, "loss": -0.05}], r"faults\[0\]\.loss: must be a fraction 0\.\.1, got -0\.05"),
        ([{"at": 2, "delay": -5}], r"faults\[0\]\.delay: must be a finite duration >= 0, got -5"),
        ([{"at": 2, "delay": 5, "jitter": "-1ms"}], r"faults\[0\]\.jitter: must be >= 0"),
        ([{"at": 2, "kill": 1, "robots": [2]}], r"faults\[0\]\.robots: not a field of kill"),
        ([{"at": 2, "restart": 1, "for": 2}], r"faults\[0\]\.for: restart is instantaneous"),
        ([{"at": 2, "loss": 0.05, "layer": "radio"}], r"faults\[0\]\.layer: must be one of"),
        ([{"at": 2, "loss": 0.05, "kill": 3}], r"needs exactly one action .* got loss, kill"),
        (
            [{"at": 2, "for": 4, "partition": "0|1"}, {"at": 4, "partition": "2|3"}],
            r"faults\[1\]\.partition: overlaps faults\[0\]",
        ),
        ("kill everyone", r"faults: expected a list"),
        ([{"at": 2, "rate": "fast"}], r"faults\[0\]\.rate: 'fast' is not a rate \(e\.g\."),
        ([{"at": 2, "rate": "2 mb"}], r"faults\[0\]\.rate: '2 mb' is not a rate"),
        ([{"at": 2, "rate": 100}], r"faults\[0\]\.rate: must be between 8000 and .* got 100$"),
        ([{"at": 2, "rate": "-1mbit"}], r"faults\[0\]\.rate: '-1mbit' is not a rate"),
        (
            [{"at": 2, "rate": "1mbit", "layer": "channel"}],
            r"faults\[0\]\.layer: a rate is made in the kernel only \(tc\), got 'channel'",
        ),
    ],
)
def test_bad_schedules_name_the_field_and_value(doc, match: str) -> None:
    bad(doc, match)


def test_rates_parse_with_tc_units_and_the_lowest_cap_holds() -> None:
    from coordinator.runtime.faults.injector import Impairments

    doc = [
        {"at": 2, "rate": "2mbit"},
        {"at": 2, "rate": 500_000, "robots": [1]},
        {"at": 3, "for": 2, "rate": "64kbit/s", "robots": [1, 2]},
        {"at": 2, "rate": "1Gbit", "robots": [3]},
    ]
    fs = parse_schedule(doc, N, STEPS)
    assert [f.rate_bps for f in fs] == [2e6, 5e5, 64e3, 1e9]
    inj = FaultInjector(fs, N)
    inj.caps = {"loss": "iptables", "delay": None, "rate": "tbf"}
    rates = {t: [k[3] for k in inj._impairments(t, "kernel").kernels().values()] for t in (2, 3, 5)}
    assert rates[2] == [2e6, 5e5] + [2e6] * 6  # robot 3: 2 Mbit/s under 1 Gbit/s
    assert rates[3] == [2e6, 64e3, 64e3] + [2e6] * 5
    assert rates[5] == rates[2]
    imp = Impairments(2)
    imp.cap((0,), 3e5)
    imp.cap((0,), 4e5)
    assert imp.kernels() == {0: (0.0, 0.0, 0.0, 3e5), 1: (0.0, 0.0, 0.0, 0.0)}
    # no tc on this backend: nothing in the kernel, and its record says so
    inj.caps = {"loss": None, "delay": None, "rate": None}
    assert all(k == (0.0, 0.0, 0.0, 0.0) for k in inj._impairments(3, "kernel").kernels().values())
    assert fs[0].action.how(fs[0], inj.caps, "process") == {
        "kernel": "not available with the process backend"
    }


def test_schedule_file_errors_name_the_setting(tmp_path: Path) -> None:
    with pytest.raises(FaultError, match=r"--faults='/nonexistent.yaml': cannot read"):
        load_schedule("/nonexistent.yaml", N, STEPS)
    p = tmp_path / "f.yaml"
    p.write_text("faults: [ {at: 2, kill: 9} ]\n")
    with pytest.raises(
        FaultError, match=r"SWARM_FAULTS=.*faults\[0\]\.kill: robot 9 does not exist"
    ):
        load_schedule(p, N, STEPS, setting=f"SWARM_FAULTS={str(p)!r}")
    p.write_text("faults: [ {at: 2, kill: 9\n")
    with pytest.raises(FaultError, match="not valid YAML"):
        load_schedule(p, N, STEPS)


def test_container_faults_need_a_backend() -> None:
    with pytest.raises(FaultError, match="kill: no fault backend"):
        FaultInjector(parse_schedule([{"at": 2, "kill": 1}], N, STEPS), N)
    FaultInjector(parse_schedule([{"at": 2, "loss": 0.1}], N, STEPS), N)  # channel faults: fine


def test_channel_state_by_step() -> None:
    fs = parse_schedule(
        [
            {"at": 2, "for": 3, "loss": 0.5},
            {"at": 3, "for": 1, "loss": 0.5, "robots": [1], "layer": "channel"},
            {"at": 3, "for": 2, "delay": 30, "jitter": 5, "robots": [2]},
            {"at": 4, "for": 2, "partition": "0,1|2,3"},
            {"at": 4, "loss": 0.1, "layer": "kernel"},
        ],
        4,
        8,
    )
    inj = FaultInjector(fs, 4)
    assert inj.channel(1) == (None, [0.0] * 4, {}, None, [])
    parts, loss, imp, links, _ = inj.channel(3)
    assert parts is None and loss == [0.5, 0.75, 0.5, 0.5] and links is None
    assert imp[2] == (0.5, 30.0, 5.0)  # no kernel delay without a backend: emulated
    parts, loss, _, _, _ = inj.channel(4)
    assert parts == ((0, 1), (2, 3)) and loss == [0.5] * 4  # kernel-only loss is not here
    assert inj.channel(6) == (None, [0.0] * 4, {}, None, [])


def test_a_cut_partitions_its_robots_from_the_rest_and_needs_two_sites(tmp_path: Path) -> None:
    from coordinator.runtime.faults.injector import Impairments
    from coordinator.runtime.faults.kinds import KINDS

    (cut, part) = parse_schedule(
        [{"at": 3, "for": 2, "cut": [4, 5, 6, 7]}, {"at": 3, "partition": "0,1|4,5"}], N, STEPS
    )
    assert (cut.robots, cut.end, cut.timeout_s, cut.action.container) == (
        (4, 5, 6, 7),
        5,
        120,
        True,
    )
    imp = Impairments(N)
    KINDS["cut"].channel(cut, imp, {})
    assert imp.groups == ((4, 5, 6, 7), (0, 1, 2, 3))
    imp = Impairments(N)  # with a partition as well: each of its groups split by the cut
    KINDS["partition"].channel(part, imp, {})
    KINDS["cut"].channel(cut, imp, {})
    assert imp.groups == ((0, 1), (4, 5), (6, 7), (2, 3))
    bad([{"at": 3, "cut": "all"}], r"faults\[0\]\.cut: .*all")
    bad([{"at": 3, "cut": [4], "timeout": 0}], r"faults\[0\]\.timeout: must be a number of")
    bad(
        [{"at": 3, "for": 3, "cut": [4]}, {"at": 4, "cut": [5]}],
        r"faults\[1\]\.cut: overlaps faults\[0\]",
    )
    # swarm run has one router: refused at start, naming the kind
    p = tmp_path / "f.yaml"
    p.write_text("faults:\n  - {at: 2, for: 1, cut: [2, 3]}\n")
    r = swarm(
        "run", "--robots", "4", "--steps", "3", "--faults", str(p), "--out", str(tmp_path / "o")
    )
    assert r.returncode == 2 and "cut: swarm run has one router and one site" in r.stderr, r.stderr


@pytest.mark.parametrize(
    "options,cut,match",
    [
        ("--robots 4", "[2, 3]", r"faults\[0\]\.cut: a cut needs two sites \(--sites 2\)"),
        ("--robots 4 --sites 2 --insecure", "[2, 3]", r"faults\[0\]\.cut: with --insecure"),
        ("--robots 5 --sites 2", "[2, 3, 4]", r"\[2, 3, 4\] is not site b's robots \[3, 4\]"),
    ],
)
def test_compose_run_refuses_cuts_it_cannot_make(
    tmp_path: Path, options: str, cut: str, match: str
) -> None:
    p = tmp_path / "f.yaml"
    p.write_text(f"faults:\n  - {{at: 2, for: 1, cut: {cut}}}\n")
    r = swarm("compose-run", *options.split(), "--faults", str(p), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and __import__("re").search(match, r.stderr), r.stderr
    assert not (tmp_path / "o").exists()


def test_a_loss_on_some_links_one_direction() -> None:
    """``from:``/``to:``: the links from those robots to those, one direction, combined
    with each other independently; nothing on the robots' other links."""
    fs = parse_schedule(
        [
            {"at": 2, "for": 2, "loss": 0.5, "from": [0], "to": [3]},
            {"at": 3, "for": 1, "loss": 0.2, "from": [0, 1], "to": "all"},
        ],
        4,
        8,
    )
    assert fs[0].describe() | {} == {
        "id": "faults[0]", "fault": "loss", "robots": [], "loss": 0.5, "layer": "channel",
        "from": [0], "to": [3],
    }  # fmt: skip
    inj = FaultInjector(fs, 4)
    _, loss, imp, links, _ = inj.channel(2)
    assert loss == [0.0] * 4 and imp == {}  # no robot-wide loss
    want = np.zeros((4, 4))
    want[0, 3] = 0.5
    np.testing.assert_array_equal(links, want)
    _, _, _, links, _ = inj.channel(3)
    want[0, 3] = 1 - 0.5 * 0.8
    want[0, 1] = want[0, 2] = want[1, 0] = want[1, 2] = want[1, 3] = 0.2
    np.testing.assert_allclose(links, want, rtol=1e-15)
    assert inj.channel(4)[3] is None


@pytest.mark.parametrize(
    "entry, match",
    [
        ({"loss": 0.5, "from": [0]}, r"faults\[0\]\.to: missing"),
        ({"loss": 0.5, "from": [0], "to": [1], "robots": [2]}, r"\.robots: not with from/to"),
        ({"loss": 0.5, "from": [0], "to": [1], "layer": "kernel"}, r"\.layer: .*channel model"),
        ({"loss": 0.5, "from": [9], "to": [1]}, r"faults\[0\]\.from: robot 9 does not exist"),
        ({"delay": 20, "from": [0], "to": [1]}, r"\.from: not a field of delay"),
    ],
)
def test_bad_link_losses_name_the_field(entry: dict, match: str) -> None:
    bad([{"at": 1, **entry}], match)


def test_a_link_loss_in_a_run_goes_one_way(tmp_path: Path) -> None:
    """Every batch from robot 0 to robot 1 lost in steps 2-3, live: robot 0's transport
    drops them (its counts toward 1), robot 1 still sends to 0, and nobody waits for a
    batch that was not sent (no batch timeout)."""
    sched = tmp_path / "f.yaml"
    sched.write_text("faults:\n  - {at: 2, for: 2, loss: 1.0, from: [0], to: [1]}\n")
    c = cfg(n=4, steps=4, iters=5)
    faults = load_schedule(sched, 4, 4)
    res = run_emulator(c, tmp_path / "out", faults=faults)
    logs = tmp_path / "out" / "logs"
    bye = {i: fields(events(logs / f"agent-{i:03d}.jsonl"), "bye")[0] for i in range(4)}
    iters = 2 * 5  # steps 2 and 3
    assert bye[0]["traffic"]["1"]["dropped_batches"] == iters
    assert bye[1]["traffic"]["0"]["dropped_batches"] == 0
    assert bye[0]["traffic"]["2"]["dropped_batches"] == 0
    for i in range(4):
        assert fields(events(logs / f"agent-{i:03d}.jsonl"), "batch_timeout") == []
    (w,) = res.to_json()["faults"]
    assert w["how"] == {
        "channel": "transport drops GBP batches on those links (LinkState.up[].loss)"
    }


def test_agent_and_coordinator_agree_on_impaired_links() -> None:
    """The robot's transport and the coordinator's channel take the same decisions, and an
    unimpaired run's decisions do not change."""
    n, seed = 6, 5
    ch = Channel(ChannelConfig(loss=0.2, seed=seed))
    rl = np.array([0.0, 0.5, 0.0, 0.9, 0.0, 0.3])
    ch.update(np.zeros((n, 3)), robot_loss=rl)
    ls = P.LinkState(
        step=3,
        loss=0.2,
        seed=seed,
        impair=[P.Impairment(robot=r, loss=float(rl[r])) for r in range(n) if rl[r] > 0],
    )
    snd, rcv = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    snd, rcv = snd[snd != rcv], rcv[snd != rcv]
    for k in range(20):
        want = ch.delivered(snd, rcv, 3, k)
        for s, r, w in zip(snd, rcv, want, strict=True):
            assert LinkView.from_msg(ls, int(s)).delivered(int(s), int(r), 3, k) == w
    assert float(link_loss(0.3, 0.0, 0.0)) == 0.3  # exactly the configured loss
    plain = Channel(ChannelConfig(loss=0.3, seed=seed))
    plain.update(np.zeros((n, 3)))
    assert np.array_equal(
        plain.delivered(snd, rcv, 2, 1), uniform(seed, LOSS_TAG, snd, rcv, 2, 1) >= 0.3
    )
    view = LinkView.from_msg(
        P.LinkState(step=1, impair=[P.Impairment(robot=2, delay_ms=40.0, jitter_ms=10.0)]), 0
    )
    ds = [view.delay_s(0, 2, 1, k) for k in range(50)]
    assert all(0.030 <= d <= 0.050 for d in ds) and len(set(ds)) > 10
    assert view.delay_s(0, 1, 1, 0) == 0.0


# ----------------------------------------------------------------------------- bad settings


def program(module: str, *args: str, env: dict | None, timeout: float):
    """``python -m module args`` with no SWARM_* setting but those of ``env``."""
    e = {k: v for k, v in os.environ.items() if not k.startswith("SWARM_")}
    e |= env or {}
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        env=e,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def swarm(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    return program("coordinator.cli", *args, env=env, timeout=timeout)


def agent(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    return program("agent.node", *args, env=env, timeout=timeout)


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    "env,match",
    [
        ({"SWARM_ROBOTS": "0"}, r"SWARM_ROBOTS='0' \(--robots\): invalid value 0"),
        ({"SWARM_ROBOTS": "eight"}, r"SWARM_ROBOTS='eight': invalid value"),
        ({"SWARM_RATE": "-2"}, r"SWARM_RATE='-2' \(--rate\): invalid value -2.0"),
        (
            {"SWARM_COMM_LOSS": "-0.1"},
            r"SWARM_COMM_LOSS='-0.1' \(--comm-loss\): invalid value -0.1",
        ),
        ({"SWARM_COLOUR": "red"}, r"SWARM_COLOUR='red': unknown setting"),
        ({"SWARM_RUN_MODE": "chaos"}, r"SWARM_RUN_MODE='chaos': invalid value"),
        ({"SWARM_REPORT_TIMEOUT": "0"}, r"SWARM_REPORT_TIMEOUT='0' \(--report-timeout\): invalid"),
        ({"SWARM_RUN": "a/b"}, r"SWARM_RUN='a/b' \(--run\)"),
    ],
)
def test_coordinator_bad_settings_fail_at_start(env: dict, match: str) -> None:
    r = swarm("coordinator", env={"SWARM_ROUTER": f"tcp/127.0.0.1:{closed_port()}", **env})
    assert r.returncode == 2, r.stderr
    assert __import__("re").search(match, r.stderr), r.stderr


def test_coordinator_fault_schedule_naming_a_missing_robot_fails_at_start(tmp_path: Path) -> None:
    p = tmp_path / "f.yaml"
    p.write_text("faults:\n  - {at: 3, restart: 11}\n")
    r = swarm("coordinator", env={"SWARM_ROBOTS": "8", "SWARM_FAULTS": str(p)})
    assert r.returncode == 2
    want = f"SWARM_FAULTS={str(p)!r} (--faults): faults[0].restart: robot 11 does not exist"
    assert want + " (robots 0..7)" in r.stderr


def test_unreachable_router_fails_at_start_naming_it() -> None:
    port = closed_port()
    t0 = time.monotonic()
    r = swarm(
        "coordinator", env={"SWARM_ROUTER": f"tcp/127.0.0.1:{port}", "SWARM_ROUTER_TIMEOUT": "1"}
    )
    assert r.returncode == 2
    assert (
        f"SWARM_ROUTER='tcp/127.0.0.1:{port}': the router cannot be reached within 1 s" in r.stderr
    )
    r = agent(env={"SWARM_ROUTER": "tcp/no-such-router.invalid:7447", "SWARM_ROUTER_TIMEOUT": "1"})
    assert r.returncode == 2
    assert (
        "SWARM_ROUTER='tcp/no-such-router.invalid:7447': the router cannot be reached" in r.stderr
    )
    assert time.monotonic() - t0 < 60


@pytest.mark.parametrize(
    "env,match",
    [
        ({"SWARM_JOIN_TIMEOUT": "-1"}, r"SWARM_JOIN_TIMEOUT='-1' \(--join-timeout\): must be > 0"),
        ({"SWARM_BATCH_TIMEOUT": "soon"}, r"SWARM_BATCH_TIMEOUT='soon': invalid value"),
        ({"SWARM_MODE": "mesh"}, r"SWARM_MODE='mesh': invalid value"),
        ({"SWARM_WANT_ID": "-3"}, r"SWARM_WANT_ID='-3' \(--want-id\): must be >= 0"),
        ({"SWARM_SPEED": "9"}, r"SWARM_SPEED='9': unknown setting"),
    ],
)
def test_agent_bad_settings_fail_at_start(env: dict, match: str) -> None:
    r = agent(env=env)
    assert r.returncode == 2
    assert __import__("re").search(match, r.stderr), r.stderr


def test_run_with_bad_schedule_fails_before_starting(tmp_path: Path) -> None:
    p = tmp_path / "f.yaml"
    p.write_text("faults:\n  - {at: 2, for: -1, pause: 1}\n")
    r = swarm(
        "run", "--robots", "4", "--steps", "3", "--faults", str(p), "--out", str(tmp_path / "o")
    )
    assert r.returncode == 2
    assert "faults[0].for: must be a number of steps >= 1, got -1" in r.stderr
    assert not (tmp_path / "o").exists()
    r = swarm("compose-run", "--robots", "0", "--out", str(tmp_path / "o2"))
    assert r.returncode == 2 and "--robots: invalid value 0" in r.stderr


# ----------------------------------------------------------------------------- live runs


def cfg(n=5, steps=7, iters=6, seed=4, dropout=0.0) -> RunConfig:
    return RunConfig(
        world=WorldConfig(robots=n, steps=steps, seed=seed),
        gbp=GBPSettings(
            seed=seed, dropout_internal=dropout, dropout_external=dropout, iters_per_step=iters
        ),
        channel=ChannelConfig(seed=seed),
    )


def events(path: Path) -> list[dict]:
    """The records of a log (agent.jsonlog's schema)."""
    return [json.loads(x) for x in path.read_text().splitlines()]


def fields(recs: list[dict], event: str) -> list[dict]:
    """The fields of the records of ``event``."""
    return [r["fields"] for r in recs if r["event"] == event]


def test_killed_agent_restarts_from_its_journal_and_catches_up(tmp_path: Path) -> None:
    """`swarm run` with a schedule: robot 2 killed at step 3 (SIGKILL), restarted at step 5
    as a new process on the same journal. It rejoins under id 2, rebuilds its graph from the
    journal (state of step 2), is sent the sensing of steps 3-4 it missed, and takes part
    again from the next iteration; nothing is lost: its final estimates cover every step."""
    c = cfg()
    sched = parse_schedule(
        [
            {"at": 3, "kill": 2},
            {"at": 5, "restart": 2},
            {"at": 2, "for": 2, "partition": "0,1|2,3,4"},
            {"at": 4, "for": 2, "loss": 0.4, "robots": [0, 3]},
        ],
        c.world.robots,
        c.world.steps,
    )
    res = run_emulator(c, tmp_path, faults=sched).to_json()
    kinds = {f["kind"]: f for f in res["faults"]}
    assert kinds["kill"]["applied_step"] == 3 and kinds["kill"]["lifted_step"] == 5
    assert kinds["kill"]["to_step"] == 4
    assert kinds["partition"]["from_step"] == 2 and kinds["partition"]["to_step"] == 3
    assert kinds["loss"]["how"]["channel"].startswith("transport drops")
    assert [r["robot"] for r in res["rejoined"]] == [2]
    assert res["left"][0]["robot"] == 2 and res["left"][0]["step"] == 3
    assert len(res["history"]) == c.world.steps
    assert set(res["per_robot_final"]) == {str(r) for r in range(c.world.robots)}  # all complete
    coord = events(tmp_path / "coordinator.jsonl")
    join2 = [e for e in fields(coord, "join") if e["robot"] == 2]
    # killed at the start of step 3, before its sensing: the journal ends at step 2
    assert len(join2) == 2 and join2[1]["want_id"] == 2 and join2[1]["resume_step"] == 2
    catch = [e for e in fields(coord, "catch_up") if e["robot"] == 2]
    assert catch and catch[-1]["first"] == 3 and catch[-1]["last"] == 4
    log2 = events(tmp_path / "logs" / "agent-002.jsonl")
    joined = fields(log2, "joined")
    assert len(joined) == 2 and joined[1]["restored"]["state_step"] == 2
    assert joined[1]["restored"]["step"] == 2
    sensed = [e["step"] for e in fields(log2, "step")]
    assert sensed == list(range(1, c.world.steps + 1))  # every step once, 3 and 4 caught up
    iterated = sorted({e["step"] for e in fields(log2, "iteration")})
    assert iterated == [1, 2, 5, 6, 7]
    med = float(np.median([v["T_WB"]["ate_m"] for v in res["per_robot_final"].values()]))
    assert res["per_robot_final"]["2"]["T_WB"]["ate_m"] < 2.0 * med
    for kind in ("fault_applied", "fault_lifted"):
        assert fields(coord, kind)


def test_paused_agent_is_left_out_and_caught_up(tmp_path: Path) -> None:
    c = cfg(n=4, steps=5, iters=5)
    sched = parse_schedule([{"at": 2, "for": 2, "pause": 1}], 4, 5)
    res = run_emulator(c, tmp_path, faults=sched).to_json()
    f = res["faults"][0]
    assert (f["applied_step"], f["lifted_step"]) == (2, 4)
    assert "SIGSTOP" in f["how"]["1"]
    assert set(res["per_robot_final"]) == {"0", "1", "2", "3"}
    coord = events(tmp_path / "coordinator.jsonl")
    live = {e["step"]: e["live"] for e in fields(coord, "step_done")}
    assert 1 not in live[2] and 1 not in live[3] and 1 in live[4]
    # thawed at the start of step 4: sent the sensing of steps 2-3, then step 4 as usual
    assert any(
        e["robot"] == 1 and (e["first"], e["last"]) == (2, 3) for e in fields(coord, "catch_up")
    )


def test_swarm_fault_by_hand(tmp_path: Path) -> None:
    """`swarm fault` on a running `swarm run`, with the operator's credentials: a partition
    and a kill/restart by hand, and a refused fault naming what is wrong; without the
    credentials the router refuses the session. (A scheduled 100 ms delay slows the run
    down so that the commands, each a new process, come in time.)"""
    c = cfg(n=4, steps=20, iters=5)
    sched = parse_schedule([{"at": 1, "delay": 100}], 4, 20)
    out: dict[str, list] = {"replies": []}

    def step_now(log: Path) -> int:
        done = [e["step"] for e in fields(events(log), "step_done")] if log.exists() else []
        return max(done, default=0)

    def driver(procs):
        endpoint = procs[0].args[procs[0].args.index("--connect") + 1]
        operator = ["--credentials", str(tmp_path / "credentials" / "operator.json")]

        def fault(*args: str) -> str:
            """`swarm fault ...` in this process (a new process per command can be slower
            than the run on a loaded machine)."""
            import contextlib
            import io

            from coordinator.cli import main

            buf = io.StringIO()
            with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
                code = main(["fault", *args, "--run", "handrun", "--connect", endpoint, *operator])
            out["replies"].append((args, code, buf.getvalue()))
            return buf.getvalue()

        def go():
            log = tmp_path / "coordinator.jsonl"
            deadline = time.monotonic() + 120
            while step_now(log) < 1 and time.monotonic() < deadline:
                time.sleep(0.05)
            r = swarm("fault", "kill", "9", "--run", "handrun", "--connect", endpoint, *operator)
            out["refused"] = [(r.returncode, r.stdout + r.stderr)]
            fault("partition", "0,1|2,3", "--for", "2")
            killed = fault("kill", "3")
            at = int(killed.rsplit("applied at step", 1)[1].split()[0])
            fault("restart", "3", "--at", str(at + 2))

        def anonymous():  # no credentials, while the run goes on (its own 3 s wait)
            r = swarm(
                "fault", "kill", "1", "--run", "handrun", "--connect", endpoint,
                "--router-timeout", "3",
            )  # fmt: skip
            out["anonymous"] = [(r.returncode, r.stdout + r.stderr)]

        threading.Thread(target=go, daemon=True).start()
        threads.append(threading.Thread(target=anonymous, daemon=True))
        threads[-1].start()

    threads: list[threading.Thread] = []
    res = run_emulator(c, tmp_path, run="handrun", on_started=driver, faults=sched).to_json()
    threads[0].join(30.0)
    rep = out["replies"]
    code, text = out["refused"][0]  # the command line, in its own process
    assert code == 2 and "refused: fault.kill: robot 9 does not exist (robots 0..3)" in text
    code, text = out["anonymous"][0]  # no credentials: the router refuses the session
    assert code == 2 and "the router refused the session" in text, text
    assert [r[1] for r in rep] == [0, 0, 0] and all("applied at step" in r[2] for r in rep), rep
    kinds = [f["kind"] for f in res["faults"]]
    assert kinds == ["delay", "partition", "kill", "restart"]
    assert [f["id"] for f in res["faults"]] == ["faults[0]", "manual[0]", "manual[1]", "manual[2]"]
    part, kill, restart = res["faults"][1:]
    assert part["to_step"] == part["from_step"] + 1 and part["lifted_step"] == part["from_step"] + 2
    # at the step asked for, or the next one if the request came late (a loaded machine)
    assert restart["applied_step"] == kill["lifted_step"] >= kill["applied_step"] + 2
    assert [r["robot"] for r in res["rejoined"]] == [3]
    assert set(res["per_robot_final"]) == {"0", "1", "2", "3"}


# ----------------------------------------------------------------------------- bursty loss


def test_bursts_have_the_share_length_and_loss_they_are_given() -> None:
    """One link's Gilbert-Elliott chain over 200,000 iterations: the share of bad
    iterations, the mean length of a burst and the share of batches lost are the chain's
    (bad_share, burst, (1 - s) loss_good + s loss_bad) within a few per cent."""
    from agent.transport import burst_bad, burst_loss

    (f,) = parse_schedule(
        [{"at": 1, "burst": 5, "bad_share": 0.2, "loss_bad": 0.9, "loss_good": 0.05}], 2, 4
    )
    inj = FaultInjector([f], 2)
    (b,) = inj.channel(1).bursts
    assert b.to_good == pytest.approx(0.2) and b.to_bad == pytest.approx(0.05)
    n = 200_000
    bad = burst_bad(3, np.array([0]), np.array([1]), 1, n, b)[0]
    assert bad.mean() == pytest.approx(0.2, abs=0.01)
    starts = np.flatnonzero(bad[1:] & ~bad[:-1])
    assert len(bad) and np.sum(bad) / max(len(starts), 1) == pytest.approx(5.0, rel=0.05)
    p = burst_loss(0.0, bad, b)
    lost = uniform(3, LOSS_TAG, 0, 1, 1, np.arange(n)) < p
    assert lost.mean() == pytest.approx(0.8 * 0.05 + 0.2 * 0.9, abs=0.01)
    # the losses come in bursts: a loss follows a loss far more often than on average
    assert np.mean(lost[1:][lost[:-1]]) > 2 * lost.mean()
    assert f.describe()["mean_loss"] == pytest.approx(0.22)


def test_a_bursts_chain_is_drawn_once_per_step_and_link(monkeypatch) -> None:
    """Asking for a step's iterations in turn (as the coordinator's plan and the senders
    do) gives :func:`burst_bad`'s state at each, bit for bit, for one link and for many,
    while drawing the chain a few times (doubling) instead of once per iteration."""
    import agent.transport as T

    (f,) = parse_schedule([{"at": 1, "burst": 3, "bad_share": 0.3, "loss_bad": 0.9}], 2, 4)
    (b,) = FaultInjector([f], 2).channel(1).bursts
    calls = []
    real = T.burst_bad
    monkeypatch.setattr(T, "burst_bad", lambda *a: calls.append(a[4]) or real(*a))
    K, snd = 200, np.array([0, 2, 5])
    for it in range(K):
        assert T.burst_bad_at(7, 0, 1, 4, it, b) == real(7, 0, 1, 4, it + 1, b)[-1]
        np.testing.assert_array_equal(
            T.burst_bad_at(7, snd, 1, 4, it, b), real(7, snd, 1, 4, it + 1, b)[..., -1]
        )
    assert calls == [32, 32, 64, 64, 128, 128, 256, 256]  # one link, then three
    assert T.burst_bad_at(7, 0, 1, 5, 3, b) == real(7, 0, 1, 5, 4, b)[-1]  # another step


@pytest.mark.parametrize(
    "entry, match",
    [
        ({"burst": 0.5, "bad_share": 0.2}, r"\.burst: a mean burst length of at least 1"),
        ({"burst": 4}, r"\.bad_share: missing"),
        ({"burst": 1, "bad_share": 0.6}, r"\.bad_share: 0\.6 cannot go with bursts of 1"),
        ({"burst": 4, "bad_share": 0.2, "loss_bad": 2}, r"\.loss_bad"),
        ({"burst": 4, "bad_share": 0.2, "robots": [1]}, r"\.robots: not a field of burst"),
    ],
)
def test_bad_bursts_name_the_field(entry: dict, match: str) -> None:
    bad([{"at": 1, **entry}], match)


def test_bursts_in_a_run_agree_with_the_coordinator(tmp_path: Path) -> None:
    """Bursty loss from robots 0 and 1 to everyone in steps 2-3, live: their transports
    drop batches in bursts, the others drop none, and no robot waits for a batch that was
    not sent (the coordinator's expectations and the senders' drops agree)."""
    sched = tmp_path / "f.yaml"
    sched.write_text(
        "faults:\n  - {at: 2, for: 2, burst: 3, bad_share: 0.4, loss_bad: 1.0, from: [0, 1]}\n"
    )
    c = cfg(n=4, steps=4, iters=8)
    run_emulator(c, tmp_path / "out", faults=load_schedule(sched, 4, 4))
    logs = tmp_path / "out" / "logs"
    bye = {i: fields(events(logs / f"agent-{i:03d}.jsonl"), "bye")[0] for i in range(4)}
    dropped = {
        (i, int(p)): v["dropped_batches"] for i in range(4) for p, v in bye[i]["traffic"].items()
    }
    assert sum(v for (s, _), v in dropped.items() if s in (0, 1)) > 0
    assert all(v == 0 for (s, _), v in dropped.items() if s in (2, 3))
    assert all(v < 16 for v in dropped.values())  # 2 steps x 8 iterations: not all lost
    for i in range(4):
        assert fields(events(logs / f"agent-{i:03d}.jsonl"), "batch_timeout") == []


def test_agent_and_coordinator_agree_on_bursts() -> None:
    """The senders' transports and the coordinator's channel drop the same batches under
    two overlapping bursts, a robot impairment and the channel's loss, at every link and
    iteration of a step."""
    from coordinator.world.channel import combined_loss, delivered, with_bursts

    n, seed, t = 5, 9, 4
    fs = parse_schedule(
        [
            {"at": 1, "burst": 3, "bad_share": 0.3, "loss_bad": 0.9, "from": [0, 1]},
            {"at": 1, "burst": 2, "bad_share": 0.5, "loss_good": 0.1, "to": [2, 3, 4]},
        ],
        n,
        8,
    )
    bursts = FaultInjector(fs, n).channel(1).bursts
    rl = np.array([0.0, 0.2, 0.0, 0.0, 0.0])
    ls = P.LinkState(step=t, loss=0.1, seed=seed, bursts=bursts,
                     impair=[P.Impairment(robot=1, loss=0.2)])  # fmt: skip
    up = np.ones((n, n), bool)
    agree = drops = 0
    for k in range(12):
        for r in range(n):
            snd = np.array([s for s in range(n) if s != r])
            loss = with_bursts(combined_loss(0.1, rl, None, snd, r), bursts, seed, snd, r, t, k)
            want = delivered(up, loss, seed, snd, r, t, k)
            got = [LinkView.from_msg(ls, int(s)).delivered(int(s), r, t, k) for s in snd]
            agree += int(np.array_equal(want, got))
            drops += int((~want).sum())
    assert agree == 12 * n and drops > 0


@pytest.mark.parametrize(
    "argv,spec",
    [
        (["loss", "0.5", "--from", "0", "--to", "2,3"], {"loss": 0.5, "from": [0], "to": [2, 3]}),
        (
            ["burst", "4", "--bad-share", "0.25", "--from", "7", "--loss-good", "0.1"],
            {"burst": 4.0, "bad_share": 0.25, "from": [7], "loss_good": 0.1},
        ),
        (
            ["rate", "2mbit", "--robots", "1", "--for", "3"],
            {"rate": "2mbit", "robots": [1], "for": 3},
        ),
        (["cut", "4,5"], {"cut": [4, 5]}),
    ],
)
def test_swarm_fault_takes_links_bursts_rates_and_cuts(argv: list[str], spec: dict) -> None:
    """`swarm fault KIND VALUE [options]` makes the schedule entry, which the coordinator
    then checks as it checks a schedule's (here: parse_fault, as it does)."""
    from coordinator.cli import parser
    from coordinator.cli.compose import fault_spec
    from coordinator.runtime.faults.schedule import parse_fault

    a = parser()[0].parse_args(["fault", *argv])
    assert fault_spec(a) == spec
    f = parse_fault(spec | {"at": 2}, 0, N, STEPS)
    assert f.kind == argv[0]


def test_swarm_fault_names_a_bad_id_option(capsys) -> None:
    from coordinator.cli import main

    assert main(["fault", "loss", "0.5", "--from", "zero", "--run", "x"]) == 2
    assert "--from: 'zero' is not robot ids ('1,2' or all)" in capsys.readouterr().err

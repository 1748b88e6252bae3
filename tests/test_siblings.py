"""Several robots from one ``swarm-agent --processes K`` command (agent/siblings.py), live:
a router with the run's access rules, ``swarm coordinator`` and one agent command for the
whole swarm, as one container of ``swarm compose-run --agents-per-container K`` runs it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import agent.credentials as C
from agent.node import parse_args
from agent.siblings import as_sibling, sibling_credentials
from coordinator.runtime.launcher import free_port

ROOT = Path(__file__).resolve().parents[1]
OPTS = {"SWARM_ROBOTS": "4", "SWARM_STEPS": "3", "SWARM_ITERS": "4", "SWARM_SEED": "1"}


def test_each_sibling_gets_its_own_files() -> None:
    cfg = parse_args(
        ["--processes", "3", "--credentials", "/c/robot.json", "--credentials-wait", "5"]
        + ["--journal-dir", "/j"]
    )
    assert cfg.processes == 3 and cfg.credentials is None
    kid = as_sibling(cfg, 2)
    assert kid.processes == 1
    assert (
        kid.credentials_file
        == Path("/c/robot-2.json")
        == sibling_credentials(Path("/c/robot.json"), 2)
    )
    assert kid.journal_dir == Path("/j/2")


@pytest.mark.parametrize(
    "argv,match",
    [
        (["--processes", "0"], r"--processes: must be >= 1"),
        (["--processes", "2", "--want-id", "1"], r"--want-id: one id for 2 robots"),
        (
            ["--processes", "2", "--credentials", "/c/robot.json"],
            r"--credentials.*several robots \(--processes\) wait for their files",
        ),
    ],
)
def test_bad_sibling_settings_name_the_option(argv: list[str], match: str, capsys) -> None:
    with pytest.raises(SystemExit):
        parse_args(argv)
    assert __import__("re").search(match, capsys.readouterr().err)


def test_one_command_runs_four_authenticated_robots_as_swarm_sim_does(tmp_path: Path) -> None:
    """Child k finds its own credentials (here robot 3 - k's, to tell them apart), joins as
    that robot in a process of its own and journals in its own folder; the run's estimates
    are those of ``swarm sim`` with the same options, exactly."""
    run = "sib"
    rc = C.make(tmp_path / "cred", 4, run=run)
    handed = tmp_path / "handed"
    handed.mkdir(mode=0o700)
    for k in range(4):
        dst = sibling_credentials(handed / "robot.json", k)
        shutil.copy2(rc.robot(3 - k), dst)
        os.chmod(dst, 0o600)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SWARM_")}
    router = subprocess.Popen(
        [sys.executable, "-m", "coordinator.runtime.router", "--listen", endpoint]
        + ["--users", str(rc.users_file), "--access", str(rc.access_file)],
        stdout=subprocess.DEVNULL,
        env=env,
    )
    common = env | {"SWARM_ROUTER": endpoint, "SWARM_RUN": run, "SWARM_OUT": str(tmp_path)}
    coord = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "coordinator"],
        env=common | OPTS | {"SWARM_CREDENTIALS": str(rc.coordinator)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    agents = subprocess.Popen(
        [sys.executable, "-m", "agent.node", "--processes", "4"]
        + ["--credentials", str(handed / "robot.json"), "--credentials-wait", "30"]
        + ["--journal-dir", str(tmp_path / "journal")],
        env=common,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _, err = coord.communicate(timeout=240)
        assert coord.returncode == 0, err[-3000:]
        _, agent_err = agents.communicate(timeout=60)
        assert agents.returncode == 0, agent_err[-3000:]
    finally:
        for p in (agents, coord, router):
            if p.poll() is None:
                p.kill()
                p.wait(10)
    res = json.loads((tmp_path / run / "results.json").read_text())
    ref_out = tmp_path / "sim"
    r = subprocess.run(
        [sys.executable, "-m", "coordinator.cli", "sim", "--robots", "4", "--steps", "3"]
        + ["--iters", "4", "--seed", "1", "--out", str(ref_out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    ref = json.loads((ref_out / "results.json").read_text())
    assert res["final"] == ref["final"] and res["history"] == ref["history"]

    logs = {}
    for p in sorted((tmp_path / run / "logs").glob("agent-*.jsonl")):
        recs = [json.loads(x) for x in p.read_text().splitlines()]
        logs[int(p.stem.split("-")[1])] = recs
    assert sorted(logs) == [0, 1, 2, 3]
    pids = {rid: {r["pid"] for r in recs} for rid, recs in logs.items()}
    assert all(len(v) == 1 for v in pids.values())  # one process each ...
    assert len(set.union(*pids.values())) == 4 and agents.pid not in set.union(*pids.values())
    assert all(recs[-1]["event"] == "bye" for recs in logs.values())
    # ... which used child k's files: robot 3 - k's credentials, journal folder k
    for k in range(4):
        journal = tmp_path / "journal" / str(k)
        assert json.loads((journal / "journal.json").read_text())["robot"] == 3 - k
    joins = [
        json.loads(x)["fields"]
        for x in (tmp_path / run / "coordinator.jsonl").read_text().splitlines()
        if '"join"' in x
    ]
    assert sorted(j["robot"] for j in joins) == [0, 1, 2, 3]
    assert all(j["want_id"] == j["robot"] for j in joins)


@pytest.mark.parametrize(
    "options,faults,match",
    [
        ("--robots 6 --agents-per-container 4", None, r"4 does not divide the robots of each "),
        (
            "--robots 6 --sites 2 --agents-per-container 2",
            None,
            r"2 does not divide the robots of each site \[3, 3\]",
        ),
        (
            "--robots 8 --agents-per-container 4",
            "{at: 2, kill: 5}",
            r"faults\[0\]\.kill: a kill acts on a whole container, which holds 4 robots",
        ),
        (
            "--robots 8 --agents-per-container 4",
            "{at: 2, loss: 0.3, robots: [1, 4, 5, 6, 7]}",
            r"faults\[0\]\.robots: robots \[1\] share a container with \[0, 2, 3\]",
        ),
        (
            "--robots 8 --agents-per-container 4 --insecure",
            "{at: 2, rate: 1mbit, robots: [0, 1, 2, 3]}",
            r"faults\[0\]\.layer: 'kernel' with --agents-per-container 4 and --insecure",
        ),
        (
            "--robots 5 --agents-per-container 2 --engine swarm",
            None,
            r"--agents-per-container: 2 does not divide the robots of each site \[5\]",
        ),
        ("--robots 4 --agents-per-container 0", None, r"--agents-per-container: invalid value 0"),
    ],
)
def test_compose_run_refuses_robots_that_do_not_fill_their_containers(
    tmp_path: Path, options: str, faults: str | None, match: str
) -> None:
    """Checked before anything starts (no Docker Engine needed): exit 2, the option or the
    fault named."""
    args = [*options.split(), "--out", str(tmp_path / "o")]
    if faults is not None:
        (tmp_path / "f.yaml").write_text(f"faults:\n  - {faults}\n")
        args += ["--faults", str(tmp_path / "f.yaml")]
    env = {k: v for k, v in os.environ.items() if not k.startswith("SWARM_")}
    r = subprocess.run(
        [sys.executable, "-m", "coordinator.cli", "compose-run", *args],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, r.stdout + r.stderr
    assert __import__("re").search(match, r.stderr), r.stderr
    assert not (tmp_path / "o").exists()

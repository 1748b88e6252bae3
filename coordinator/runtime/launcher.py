"""``swarm run``: the embedded emulator on loopback, no router or docker to start by hand.

This process opens a Zenoh session in router mode on a free loopback port (multicast
scouting off) and plays the coordinator on it; N ``swarm-agent`` processes connect to it
as clients. Every child is terminated on the way out: normal end, Ctrl-C or failure.
On Linux the agents are forked from one warmed fork server (:mod:`agent.forkserver`)
rather than each started as a new interpreter (``spawn="exec"``, the ``swarm-agent``
command); the agents and their behaviour are the same either way.

With a fault schedule the coordinator can pause (SIGSTOP), kill (SIGKILL) and restart
agents (a new process on the same journal, which rejoins under its old id), see
:class:`coordinator.runtime.faults.ProcessBackend`; when the schedule kills or restarts robots each
agent keeps a journal in ``OUT/journal/slot-<i>``.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from agent.session import zenoh_config
from coordinator.runs.config import RunConfig
from coordinator.runs.observe import Observer
from coordinator.runs.result import RunResult
from coordinator.runtime.coordinator import Coordinator
from coordinator.world.channel import ChannelConfig
from coordinator.world.mrclam import MrclamConfig, MrclamScenario, load
from coordinator.world.simulated import WorldConfig


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def agent_command(
    run: str, endpoint: str, log_dir: Path, journal_dir: Path | None = None
) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "agent.node",
        "--run",
        run,
        "--mode",
        "client",
        "--connect",
        endpoint,
        "--log-dir",
        str(log_dir),
    ]
    if journal_dir is not None:
        cmd += ["--journal-dir", str(journal_dir)]
    return cmd


SPAWN_METHODS = ("fork", "exec")


def spawn_method(spawn: str | None) -> str:
    """``spawn`` checked; None: ``fork`` (from the warmed fork server) where that is safe,
    else ``exec``."""
    if spawn is None:
        from agent import forkserver

        return "fork" if forkserver.available() else "exec"
    if spawn not in SPAWN_METHODS:
        raise ValueError(f"spawn: must be one of {', '.join(SPAWN_METHODS)}, got {spawn!r}")
    return spawn


def agent_env() -> dict[str, str]:
    """An agent's environment: this one without ``SWARM_*`` settings (the command line
    says everything), BLAS and numba limited to one thread."""
    from agent.envsettings import ONE_THREAD

    env = {k: v for k, v in os.environ.items() if not k.startswith("SWARM_")}
    return env | ONE_THREAD


def spawn_agent(
    i: int,
    run: str,
    endpoint: str,
    log_dir: Path,
    journal_root: Path | None = None,
    spawn: str = "exec",
) -> Any:
    """Agent process slot ``i`` (its stderr appends to ``agent-proc-<i>.stderr``).
    ``spawn``: ``exec`` runs the ``swarm-agent`` command (a :class:`subprocess.Popen`),
    ``fork`` forks it from the warmed fork server (:class:`agent.forkserver.ForkedAgent`,
    the same arguments and environment)."""
    spawn = spawn_method(spawn)
    env = agent_env()
    log_dir.mkdir(parents=True, exist_ok=True)
    journal = journal_root / f"slot-{i:03d}" if journal_root is not None else None
    cmd = agent_command(run, endpoint, log_dir, journal)
    stderr_path = log_dir / f"agent-proc-{i:03d}.stderr"
    if spawn == "fork":
        from agent.forkserver import ForkedAgent

        return ForkedAgent(cmd[3:], stderr_path, env)
    with open(stderr_path, "ab") as err:
        return subprocess.Popen(
            cmd,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=err,
            start_new_session=True,
        )


def stop_all(procs: list[Any], grace_s: float = 5.0) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(0.01, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def agent_peak_memory(log_dir: Path) -> dict[str, float]:
    """Median and largest peak resident memory of the agents (``VmHWM``), and the median of
    the memory each held alone at its end (``private_median``), from their bye events."""
    import statistics

    from agent.jsonlog import read

    peaks, private = [], []
    for path in sorted(log_dir.glob("agent-*.jsonl")):
        for rec in read(path):
            f = rec["fields"]
            if rec["event"] == "bye" and "max_rss_mb" in f:
                peaks.append(float(f["max_rss_mb"]))
                if f.get("private_mb") is not None:
                    private.append(float(f["private_mb"]))
    if not peaks:
        return {}
    out = {"median": statistics.median(peaks), "max": max(peaks), "agents": len(peaks)}
    if private:
        out["private_median"] = statistics.median(private)
    return out


def run_emulator(
    cfg: RunConfig,
    out_dir: Path,
    run: str | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    on_started: Callable[[list[Any]], None] | None = None,
    scenario: Any = None,
    faults: list[Any] | None = None,
    journal: bool | None = None,
    spawn: str | None = None,
    observer: Observer | None = None,
) -> RunResult:
    """Run coordinator + N agent processes; returns the results (schema of ``swarm sim``).

    ``scenario``: what the coordinator plays (default: the simulated world of
    ``cfg.world``), see :class:`coordinator.runtime.coordinator.Coordinator`. ``faults``: a
    validated schedule (:func:`coordinator.runtime.faults.load_schedule`), applied to the
    agent processes.
    ``on_started(procs)`` is called once the agents are started; ``procs`` is the live
    list (a restarted agent replaces its slot's entry). ``journal``: give each agent a
    journal in ``out_dir/journal`` (default: when the schedule kills or restarts robots;
    without one a restarted agent rebuilds from the resent sensing alone). ``spawn``: how
    agents start (:func:`spawn_agent`; default :func:`spawn_method`'s)."""
    from coordinator.runtime.faults import FaultInjector, ProcessBackend

    spawn = spawn_method(spawn)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = run or f"r{os.getpid()}"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config("router", (), (endpoint,)))
    procs: list[Any] = []
    if journal is None:
        journal = any(f.kind in ("kill", "restart") for f in faults or [])
    journal_root = out_dir / "journal" if journal else None
    n = scenario.n if scenario is not None else cfg.world.robots
    backend = ProcessBackend(
        procs, lambda i: spawn_agent(i, run, endpoint, out_dir / "logs", journal_root, spawn)
    )
    injector = FaultInjector(list(faults or []), n, backend)
    coord = Coordinator(
        cfg,
        session,
        run,
        out_dir,
        progress=progress,
        scenario=scenario,
        faults=injector,
        observer=observer,
    )
    try:
        procs.extend(
            spawn_agent(i, run, endpoint, out_dir / "logs", journal_root, spawn)
            for i in range(coord.n)
        )
        coord.pids = {i: p.pid for i, p in enumerate(procs)}
        if on_started is not None:
            on_started(procs)
        res = coord.execute()
        codes: list[int | None] = []
        stop_deadline = time.monotonic() + 10.0
        for p in procs:
            try:
                codes.append(p.wait(timeout=max(0.01, stop_deadline - time.monotonic())))
            except subprocess.TimeoutExpired:
                codes.append(None)
        res.extra["agent_exit_codes"] = codes
        res.extra["agent_max_rss_mb"] = agent_peak_memory(out_dir / "logs")
        return res
    finally:
        stop_all(procs)
        coord.close()
        session.close()


def run_mrclam(
    cfg: MrclamConfig,
    out_dir: Path,
    ds: Any = None,
    progress: Callable[[str, int, int], None] | None = None,
    observer: Observer | None = None,
) -> RunResult:
    """MR.CLAM with one ``swarm-agent`` process per robot and this process as coordinator
    (lockstep); the results of :func:`coordinator.runs.mrclam.run_inproc`."""
    from coordinator.runs.mrclam import result

    t0 = time.perf_counter()
    ds = load(cfg) if ds is None else ds
    sc = MrclamScenario(ds, cfg)
    run_cfg = RunConfig(
        world=WorldConfig(robots=sc.n, steps=sc.steps, seed=cfg.seed),
        gbp=cfg.settings,
        channel=ChannelConfig(seed=cfg.seed),
    )
    res = run_emulator(run_cfg, out_dir, progress=progress, scenario=sc, observer=observer)
    if res.estimates is None:
        missing = [r for r in range(sc.n) if str(r) not in res.extra["per_robot_final"]]
        raise RuntimeError(f"robots {missing} reported no estimates (see {out_dir / 'logs'})")
    replay = MrclamScenario(ds, cfg)  # the coordinator's dead reckoning: replay the odometry
    init = replay.initial([replay.advance() for _ in range(sc.steps)])
    wall = time.perf_counter() - t0
    out = result(cfg, sc, res.estimates, init, res.history, wall, res.traffic, "zenoh")
    for k in ("left", "join_s", "bad_inputs", "agent_exit_codes", "agent_max_rss_mb"):
        out.extra[k] = res.extra[k]
    return out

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

``router="process"`` runs the router as a child process of its own (``python -m
coordinator.runtime.router``) and the coordinator as its client, so that the router can be
killed and restarted under a running swarm; ``coordinator="process"`` also runs the
coordinator as a child (``swarm coordinator``), restarted with ``--resume`` if it dies of a
signal (as compose's ``restart: on-failure`` would). Their command lines are built in one
place, :func:`service_command`.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from agent import credentials as creds
from agent.credentials import RunCredentials
from agent.session import Security, zenoh_config
from coordinator.runs.config import RunConfig
from coordinator.runs.observe import Observer
from coordinator.runs.result import RunResult
from coordinator.runtime.coordinator import Coordinator
from coordinator.world.channel import ChannelConfig
from coordinator.world.mrclam import MrclamConfig, MrclamScenario, load
from coordinator.world.simulated import WorldConfig
from protocol.access import access_control


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def agent_command(
    run: str,
    endpoint: str,
    log_dir: Path,
    journal_dir: Path | None = None,
    credentials: Path | None = None,
    belief_checks: bool = True,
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
    if credentials is not None:
        cmd += ["--credentials", str(credentials)]
    if not belief_checks:
        cmd += ["--no-belief-checks"]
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
    credentials: RunCredentials | None = None,
    belief_checks: bool = True,
) -> Any:
    """Agent process slot ``i`` (its stderr appends to ``agent-proc-<i>.stderr``), with
    robot i's credentials if the run has them.
    ``spawn``: ``exec`` runs the ``swarm-agent`` command (a :class:`subprocess.Popen`),
    ``fork`` forks it from the warmed fork server (:class:`agent.forkserver.ForkedAgent`,
    the same arguments and environment)."""
    spawn = spawn_method(spawn)
    env = agent_env()
    log_dir.mkdir(parents=True, exist_ok=True)
    journal = journal_root / f"slot-{i:03d}" if journal_root is not None else None
    cred = credentials.robot(i) if credentials is not None else None
    cmd = agent_command(run, endpoint, log_dir, journal, cred, belief_checks)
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


SERVICES = ("router", "coordinator")


def service_command(
    kind: str,
    endpoint: str,
    args: Sequence[str] = (),
    credentials: RunCredentials | None = None,
) -> list[str]:
    """The command line of a swarm service as a child process: ``router`` (the swarm's
    Zenoh router listening on ``endpoint``) or ``coordinator`` (``swarm coordinator``, a
    client of the router at ``endpoint``), followed by ``args``. The one place these
    command lines are built; with the run's ``credentials`` the router admits only them and
    enforces the run's rules, and the coordinator proves it is the coordinator."""
    if kind == "router":
        sec = []
        if credentials is not None:
            sec = ["--users", str(credentials.users_file), "--access", str(credentials.access_file)]
        return [
            sys.executable, "-m", "coordinator.runtime.router", "--listen", endpoint, *sec, *args,
        ]  # fmt: skip
    if kind == "coordinator":
        sec = ["--credentials", str(credentials.coordinator)] if credentials is not None else []
        return [
            sys.executable, "-m", "coordinator.cli", "coordinator", "--connect", endpoint, *sec,
            *args,
        ]  # fmt: skip
    raise ValueError(f"service: must be one of {', '.join(SERVICES)}, got {kind!r}")


class ServiceProcess:
    """A router or coordinator child process (:func:`service_command`), which can be killed
    (SIGKILL, as a crash) and started again with the same command line (and ``extra``
    arguments); its stdout and stderr append to ``log_path``."""

    def __init__(
        self,
        kind: str,
        endpoint: str,
        args: Sequence[str],
        log_path: Path,
        env: dict[str, str] | None = None,
        credentials: RunCredentials | None = None,
    ) -> None:
        self.kind, self.endpoint = kind, endpoint
        self.cmd = service_command(kind, endpoint, args, credentials)
        self.log_path = log_path
        self.env = env if env is not None else agent_env()
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self, extra: Sequence[str] = ()) -> ServiceProcess:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(
                [*self.cmd, *extra],
                env=self.env,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self.starts += 1
        return self

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def poll(self) -> int | None:
        return self.proc.poll() if self.proc is not None else None

    def wait(self, timeout: float | None = None) -> int:
        assert self.proc is not None
        return self.proc.wait(timeout=timeout)

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Until the router's port accepts TCP connections (RuntimeError if the process
        exits or the time runs out)."""
        from agent.session import tcp_address

        host, port = tcp_address(self.endpoint)
        deadline = time.monotonic() + timeout_s
        while True:
            if self.poll() is not None:
                raise RuntimeError(f"{self.kind} exited with {self.poll()} (see {self.log_path})")
            try:
                with socket.create_connection((host, port), timeout=0.5):
                    return
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"{self.kind}: {self.endpoint} not up in {timeout_s} s"
                    ) from None
                time.sleep(0.05)

    def kill(self) -> None:
        """SIGKILL, as a crash (and reap it)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()

    def stop(self, grace_s: float = 5.0) -> None:
        if self.proc is not None:
            stop_all([self.proc], grace_s)


@dataclass
class Services:
    """The child services of a :func:`run_emulator` run (None: not a process of its own)."""

    endpoint: str
    router: ServiceProcess | None = None
    coordinator: ServiceProcess | None = None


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


def exit_codes(procs: list[Any], within_s: float = 10.0) -> list[int | None]:
    """Each agent's exit code, waited for ``within_s`` seconds in all (None: still running)."""
    codes: list[int | None] = []
    deadline = time.monotonic() + within_s
    for p in procs:
        try:
            codes.append(p.wait(timeout=max(0.01, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            codes.append(None)
    return codes


def security_record(run_creds: RunCredentials | None) -> dict[str, Any]:
    """What ``results.json`` says of a run's authentication and access control."""
    return {
        "authentication": "usrpwd" if run_creds is not None else None,
        "access_control": run_creds is not None,
        "credentials": str(run_creds.folder) if run_creds is not None else None,
    }


def agent_refusals(log_dir: Path) -> dict[str, Any]:
    """What the agents refused, from their bye events: batches rejected by each check, exact
    repeats (``duplicates``) and batches the bounded queues dropped, summed over the agents,
    and the rejections per receiving robot."""
    from agent.jsonlog import read

    by_check: dict[str, int] = {}
    per_robot: dict[str, int] = {}
    dup = dropped = 0
    for path in sorted(log_dir.glob("agent-*.jsonl")):
        for rec in read(path):
            if rec["event"] != "bye":
                continue
            f = rec["fields"]
            for check, k in (f.get("rejected") or {}).items():
                by_check[check] = by_check.get(check, 0) + int(k)
                per_robot[str(f.get("robot"))] = per_robot.get(str(f.get("robot")), 0) + int(k)
            for c in (f.get("traffic") or {}).values():
                dup += int(c.get("duplicates", 0))
                dropped += int(c.get("dropped", 0))
    return {
        "rejected": dict(sorted(by_check.items())),
        "rejected_by_receiver": per_robot,
        "duplicates": dup,
        "dropped": dropped,
    }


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
    secure: bool = True,
    belief_checks: bool = True,
    router: str = "embedded",
    coordinator: str = "inproc",
    on_services: Callable[[Services], None] | None = None,
    log_denials: bool = False,
) -> RunResult:
    """Run coordinator + N agent processes; returns the results (schema of ``swarm sim``).

    ``router``: ``embedded`` (this process's session is the router) or ``process`` (a
    child process of its own, :class:`ServiceProcess`; this process is its client).
    ``coordinator``: ``inproc`` (this process) or ``process`` (``swarm coordinator`` as a
    child, which needs ``router="process"``; restarted with ``--resume`` when a signal kills
    it; its files are in ``out_dir/<run>``, its results and estimates copied to
    ``out_dir``; no faults, no observer). ``on_services(services)`` is called once the
    services and the agents are started. ``log_denials``: the router (a process of its
    own, secure) logs what its access rules refuse (``--log-denials``) in
    ``out_dir/logs/router.log``.

    ``belief_checks``: the agents check what they receive (the default; False only to
    measure what that costs, ``swarm-agent --no-belief-checks``).
    ``secure`` (the default): fresh credentials for every identity in
    ``out_dir/credentials`` (:mod:`agent.credentials`), and the router, which is this
    process's session, admits only them and enforces the run's access rules
    (:mod:`protocol.access`); False: neither (a trusted bench, ``--insecure``).

    ``scenario``: what the coordinator plays (default: the simulated world of
    ``cfg.world``), see :class:`coordinator.runtime.coordinator.Coordinator`. ``faults``: a
    validated schedule (:func:`coordinator.runtime.faults.load_schedule`), applied to the
    agent processes.
    ``on_started(procs)`` is called once the agents are started; ``procs`` is the live
    list (a restarted agent replaces its slot's entry). ``journal``: give each agent a
    journal in ``out_dir/journal`` (default: when the schedule kills or restarts robots;
    without one a restarted agent rebuilds from the resent sensing alone). ``spawn``: how
    agents start (:func:`spawn_agent`; default :func:`spawn_method`'s)."""
    from coordinator.runtime.denials import read_totals
    from coordinator.runtime.faults import FaultInjector, ProcessBackend

    spawn = spawn_method(spawn)
    if router not in ("embedded", "process") or coordinator not in ("inproc", "process"):
        raise ValueError(f"router {router!r} or coordinator {coordinator!r}: not a choice")
    if router == "embedded" and coordinator == "process":
        raise ValueError("coordinator='process' needs router='process'")
    if log_denials and (router != "process" or not secure):
        raise ValueError("log_denials: needs router='process' and secure=True")
    out_dir.mkdir(parents=True, exist_ok=True)
    run = run or f"r{os.getpid()}"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    zenoh.init_log_from_env_or("error")
    if coordinator == "process":
        if faults or observer is not None or scenario is not None:
            raise ValueError("coordinator='process': no faults, observer or scenario")
        return _run_split(
            cfg, out_dir, run, endpoint, on_started, on_services, journal, spawn, secure=secure
        )
    n = scenario.n if scenario is not None else cfg.world.robots
    run_creds = creds.make(out_dir / "credentials", n, run=run) if secure else None
    services = Services(endpoint)
    if router == "process":
        services.router = ServiceProcess(
            "router",
            endpoint,
            ("--log-denials",) if log_denials else (),
            out_dir / "logs" / "router.log",
            credentials=run_creds,
        )
        services.router.start().wait_ready()
    if services.router is not None:
        own = Security(credentials=creds.load(run_creds.coordinator)) if run_creds else None
        session = zenoh.open(zenoh_config("client", (endpoint,), (), security=own))
    else:
        security = (
            Security(users_file=run_creds.users_file, access=access_control(run, n))
            if run_creds is not None
            else None
        )
        session = zenoh.open(zenoh_config("router", (), (endpoint,), security=security))
    procs: list[Any] = []
    if journal is None:
        journal = any(f.kind in ("kill", "restart") for f in faults or [])
    journal_root = out_dir / "journal" if journal else None

    def start(i: int) -> Any:
        return spawn_agent(
            i, run, endpoint, out_dir / "logs", journal_root, spawn, run_creds, belief_checks
        )

    backend = ProcessBackend(procs, start)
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
        procs.extend(start(i) for i in range(coord.n))
        coord.pids = {i: p.pid for i, p in enumerate(procs)}
        if on_started is not None:
            on_started(procs)
        if on_services is not None:
            on_services(services)
        res = coord.execute()
        res.extra["agent_exit_codes"] = exit_codes(procs)
        res.extra["security"] = security_record(run_creds)
        res.extra["agent_max_rss_mb"] = agent_peak_memory(out_dir / "logs")
        res.extra["refused"] = agent_refusals(out_dir / "logs")
    finally:
        stop_all(procs)
        coord.close()
        session.close()
        if services.router is not None:
            services.router.stop()
    if log_denials and services.router is not None:
        # the router's totals, logged as it stopped (access_denied events: its log)
        res.extra["refused"]["router"] = read_totals(services.router.log_path)
    return res


def _config_file(cfg: RunConfig, path: Path) -> Path:
    """``cfg`` as a scenario file of ``swarm coordinator`` (a run's ``config``, which its
    ``--config`` reads; a setting its options cannot give makes it fail at start). ValueError
    for what the file cannot say: seeds other than the one ``--seed`` sets everywhere."""
    from coordinator.runs.result import write_json

    if not cfg.world.seed == cfg.gbp.seed == cfg.channel.seed:
        raise ValueError(f"swarm coordinator has one seed: world, gbp and channel differ ({cfg})")
    return write_json(path, {"config": cfg.to_dict()})


def _run_split(
    cfg: RunConfig,
    out_dir: Path,
    run: str,
    endpoint: str,
    on_started: Callable[[list[Any]], None] | None,
    on_services: Callable[[Services], None] | None,
    journal: bool | None,
    spawn: str,
    max_restarts: int = 3,
    secure: bool = True,
) -> RunResult:
    """:func:`run_emulator` with the router and the coordinator as child processes; the
    coordinator is restarted with ``--resume`` when a signal kills it."""
    import json
    import shutil

    import numpy as np

    from coordinator.world.scenario import Estimates

    logs = out_dir / "logs"
    n = cfg.world.robots
    run_creds = creds.make(out_dir / "credentials", n, run=run) if secure else None
    services = Services(endpoint)
    services.router = ServiceProcess(
        "router", endpoint, (), logs / "router.log", credentials=run_creds
    )
    config = _config_file(cfg, out_dir / "run-config.json")
    args = [
        "--run", run, "--out", str(out_dir), "--config", str(config), "--fault-backend", "none",
        "--join-timeout", "120", "--report-timeout", "120",
    ]  # fmt: skip
    services.coordinator = ServiceProcess(
        "coordinator", endpoint, args, logs / "coordinator.log", credentials=run_creds
    )
    journal_root = out_dir / "journal" if journal else None
    procs: list[Any] = []
    try:
        services.router.start().wait_ready()
        services.coordinator.start()
        procs.extend(
            spawn_agent(i, run, endpoint, logs, journal_root, spawn, run_creds) for i in range(n)
        )
        if on_started is not None:
            on_started(procs)
        if on_services is not None:
            on_services(services)
        while True:
            code = services.coordinator.wait()
            if code == 0:
                break
            if code < 0 and services.coordinator.starts <= max_restarts:
                time.sleep(1.0)  # compose's restart policy waits too
                services.coordinator.start(["--resume"])
                continue
            raise RuntimeError(f"swarm coordinator exited with {code} (see {logs})")
        coord_out = out_dir / run
        for name in ("results.json", "estimates.npz"):
            shutil.copyfile(coord_out / name, out_dir / name)
        doc = json.loads((coord_out / "results.json").read_text())
        want = json.loads(json.dumps(cfg.to_dict() | {"backend": "zenoh"}))
        if doc["config"] != want:
            raise RuntimeError(f"swarm coordinator ran {doc['config']}, not {want}")
        keys = ("complete", "config", "initial", "final", "history", "wall_s", "traffic")
        with np.load(coord_out / "estimates.npz") as z:
            n = cfg.world.robots
            have = all(f"T_WB_{r}" in z.files for r in range(n))
            est = (
                Estimates(
                    *(np.stack([z[f"{k}_{r}"] for r in range(n)]) for k in ("T_WB", "T_BS", "t_BM"))
                )
                if have
                else None
            )
        res = RunResult(
            config=doc["config"], initial=doc["initial"], final=doc["final"],
            history=doc["history"], wall_s=doc["wall_s"], traffic=doc["traffic"],
            extra={k: v for k, v in doc.items() if k not in keys}, estimates=est,
            complete=doc["complete"],
        )  # fmt: skip
        res.extra["agent_exit_codes"] = exit_codes(procs)
        res.extra["coordinator_starts"] = services.coordinator.starts
        res.extra["security"] = security_record(run_creds)
        return res
    finally:
        stop_all(procs)
        services.coordinator.stop()
        services.router.stop()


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

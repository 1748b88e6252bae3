"""``swarm run``: the emulator, a coordinator and N ``swarm-agent`` processes over Zenoh; and
``swarm coordinator``, the coordinator as its own process (compose)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from rich.console import Console

from agent.envsettings import source
from agent.session import ROUTER_TIMEOUT_HELP
from coordinator.cli.options import (
    ConfigError,
    add_run_options,
    check_rate,
    config_from_args,
    default_out,
    load_faults,
    named_tasks,
    print_faults,
    progress_bar,
    run_observers,
)
from coordinator.runs.result import print_report


def add(sub) -> argparse.ArgumentParser:  # noqa: ANN001
    """Adds ``run`` and ``coordinator``; returns the coordinator's parser (whose options
    the environment may set)."""
    pr = sub.add_parser("run", help="the emulator: coordinator + N swarm-agent processes")
    add_run_options(pr)
    pr.add_argument(
        "--mode",
        choices=["lockstep", "async"],
        default="lockstep",
        help="lockstep: every robot iterates when told (the same estimates as swarm sim); "
        "async: each at its own rate",
    )
    pr.add_argument(
        "--rate", type=float, default=20.0, help="async: iterations per second per robot [1/s]"
    )
    pr.add_argument(
        "--faults", type=Path, default=None, help="a YAML fault schedule (default: none)"
    )
    pr.add_argument(
        "--insecure",
        action="store_true",
        help="no credentials and no access control: any process that reaches the run's "
        "port may speak for any robot (a trusted bench only; README, Security)",
    )
    pr.add_argument(
        "--log-denials",
        action="store_true",
        help="run the router as a process of its own that logs every message its access rules "
        "refuse (logs/router.log; totals in results.json's refused.router)",
    )
    pr.add_argument(
        "--spawn",
        choices=["fork", "exec"],
        default=None,
        help="how agents start: forked from one warmed parent, or each as a new swarm-agent "
        "command (default: fork on Linux, else exec)",
    )
    pr.set_defaults(func=cmd_run)
    pc = sub.add_parser(  # internal (compose's coordinator service): not listed in swarm --help
        "coordinator",
        description="the coordinator as its own process (compose's coordinator service); "
        "every option is also a SWARM_* environment variable",
    )
    add_run_options(pc)
    pc.add_argument("--run", default="run", help="the run's name (its Zenoh keys and folder)")
    pc.add_argument(
        "--connect",
        action="append",
        default=None,
        help="router endpoint, repeatable (default: tcp/127.0.0.1:7447)",
    )
    pc.add_argument(
        "--zenoh-mode", choices=["client", "peer"], default="client", help="Zenoh session mode"
    )
    pc.add_argument(
        "--run-mode",
        choices=["lockstep", "async"],
        default="lockstep",
        help="as swarm run's --mode",
    )
    pc.add_argument(
        "--rate", type=float, default=20.0, help="async: iterations per second per robot [1/s]"
    )
    pc.add_argument(
        "--join-timeout", type=float, default=120.0, help="wait for every robot to join [s]"
    )
    pc.add_argument(
        "--report-timeout",
        type=float,
        default=60.0,
        help="wait for a robot's report before it counts as lost [s]",
    )
    pc.add_argument("--router-timeout", type=float, default=30.0, help=ROUTER_TIMEOUT_HELP)
    pc.add_argument(
        "--faults", type=Path, default=None, help="a YAML fault schedule (default: none)"
    )
    pc.add_argument(
        "--credentials",
        type=Path,
        default=None,
        help="its credentials file, mode 600 (the coordinator's of the run; default: none, a "
        "router without authentication)",
    )
    pc.add_argument(
        "--placement",
        type=Path,
        default=None,
        help="robot ids to containers, as swarm compose-run handed out their credentials: "
        "container faults go there, never to a joiner's hostname (default: none)",
    )
    pc.add_argument(
        "--resume",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="go on with the run of the journal in the run's folder, if it is this run's "
        "(same --run and settings) and not complete (a restarted coordinator; the agents "
        "keep their graphs); else start afresh",
    )
    pc.add_argument(
        "--fault-backend",
        choices=["auto", "docker", "none"],
        default="auto",
        help="who pauses/kills/restarts robots (auto: docker if its socket is there)",
    )
    pc.set_defaults(func=cmd_coordinator)
    return pc


def cmd_run(a: argparse.Namespace) -> int:
    from coordinator.runtime.launcher import run_emulator

    console = Console()
    cfg = config_from_args(a, "gbp")
    check_rate(a)
    if a.log_denials and a.insecure:
        raise ConfigError("--log-denials: there are no access rules to refuse by with --insecure")
    cfg = dataclasses.replace(cfg, mode=a.mode, rate_hz=a.rate)
    faults = load_faults(a, cfg)
    out = a.out or default_out("run")
    observer = run_observers(a, out)
    with progress_bar(console) as prog:
        progress = named_tasks(prog)
        res = run_emulator(
            cfg,
            out,
            progress=progress,
            faults=faults,
            spawn=a.spawn,
            observer=observer,
            secure=not a.insecure,
            router="process" if a.log_denials else "embedded",
            log_denials=a.log_denials,
        )
    path = res.write(out)
    print_report(res, console)
    if res.extra.get("left"):
        console.print(f"robots that left: {res.extra['left']}")
    print_faults(res.to_json(), console)
    console.print(f"results: {path}  trajectories: {out / 'tum'}  logs: {out / 'logs'}")
    if a.mcap:
        console.print(f"ROS 2 recording: {a.mcap}")
    if a.rerun_save:
        console.print(f"recording: {a.rerun_save} (open it with: rerun {a.rerun_save})")
    return 0


def cmd_coordinator(a: argparse.Namespace) -> int:
    """The coordinator as its own process (compose): a Zenoh client of the router."""
    import zenoh

    from agent.credentials import CredentialsError
    from agent.credentials import load as load_credentials
    from agent.session import RouterUnreachableError, Security, wait_for_router, zenoh_config
    from coordinator.deploy.dockerfaults import make_backend
    from coordinator.runtime.coordinator import Coordinator
    from coordinator.runtime.faults import FaultInjector

    cfg = config_from_args(a, "gbp")
    check_rate(a)
    cfg = dataclasses.replace(cfg, mode=a.run_mode, rate_hz=a.rate)
    env = getattr(a, "env_sources", None)
    for flag, dest in (
        ("--join-timeout", "join_timeout"),
        ("--report-timeout", "report_timeout"),
        ("--router-timeout", "router_timeout"),
    ):
        v = getattr(a, dest)
        if not v > 0:
            raise ConfigError(f"{source(flag, dest, v, env)}: invalid value {v!r} (seconds, > 0)")
    import protocol as P

    try:
        P.join_key(a.run)
    except P.KeyExprError as e:
        raise ConfigError(f"{source('--run', 'run', a.run, env)}: {e}") from None
    security = None
    if a.credentials is not None:
        try:
            security = Security(credentials=load_credentials(a.credentials))
        except CredentialsError as e:
            where = source("--credentials", "credentials", a.credentials, env)
            raise ConfigError(f"{where}: {e}") from None
    schedule = load_faults(a, cfg)
    backend = make_backend(a.fault_backend, {f.kind for f in schedule}, a.placement)
    injector = FaultInjector(schedule, cfg.world.robots, backend)
    observer = run_observers(a, (a.out or Path("runs")) / a.run)
    try:
        wait_for_router(tuple(a.connect), a.router_timeout, a.connect_from_env or "--connect")
    except RouterUnreachableError as e:
        raise ConfigError(str(e)) from None
    out = (a.out or Path("runs")) / a.run
    out.mkdir(parents=True, exist_ok=True)
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config(a.zenoh_mode, tuple(a.connect), (), security=security))
    coord = Coordinator(
        cfg,
        session,
        a.run,
        out,
        join_timeout_s=a.join_timeout,
        report_timeout_s=a.report_timeout,
        faults=injector,
        observer=observer,
        resume=a.resume,
    )
    try:
        res = coord.execute()
    finally:
        coord.close()
        session.close()
    path = res.write(out)
    print_report(res)
    print_faults(res.to_json())
    print(f"results: {path}")
    return 0

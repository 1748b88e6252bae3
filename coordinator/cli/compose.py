"""``swarm compose-run`` (the emulator in containers, :mod:`coordinator.deploy.compose`) and
``swarm fault`` (one fault into a running swarm, asked of its coordinator by a query on
``swarm/<run>/ctl/fault``; inside compose:
``docker compose -p PROJECT exec coordinator swarm fault kill 3``)."""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from coordinator.cli.options import (
    ConfigError,
    add_run_options,
    check_rate,
    config_from_args,
    default_out,
    load_faults,
    print_faults,
    progress_bar,
)
from coordinator.deploy.compose import (
    COMPOSE_FILES,
    DEFAULT_IMAGE,
    ROOT,
    ComposeError,
    MemorySampler,
    _agent_rss,
    _memory_summary,
    _print_memory,
    _service_container,
    _wait_services_exit,
    build_image,
    compose_command,
    docker_client,
    follow_log,
    run_name_of,
    swarm_env,
)
from coordinator.runs.result import print_report


def add(sub: Any) -> None:
    pc = sub.add_parser(
        "compose-run",
        help="build the image, run router + coordinator + N agent containers with a fault "
        "schedule, collect logs and results, report, tear down",
    )
    add_run_options(pc)
    pc.add_argument("--faults", type=Path, default=None, help="a YAML fault schedule")
    pc.add_argument("--mode", choices=["lockstep", "async"], default="lockstep")
    pc.add_argument("--rate", type=float, default=20.0, help="async: iterations per second")
    pc.add_argument(
        "--sites",
        type=int,
        default=1,
        help="1: one network and router; 2: two networks, a router each, connected",
    )
    pc.add_argument("--image", default=DEFAULT_IMAGE)
    pc.add_argument(
        "--build",
        choices=["auto", "always", "never"],
        default="auto",
        help="auto: run docker/build-image.sh if the image is missing or older than the sources",
    )
    pc.add_argument("--compose-file", type=Path, default=None)
    pc.add_argument("--project", default=None, help="compose project name (default gbp-<run>)")
    pc.add_argument("--join-timeout", type=float, default=180.0)
    pc.add_argument("--timeout", type=float, default=3600.0, help="seconds for the whole run")
    pc.add_argument("--sample-period", type=float, default=2.0, help="memory sampling [s]")
    pc.add_argument("--keep", action="store_true", help="leave the project running")
    pc.set_defaults(func=cmd_compose_run)

    pf = sub.add_parser("fault", help="inject one fault into a running swarm")
    pf.add_argument("kind", metavar="KIND", help="loss|delay|partition|pause|unpause|kill|restart")
    pf.add_argument(
        "value",
        metavar="VALUE",
        help="loss %%, delay ms, groups '0,1|2,3', or robot ids '3' / '1,2' / all",
    )
    pf.add_argument("--at", type=int, default=None, help="step (default: the next one)")
    pf.add_argument("--for", dest="for_", metavar="N", type=int, default=None, help="steps")
    pf.add_argument("--robots", default=None, help="loss/delay: ids '1,2' or all (default)")
    pf.add_argument("--jitter", default=None, help="delay: jitter ms")
    pf.add_argument("--layer", choices=["kernel", "channel", "both"], default=None)
    pf.add_argument("--no-wait", action="store_true", help="restart: do not hold the run")
    pf.add_argument("--run", default=os.environ.get("SWARM_RUN", "run"))
    pf.add_argument(
        "--connect",
        dest="endpoints",
        action="append",
        default=None,
        help="router endpoint (default $SWARM_ROUTER or tcp/127.0.0.1:7447)",
    )
    pf.add_argument("--router-timeout", type=float, default=10.0)
    pf.add_argument("--timeout", type=float, default=20.0)
    pf.set_defaults(func=cmd_fault)


def cmd_compose_run(a: argparse.Namespace) -> int:
    console = Console()
    # 1. every setting first: nothing starts if one is bad
    cfg = config_from_args(a, "gbp")
    check_rate(a)
    if a.sites not in COMPOSE_FILES:
        raise ConfigError(f"--sites: invalid value {a.sites!r} (1 or 2)")
    if a.sites == 2 and a.robots < 2:
        raise ConfigError(f"--robots: invalid value {a.robots!r} (--sites 2 needs >= 2 robots)")
    if not a.join_timeout > 0:
        raise ConfigError(f"--join-timeout: invalid value {a.join_timeout!r}")
    schedule = load_faults(a, cfg)
    out = (a.out or default_out("compose")).resolve()
    run = run_name_of(out)
    compose_file = a.compose_file or ROOT / COMPOSE_FILES[a.sites]
    if not compose_file.exists():
        raise ConfigError(f"--compose-file: {str(compose_file)!r} does not exist")
    project = a.project or re.sub(r"[^a-z0-9_-]", "-", f"gbp-{run}".lower())[:60]
    compose = compose_command()
    client = docker_client()

    # 2. the image
    t_build = build_image(a.image, a.build, client, lambda m: console.print(m))
    if t_build:
        console.print(f"image {a.image} built in {t_build:.1f} s")

    # 3. the project's environment: SWARM_* for the programs, GBP_SWARM_* for compose
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("results.json", "coordinator.jsonl", "estimates.npz", "compose.log"):
        (out / stale).unlink(missing_ok=True)
    faults_dir = None
    faults_in = None
    if schedule:
        faults_dir = out / "faults"
        faults_dir.mkdir(exist_ok=True)
        shutil.copy(a.faults, faults_dir / "schedule.yaml")
        faults_in = "/faults/schedule.yaml"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SWARM_")}
    env |= swarm_env(a, run, faults_in)
    env |= {
        "COMPOSE_PROJECT_NAME": project,
        "GBP_SWARM_IMAGE": a.image,
        "GBP_SWARM_RUNS": str(out.parent),
        "GBP_SWARM_FAULTS": str(faults_dir or (ROOT / "faults")),
    }
    base = [*compose, "-f", str(compose_file), "-p", project]
    if a.sites == 1:
        scale = ["--scale", f"agent={a.robots}"]
    else:
        na = (a.robots + 1) // 2
        scale = ["--scale", f"agent_a={na}", "--scale", f"agent_b={a.robots - na}"]

    def dc(
        *args: str, check: bool = True, capture: bool = True, timeout: float = 600
    ) -> subprocess.CompletedProcess:
        r = subprocess.run(
            [*base, *args], env=env, capture_output=capture, text=True, timeout=timeout
        )
        if check and r.returncode != 0:
            raise ComposeError(
                f"{' '.join(base[:1] + list(args))} failed: {(r.stderr or '')[-3000:]}"
            )
        return r

    # Ctrl-C and SIGTERM both come here as KeyboardInterrupt: always tear down
    def interrupt(*_: Any) -> None:
        raise KeyboardInterrupt

    prev = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGTERM, signal.SIGINT)}
    sampler = MemorySampler(client, project, period=a.sample_period)
    t0 = time.perf_counter()
    code = 1
    res: dict[str, Any] | None = None
    try:
        console.print(
            f"compose project {project}: router, coordinator, {a.robots} agents "
            f"({a.sites} site{'s' if a.sites > 1 else ''}); out {out}"
        )
        dc("up", "-d", "--no-build", "--remove-orphans", *scale)
        t_up = time.perf_counter() - t0
        sampler.start()
        coord = _service_container(client, project, "coordinator")
        log_path = out / "coordinator.jsonl"
        pos = 0
        joined: set[int] = set()
        deadline = time.monotonic() + a.timeout
        with progress_bar(console) as prog:
            joins = prog.add_task("joins", total=a.robots)
            steps = prog.add_task("steps", total=a.steps)
            while True:
                recs, pos = follow_log(log_path, pos)
                for r in recs:
                    if r.get("kind") == "join":
                        joined.add(r.get("robot"))
                        prog.update(joins, completed=len(joined))
                    elif r.get("kind") == "step_done":
                        prog.update(steps, completed=r["step"])
                    elif r.get("kind") in ("fault_applied", "fault_lifted", "fault_error"):
                        prog.console.print(
                            f"step {r.get('step')}: {r['kind']} {r.get('id', '')} "
                            f"{r.get('fault', '')} {r.get('robots', '')} {r.get('error', '')}"
                        )
                coord.reload()
                if coord.status in ("exited", "dead"):
                    break
                if time.monotonic() > deadline:
                    raise ComposeError(f"--timeout: the run did not end within {a.timeout:g} s")
                time.sleep(0.5)
        code = int(coord.attrs["State"]["ExitCode"])
        wall = time.perf_counter() - t0
        sampler.stop()
        # give the agents a moment to write their bye and exit
        _wait_services_exit(client, project, ("agent", "agent_a", "agent_b"), 20.0)
        sampler.sample()
        logs = dc("logs", "--no-color", check=False, timeout=120)
        (out / "compose.log").write_text(logs.stdout or "")
        if code != 0 or not (out / "results.json").exists():
            tail = "\n".join((logs.stdout or "").splitlines()[-40:])
            raise ComposeError(f"the coordinator exited with code {code}; last output:\n{tail}")
        res = json.loads((out / "results.json").read_text())
        mem = _memory_summary(sampler.peaks)
        mem["agent_process_rss_mb"] = _agent_rss(out / "logs")
        res["compose"] = {
            "project": project,
            "sites": a.sites,
            "image": a.image,
            "build_s": t_build,
            "up_s": t_up,
            "wall_s": wall,
            "memory": mem,
        }
        (out / "results.json").write_text(json.dumps(res, indent=1))
        print_report(res, console)
        print_faults(res, console)
        _print_memory(console, Table, mem)
        n_logs = len(list((out / "logs").glob("agent-*.jsonl")))
        console.print(
            f"wall time {wall:.1f} s (up {t_up:.1f} s); agent logs: {n_logs} in "
            f"{out / 'logs'}; results: {out / 'results.json'}; container output: "
            f"{out / 'compose.log'}"
        )
        return 0
    except KeyboardInterrupt:
        console.print("interrupted: tearing down")
        return 130
    finally:
        sampler.stop()
        if not a.keep:
            dc("down", "-v", "--remove-orphans", "--timeout", "5", check=False, timeout=300)
        else:
            console.print(
                f"--keep: project {project} left running; {' '.join(base)} down -v  removes it"
            )
        for sig, handler in prev.items():
            signal.signal(sig, handler)



def fault_spec(a: argparse.Namespace) -> dict[str, Any]:
    """The schedule entry of ``swarm fault KIND VALUE [options]``."""
    from coordinator.runtime.faults import ACTIONS, FaultError

    if a.kind not in ACTIONS:
        raise FaultError(f"KIND: {a.kind!r} is not one of {', '.join(ACTIONS)}")
    spec: dict[str, Any] = {}
    v: Any = a.value
    if a.kind in ("pause", "unpause", "kill", "restart"):
        v = "all" if v == "all" else [int(x) for x in v.split(",") if x.strip()]
    elif a.kind == "partition":
        v = str(v)
    elif a.kind in ("loss", "delay"):
        v = v if v.endswith(("%", "ms", "s")) else float(v)
    spec[a.kind] = v
    if a.at is not None:
        spec["at"] = a.at
    if a.for_ is not None:
        spec["for"] = a.for_
    if a.robots is not None:
        spec["robots"] = (
            a.robots if a.robots == "all" else [int(x) for x in a.robots.split(",") if x.strip()]
        )
    if a.jitter is not None:
        spec["jitter"] = a.jitter
    if a.layer is not None:
        spec["layer"] = a.layer
    if a.no_wait:
        spec["wait"] = False
    return spec


def cmd_fault(a: argparse.Namespace) -> int:
    import socket

    import zenoh

    import protocol as P
    from agent.session import RouterUnreachableError, wait_for_router, zenoh_config

    try:
        spec = fault_spec(a)
    except ValueError as e:
        raise ConfigError(f"VALUE: {a.value!r}: {e}") from None
    connect = a.endpoints or [
        e for e in os.environ.get("SWARM_ROUTER", "tcp/127.0.0.1:7447").split(",") if e
    ]
    try:
        wait_for_router(
            tuple(connect), a.router_timeout, "--connect" if a.endpoints else "SWARM_ROUTER"
        )
    except RouterUnreachableError as e:
        raise ConfigError(str(e)) from None
    zenoh.init_log_from_env_or("error")
    req = P.FaultRequest(spec=spec, requester=f"swarm fault@{socket.gethostname()}")
    with zenoh.open(zenoh_config("client", tuple(connect), ())) as s:
        deadline = time.monotonic() + a.timeout
        while time.monotonic() < deadline:
            for reply in s.get(P.fault_key(a.run), payload=P.encode(req), timeout=5.0):
                if reply.ok is None:
                    continue
                msg = P.decode(bytes(reply.ok.payload.to_bytes()))
                if isinstance(msg, P.FaultReply):
                    if msg.ok:
                        print(f"swarm fault: {msg.message}: applied at step {msg.step}")
                        return 0
                    print(f"swarm fault: refused: {msg.message}", file=sys.stderr)
                    return 2
            time.sleep(0.5)
    print(
        f"swarm fault: no coordinator of run {a.run!r} answered in {a.timeout:g} s", file=sys.stderr
    )
    return 1

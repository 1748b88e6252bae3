"""``swarm compose-run`` (the emulator in containers, :mod:`coordinator.deploy.compose`) and
``swarm fault`` (one fault into a running swarm, asked of its coordinator by a query on
``swarm/<run>/ctl/fault``); both: ``docs/compose.md``."""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import shutil
import signal
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from coordinator.cli import options
from coordinator.deploy.compose import (
    COMPOSE_FILES,
    DEFAULT_IMAGE,
    FAULTS_IN_CONTAINER,
    ROOT,
    Project,
    build_image,
    compose_command,
    docker_client,
    prepare_out,
    run_name_of,
    site_shares,
    swarm_env,
)
from coordinator.deploy.identities import make_secrets
from coordinator.deploy.stack import STACK_FILE, Stack, SwarmMode, stack_command, swarm_mode
from coordinator.runs.result import print_report
from coordinator.runtime.faults import ACTIONS, KINDS, LAYERS, FaultError
from coordinator.runtime.faults.kinds import Impairment
from coordinator.runtime.faults.values import fraction


def add(sub: Any) -> None:
    pc = sub.add_parser(
        "compose-run",
        help="build the image, run router + coordinator + N agent containers with a fault "
        "schedule, collect logs and results, report, tear down",
    )
    options.add_run_options(pc)
    pc.add_argument(
        "--faults", type=Path, default=None, help="a YAML fault schedule (default: none)"
    )
    pc.add_argument(
        "--mode", choices=["lockstep", "async"], default="lockstep", help="as swarm run's --mode"
    )
    pc.add_argument(
        "--rate", type=float, default=20.0, help="async: iterations per second per robot [1/s]"
    )
    pc.add_argument(
        "--sites",
        type=int,
        default=1,
        help="1: one network and router; 2: two networks, a router each, connected [count]",
    )
    pc.add_argument(
        "--engine",
        choices=["compose", "swarm"],
        default="compose",
        help="compose: docker compose up; swarm: docker stack deploy on a swarm (a one-node "
        "swarm is made where there is none, and left at the end)",
    )
    pc.add_argument(
        "--agents-per-container",
        type=int,
        default=1,
        metavar="K",
        help="robots per agent container, each its own process forked from one warmed parent "
        "(agent/siblings.py); --robots (each site's share) must be a multiple [count]",
    )
    pc.add_argument("--image", default=DEFAULT_IMAGE, help="the image of every service")
    pc.add_argument(
        "--build",
        choices=["auto", "always", "never"],
        default="auto",
        help="auto: run docker/build-image.sh if the image is missing or older than the sources",
    )
    pc.add_argument(
        "--compose-file",
        type=Path,
        default=None,
        help="(default: compose.yaml, compose.two-sites.yaml with --sites 2, "
        "compose.stack.yaml with --engine swarm)",
    )
    pc.add_argument("--project", default=None, help="compose project name (default: gbp-<run>)")
    pc.add_argument(
        "--insecure",
        action="store_true",
        help="no credentials and no access control (compose.yaml alone): any container on "
        "the network may speak for any robot (a trusted bench only; README, Security)",
    )
    pc.add_argument(
        "--join-timeout", type=float, default=180.0, help="wait for every robot to join [s]"
    )
    pc.add_argument("--timeout", type=float, default=3600.0, help="the whole run [s]")
    pc.add_argument("--sample-period", type=float, default=2.0, help="memory sampling [s]")
    pc.add_argument("--keep", action="store_true", help="leave the project running")
    pc.set_defaults(func=cmd_compose_run)

    pf = sub.add_parser("fault", help="inject one fault into a running swarm")
    pf.add_argument("kind", metavar="KIND", help="|".join(ACTIONS))
    pf.add_argument(
        "value",
        metavar="VALUE",
        help="loss: a fraction 0..1 (0.3 is 30 %%); delay: ms; rate: bit/s or '2mbit'; "
        "partition: groups '0,1|2,3'; "
        "kill, pause, ...: robot ids '3' / '1,2' / all",
    )
    pf.add_argument(
        "--at", type=int, default=None, help="the step [timestep] (default: the next one)"
    )
    pf.add_argument(
        "--for",
        dest="for_",
        metavar="N",
        type=int,
        default=None,
        help="how long [timesteps] (default: none, to the end)",
    )
    pf.add_argument(
        "--robots", default=None, help="loss/delay/rate: ids '1,2' or all (default: all)"
    )
    pf.add_argument("--jitter", default=None, help="delay: jitter [ms] (default: none)")
    pf.add_argument(
        "--from",
        dest="frm",
        default=None,
        help="loss, burst: only the batches from these robots, ids '0,1' (default: all)",
    )
    pf.add_argument(
        "--to", default=None, help="loss, burst: ... to these robots, ids '5' (default: all)"
    )
    pf.add_argument(
        "--bad-share",
        type=float,
        default=None,
        help="burst: its share of bad iterations [fraction 0..1]",
    )
    pf.add_argument(
        "--loss-bad",
        type=float,
        default=None,
        help="burst: loss in the bad state [fraction 0..1] (default: 1)",
    )
    pf.add_argument(
        "--loss-good",
        type=float,
        default=None,
        help="burst: loss in the good state [fraction 0..1] (default: 0)",
    )
    pf.add_argument(
        "--layer",
        choices=list(LAYERS),
        default=None,
        help="loss/delay: where they are made (default: both)",
    )
    pf.add_argument("--no-wait", action="store_true", help="restart: do not hold the run")
    pf.add_argument(
        "--run",
        default=os.environ.get("SWARM_RUN", "run"),
        help="the run's name (default: $SWARM_RUN, else run)",
    )
    pf.add_argument(
        "--connect",
        dest="endpoints",
        action="append",
        default=None,
        help="router endpoint (default: $SWARM_ROUTER, else tcp/127.0.0.1:7447)",
    )
    pf.add_argument(
        "--credentials",
        type=Path,
        default=os.environ.get("SWARM_CREDENTIALS"),
        help="the operator's credentials file (a run's credentials/operator.json; default: "
        "$SWARM_CREDENTIALS, else none: a run without authentication)",
    )
    pf.add_argument(
        "--router-timeout",
        type=float,
        default=10.0,
        help="wait for the router's port to accept connections [s]",
    )
    pf.add_argument(
        "--timeout", type=float, default=20.0, help="wait for the coordinator's answer [s]"
    )
    pf.set_defaults(func=cmd_fault)


class Settings(NamedTuple):
    """compose-run's settings, checked."""

    schedule: list
    out: Path
    run: str
    file: Path
    project: str


def check_settings(a: argparse.Namespace) -> Settings:
    """Every setting first: nothing starts if one is bad (ConfigError/FaultError name it)."""
    cfg = options.config_from_args(a, "gbp")
    options.check_rate(a)
    if a.sites not in COMPOSE_FILES:
        raise options.ConfigError(f"--sites: invalid value {a.sites!r} (1 or 2)")
    if a.engine == "swarm" and a.sites != 1:
        raise options.ConfigError(
            f"--sites: invalid value {a.sites!r} with --engine swarm (a stack is one site; "
            "docs/compose.md says how to place robots on several nodes)"
        )
    if a.sites == 2 and a.robots < 2:
        raise options.ConfigError(
            f"--robots: invalid value {a.robots!r} (--sites 2 needs >= 2 robots)"
        )
    if not a.join_timeout > 0:
        raise options.ConfigError(f"--join-timeout: invalid value {a.join_timeout!r}")
    schedule = options.load_faults(a, cfg)
    check_per_container(a, schedule)
    check_cuts(a, schedule)
    out = (a.out or options.default_out("compose")).resolve()
    run = run_name_of(out)
    default_file = STACK_FILE if a.engine == "swarm" else COMPOSE_FILES[a.sites]
    compose_file = a.compose_file or ROOT / default_file
    if not compose_file.exists():
        raise options.ConfigError(f"--compose-file: {str(compose_file)!r} does not exist")
    # a stack's service names, <stack>_coordinator, must fit Docker's 63 characters
    longest = 48 if a.engine == "swarm" else 60
    project = a.project or re.sub(r"[^a-z0-9_-]", "-", f"gbp-{run}".lower())[:longest]
    return Settings(schedule, out, run, compose_file, project)


def check_per_container(a: argparse.Namespace, schedule: list) -> None:
    """``--agents-per-container K``: the robots fill whole containers (robot i in container
    i // K of its site), and a fault on containers (pause, kill, restart) or in their kernels
    names whole containers: a container's robots share its processes' fate and its network
    namespace. ConfigError naming the option or the fault otherwise."""
    k = a.agents_per_container
    if k < 1:
        raise options.ConfigError(f"--agents-per-container: invalid value {k!r} (>= 1)")
    if k == 1:
        return
    shares = site_shares(a.robots, a.sites)
    if any(n % k for n in shares):
        raise options.ConfigError(
            f"--agents-per-container: {k} does not divide the robots of each site {shares} "
            f"(--robots {a.robots}, --sites {a.sites})"
        )
    for f in schedule:
        if f.action.container:
            raise options.ConfigError(
                f"{f.label}.{f.kind}: a {f.kind} acts on a whole container, which holds "
                f"{k} robots here (--agents-per-container {k}): use 1 to {f.kind} one robot"
            )
        if not (isinstance(f.action, Impairment) and f.layer in ("kernel", "both")):
            continue
        if a.insecure:
            raise options.ConfigError(
                f"{f.label}.layer: {f.layer!r} with --agents-per-container {k} and --insecure "
                "(robots take ids as they join, so no one knows which container holds which): "
                "use layer: channel"
            )
        named = set(f.robots)
        for c in range(0, a.robots, k):
            held = set(range(c, c + k))
            if named & held and not held <= named:
                raise options.ConfigError(
                    f"{f.label}.robots: robots {sorted(named & held)} share a container with "
                    f"{sorted(held - named)} (--agents-per-container {k}), and a {f.kind} in the "
                    "kernel reaches all of them: name whole containers, or layer: channel"
                )


def check_cuts(a: argparse.Namespace, schedule: list) -> None:
    """A ``cut`` takes site B's router off the link between the sites: it needs two sites,
    the credentials (they fix which robots are at which site) and all of site B's robots,
    ``--robots`` minus the first half (rounded up)."""
    for f in schedule:
        if f.kind != "cut":
            continue
        where = f"{f.label}.cut"
        if a.sites != 2:
            raise options.ConfigError(f"{where}: a cut needs two sites (--sites 2)")
        if a.insecure:
            raise options.ConfigError(
                f"{where}: with --insecure robots take ids as they join, so no one knows "
                "which site holds which: a cut needs the credentials"
            )
        site_b = list(range(site_shares(a.robots, 2)[0], a.robots))
        if sorted(f.robots) != site_b:
            raise options.ConfigError(
                f"{where}: {sorted(f.robots)} is not site b's robots {site_b} (site a, the "
                "coordinator's, holds the first half of --robots, rounded up)"
            )


@contextlib.contextmanager
def interrupts() -> Iterator[None]:
    """Ctrl-C and SIGTERM both as KeyboardInterrupt (so that the project is torn down)."""

    def interrupt(*_: Any) -> None:
        raise KeyboardInterrupt

    prev = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in prev.items():
            signal.signal(sig, handler)


def show_progress(prog: Progress, robots: int, steps: int) -> Callable[[dict[str, Any]], None]:
    """An ``on_record`` for :meth:`Project.follow`: bars of joins and steps, and a line per
    fault applied, lifted or failed."""
    joins = prog.add_task("joins", total=robots)
    done = prog.add_task("steps", total=steps)
    joined: set[int] = set()

    def on_record(r: dict[str, Any]) -> None:  # a line of agent.jsonlog's schema
        event, f = r.get("event"), r.get("fields") or {}
        if event == "join":
            joined.add(f.get("robot"))
            prog.update(joins, completed=len(joined))
        elif event == "step_done":
            prog.update(done, completed=f["step"])
        elif event in ("fault_applied", "fault_lifted", "fault_error"):
            prog.console.print(
                f"step {f.get('step')}: {event} {f.get('id', '')} "
                f"{f.get('fault', '')} {f.get('robots', '')} {f.get('error', '')}"
            )

    return on_record


def report(console: Console, res: dict[str, Any], project: Project) -> None:
    """The report of ``swarm run``, the faults, the containers' peak memory by service (and
    the agent processes' own) and where the files are."""
    print_report(res, console)
    options.print_faults(res, console)
    mem = res["compose"]["memory"]
    t = Table(title="peak memory per container (MB)")
    for col in ("service", "containers", "median", "max", "total"):
        t.add_column(col, justify="right")
    for svc, s in mem["by_service"].items():
        mb = (f"{s[k]:.0f}" for k in ("median_mb", "max_mb", "total_mb"))
        t.add_row(svc, str(s["containers"]), *mb)
    console.print(t)
    rss = mem.get("agent_process_rss_mb") or {}
    if rss:
        console.print(
            f"(cgroup peaks include page cache) agent process peak RSS: median "
            f"{rss['median']:.0f} MB, max {rss['max']:.0f} MB over {rss['agents']:.0f} agents"
        )
    out = project.out
    n_logs = len(list((out / "logs").glob("agent-*.jsonl")))
    console.print(
        f"wall time {project.wall_s:.1f} s (up {project.up_s:.1f} s); agent logs: {n_logs} in "
        f"{out / 'logs'}; results: {out / 'results.json'}; container output: "
        f"{out / 'compose.log'}"
    )


def cmd_compose_run(a: argparse.Namespace) -> int:
    console = Console()
    s = check_settings(a)
    command = stack_command() if a.engine == "swarm" else compose_command()
    client = docker_client()
    t_build = build_image(a.image, a.build, client, console.print)
    if t_build:
        console.print(f"image {a.image} built in {t_build:.1f} s")
    if options.check_view(a):
        start_view(a, client, console)
    faults_dir = prepare_out(s.out, a.faults if s.schedule else None)
    swarm = swarm_env(a, s.run, FAULTS_IN_CONTAINER if faults_dir else None)
    secrets = None if a.insecure else make_secrets(s.run, a.robots, a.sites)
    if secrets is not None:
        console.print(
            f"credentials: {secrets.folder} (swarm fault: --credentials {secrets.operator})"
        )
    kind = Stack if a.engine == "swarm" else Project
    mode: SwarmMode | None = None
    try:
        with interrupts(), engine_mode(a.engine, client, console.print, a.keep) as mode:
            project = kind(
                command,
                s.file,
                s.project,
                client,
                s.out,
                swarm,
                faults_dir,
                sites=a.sites,
                robots=a.robots,
                image=a.image,
                sample_period=a.sample_period,
                secrets=secrets,
                per_container=a.agents_per_container,
            )
            return run_project(a, s, project, t_build, console)
    finally:
        if mode is not None:  # after the swarm was left (or kept, with --keep)
            record_swarm(s.out, mode, keep=a.keep)


def run_project(
    a: argparse.Namespace, s: Settings, project: Project, t_build: float, console: Console
) -> int:
    """Up, follow with progress bars, collect and report, then down (unless ``--keep``)."""
    try:
        what = "stack" if a.engine == "swarm" else "compose project"
        console.print(
            f"{what} {s.project}: router, coordinator, {a.robots} agents "
            f"({a.sites} site{'s' if a.sites > 1 else ''}); out {s.out}"
        )
        project.up()
        with options.progress_bar(console) as prog:
            project.follow(show_progress(prog, a.robots, a.steps), a.timeout)
        report(console, project.collect(t_build), project)
        save_view(a, s.out, console)
        return 0
    except KeyboardInterrupt:
        console.print("interrupted: tearing down")
        return 130
    finally:
        project.close(keep=a.keep)
        if a.keep:
            down = f"rm {s.project}" if a.engine == "swarm" else "down -v"
            console.print(
                f"--keep: {s.project} left running; {' '.join(project.base)} {down}  removes it"
            )


@contextlib.contextmanager
def engine_mode(
    engine: str, client: Any, log: Callable[[str], None], keep: bool
) -> Iterator[SwarmMode | None]:
    """``--engine swarm``: :func:`swarm_mode` (a swarm for the run); compose: nothing."""
    if engine != "swarm":
        yield None
        return
    with swarm_mode(client, log, keep) as mode:
        yield mode


def record_swarm(out: Path, mode: SwarmMode, keep: bool) -> None:
    """The swarm's state before the run and what was done to it, in ``results.json``
    (``compose.swarm``); with ``--keep`` the swarm is not left either."""
    import json

    path = out / "results.json"
    if not path.exists():
        return
    res = json.loads(path.read_text())
    res.setdefault("compose", {})["swarm"] = mode.record() | {"kept": keep}
    path.write_text(json.dumps(res, indent=1))


def start_view(a: argparse.Namespace, client: Any, console: Console) -> None:
    """The live view of a compose run: the image must have rerun-sdk (the containers log);
    ``--rerun`` spawns a viewer here, which they reach as ``host.docker.internal``."""
    try:
        client.containers.run(a.image, ["python", "-c", "import rerun"], remove=True)
    except Exception:  # noqa: BLE001 - a non-zero exit (ContainerError) or no such image
        raise options.ConfigError(
            f"--rerun, --rerun-connect, --rerun-save: image {a.image} has no rerun-sdk; build "
            f"it with the view extra: EXTRAS=lm,view docker/build-image.sh --tag {a.image}"
        ) from None
    if a.rerun:
        import rerun as rr

        rr.spawn(port=9876, connect=False, hide_welcome_screen=True)
        console.print("rerun viewer on port 9876 (the containers: host.docker.internal:9876)")


def save_view(a: argparse.Namespace, out: Path, console: Console) -> None:
    """``--rerun-save FILE``: the recording the containers made in ``out``, moved to FILE."""
    if a.rerun_save is None:
        return
    made = out / "view.rrd"
    if not made.exists():
        console.print(f"--rerun-save: the coordinator left no recording ({made})")
        return
    if made.resolve() != a.rerun_save.resolve():
        a.rerun_save.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(made, a.rerun_save)
    console.print(f"recording: {a.rerun_save} (open it with: rerun {a.rerun_save})")


def robot_ids_option(text: str | None, option: str) -> list[int] | str | None:
    """``'1,2'`` -> [1, 2], ``all`` as it is, None if not given; ConfigError naming
    ``option`` if it is not a list of ids."""
    if text is None or text == "all":
        return text
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise options.ConfigError(f"{option}: {text!r} is not robot ids ('1,2' or all)") from None


def fault_spec(a: argparse.Namespace) -> dict[str, Any]:
    """The schedule entry of ``swarm fault KIND VALUE [options]``."""
    if a.kind not in ACTIONS:
        raise FaultError(f"KIND: {a.kind!r} is not one of {', '.join(ACTIONS)}")
    spec: dict[str, Any] = {a.kind: KINDS[a.kind].from_text(a.value)}
    if a.kind == "loss":  # a fraction, as every loss: refused here, before anything is sent
        fraction(spec["loss"], "loss")
    given: dict[str, Any] = {"at": a.at, "for": a.for_, "jitter": a.jitter, "layer": a.layer}
    for key, option, ids in (
        ("robots", "--robots", a.robots),
        ("from", "--from", a.frm),
        ("to", "--to", a.to),
    ):
        given[key] = robot_ids_option(ids, option)
    given |= {"bad_share": a.bad_share, "loss_bad": a.loss_bad, "loss_good": a.loss_good}
    spec |= {k: v for k, v in given.items() if v is not None}
    if a.no_wait:
        spec["wait"] = False
    return spec


def cmd_fault(a: argparse.Namespace) -> int:
    import socket

    import zenoh

    import protocol as P
    from agent.credentials import CredentialsError
    from agent.credentials import load as load_credentials
    from agent.session import RouterUnreachableError, Security, wait_for_router, zenoh_config

    try:
        spec = fault_spec(a)
    except options.ConfigError:
        raise
    except ValueError as e:
        raise options.ConfigError(f"VALUE: {a.value!r}: {e}") from None
    connect = a.endpoints or [
        e for e in os.environ.get("SWARM_ROUTER", "tcp/127.0.0.1:7447").split(",") if e
    ]
    try:
        wait_for_router(
            tuple(connect), a.router_timeout, "--connect" if a.endpoints else "SWARM_ROUTER"
        )
    except RouterUnreachableError as e:
        raise options.ConfigError(str(e)) from None
    security = None
    if a.credentials is not None:
        try:
            security = Security(credentials=load_credentials(a.credentials))
        except CredentialsError as e:
            raise options.ConfigError(f"--credentials: {e}") from None
    zenoh.init_log_from_env_or("error")
    req = P.FaultRequest(spec=spec, requester=f"swarm fault@{socket.gethostname()}")
    try:
        session = zenoh.open(
            zenoh_config(
                "client",
                tuple(connect),
                (),
                security=security,
                connect_timeout_ms=int(1e3 * a.router_timeout),
            )
        )
    except zenoh.ZError as e:
        raise options.ConfigError(
            f"--connect {','.join(connect)}: the router refused the session (wrong or missing "
            f"--credentials?): {e}"
        ) from None
    with session as s:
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

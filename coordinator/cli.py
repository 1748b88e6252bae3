"""The ``swarm`` command line.

``swarm sim``     the whole swarm in this process (fast path; ``--solver gbp|lm``)
``swarm run``     the emulator: a coordinator and N ``swarm-agent`` processes over Zenoh
``swarm mrclam``  real data: UTIAS MR.CLAM in SE(2), sliding-window GBP (paper Table II)
``swarm compose-run``  the emulator in containers: router, coordinator, N agents, faults
``swarm fault``   inject a fault into a running swarm by hand
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from agent.envsettings import EnvError, apply_env_defaults, check_unknown, source
from agent.gbp.settings import GBPSettings
from coordinator.channel import ChannelConfig
from coordinator.report import print_report, write_results
from coordinator.sim import RunConfig, run_gbp
from coordinator.world import WorldConfig


class ConfigError(ValueError):
    """A bad setting; the message names the setting and the value."""


def parse_partitions(text: str | None) -> tuple[tuple[int, ...], ...]:
    """``"0,1,2|3,4"`` -> ((0, 1, 2), (3, 4))."""
    if not text:
        return ()
    try:
        return tuple(tuple(int(x) for x in g.split(",") if x.strip()) for g in text.split("|"))
    except ValueError as e:
        raise ConfigError(f"--partitions: cannot parse {text!r} (use e.g. 0,1,2|3,4)") from e


def add_run_options(p: argparse.ArgumentParser) -> None:
    """Options common to every way of running the swarm."""
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--iters", type=int, default=30, help="GBP iterations after each motion")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--calib", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--robust", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--dropout", type=float, default=0.3, help="internal and external")
    p.add_argument("--outliers", type=float, default=0.0)
    p.add_argument("--lambda-max", type=float, default=10.0, help="cap of the regulariser")
    p.add_argument(
        "--paper-lambda", action="store_true", help="the paper's regulariser, no cap on lambda"
    )
    p.add_argument("--comm-range", type=float, default=None, help="metres (default unlimited)")
    p.add_argument("--comm-loss", type=float, default=0.0)
    p.add_argument("--partitions", type=str, default=None, help="groups, e.g. 0,1,2|3,4")
    p.add_argument("--out", type=Path, default=None)


def config_from_args(a: argparse.Namespace, solver: str = "gbp") -> RunConfig:
    checks = [
        ("--robots", a.robots, a.robots >= 1),
        ("--steps", a.steps, a.steps >= 1),
        ("--iters", a.iters, a.iters >= 1),
        ("--dropout", a.dropout, 0.0 <= a.dropout <= 1.0),
        ("--outliers", a.outliers, 0.0 <= a.outliers <= 1.0),
        ("--comm-loss", a.comm_loss, 0.0 <= a.comm_loss <= 1.0),
        ("--comm-range", a.comm_range, a.comm_range is None or a.comm_range >= 0.0),
        ("--lambda-max", a.lambda_max, a.lambda_max > 0.0),
    ]
    env = getattr(a, "env_sources", None)
    for name, value, ok in checks:
        if not ok:
            where = source(name, name[2:].replace("-", "_"), value, env)
            raise ConfigError(f"{where}: invalid value {value!r}")
    parts = parse_partitions(a.partitions)
    for g in parts:
        for r in g:
            if not 0 <= r < a.robots:
                raise ConfigError(
                    f"--partitions: robot {r} does not exist (robots 0..{a.robots - 1})"
                )
    gbp = GBPSettings(
        seed=a.seed,
        calib=a.calib,
        robust=a.robust,
        dropout_internal=a.dropout,
        dropout_external=a.dropout,
        lambda_max=None if a.paper_lambda else a.lambda_max,
        iters_per_step=a.iters,
    )
    return RunConfig(
        world=WorldConfig(robots=a.robots, steps=a.steps, seed=a.seed, outliers=a.outliers),
        gbp=gbp,
        channel=ChannelConfig(
            comm_range=a.comm_range, loss=a.comm_loss, partitions=parts, seed=a.seed
        ),
        solver=solver,
    )


def default_out(kind: str) -> Path:
    return Path("runs") / f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}"


def progress_bar(console: Console) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )


def named_tasks(prog: Progress) -> Callable[[str, int, int], None]:
    """A ``progress(what, done, total)`` callback: one bar per ``what``, added on first use."""
    tasks: dict[str, int] = {}

    def progress(what: str, done: int, total: int) -> None:
        if what not in tasks:
            tasks[what] = prog.add_task(what, total=total)
        prog.update(tasks[what], completed=done)

    return progress


def cmd_sim(a: argparse.Namespace) -> int:
    console = Console()
    cfg = config_from_args(a, a.solver)
    out = a.out or default_out("sim")
    if a.solver == "lm":
        from coordinator.baselines.lm import run_lm

        with console.status("GTSAM Levenberg-Marquardt"):
            res = run_lm(cfg)
    else:
        with progress_bar(console) as prog:
            task = prog.add_task("GBP iterations", total=cfg.world.steps * cfg.gbp.iters_per_step)
            res = run_gbp(cfg, progress=lambda k, n: prog.update(task, completed=k))
    path = write_results(out, res)
    print_report(res, console)
    console.print(f"results: {path}")
    return 0


def load_faults(a: argparse.Namespace, cfg: RunConfig) -> list:
    """The validated fault schedule of ``--faults`` (empty without one)."""
    from coordinator.faults import load_schedule

    if not getattr(a, "faults", None):
        return []
    where = source("--faults", "faults", a.faults, getattr(a, "env_sources", None))
    return load_schedule(a.faults, cfg.world.robots, cfg.world.steps, setting=where)


def check_rate(a: argparse.Namespace) -> None:
    if not a.rate > 0:
        where = source("--rate", "rate", a.rate, getattr(a, "env_sources", None))
        raise ConfigError(f"{where}: invalid value {a.rate!r} (iterations per second, > 0)")


def cmd_run(a: argparse.Namespace) -> int:
    from coordinator.launcher import run_emulator

    console = Console()
    cfg = config_from_args(a, "gbp")
    check_rate(a)
    cfg = dataclasses.replace(cfg, mode=a.mode, rate_hz=a.rate)
    faults = load_faults(a, cfg)
    out = a.out or default_out("run")
    with progress_bar(console) as prog:
        progress = named_tasks(prog)
        res = run_emulator(cfg, out, progress=progress, faults=faults, spawn=a.spawn)
    path = write_results(out, res)
    print_report(res, console)
    if res.get("left"):
        console.print(f"robots that left: {res['left']}")
    print_faults(res, console)
    console.print(f"results: {path}  logs: {out / 'logs'}")
    return 0


def cmd_coordinator(a: argparse.Namespace) -> int:
    """The coordinator as its own process (compose): a Zenoh client of the router."""
    import zenoh

    from agent.node import RouterUnreachableError, wait_for_router, zenoh_config
    from coordinator.dockerfaults import make_backend
    from coordinator.faults import FaultInjector
    from coordinator.process import Coordinator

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
    schedule = load_faults(a, cfg)
    backend = make_backend(a.fault_backend, {f.kind for f in schedule})
    injector = FaultInjector(schedule, cfg.world.robots, backend)
    try:
        wait_for_router(tuple(a.connect), a.router_timeout, a.connect_from_env or "--connect")
    except RouterUnreachableError as e:
        raise ConfigError(str(e)) from None
    out = (a.out or Path("runs")) / a.run
    out.mkdir(parents=True, exist_ok=True)
    zenoh.init_log_from_env_or("error")
    session = zenoh.open(zenoh_config(a.zenoh_mode, tuple(a.connect), ()))
    coord = Coordinator(
        cfg,
        session,
        a.run,
        out,
        join_timeout_s=a.join_timeout,
        report_timeout_s=a.report_timeout,
        faults=injector,
    )
    try:
        res = coord.execute()
    finally:
        coord.close()
        session.close()
    path = write_results(out, res)
    print_report(res)
    print_faults(res)
    print(f"results: {path}")
    return 0


def print_faults(res: dict, console: Console | None = None) -> None:
    """The fault windows and rejoins of a run, one line each."""
    console = console or Console()
    for f in res.get("faults") or []:
        span = f"steps {f['from_step']}..{'end' if f['to_step'] is None else f['to_step']}"
        if f["kind"] in ("restart", "unpause"):
            span = f"step {f['from_step']}"
        shown = ("loss_percent", "delay_ms", "jitter_ms", "groups", "layer")
        extra = {k: v for k, v in f.items() if k in shown}
        console.print(
            f"fault {f['id']}: {f['kind']} robots {f['robots']} {span} {extra or ''}"
            f"{' errors: ' + '; '.join(f['errors']) if f.get('errors') else ''}"
        )
    for r in res.get("rejoined") or []:
        console.print(f"robot {r['robot']} rejoined at step {r['step']}")


def cmd_mrclam(a: argparse.Namespace) -> int:
    from coordinator.datasets.mrclam import DatasetError
    from coordinator.mrclam_run import MrclamConfig, load, run_map, write_outputs
    from coordinator.mrclam_run import run as run_mrclam

    console = Console()
    checks = [
        ("--window", a.window, a.window >= 2),
        ("--dt", a.dt, a.dt > 0.0),
        ("--duration", a.duration, a.duration is None or a.duration > 0.0),
        ("--iters", a.iters, a.iters >= 1),
        ("--dropout", a.dropout, 0.0 <= a.dropout <= 1.0),
        ("--range-sigma-per-m", a.range_sigma_per_m, 0.0 <= a.range_sigma_per_m < math.inf),
    ]
    for name, value, ok in checks:
        if not ok:
            raise ConfigError(f"{name}: invalid value {value!r}")
    if a.solver == "map" and a.backend != "inproc":
        raise ConfigError(
            f"--solver map: runs in process (centralised); --backend {a.backend} is for GBP"
        )
    gbp = GBPSettings(
        seed=a.seed,
        robust=a.robust,
        dropout_internal=a.dropout,
        dropout_external=a.dropout,
        iters_per_step=a.iters,
    )
    cfg = MrclamConfig(
        dataset=a.dataset,
        dt=a.dt,
        duration=a.duration,
        t_start=a.t_start,
        window=a.window,
        window_prior=a.window_prior,
        calib=a.calib,
        calib_noise=a.calib_noise,
        seed=a.seed,
        gbp=gbp,
        backend=a.backend,
        range_sigma_per_m=a.range_sigma_per_m,
    )
    try:
        ds = load(cfg)
    except DatasetError as e:
        print(f"swarm: dataset {cfg.dataset}: {e}", file=sys.stderr)
        return 2
    out = a.out or default_out("mrclam")
    steps = ds.times.shape[0] - 1
    console.print(
        f"MR.CLAM {cfg.dataset.name}: {len(ds.robots)} robots, {steps} steps of {cfg.dt} s, "
        f"window {cfg.window}, calib {'on' if cfg.calib else 'off'}, "
        f"calib noise {'on' if cfg.calib_noise else 'off'}, "
        + ("centralised batch MAP" if a.solver == "map" else f"GBP, backend {cfg.backend}")
    )
    with progress_bar(console) as prog:
        progress = named_tasks(prog)
        if a.solver == "map":
            res = run_map(cfg, ds, progress=lambda k, n: progress("steps", k, n))
        else:
            res = run_mrclam(cfg, out, ds, progress)
    paths = write_outputs(out, res, ds)
    print_report(res, console)
    cal = res["calibration"]
    if cfg.calib:
        g, e = cal["given_offset"], cal["estimated_offset"]
        console.print(
            f"sensor extrinsic offset from identity (RMSE over robots): given "
            f"{g['t_rmse_m']:.4f} m / {g['r_rmse_deg']:.3f} deg -> estimated "
            f"{e['t_rmse_m']:.4f} m / {e['r_rmse_deg']:.3f} deg"
        )
    console.print(f"results: {paths['results']}  plot: {paths['plot']}  TUM: {paths['tum']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="swarm", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    ps = sub.add_parser("sim", help="run the swarm in this process")
    add_run_options(ps)
    ps.add_argument("--solver", choices=["gbp", "lm"], default="gbp")
    ps.set_defaults(func=cmd_sim)
    pr = sub.add_parser("run", help="the emulator: coordinator + N swarm-agent processes")
    add_run_options(pr)
    pr.add_argument("--mode", choices=["lockstep", "async"], default="lockstep")
    pr.add_argument("--rate", type=float, default=20.0, help="async: iterations per second")
    pr.add_argument("--faults", type=Path, default=None, help="a YAML fault schedule")
    pr.add_argument(
        "--spawn",
        choices=["fork", "exec"],
        default=None,
        help="how agents start: forked from one warmed parent (default on Linux) or each "
        "as a new swarm-agent command",
    )
    pr.set_defaults(func=cmd_run)
    pm = sub.add_parser("mrclam", help="real data: UTIAS MR.CLAM, sliding-window GBP")
    pm.add_argument("--dataset", type=Path, required=True, help="an MRCLAM_DatasetN folder")
    pm.add_argument(
        "--calib-noise", action="store_true", help="add noise (0.05 m, 10 deg) to the given T_BS"
    )
    pm.add_argument(
        "--calib", action=argparse.BooleanOptionalAction, default=True, help="auto-calibration"
    )
    pm.add_argument("--window", type=int, default=30, help="timesteps in the sliding window")
    pm.add_argument(
        "--window-prior",
        choices=["joint", "messages"],
        default="joint",
        help="what a timestep leaving the window leaves: joint (default), one dense prior per "
        "robot on its next pose and extrinsics; messages, per-variable constant messages",
    )
    pm.add_argument("--dt", type=float, default=1.0, help="grid step [s]")
    pm.add_argument("--duration", type=float, default=None, help="seconds of data (default all)")
    pm.add_argument("--t-start", type=float, default=None, help="first grid time [s]")
    pm.add_argument("--iters", type=int, default=30, help="GBP iterations per step")
    pm.add_argument("--seed", type=int, default=0)
    pm.add_argument("--dropout", type=float, default=0.3, help="internal and external")
    pm.add_argument("--robust", action=argparse.BooleanOptionalAction, default=True)
    pm.add_argument("--backend", choices=["inproc", "zenoh"], default="inproc")
    pm.add_argument(
        "--solver",
        choices=["gbp", "map"],
        default="gbp",
        help="gbp (default): sliding-window GBP; map: the centralised batch MAP of the same "
        "factors over the whole run (coordinator/baselines/batch_map.py)",
    )
    pm.add_argument(
        "--range-sigma-per-m",
        type=float,
        default=0.0,
        help="range sigma grows with range: max(0.08 m, this * range); 0 (default): the "
        "paper's constant 0.08 m. Dataset 6's readings against its ground truth: 0.045",
    )
    pm.add_argument("--out", type=Path, default=None)
    pm.set_defaults(func=cmd_mrclam)
    pc = sub.add_parser("coordinator", help="the coordinator process (for compose)")
    add_run_options(pc)
    pc.add_argument("--run", default="run")
    pc.add_argument("--connect", action="append", default=None, help="router endpoint")
    pc.add_argument("--zenoh-mode", choices=["client", "peer"], default="client")
    pc.add_argument("--run-mode", choices=["lockstep", "async"], default="lockstep")
    pc.add_argument("--rate", type=float, default=20.0)
    pc.add_argument("--join-timeout", type=float, default=120.0)
    pc.add_argument("--report-timeout", type=float, default=60.0)
    pc.add_argument(
        "--router-timeout",
        type=float,
        default=30.0,
        help="seconds to wait for the router before failing",
    )
    pc.add_argument("--faults", type=Path, default=None, help="a YAML fault schedule")
    pc.add_argument(
        "--fault-backend",
        choices=["auto", "docker", "none"],
        default="auto",
        help="who pauses/kills/restarts robots (auto: docker if its socket is there)",
    )
    pc.set_defaults(func=cmd_coordinator)
    from coordinator.compose import add_commands

    add_commands(sub, add_run_options)
    try:
        check_unknown()
        applied = apply_env_defaults(
            pc, rename={"connect": "SWARM_ROUTER", "zenoh_mode": "SWARM_MODE"}
        )
    except EnvError as e:
        print(f"swarm: {e}", file=sys.stderr)
        return 2
    a = p.parse_args(argv)
    a.env_sources = applied if a.cmd == "coordinator" else {}
    a.connect_from_env = None
    if getattr(a, "connect", "absent") is None:
        a.connect = ["tcp/127.0.0.1:7447"]
    elif isinstance(getattr(a, "connect", None), str):
        if "connect" in applied and applied["connect"][2] == a.connect:
            a.connect_from_env = applied["connect"][0]
        a.connect = [e for e in a.connect.split(",") if e]
    from coordinator.faults import FaultError

    try:
        return int(a.func(a) or 0)
    except (ConfigError, FaultError) as e:
        print(f"swarm: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"swarm: invalid setting: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

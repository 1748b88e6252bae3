"""Options shared by the commands that run the swarm, and how they become a run's config.

Every bad setting raises :class:`ConfigError` naming the setting and the value (the
environment variable when it came from one).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from agent.envsettings import source
from agent.gbp.settings import GBPSettings
from agent.measurements import MODELS
from agent.window import WINDOW_PRIORS
from coordinator.runs.config import RunConfig
from coordinator.world.channel import ChannelConfig, PathLoss
from coordinator.world.simulated import WorldConfig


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
    add_config_option(p)
    p.add_argument("--robots", type=int, default=16, help="robots in the swarm [count]")
    p.add_argument("--steps", type=int, default=20, help="motions of each robot [timesteps]")
    add_gbp_options(p, seed_help="of the world, GBP's dropout and the channel [integer]")
    p.add_argument(
        "--calib",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="estimate the extrinsics T_BS, t_BM",
    )
    p.add_argument(
        "--outliers",
        type=float,
        default=0.0,
        help="probability that an observation is an outlier [fraction 0..1]",
    )
    p.add_argument(
        "--lambda-max",
        type=float,
        default=10.0,
        help="cap of the adaptive regulariser lambda [information units]",
    )
    p.add_argument(
        "--paper-lambda",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="the paper's regulariser, no cap on lambda",
    )
    p.add_argument(
        "--comm-range",
        type=float,
        default=None,
        help="range of a link, between true positions [m] (default: none, unlimited)",
    )
    p.add_argument(
        "--comm-loss",
        type=float,
        default=0.0,
        help="probability that a batch between two robots is lost [fraction 0..1: 0.3 is 30 %%]",
    )
    p.add_argument(
        "--path-loss",
        type=str,
        default=None,
        metavar="n=3,sigma=4,margin=20,d0=1",
        help="loss that rises with distance: log-distance path loss with exponent n, "
        "shadowing sigma [dB], link margin [dB] at d0 [m]; half the batches are lost at "
        "d0 10^(margin/(10 n)) (default: none; README, channel model)",
    )
    p.add_argument(
        "--partitions",
        type=str,
        default=None,
        help="groups of robots that only hear each other, e.g. 0,1,2|3,4 (default: none)",
    )
    p.add_argument(
        "--sensor",
        choices=list(MODELS),
        default="range-bearing",
        help="what a robot measures of a peer's marker (agent.measurements)",
    )
    p.add_argument(
        "--window",
        type=int,
        default=None,
        help="each robot's sliding window [timesteps] (default: none, the whole run)",
    )
    p.add_argument(
        "--window-prior",
        choices=list(WINDOW_PRIORS),
        default="joint",
        help="what a timestep leaving the window leaves (agent.window)",
    )
    p.add_argument(
        "--out", type=Path, default=None, help="the run's folder (default: runs/KIND-TIME)"
    )
    add_view_options(p)
    add_ros2_options(p)


def add_ros2_options(p: argparse.ArgumentParser) -> None:
    """``--mcap FILE`` and ``--ros2 ENDPOINT``: the run as ROS 2 messages
    (:mod:`coordinator.outputs.ros2`)."""
    g = p.add_argument_group("ROS 2 tools (rosbags, mcap: pip install 'gbp-swarm[ros2]')")
    g.add_argument(
        "--mcap",
        metavar="FILE",
        type=Path,
        default=None,
        help="record the run's ROS 2 messages (poses with covariance, truth, paths, links, "
        "events) to FILE.mcap, which Foxglove opens",
    )
    g.add_argument(
        "--ros2",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help="publish the same messages on Zenoh, laid out as zenoh-bridge-ros2dds lays out "
        "ROS 2 topics, to the bridge or router at ENDPOINT (e.g. tcp/127.0.0.1:7447)",
    )
    g.add_argument(
        "--ros2-namespace",
        metavar="NS",
        default="/",
        help="the bridge's ROS 2 namespace, prefixed to every key (default: /, none)",
    )


def output_observers(
    a: argparse.Namespace,
    out: Path | None,
    times: Sequence[float] | None = None,
    names: Sequence[str] | None = None,
) -> list:
    """The observers that write a run's files for other tools: the TUM trajectories in
    ``out`` (None: not these), ``--mcap`` and ``--ros2``. ``times[t]``: the time of step
    ``t`` (default ``t`` s); ``names``: the robots' names (default ``robot<id>``)."""
    members: list = []
    if out is not None:
        from coordinator.outputs.tum import TumFiles

        members.append(TumFiles(out, times))
    env = getattr(a, "env_sources", None)
    mcap, ros2 = getattr(a, "mcap", None), getattr(a, "ros2", None)
    if mcap is not None and mcap.suffix != ".mcap":
        where = source("--mcap", "mcap", mcap, env)
        raise ConfigError(f"{where}: {str(mcap)!r} is not a .mcap file name")
    try:
        if mcap is not None:
            from coordinator.outputs.mcapfile import McapRecording

            members.append(McapRecording(mcap, times, names))
        if ros2:
            from coordinator.outputs.ros2bridge import Ros2Bridge

            endpoints = [e for x in ros2 for e in x.split(",") if e]
            members.append(Ros2Bridge(endpoints, times, names, a.ros2_namespace))
    except ImportError as e:
        raise ConfigError(str(e)) from None
    except ValueError as e:
        where = source("--ros2-namespace", "ros2_namespace", a.ros2_namespace, env)
        raise ConfigError(f"{where}: {e}") from None
    return members


def combine(*observers):  # noqa: ANN201, ANN002 - an Observer, or None
    """One observer of several (None among them skipped; None if none is left)."""
    from coordinator.runs.observe import Observers

    members = [o for o in observers if o is not None]
    if not members:
        return None
    return members[0] if len(members) == 1 else Observers(members)


def run_observers(a: argparse.Namespace, out: Path | None):  # noqa: ANN201 - Observer or None
    """Every observer a run's options ask for: the live view (:func:`view_observer`) and
    :func:`output_observers`."""
    return combine(view_observer(a), *output_observers(a, out))


def add_view_options(p: argparse.ArgumentParser) -> None:
    """``--rerun``, ``--rerun-connect``, ``--rerun-save``: the live view
    (:mod:`coordinator.outputs.rerun`)."""
    g = p.add_argument_group("live 3-D view (rerun-sdk: pip install 'gbp-swarm[view]')")
    g.add_argument(
        "--rerun",
        action="store_true",
        help="spawn a rerun viewer (port 9876; reuses one already there) and show the run live",
    )
    g.add_argument(
        "--rerun-connect",
        metavar="ADDR",
        default=None,
        help="show the run in the viewer or rerun gRPC server at ADDR "
        "(rerun+http://HOST:PORT/proxy, HOST:PORT or PORT)",
    )
    g.add_argument(
        "--rerun-save",
        metavar="FILE.rrd",
        type=Path,
        default=None,
        help="record the run to FILE.rrd (open it with: rerun FILE.rrd)",
    )


def view_observer(a: argparse.Namespace):  # noqa: ANN201 - an Observer, or None
    """The :class:`~coordinator.outputs.rerun.RerunObserver` of ``--rerun``,
    ``--rerun-connect`` and ``--rerun-save`` (None without them; :func:`check_view`)."""
    if not check_view(a):
        return None
    from coordinator.outputs.rerun import RerunObserver, RerunTarget

    save = a.rerun_save
    return RerunObserver(
        RerunTarget(spawn=a.rerun, connect=a.rerun_connect, save=save.resolve() if save else None)
    )


def check_view(a: argparse.Namespace) -> bool:
    """Whether the options ask for the live view; ConfigError for a bad address or file name,
    or when rerun-sdk is missing (with the install command)."""
    spawn, connect, save = a.rerun, a.rerun_connect, a.rerun_save
    if not (spawn or connect or save):
        return False
    env = getattr(a, "env_sources", None)
    if spawn and connect:
        raise ConfigError("--rerun and --rerun-connect: choose one (spawn a viewer or connect)")
    try:
        from coordinator.outputs.rerun import grpc_url, require_rerun

        require_rerun("--rerun" if spawn else "--rerun-connect" if connect else "--rerun-save")
    except ImportError as e:
        raise ConfigError(str(e)) from None
    if connect:
        try:
            grpc_url(connect)
        except ValueError as e:
            where = source("--rerun-connect", "rerun_connect", connect, env)
            raise ConfigError(f"{where}: {e}") from None
    if save is not None and save.suffix != ".rrd":
        where = source("--rerun-save", "rerun_save", save, env)
        raise ConfigError(f"{where}: {str(save)!r} is not a .rrd file name")
    return True


def add_config_option(p: argparse.ArgumentParser) -> None:
    """``--config FILE``: a scenario file (:mod:`coordinator.cli.configfile`)."""
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        default=None,
        help="a scenario file (YAML, TOML, or a run's results.json): its settings, which the "
        "options given here override",
    )


def check_loss(flag: str, dest: str, value: float, env: object) -> None:
    """A loss is a fraction 0..1 (every loss: options, fault schedules, swarm fault)."""
    if 0.0 <= value <= 1.0:
        return
    where = source(flag, dest, value, env)  # type: ignore[arg-type]
    hint = f" ({value:g} % is {value / 100:g})" if 1.0 < value <= 100.0 else ""
    raise ConfigError(f"{where}: invalid value {value!r}: a loss is a fraction 0..1{hint}")


def config_from_args(a: argparse.Namespace, solver: str = "gbp") -> RunConfig:
    checks = [
        ("--robots", a.robots, a.robots >= 1),
        ("--steps", a.steps, a.steps >= 1),
        ("--iters", a.iters, a.iters >= 1),
        ("--dropout", a.dropout, 0.0 <= a.dropout <= 1.0),
        ("--outliers", a.outliers, 0.0 <= a.outliers <= 1.0),
        ("--comm-range", a.comm_range, a.comm_range is None or a.comm_range >= 0.0),
        ("--lambda-max", a.lambda_max, a.lambda_max > 0.0),
        ("--window", a.window, a.window is None or a.window >= 2),
    ]
    env = getattr(a, "env_sources", None)
    for name, value, ok in checks:
        if not ok:
            where = source(name, name[2:].replace("-", "_"), value, env)
            raise ConfigError(f"{where}: invalid value {value!r}")
    check_loss("--comm-loss", "comm_loss", a.comm_loss, env)
    path_loss = None
    if a.path_loss is not None:
        try:
            path_loss = PathLoss.parse(a.path_loss)
        except ValueError as e:
            where = source("--path-loss", "path_loss", a.path_loss, env)
            raise ConfigError(f"{where}: {e}") from None
    parts = parse_partitions(a.partitions)
    for g in parts:
        for r in g:
            if not 0 <= r < a.robots:
                raise ConfigError(
                    f"--partitions: robot {r} does not exist (robots 0..{a.robots - 1})"
                )
    gbp = gbp_settings(a, calib=a.calib, lambda_max=None if a.paper_lambda else a.lambda_max)
    return RunConfig(
        world=WorldConfig(
            robots=a.robots,
            steps=a.steps,
            seed=a.seed,
            outliers=a.outliers,
            sensor=a.sensor,
            window=a.window,
            window_prior=a.window_prior,
        ),
        gbp=gbp,
        channel=ChannelConfig(
            comm_range=a.comm_range,
            loss=a.comm_loss,
            partitions=parts,
            seed=a.seed,
            path_loss=path_loss,
        ),
        solver=solver,
    )


def add_gbp_options(p: argparse.ArgumentParser, seed_help: str) -> None:
    """The options :func:`gbp_settings` reads: ``--iters --seed --robust --dropout``."""
    p.add_argument("--iters", type=int, default=30, help="GBP iterations per step [count]")
    p.add_argument("--seed", type=int, default=0, help=seed_help)
    p.add_argument(
        "--robust",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="DCS kernel on the observation factors",
    )
    p.add_argument(
        "--dropout",
        type=float,
        default=0.3,
        help="probability that a GBP message is dropped, internal and external [fraction 0..1]",
    )


def gbp_settings(a: argparse.Namespace, **extra: object) -> GBPSettings:
    """The GBP settings of ``--seed --robust --dropout --iters`` (and ``extra``)."""
    return GBPSettings(
        seed=a.seed,
        robust=a.robust,
        dropout_internal=a.dropout,
        dropout_external=a.dropout,
        iters_per_step=a.iters,
        **extra,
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


def load_faults(a: argparse.Namespace, cfg: RunConfig) -> list:
    """The validated fault schedule of ``--faults`` (empty without one)."""
    from coordinator.runtime.faults import load_schedule

    if not getattr(a, "faults", None):
        return []
    where = source("--faults", "faults", a.faults, getattr(a, "env_sources", None))
    return load_schedule(a.faults, cfg.world.robots, cfg.world.steps, setting=where)


def check_rate(a: argparse.Namespace) -> None:
    if not a.rate > 0:
        where = source("--rate", "rate", a.rate, getattr(a, "env_sources", None))
        raise ConfigError(f"{where}: invalid value {a.rate!r} (iterations per second, > 0)")


def print_faults(res: dict, console: Console | None = None) -> None:
    """The fault windows and rejoins of a run, one line each."""
    console = console or Console()
    for f in res.get("faults") or []:
        span = f"steps {f['from_step']}..{'end' if f['to_step'] is None else f['to_step']}"
        if f["kind"] in ("restart", "unpause"):
            span = f"step {f['from_step']}"
        shown = ("loss", "delay_ms", "jitter_ms", "groups", "layer", "burst", "bad_share")
        shown += ("loss_bad", "loss_good", "mean_loss")
        extra = {k: v for k, v in f.items() if k in shown}
        who = f"robots {f['robots']}"
        if "from" in f:
            who = f"links from {f['from']} to {f['to']}"
        console.print(
            f"fault {f['id']}: {f['kind']} {who} {span} {extra or ''}"
            f"{' errors: ' + '; '.join(f['errors']) if f.get('errors') else ''}"
        )
    for r in res.get("rejoined") or []:
        console.print(f"robot {r['robot']} rejoined at step {r['step']}")

"""Options shared by the commands that run the swarm, and how they become a run's config.

Every bad setting raises :class:`ConfigError` naming the setting and the value (the
environment variable when it came from one).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from agent.envsettings import source
from agent.gbp.settings import GBPSettings
from agent.measurements import MODELS
from agent.window import WINDOW_PRIORS
from coordinator.runs.config import RunConfig
from coordinator.world.channel import ChannelConfig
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
        help="each robot's sliding window in timesteps (default none: the whole run)",
    )
    p.add_argument(
        "--window-prior",
        choices=list(WINDOW_PRIORS),
        default="joint",
        help="what a timestep leaving the window leaves (agent.window)",
    )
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
        ("--window", a.window, a.window is None or a.window >= 2),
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
            comm_range=a.comm_range, loss=a.comm_loss, partitions=parts, seed=a.seed
        ),
        solver=solver,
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
        shown = ("loss_percent", "delay_ms", "jitter_ms", "groups", "layer")
        extra = {k: v for k, v in f.items() if k in shown}
        console.print(
            f"fault {f['id']}: {f['kind']} robots {f['robots']} {span} {extra or ''}"
            f"{' errors: ' + '; '.join(f['errors']) if f.get('errors') else ''}"
        )
    for r in res.get("rejoined") or []:
        console.print(f"robot {r['robot']} rejoined at step {r['step']}")

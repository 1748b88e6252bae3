"""``swarm sim``: the whole swarm in this process (``--solver gbp|lm``)."""

from __future__ import annotations

import argparse

from rich.console import Console

from coordinator.cli.options import (
    ConfigError,
    add_run_options,
    config_from_args,
    default_out,
    progress_bar,
    run_observers,
)
from coordinator.runs.inproc import run_gbp
from coordinator.runs.result import print_report


def add(sub) -> None:  # noqa: ANN001
    ps = sub.add_parser("sim", help="run the swarm in this process")
    add_run_options(ps)
    ps.add_argument(
        "--solver",
        choices=["gbp", "lm"],
        default="gbp",
        help="gbp: GBP; lm: GTSAM's Levenberg-Marquardt on the same graph, in batch "
        "(pip install 'gbp-swarm[lm]')",
    )
    ps.set_defaults(func=cmd_sim)


def cmd_sim(a: argparse.Namespace) -> int:
    console = Console()
    cfg = config_from_args(a, a.solver)
    out = a.out or default_out("sim")
    if a.solver == "lm" and (a.rerun or a.rerun_connect or a.rerun_save):
        raise ConfigError("--rerun, --rerun-connect, --rerun-save: with --solver gbp only")
    observer = run_observers(a, out)
    if a.solver == "lm":
        from coordinator.baselines.lm import run_lm  # GTSAM: imported only when asked for

        with console.status("GTSAM Levenberg-Marquardt"):
            res = run_lm(cfg, observer=observer)
    else:
        with progress_bar(console) as prog:
            task = prog.add_task("GBP iterations", total=cfg.world.steps * cfg.gbp.iters_per_step)
            res = run_gbp(
                cfg, progress=lambda k, n: prog.update(task, completed=k), observer=observer
            )
    path = res.write(out)
    print_report(res, console)
    console.print(f"results: {path}  trajectories: {out / 'tum'}")
    if a.mcap:
        console.print(f"ROS 2 recording: {a.mcap}")
    if a.rerun_save:
        console.print(f"recording: {a.rerun_save} (open it with: rerun {a.rerun_save})")
    return 0

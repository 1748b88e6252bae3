"""``swarm mrclam``: real data, UTIAS MR.CLAM in SE(2) with sliding-window GBP (Table II)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from rich.console import Console

from agent.window import WINDOW_PRIORS
from coordinator.cli.options import (
    ConfigError,
    add_config_option,
    add_gbp_options,
    add_ros2_options,
    add_view_options,
    combine,
    default_out,
    gbp_settings,
    named_tasks,
    output_observers,
    progress_bar,
    view_observer,
)
from coordinator.runs.result import print_report


def add(sub) -> None:  # noqa: ANN001
    pm = sub.add_parser("mrclam", help="real data: UTIAS MR.CLAM, sliding-window GBP")
    add_config_option(pm)
    pm.add_argument(
        "--dataset",
        type=Path,
        default=None,
        help="an MRCLAM_DatasetN folder (required, here or in --config)",
    )
    pm.add_argument(
        "--calib-noise",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="add noise (0.05 m, 10 deg) to the given T_BS",
    )
    pm.add_argument(
        "--calib", action=argparse.BooleanOptionalAction, default=True, help="auto-calibration"
    )
    pm.add_argument("--window", type=int, default=30, help="the sliding window [timesteps]")
    pm.add_argument(
        "--window-prior",
        choices=list(WINDOW_PRIORS),
        default="joint",
        help="what a timestep leaving the window leaves: joint, one dense prior per robot on "
        "its next pose and extrinsics; messages, per-variable constant messages",
    )
    pm.add_argument("--dt", type=float, default=1.0, help="grid step [s]")
    pm.add_argument(
        "--duration", type=float, default=None, help="data used [s] (default: none, all)"
    )
    pm.add_argument(
        "--t-start",
        type=float,
        default=None,
        help="first grid time [s] (default: none, the first time every stream is defined)",
    )
    add_gbp_options(pm, seed_help="of GBP's dropout [integer]")
    pm.add_argument(
        "--backend",
        choices=["inproc", "zenoh"],
        default="inproc",
        help="the robots in this process, or one swarm-agent process each over Zenoh",
    )
    pm.add_argument(
        "--solver",
        choices=["gbp", "map"],
        default="gbp",
        help="gbp: sliding-window GBP; map: the centralised batch MAP of the same factors over "
        "the whole run (coordinator/baselines/batch_map.py)",
    )
    pm.add_argument(
        "--range-sigma-per-m",
        type=float,
        default=0.0,
        help="range sigma grows with range: max(0.08 m, this * range); 0: the paper's "
        "constant 0.08 m. Dataset 6's readings against its ground truth: 0.045 [m/m]",
    )
    pm.add_argument(
        "--out", type=Path, default=None, help="the run's folder (default: runs/mrclam-TIME)"
    )
    add_view_options(pm)
    add_ros2_options(pm)
    pm.set_defaults(func=cmd_mrclam)


def cmd_mrclam(a: argparse.Namespace) -> int:
    from coordinator.baselines.batch_map import run_map
    from coordinator.outputs.mrclam import write_outputs
    from coordinator.runs.mrclam import run_inproc
    from coordinator.runtime.launcher import run_mrclam
    from coordinator.world.datasets.mrclam import DatasetError
    from coordinator.world.mrclam import MrclamConfig, load

    console = Console()
    if a.dataset is None:
        raise ConfigError("--dataset: missing (an MRCLAM_DatasetN folder, or dataset: in --config)")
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
    if a.solver == "map" and (a.rerun or a.rerun_connect or a.rerun_save):
        raise ConfigError("--rerun, --rerun-connect, --rerun-save: with --solver gbp only")
    if a.solver == "map" and (a.mcap or a.ros2):
        raise ConfigError("--mcap, --ros2: with --solver gbp only")
    observer = view_observer(a)
    fields = "dataset dt duration t_start window window_prior calib calib_noise seed backend"
    cfg = MrclamConfig(
        gbp=gbp_settings(a),
        range_sigma_per_m=a.range_sigma_per_m,
        **{k: getattr(a, k) for k in fields.split()},
    )
    try:
        ds = load(cfg)
    except DatasetError as e:
        print(f"swarm: dataset {cfg.dataset}: {e}", file=sys.stderr)
        return 2
    names = [f"robot{r.subject}" for r in ds.robots]  # TUM files and topics: the dataset's
    observer = combine(observer, *output_observers(a, None, ds.times, names))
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
        elif cfg.backend == "zenoh":
            res = run_mrclam(cfg, out, ds, progress, observer=observer)
        else:
            res = run_inproc(
                cfg, ds, lambda k, n: progress("GBP iterations", k, n), observer=observer
            )
    paths = write_outputs(out, res, ds)
    print_report(res, console)
    cal = res.extra["calibration"]
    if cfg.calib:
        g, e = cal["given_offset"], cal["estimated_offset"]
        console.print(
            f"sensor extrinsic offset from identity (RMSE over robots): given "
            f"{g['t_rmse_m']:.4f} m / {g['r_rmse_deg']:.3f} deg -> estimated "
            f"{e['t_rmse_m']:.4f} m / {e['r_rmse_deg']:.3f} deg"
        )
    console.print(f"results: {paths['results']}  plot: {paths['plot']}  TUM: {paths['tum']}")
    if a.mcap:
        console.print(f"ROS 2 recording: {a.mcap}")
    return 0

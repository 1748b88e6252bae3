"""Runs on MR.CLAM (Table II): in process, and their results (the output files:
:mod:`coordinator.outputs.mrclam`).

:func:`run_inproc` drives the replay (:class:`coordinator.world.mrclam.MrclamScenario`) with
the one schedule, robots on a shared graph sliding their windows together; the emulator
runs it with :func:`coordinator.runtime.launcher.run_emulator` (``scenario=``) and
:func:`result` assembles either into the results schema with the calibration report.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from agent.lie import SE2
from coordinator.runs import schedule as S
from coordinator.runs.inproc import Swarm, run_schedule
from coordinator.runs.metrics import metrics
from coordinator.runs.observe import Observer
from coordinator.runs.result import RunResult
from coordinator.world.channel import Channel, ChannelConfig
from coordinator.world.datasets.mrclam import PlanarDataset
from coordinator.world.mrclam import MrclamConfig, MrclamScenario, load
from coordinator.world.scenario import Estimates

ESTIMATE_TAKEN = "each T_WB[k] when it leaves the window; the last window at the end"


def calibration_report(T_BS: np.ndarray, t_BM: np.ndarray, given: np.ndarray) -> dict[str, Any]:
    """Per robot: the given and the estimated sensor extrinsic as (x [m], y [m], theta
    [deg]) offsets from the identity, and the estimated marker position."""

    def xyt(T: np.ndarray) -> list[list[float]]:
        p = SE2.to_xytheta(T)
        p[..., 2] = np.degrees(p[..., 2])
        return p.tolist()

    def norms(T: np.ndarray) -> dict[str, float]:
        p = SE2.to_xytheta(T)
        return {
            "t_rmse_m": float(np.sqrt(np.mean(np.sum(p[:, :2] ** 2, -1)))),
            "r_rmse_deg": float(np.degrees(np.sqrt(np.mean(p[:, 2] ** 2)))),
        }

    return {
        "given_T_BS_xy_deg": xyt(given),
        "estimated_T_BS_xy_deg": xyt(T_BS),
        "estimated_t_BM": np.asarray(t_BM).tolist(),
        "given_offset": norms(given),
        "estimated_offset": norms(T_BS),
    }


def result(
    cfg: MrclamConfig,
    sc: MrclamScenario,
    est: Estimates,
    init: Estimates,
    history: list[dict[str, Any]],
    wall_s: float,
    traffic: dict[str, Any],
    backend: str,
) -> RunResult:
    """The results schema of a MR.CLAM run, with ``calibration`` and ``data``."""
    gt = sc.truth()
    given = np.stack([p.sensor_calib for p in sc.priors])
    config = cfg.to_dict() | {
        "robots": sc.n,
        "steps": sc.steps,
        "subjects": sc.subjects,
        "t0": float(sc.ds.times[0]),
        "estimate_taken": ESTIMATE_TAKEN,
        "backend": backend,
    }
    return RunResult(
        config=config,
        initial=metrics(*init, *gt),
        final=metrics(*est, *gt),
        history=history,
        wall_s=wall_s,
        traffic=traffic,
        extra={
            "calibration": calibration_report(est.T_BS, est.t_BM, given),
            "data": {
                "grid_times": int(sc.ds.times.shape[0]),
                "robot_observations": int(sum(len(x) for s in sc._obs for x in s)),
                "landmark_observations": int(sum(len(x) for s in sc._lms for x in s)),
                "unused_first_step_observations": sc.unused_first_step,
                "dropped_unknown_barcodes": sc.ds.dropped_unknown_barcodes,
            },
        },
        estimates=est,
    )


def run_inproc(
    cfg: MrclamConfig,
    ds: PlanarDataset | None = None,
    progress: Callable[[int, int], None] | None = None,
    observer: Observer | None = None,
) -> RunResult:
    """All robots in this process, one shared graph, remote edges through the channel."""
    t0 = time.perf_counter()
    sc = MrclamScenario(load(cfg) if ds is None else ds, cfg)
    swarm = Swarm.of(sc, cfg.settings)
    sched = S.Schedule(sc.steps, cfg.settings.iters_per_step, window=sc.window)
    if observer is not None:
        observer.start(cfg.to_dict(), sc.n)
    channel = Channel(ChannelConfig(seed=cfg.seed))
    history, c = run_schedule(swarm, sched, channel, progress, observer=observer)
    traffic = {
        "inter_robot_messages_delivered": c.delivered,
        "max_lambda": c.max_lambda,
        **{f"max_graph_{k}": v for k, v in c.max_size.items()},
    }
    wall = time.perf_counter() - t0
    res = result(cfg, sc, swarm.estimates(), swarm.initial(), history, wall, traffic, "inproc")
    if observer is not None:
        observer.close(res, sc.truth())
    return res

"""The files of a MR.CLAM run (``swarm mrclam``): ``results.json``, TUM trajectories per
robot under the dataset's robot numbers (``tum/robot<subject>_{est,gt}.tum``, timestamps the
grid times) and a plot of every robot's trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coordinator.outputs.tum import write_trajectories
from coordinator.runs.result import RunResult
from coordinator.world.datasets.mrclam import PlanarDataset
from coordinator.world.mrclam import xytheta_to_se2


def write_outputs(out_dir: Path, res: RunResult, ds: PlanarDataset) -> dict[str, Path]:
    """results.json, TUM files per robot (estimate and ground truth) and a PNG plot."""
    paths = {"results": res.write(out_dir)}
    assert res.estimates is not None
    gt = np.stack([xytheta_to_se2(r.gt) for r in ds.robots])
    names = [f"robot{r.subject}" for r in ds.robots]
    paths["tum"] = write_trajectories(out_dir / "tum", res.estimates.T_WB, gt, ds.times, names)
    paths["plot"] = plot_trajectories(out_dir / "trajectories.png", res, ds)
    return paths


def plot_trajectories(path: Path, res: RunResult, ds: PlanarDataset) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    assert res.estimates is not None
    T_WB = res.estimates.T_WB
    n = len(ds.robots)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.4), squeeze=False)
    lm = np.stack([xy for xy, _ in ds.landmarks.values()]) if ds.landmarks else np.zeros((0, 2))
    cfg = res.config
    for i, (ax, r) in enumerate(zip(axes[0], ds.robots, strict=True)):
        e = T_WB[i, :, :2, 2]
        ate = float(np.sqrt(np.mean(np.sum((e - r.gt[:, :2]) ** 2, -1))))
        ax.plot(r.gt[:, 0], r.gt[:, 1], "k-", lw=1.0, label="ground truth")
        ax.plot(e[:, 0], e[:, 1], "-", color="tab:red", lw=1.0, label="GBP")
        if len(lm):
            ax.plot(lm[:, 0], lm[:, 1], "b^", ms=4, label="landmarks")
        ax.set_title(f"robot {r.subject}: ATE {ate:.3f} m")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        if i == 0:
            ax.set_ylabel("y [m]")
            ax.legend(loc="best", fontsize=7)
    fig.suptitle(
        f"MR.CLAM, window {cfg['window']}, calib {'on' if cfg['calib'] else 'off'}, "
        f"calib noise {'on' if cfg['calib_noise'] else 'off'}: "
        f"RMSE ATE {res.final['T_WB']['ate_m']:.3f} m"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

"""TUM trajectory files of a run: per robot, its estimate and its ground truth, one pose a
line (``timestamp x y z qx qy qz qw``), as evo and the other trajectory tools read them.

Planar poses (SE(2), 3x3) are written as the spatial pose they are (z = 0, a rotation about
z). The timestamp of step ``t`` is ``t`` (seconds) unless the run has its own times (MR.CLAM:
the grid times). :class:`TumFiles` writes them at the end of any run it observes;
:func:`write_trajectories` is the same for a caller that has the estimates and the truth.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from coordinator.runs.observe import Observer, StepView
from coordinator.world.scenario import Estimates


def as_se3(T: np.ndarray) -> np.ndarray:
    """Poses (..., 4, 4) of spatial (..., 4, 4) or planar (..., 3, 3) ones (z = 0)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] == (4, 4):
        return T
    if T.shape[-2:] != (3, 3):
        raise ValueError(f"poses: expected (..., 4, 4) or (..., 3, 3), got {T.shape}")
    out = np.zeros((*T.shape[:-2], 4, 4))
    out[..., :2, :2] = T[..., :2, :2]
    out[..., :2, 3] = T[..., :2, 2]
    out[..., 2, 2] = out[..., 3, 3] = 1.0
    return out


def quaternions(R: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (x, y, z, w) of rotation matrices (..., 3, 3), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q *= np.where(q[:, 3:] < 0, -1.0, 1.0)
    return q.reshape(*R.shape[:-2], 4)


def tum_rows(times: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(K, 8) rows ``t x y z qx qy qz qw`` of K poses (K, 4, 4) or (K, 3, 3)."""
    T = as_se3(T)
    times = np.asarray(times, dtype=np.float64)
    if T.ndim != 3 or times.shape != (T.shape[0],):
        raise ValueError(f"times {times.shape} and poses {T.shape}: one time per pose expected")
    return np.column_stack([times, T[:, :3, 3], quaternions(T[:, :3, :3])])


def write_tum(path: Path, times: np.ndarray, T: np.ndarray) -> Path:
    """One TUM file; poses at full precision (``%.17g``: they read back exactly)."""
    rows = tum_rows(times, T)
    np.savetxt(path, rows, fmt=["%.9f"] + ["%.17g"] * 7, delimiter=" ")
    return path


def write_trajectories(
    folder: Path,
    est: np.ndarray,
    gt: np.ndarray,
    times: np.ndarray | None = None,
    names: Sequence[str] | None = None,
) -> Path:
    """``folder/<name>_est.tum`` and ``folder/<name>_gt.tum`` for every robot of ``est`` and
    ``gt`` (N, K, d, d); ``names`` default ``robot<i>``, ``times`` default ``0..K-1``."""
    est, gt = np.asarray(est), np.asarray(gt)
    if est.shape != gt.shape:
        raise ValueError(f"estimates {est.shape} and ground truth {gt.shape} differ in shape")
    n, k = est.shape[:2]
    times = np.arange(k, dtype=np.float64) if times is None else np.asarray(times)[:k]
    names = [f"robot{i}" for i in range(n)] if names is None else list(names)
    if len(names) != n:
        raise ValueError(f"names: {len(names)} for {n} robots")
    folder.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        write_tum(folder / f"{name}_est.tum", times, est[i])
        write_tum(folder / f"{name}_gt.tum", times, gt[i])
    return folder


class TumFiles(Observer):
    """Writes ``out_dir/tum/robot<i>_{est,gt}.tum`` at the end of the run it observes.

    From the final estimates of every robot; when some robots did not finish (the
    emulator's result then has no estimates), from the last step every reporting robot
    completed, under the robots' own ids. ``times[t]``: the timestamp of step ``t``."""

    def __init__(self, out_dir: Path, times: np.ndarray | None = None) -> None:
        self.folder = Path(out_dir) / "tum"
        self.times = times
        self._last: StepView | None = None

    def step(self, view: StepView) -> None:
        self._last = view

    def close(self, result: Any, truth: Estimates | None) -> None:
        est: Estimates | None = getattr(result, "estimates", None)
        if est is not None and truth is not None:
            robots = list(range(len(est.T_WB)))
            T, G = est.T_WB, truth.T_WB[:, : est.T_WB.shape[1]]
        elif self._last is not None:
            robots = self._last.robots
            T, G = self._last.estimates.T_WB, self._last.truth.T_WB
        else:
            return
        write_trajectories(self.folder, T, G, self.times, [f"robot{r}" for r in robots])

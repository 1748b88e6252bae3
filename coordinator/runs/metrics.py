"""Accuracy metrics of the common results schema.

RMSE over all robots and all timesteps, no alignment (the priors fix the world frame):
``ate_m = sqrt(mean ||t_est - t_gt||^2)``, ``are_deg = sqrt(mean angle(R_gt^T R_est)^2)``.
"""

from __future__ import annotations

import numpy as np

from agent.lie import SO3


def pose_rmse(est: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """RMSE ATE [m] and ARE [deg] of poses (..., k, k) (SE(2) or SE(3))."""
    d = est.shape[-1] - 1
    te = est[..., :d, d] - gt[..., :d, d]
    R = np.swapaxes(gt[..., :d, :d], -1, -2) @ est[..., :d, :d]
    if d == 3:
        ang = SO3.angle(R)
    else:
        ang = np.abs(np.arctan2(R[..., 1, 0], R[..., 0, 0]))
    return {
        "ate_m": float(np.sqrt(np.mean(np.sum(te**2, axis=-1)))),
        "are_deg": float(np.degrees(np.sqrt(np.mean(ang**2)))),
    }


def point_rmse(est: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    return {"ate_m": float(np.sqrt(np.mean(np.sum((est - gt) ** 2, axis=-1))))}


def metrics(
    T_WB: np.ndarray,
    T_BS: np.ndarray,
    t_BM: np.ndarray,
    gt_T_WB: np.ndarray,
    gt_T_BS: np.ndarray,
    gt_t_BM: np.ndarray,
) -> dict[str, dict[str, float]]:
    """The schema's ``M``: T_WB over (N, T+1) poses, T_BS and t_BM over N robots."""
    return {
        "T_WB": pose_rmse(T_WB, gt_T_WB),
        "T_BS": pose_rmse(T_BS, gt_T_BS),
        "t_BM": point_rmse(t_BM, gt_t_BM),
    }

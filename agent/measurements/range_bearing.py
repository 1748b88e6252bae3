"""Range-bearing (paper eq. 8): ``(|p|, atan2(p_y, p_x), atan2(p_z, |p_xy|))`` on
R x SO(2) x SO(2) in 3-D, ``(|p|, atan2(p_y, p_x))`` on R x SO(2) in the plane."""

from __future__ import annotations

import numpy as np

from agent.kernels.factors import H_RANGE_BEARING
from agent.lie.so2 import wrap
from agent.measurements.base import MeasurementModel


def _h3(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    q2 = x * x + y * y
    q = np.sqrt(q2)
    r2 = q2 + z * z
    r = np.sqrt(r2)
    h = np.stack([r, np.arctan2(y, x), np.arctan2(z, q)], -1)
    H = np.zeros(p.shape[:-1] + (3, 3))
    H[..., 0, :] = p / r[..., None]
    H[..., 1, 0] = -y / q2
    H[..., 1, 1] = x / q2
    H[..., 2, 0] = -x * z / (r2 * q)
    H[..., 2, 1] = -y * z / (r2 * q)
    H[..., 2, 2] = q / r2
    return h, H


def _h2(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y = p[..., 0], p[..., 1]
    r2 = x * x + y * y
    r = np.sqrt(r2)
    h = np.stack([r, np.arctan2(y, x)], -1)
    H = np.zeros(p.shape[:-1] + (2, 2))
    H[..., 0, :] = p / r[..., None]
    H[..., 1, 0] = -y / r2
    H[..., 1, 1] = x / r2
    return h, H


class RangeBearing(MeasurementModel):
    name = "range-bearing"
    kernel = H_RANGE_BEARING

    def dim(self, d: int) -> int:
        return d

    def predict(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _h3(p) if p.shape[-1] == 3 else _h2(p)

    def measure(self, p: np.ndarray) -> np.ndarray:
        """``h(p)`` written with ``norm`` and ``hypot``, as the simulated world has always
        computed its measurements (the same values as :meth:`predict` to rounding; kept so
        that the worlds of recorded runs are bitwise the same)."""
        r = np.linalg.norm(p, axis=-1)
        az = np.arctan2(p[..., 1], p[..., 0])
        if p.shape[-1] == 2:
            return np.stack([r, az], -1)
        return np.stack([r, az, np.arctan2(p[..., 2], np.hypot(p[..., 0], p[..., 1]))], -1)

    def residual(self, h: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``h - z``, the bearing angles wrapped to (-pi, pi]."""
        r = h - z
        r[..., 1:] = wrap(r[..., 1:])
        return r

    def sigma(self, d: int, range_m: float, angle_rad: float) -> np.ndarray:
        return np.array([range_m] + [angle_rad] * (d - 1))

    def bounds(self, d: int, r_max: float, fov_rad: float) -> list[tuple[float, float]]:
        return [(0.0, r_max)] + [(-fov_rad, fov_rad)] * (d - 1)

    def normalise(self, z: np.ndarray) -> np.ndarray:
        z[1] = np.arctan2(np.sin(z[1]), np.cos(z[1]))
        return z


RANGE_BEARING = RangeBearing()

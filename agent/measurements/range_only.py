"""Range only, as from UWB radios: the distance ``|p|`` from the sensor to the point.

``dh/dp = p^T / |p|``. Its information on a sensor pose has rank one (no bearing), which
the engine's Schur complements take as they take range-bearing's rank three."""

from __future__ import annotations

import numpy as np

from agent.kernels.factors import H_RANGE
from agent.measurements.base import MeasurementModel


class RangeOnly(MeasurementModel):
    name = "range-only"
    kernel = H_RANGE

    def dim(self, d: int) -> int:
        return 1

    def predict(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = np.sqrt(np.sum(p * p, axis=-1))
        return r[..., None], (p / r[..., None])[..., None, :]

    def sigma(self, d: int, range_m: float, angle_rad: float) -> np.ndarray:
        return np.array([range_m])

    def bounds(self, d: int, r_max: float, fov_rad: float) -> list[tuple[float, float]]:
        return [(0.0, r_max)]


RANGE_ONLY = RangeOnly()

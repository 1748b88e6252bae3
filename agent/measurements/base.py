"""The contract of a measurement model (see :mod:`agent.measurements`)."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class MeasurementModel(ABC):
    """``z = h(p) + n`` for a point ``p`` (..., d) in the sensor frame, d = 2 or 3."""

    #: Name on the wire and on the command line.
    name: str
    #: Its code in the compiled linearisation (:mod:`agent.kernels.factors`), 0 if it has
    #: none (its factors are then linearised by :meth:`predict` in numpy).
    kernel: int = 0

    @abstractmethod
    def dim(self, d: int) -> int:
        """Size of a measurement of a point in ``d`` dimensions."""

    @abstractmethod
    def predict(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``h(p)`` (..., m) and ``dh/dp`` (..., m, d)."""

    def measure(self, p: np.ndarray) -> np.ndarray:
        """The noise-free measurement of ``p`` (..., d), what the simulated world adds noise
        to: ``h(p)`` (a model may write it as the world computes it, see range-bearing)."""
        return self.predict(p)[0]

    def residual(self, h: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``h - z`` (a model with angles wraps them to (-pi, pi])."""
        return h - z

    @abstractmethod
    def sigma(self, d: int, range_m: float, angle_rad: float) -> np.ndarray:
        """Standard deviations of a measurement, from a range and an angle sigma."""

    @abstractmethod
    def bounds(self, d: int, r_max: float, fov_rad: float) -> list[tuple[float, float]]:
        """The measurement space (per component, low and high) inside a field of view
        ``+-fov_rad`` and up to ``r_max``: where the simulated world draws outliers."""

    def normalise(self, z: np.ndarray) -> np.ndarray:
        """A sampled measurement in its canonical range (in place); the identity here."""
        return z

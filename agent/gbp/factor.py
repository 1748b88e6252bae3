"""The factor contract: what a factor type gives the GBP engine (GTSAM's factor/noise split).

A factor type is the measurement model only: the groups its slots live on, the size of its
residual, the constants each instance carries, and how to linearise a batch of instances:

    r(X (+) d) ~= r(X) + J d,   J = [J_1 ... J_k]   (right perturbations, slot order)

The noise model (the information ``L`` of each instance, :func:`information`) and the
robust kernel are the engine's.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from agent.lie import LieGroup


class FactorType(ABC):
    name: str
    kind: int  # factor kind of agent.gbp.keys (orders sums and keys)
    slots: tuple[LieGroup, ...]
    res_dim: int
    robust: bool = False  # whether the DCS kernel applies when robust mode is on
    constant: bool = False  # its message is fixed: the engine never linearises it
    consts: dict[str, tuple[int, ...]] = {}  # name -> per-instance shape

    def __init__(
        self,
        name: str,
        kind: int,
        slots: tuple[LieGroup, ...],
        res_dim: int,
        consts: dict[str, tuple[int, ...]] | None = None,
    ) -> None:
        self.name, self.kind, self.slots, self.res_dim = name, kind, tuple(slots), res_dim
        self.consts = dict(consts or {})

    def __repr__(self) -> str:
        return self.name

    @property
    def dim(self) -> int:
        return sum(s.dim for s in self.slots)

    def kernel_code(self) -> tuple[int, tuple[int, ...]]:
        """The compiled linearisation of :mod:`agent.kernels.factors` that computes what
        :meth:`linearise` does, and its integer parameters; ``(NUMPY, ())`` (0): none, the
        engine calls :meth:`linearise`."""
        return 0, ()

    @abstractmethod
    def linearise(
        self, X: list[np.ndarray], c: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (n, m) and Jacobians (n, m, dim) of n instances at points ``X[slot]``."""


def information(sigma: np.ndarray) -> np.ndarray:
    """Diagonal information matrix from standard deviations."""
    return np.diag(1.0 / np.asarray(sigma, dtype=np.float64) ** 2)

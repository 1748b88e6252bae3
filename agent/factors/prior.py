"""A prior on one variable of any group: ``r = X (-) Z``, ``J = Jr^-1(r)`` (on R^n:
``r = x - z``, ``J = I``). The start pose and the factory calibration of sensor and marker."""

from __future__ import annotations

from agent.gbp.factor import FactorType
from agent.kernels import factors as KF
from agent.lie import LieGroup


class Prior(FactorType):
    def __init__(self, group: LieGroup, kind: int, name: str) -> None:
        super().__init__(
            f"{name}_{group.name}", kind, (group,), group.dim, {"Z": group.point_shape}
        )

    def kernel_code(self) -> tuple[int, tuple[int, ...]]:
        return KF.PRIOR, ()

    def linearise(self, X, c):
        g = self.slots[0]
        r = g.minus(X[0], c["Z"])
        return r, g.jr_inv(r)

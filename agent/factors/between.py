"""Relative motion between two variables of any group (odometry, paper eq. 9), as GTSAM's
``BetweenFactor<VALUE>``.

``r = (X1^-1 X2) (-) Z = Log(Z^-1 X1^-1 X2)``; with ``D = X1^-1 X2``:
``J_1 = -Jr^-1(r) Ad(D^-1)``, ``J_2 = Jr^-1(r)``.
"""

from __future__ import annotations

import numpy as np

from agent.gbp.factor import FactorType
from agent.kernels import factors as KF
from agent.lie import LieGroup


class Between(FactorType):
    def __init__(self, group: LieGroup, kind: int, name: str) -> None:
        slots = (group, group)
        super().__init__(f"{name}_{group.name}", kind, slots, group.dim, {"Z": group.point_shape})

    def kernel_code(self) -> tuple[int, tuple[int, ...]]:
        return KF.BETWEEN, ()

    def linearise(self, X, c):
        g = self.slots[0]
        D, JD1, _ = g.between(X[0], X[1])
        r = g.minus(D, c["Z"])
        Jri = g.jr_inv(r)
        return r, np.concatenate([Jri @ JD1, Jri], axis=-1)

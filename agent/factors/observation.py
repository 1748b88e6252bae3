"""A sensor pose observing a point, for any measurement model and any pose group (paper
eq. 8 for range-bearing).

``p = T_WS^-1 m`` (the point in the sensor frame), ``r = residual(h(p), z)`` with the
model's ``h`` and its angles wrapped, ``J = [H dp/dT_WS, H dp/dm]`` with ``H = dh/dp`` and
the group's ``act_inv`` Jacobians. The ``landmark`` variant observes a known point (a
constant ``m`` instead of the second slot).
"""

from __future__ import annotations

import numpy as np

from agent.gbp.factor import FactorType
from agent.kernels import factors as KF
from agent.lie import LieGroup
from agent.measurements import MeasurementModel


class Observes(FactorType):
    robust = True

    def __init__(
        self, model: MeasurementModel, group: LieGroup, kind: int, landmark: bool = False
    ) -> None:
        point = group.acts_on
        assert point is not None, f"{group.name} does not act on points"
        self.model, self.group, self.landmark = model, group, landmark
        m = model.dim(point.dim)
        super().__init__(
            f"{'landmark_' if landmark else ''}{model.name}_{group.name}",
            kind,
            (group,) if landmark else (group, point),
            m,
            {"z": (m,), "m": point.point_shape} if landmark else {"z": (m,)},
        )

    def kernel_code(self) -> tuple[int, tuple[int, ...]]:
        if not self.model.kernel:
            return KF.NUMPY, ()
        return KF.OBSERVES, (self.model.kernel, 0, int(self.landmark), self.group.acts_on.dim)

    def linearise(self, X, c):
        m = c["m"] if self.landmark else X[1]
        p, J_T, J_m = self.group.act_inv(X[0], m)
        h, H = self.model.predict(p)
        blocks = [H @ J_T] if self.landmark else [H @ J_T, H @ J_m]
        return self.model.residual(h, c["z"]), np.concatenate(blocks, -1)

"""Calibration factors tying world-frame sensor and marker to the base (paper eq. 10), for
any pose group.

Sensor: ``r = Log(T_WS^-1 T_WB T_BS)``. With ``C = T_WB T_BS``, ``r = C (-) T_WS``:
``J_WS = -Jl^-1(r)``, ``J_WB = Jr^-1(r) Ad(T_BS^-1)``, ``J_BS = Jr^-1(r)``.

Marker: ``r = T_WB t_BM - t_WM``: ``J_WM = -I``, ``J_WB`` and ``J_BM`` those of the group's
action on points.

The ``fixed`` variants hold the extrinsic as a constant (``--no-calib``): the same
residual, without the extrinsic's slot.
"""

from __future__ import annotations

import numpy as np

from agent.gbp.factor import FactorType
from agent.kernels import factors as KF
from agent.lie import LieGroup


class SensorCalib(FactorType):
    def __init__(self, group: LieGroup, kind: int, fixed: bool = False) -> None:
        self.fixed = fixed
        super().__init__(
            f"sensor_calib{'_fixed' if fixed else ''}_{group.name}",
            kind,
            (group, group) if fixed else (group, group, group),
            group.dim,
            {"T_BS": group.point_shape} if fixed else {},
        )

    def kernel_code(self) -> tuple[int, tuple[int, ...]]:
        return KF.SENSOR_CALIB, (0, int(self.fixed))

    def linearise(self, X, c):
        g = self.slots[0]
        T_WS, T_WB = X[0], X[1]
        T_BS = c["T_BS"] if self.fixed else X[2]
        C = T_WB @ T_BS
        r = g.minus(C, T_WS)
        Jri = g.jr_inv(r)
        J_WS = -g.jl_inv(r)
        J_WB = Jri @ g.adjoint(g.inverse(T_BS))
        blocks = [J_WS, J_WB] if self.fixed else [J_WS, J_WB, Jri]
        return r, np.concatenate(blocks, axis=-1)


class MarkerCalib(FactorType):
    def __init__(self, group: LieGroup, kind: int, fixed: bool = False) -> None:
        point = group.acts_on
        assert point is not None, f"{group.name} does not act on points"
        self.fixed, self.group = fixed, group
        super().__init__(
            f"marker_calib{'_fixed' if fixed else ''}_{group.name}",
            kind,
            (point, group) if fixed else (point, group, point),
            point.dim,
            {"t_BM": point.point_shape} if fixed else {},
        )

    def kernel_code(self) -> tuple[int, tuple[int, ...]]:
        return KF.MARKER_CALIB, (0, int(self.fixed))

    def linearise(self, X, c):
        t_WM, T_WB = X[0], X[1]
        t_BM = c["t_BM"] if self.fixed else X[2]
        y, J_WB, J_BM = self.group.act(T_WB, t_BM)
        n, d = t_WM.shape
        J_WM = -np.broadcast_to(np.eye(d), (n, d, d))
        blocks = [J_WM, J_WB] if self.fixed else [J_WM, J_WB, J_BM]
        return y - t_WM, np.concatenate(blocks, axis=-1)

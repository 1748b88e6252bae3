"""Factor types: measurement models with analytic Jacobians, each written once for every
group (the contract: :class:`agent.gbp.factor.FactorType`).

:func:`for_group` gives the factor types a robot whose poses live on ``group`` builds its
graph from; ``factors_of(group).observes(model)`` the observation factor of a measurement
model (:mod:`agent.measurements`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from agent.factors.between import Between
from agent.factors.calibration import MarkerCalib, SensorCalib
from agent.factors.observation import Observes
from agent.factors.prior import Prior
from agent.gbp import keys as K
from agent.gbp.factor import FactorType
from agent.lie import LieGroup
from agent.measurements import MeasurementModel, model


@dataclass(frozen=True)
class Factors:
    """The factor types of robots whose poses live on one group."""

    group: LieGroup
    pose_prior: Prior
    sensor_prior: Prior
    marker_prior: Prior
    odometry: Between
    sensor_calib: SensorCalib
    sensor_calib_fixed: SensorCalib
    marker_calib: MarkerCalib
    marker_calib_fixed: MarkerCalib

    def observes(self, m: MeasurementModel | str) -> Observes:
        """The factor of a sensor pose observing a peer's marker with model ``m``."""
        return _observes(model(m) if isinstance(m, str) else m, self.group, False)

    def landmark(self, m: MeasurementModel | str) -> Observes:
        """The factor of a sensor pose observing a known landmark with model ``m``."""
        return _observes(model(m) if isinstance(m, str) else m, self.group, True)


@functools.cache
def _observes(m: MeasurementModel, group: LieGroup, landmark: bool) -> Observes:
    return Observes(m, group, K.F_LANDMARK if landmark else K.F_OBSERVATION, landmark)


@functools.cache
def for_group(group: LieGroup) -> Factors:
    point = group.acts_on
    assert point is not None, f"{group.name} does not act on points"
    return Factors(
        group=group,
        pose_prior=Prior(group, K.F_PRIOR_POSE, "prior_pose"),
        sensor_prior=Prior(group, K.F_PRIOR_SENSOR, "prior_sensor"),
        marker_prior=Prior(point, K.F_PRIOR_MARKER, "prior_point"),
        odometry=Between(group, K.F_ODOMETRY, "odometry"),
        sensor_calib=SensorCalib(group, K.F_SENSOR_CALIB),
        sensor_calib_fixed=SensorCalib(group, K.F_SENSOR_CALIB, fixed=True),
        marker_calib=MarkerCalib(group, K.F_MARKER_CALIB),
        marker_calib_fixed=MarkerCalib(group, K.F_MARKER_CALIB, fixed=True),
    )


__all__ = [
    "Between",
    "FactorType",
    "Factors",
    "MarkerCalib",
    "Observes",
    "Prior",
    "SensorCalib",
    "for_group",
]

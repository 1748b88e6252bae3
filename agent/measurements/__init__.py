"""Measurement models: what a robot's sensor measures of a point in the sensor frame.

A :class:`~agent.measurements.base.MeasurementModel` gives the prediction ``h(p)`` with its
Jacobian, the residual (angles wrapped), default noise and the measurement space (for the
simulated world's outliers). The factor that uses it, sensor pose observing a point, is
:class:`agent.factors.observation.Observes`, written once for every model and group. A new
measurement is a module here and one line below (its registration); ``--sensor`` on the
command line lists what is registered.
"""

from agent.measurements.base import MeasurementModel
from agent.measurements.range_bearing import RANGE_BEARING
from agent.measurements.range_only import RANGE_ONLY

#: Every measurement model, by name (the ``model`` of an observation on the wire).
MODELS: dict[str, MeasurementModel] = {m.name: m for m in (RANGE_BEARING, RANGE_ONLY)}


def model(name: str) -> MeasurementModel:
    """The registered model ``name``; ValueError naming it and the known ones otherwise."""
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(
            f"unknown measurement model {name!r} (known: {', '.join(MODELS)})"
        ) from None


__all__ = ["MODELS", "RANGE_BEARING", "RANGE_ONLY", "MeasurementModel", "model"]

"""Lie groups for the estimator, one interface (:class:`agent.lie.base.LieGroup`):
SO(2), SO(3), SE(2), SE(3) and R^n, batched numpy, float64, tangent order [translation,
rotation], right plus/minus, right Jacobians."""

from agent.lie.base import LieGroup
from agent.lie.rn import R2, R3, Rn
from agent.lie.se2 import SE2
from agent.lie.se3 import SE3
from agent.lie.so2 import SO2
from agent.lie.so3 import SO3

#: The groups GBP variables live on, by name.
GROUPS: dict[str, LieGroup] = {g.name: g for g in (SE3, SE2, R3, R2)}

__all__ = ["GROUPS", "R2", "R3", "SE2", "SE3", "SO2", "SO3", "LieGroup", "Rn"]

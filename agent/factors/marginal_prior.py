"""The dense prior a sliding window leaves on what stays: one factor over several variables.

When a robot's oldest timestep leaves its window, :mod:`agent.window.joint`
eliminates it from the robot's own factors (a Schur complement, as a fixed-lag smoother
does) and the result is a Gaussian on the robot's remaining variables that those factors
touched, its *blanket*: the next pose ``T_WB[k+1]`` and the extrinsics ``T_BS``, ``t_BM``.
It is stored in the tangent spaces at the blanket's estimates ``Z_s`` when it was made, as
information ``Lambda = R^T R`` and mean ``mu``:

    ``r(X) = R (delta - mu)``,  ``delta = [X_1 (-) Z_1, ..., X_k (-) Z_k]``,  ``L = I``

so its energy is ``(delta - mu)^T Lambda (delta - mu)``. With right perturbations
``X_s (+) d_s``, ``d delta_s / d d_s = Jr^-1(delta_s)`` (the identity on a Euclidean slot),
hence ``J = R diag(Jr^-1(delta_1), ..., Jr^-1(delta_k))``. The information itself stays
the one linearised at ``Z`` (as in any fixed-lag smoother); the factor relinearises only
the manifold's local coordinates, like GTSAM's ``LinearContainerFactor``.

Unlike the per-variable constant messages of :class:`agent.window.messages.ConstantMessage`,
it keeps the correlations between the blanket's variables: between a robot's heading and
its sensor's rotation, which the readings constrain only jointly.
"""

from __future__ import annotations

import numpy as np

from agent.gbp import keys
from agent.gbp.factor import FactorType
from agent.kernels import factors as KF
from agent.lie import LieGroup

MARGINAL_PRIOR_AUX = 0x100
"""``aux`` of a marginal prior's factor key (the per-variable constant messages use the
variable's kind, 0-4, so the two never collide)."""


class MarginalPrior(FactorType):
    """A Gaussian over the slots' variables, in the tangents at the points ``Z0, Z1, ...``."""

    def __init__(self, slots: tuple[LieGroup, ...]) -> None:
        m = sum(s.dim for s in slots)
        consts = {f"Z{k}": s.point_shape for k, s in enumerate(slots)} | {"R": (m, m), "mu": (m,)}
        name = "marginal_prior_" + "_".join(s.name for s in slots)
        super().__init__(name, keys.F_WINDOW_PRIOR, tuple(slots), m, consts)

    def kernel_code(self) -> tuple[int, tuple[int, ...]]:
        return KF.MARGINAL, ()

    def linearise(self, X, c):
        deltas, blocks = [], []
        for k, sp in enumerate(self.slots):
            d = sp.minus(X[k], c[f"Z{k}"])
            deltas.append(d)
            blocks.append(sp.jr_inv(d))
        delta = np.concatenate(deltas, axis=-1)
        R = c["R"]
        r = np.einsum("nij,nj->ni", R, delta - c["mu"])
        J = np.zeros(R.shape)
        o = 0
        for B, sp in zip(blocks, self.slots, strict=True):
            J[:, :, o : o + sp.dim] = R[:, :, o : o + sp.dim] @ B
            o += sp.dim
        return r, J


_TYPES: dict[tuple[str, ...], MarginalPrior] = {}


def marginal_prior(slots: tuple[LieGroup, ...]) -> MarginalPrior:
    """The (shared) factor type of a marginal prior over ``slots``."""
    key = tuple(s.name for s in slots)
    if key not in _TYPES:
        _TYPES[key] = MarginalPrior(tuple(slots))
    return _TYPES[key]


def marginal_prior_key(owner: int, t: int) -> int:
    """Key of robot ``owner``'s marginal prior whose oldest pose is ``T_WB[t]``."""
    return keys.factor_key(keys.F_WINDOW_PRIOR, owner, t, MARGINAL_PRIOR_AUX)

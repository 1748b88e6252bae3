"""The compiled linearisations (:mod:`agent.kernels.factors`, called one instance at a time
by :func:`agent.gbp.phases.linearise`, as the phases call them) against each factor type's
numpy ``linearise``, at random points of every group they run on."""

from __future__ import annotations

import numpy as np
import pytest

from agent.factors import for_group
from agent.factors.marginal_prior import marginal_prior
from agent.gbp.factor import FactorType
from agent.gbp.phases import linearise
from agent.kernels import factors as KF
from agent.lie import SE2, SE3, LieGroup
from agent.measurements import model


def _random(space: LieGroup, n: int, rs: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    if space.euclidean:
        return scale * rs.normal(size=(n, space.dim))
    return space.plus(space.identity(n), scale * rs.normal(size=(n, space.dim)))


def _types(group: LieGroup) -> dict[str, FactorType]:
    F = for_group(group)
    out = {
        name: getattr(F, name)
        for name in (
            "pose_prior", "sensor_prior", "marker_prior", "odometry", "sensor_calib",
            "sensor_calib_fixed", "marker_calib", "marker_calib_fixed",
        )
    }  # fmt: skip
    for m in ("range-bearing", "range-only"):
        out[f"observes {m}"] = F.observes(model(m))
        if group is SE2:
            out[f"landmark {m}"] = F.landmark(model(m))
    out["marginal prior"] = marginal_prior((group, group, group.acts_on))
    return out


CASES = [(g, name) for g in (SE3, SE2) for name in _types(g)]


@pytest.mark.parametrize(("group", "name"), CASES, ids=[f"{g.name}-{n}" for g, n in CASES])
def test_compiled_linearisation_is_numpys(group: LieGroup, name: str) -> None:
    """Residual and Jacobian agree to 1e-12 (measured: 1.2e-15 at worst) on 50 random factors,
    angles near +-pi included (the bearing wraps)."""
    ft = _types(group)[name]
    assert ft.kernel_code()[0] != KF.NUMPY
    rs = np.random.default_rng(7)
    n = 50
    X = [_random(sp, n, rs) for sp in ft.slots]
    c: dict[str, np.ndarray] = {}
    for key, shape in ft.consts.items():
        if key in ("Z", "T_BS") or key[0] == "Z":
            space = group if key == "T_BS" else ft.slots[int(key[1:] or 0)]
            c[key] = _random(space, n, rs, 0.5)
        elif key == "z":  # ranges > 0, angles over the whole circle
            z = rs.uniform(-np.pi, np.pi, size=(n, *shape))
            z[:, 0] = rs.uniform(0.5, 20.0, size=n)
            c[key] = z
        else:
            c[key] = rs.normal(size=(n, *shape))
    r0, J0 = ft.linearise(X, c)
    r, J = linearise(ft, X, c)
    assert r.shape == r0.shape and J.shape == J0.shape
    for i in range(n):
        np.testing.assert_allclose(r[i], r0[i], rtol=0, atol=1e-12 * max(1.0, np.abs(r0[i]).max()))
        np.testing.assert_allclose(J[i], J0[i], rtol=0, atol=1e-12 * max(1.0, np.abs(J0[i]).max()))

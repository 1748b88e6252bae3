"""The compiled linearisations (:mod:`agent.kernels.factors`) against each factor type's numpy
``linearise``, factor by factor, at random points of every group they run on."""

from __future__ import annotations

import numpy as np
import pytest

from agent.factors import for_group
from agent.gbp.factor import FactorType
from agent.kernels import factors as KF
from agent.lie import SE2, SE3, LieGroup
from agent.measurements import model


def _code(space: LieGroup) -> int:
    return KF.G_RN if space.euclidean else {"SE3": KF.G_SE3, "SE2": KF.G_SE2}[space.name]


def _random(space: LieGroup, n: int, rs: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    if space.euclidean:
        return scale * rs.normal(size=(n, space.dim))
    return space.plus(space.identity(n), scale * rs.normal(size=(n, space.dim)))


def _compiled(ft: FactorType, X: list[np.ndarray], c: dict[str, np.ndarray], i: int):
    """Factor ``i``'s residual and Jacobian from its compiled linearisation."""
    code, ints = ft.kernel_code()
    s = ft.slots
    D = sum(sp.dim for sp in s)
    r, J, W = np.empty(ft.res_dim), np.empty((ft.res_dim, D)), KF.work(D)

    def flat(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a[i]).ravel()

    x = [flat(a) for a in X]
    g0, d0 = _code(s[0]), s[0].dim
    if code == KF.PRIOR:
        bad = KF.lin_prior(g0, d0, x[0], flat(c["Z"]), r, J, W)
    elif code == KF.BETWEEN:
        bad = KF.lin_between(g0, d0, x[0], x[1], flat(c["Z"]), r, J, W)
    elif code == KF.SENSOR_CALIB:
        fixed = bool(ints[1])
        T_BS = flat(c["T_BS"]) if fixed else x[2]
        bad = KF.lin_sensor_calib(g0, d0, x[0], x[1], T_BS, fixed, r, J, W)
    elif code == KF.MARKER_CALIB:
        fixed = bool(ints[1])
        t_BM = flat(c["t_BM"]) if fixed else x[2]
        bad = KF.lin_marker_calib(_code(s[1]), d0, x[0], x[1], t_BM, fixed, r, J, W)
    else:
        assert code == KF.OBSERVES
        landmark = bool(ints[2])
        m = flat(c["m"]) if landmark else x[1]
        bad = KF.lin_observes(g0, ints[3], ints[0], x[0], m, flat(c["z"]), landmark, r, J, W)
    assert bad == 0
    return r, J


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
        if key in ("Z", "T_BS"):
            space = ft.slots[0] if key == "Z" else group
            c[key] = _random(space, n, rs, 0.5)
        elif key == "z":  # ranges > 0, angles over the whole circle
            z = rs.uniform(-np.pi, np.pi, size=(n, *shape))
            z[:, 0] = rs.uniform(0.5, 20.0, size=n)
            c[key] = z
        else:
            c[key] = rs.normal(size=(n, *shape))
    r0, J0 = ft.linearise(X, c)
    for i in range(n):
        r, J = _compiled(ft, X, c, i)
        np.testing.assert_allclose(r, r0[i], rtol=0, atol=1e-12 * max(1.0, np.abs(r0[i]).max()))
        np.testing.assert_allclose(J, J0[i], rtol=0, atol=1e-12 * max(1.0, np.abs(J0[i]).max()))

"""Tests for agent.factors: analytic Jacobians against manifold finite differences, angle
wrapping of range-bearing residuals, and consistency of the calibration factors.

Finite differences: column ``i`` of slot ``k`` is
``(r(X_k (+) eps e_i) - r(X_k (+) -eps e_i)) / (2 eps)`` with the slot's own
``Space.retract``; angular residual components of range-bearing factors are wrapped before
dividing. With ``FD_EPS = 1e-6`` the truncation error is ~eps^2 |r'''| ~ 1e-12 and rounding
~1e-16 / eps ~ 1e-10; the measured maximum over every factor type and seed is 2.5e-9
(relative to max(1, |J|)), so ``FD_TOL = 1e-7`` leaves a factor of ~40.
"""

from __future__ import annotations

import numpy as np
import pytest

from agent import factors as F
from agent.factors.base import FactorType
from agent.factors.calibration import MarkerCalib, SensorCalib
from agent.factors.odometry import Odometry
from agent.factors.priors import PosePrior
from agent.factors.range_bearing import RangeBearing2D, RangeBearing3D
from agent.gbp.spaces import R2, R3, SE2, SE3, Space
from agent.lie import se2, se3, so2

FD_EPS = 1e-6
FD_TOL = 1e-7  # relative to max(1, |J|); measured max 2.5e-9 (landmark_rb_3d)
N = 24  # instances per batch
MAX_RES_ANGLE = 2.5  # keep Log away from its cut at pi (Jr^-1 blows up there)

_MAX_ERR: dict[str, float] = {}


# ------------------------------------------------------------------ random instances
def _rand_point(rng: np.random.Generator, sp: Space, n: int) -> np.ndarray:
    if sp is SE3:
        return se3.random(rng, (n,), t_scale=2.0)
    if sp is SE2:
        xy = rng.normal(size=(n, 2)) * 2.0
        return se2.from_xytheta(xy[:, 0], xy[:, 1], rng.uniform(-np.pi, np.pi, n))
    return rng.normal(size=(n, sp.dim)) * 2.0


def _is_rb(ft: FactorType) -> bool:
    return isinstance(ft, (RangeBearing2D, RangeBearing3D))


def _is_pose_residual(ft: FactorType) -> bool:
    return isinstance(ft, (PosePrior, Odometry, SensorCalib))


def _rb_local(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    """Points in the sensor frame: range 1..10 m, any azimuth (the residual wraps), and
    elevation within +-1.2 rad, away from the singular z axis (sqrt(x^2+y^2) >= 0.36 r)."""
    r = rng.uniform(1.0, 10.0, n)
    az = rng.uniform(-np.pi, np.pi, n)
    if dim == 2:
        return np.stack([r * np.cos(az), r * np.sin(az)], -1)
    el = rng.uniform(-1.2, 1.2, n)
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], -1)


def _h(p: np.ndarray) -> np.ndarray:
    if p.shape[-1] == 2:
        return np.stack([np.linalg.norm(p, axis=-1), np.arctan2(p[:, 1], p[:, 0])], -1)
    q = np.hypot(p[:, 0], p[:, 1])
    return np.stack(
        [np.linalg.norm(p, axis=-1), np.arctan2(p[:, 1], p[:, 0]), np.arctan2(p[:, 2], q)], -1
    )


def instances(ft: FactorType, rng: np.random.Generator, n: int = N):
    """Random points for every slot and constants of the right shapes."""
    X = [_rand_point(rng, sp, n) for sp in ft.slots]
    c: dict[str, np.ndarray] = {}
    if _is_rb(ft):
        dim = ft.res_dim
        T = X[0]
        d = T.shape[-1] - 1
        p = _rb_local(rng, n, dim)
        m = np.einsum("nij,nj->ni", T[:, :d, :d], p) + T[:, :d, d]
        if ft.landmark:
            c["m"] = m
        else:
            X[1] = m
        z = _h(p) + rng.normal(size=(n, dim)) * 0.1
        z[:, 1] = so2.wrap(z[:, 1])
        c["z"] = z
        return X, c
    for name, shape in ft.consts.items():
        if shape == (4, 4):
            c[name] = se3.random(rng, (n,), t_scale=2.0)
        elif shape == (3, 3):
            c[name] = _rand_point(rng, SE2, n)
        else:
            c[name] = rng.normal(size=(n,) + shape) * 2.0
    return X, c


def _keep(ft: FactorType, X, c):
    """Drop instances whose pose residual's rotation angle is near pi."""
    if not _is_pose_residual(ft):
        return X, c
    r, _ = ft.linearise(X, c)
    ang = np.linalg.norm(r[:, 3:], axis=-1) if r.shape[1] == 6 else np.abs(r[:, 2])
    ok = ang < MAX_RES_ANGLE
    return [x[ok] for x in X], {k: v[ok] for k, v in c.items()}


def numeric_jacobian(ft: FactorType, X, c, eps: float = FD_EPS) -> np.ndarray:
    n = X[0].shape[0]
    cols = []
    for k, sp in enumerate(ft.slots):
        for i in range(sp.dim):
            e = np.zeros((n, sp.dim))
            e[:, i] = eps
            Xp, Xm = list(X), list(X)
            Xp[k] = sp.retract(X[k], e)
            Xm[k] = sp.retract(X[k], -e)
            diff = ft.linearise(Xp, c)[0] - ft.linearise(Xm, c)[0]
            if _is_rb(ft):
                diff[:, 1:] = so2.wrap(diff[:, 1:])
            cols.append(diff / (2.0 * eps))
    return np.stack(cols, -1)


# ------------------------------------------------------------------ Jacobians
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("name", sorted(F.ALL))
def test_jacobian_matches_manifold_finite_differences(name: str, seed: int) -> None:
    ft = F.ALL[name]
    rng = np.random.default_rng([seed, sum(map(ord, name))])
    X, c = _keep(ft, *instances(ft, rng))
    n = X[0].shape[0]
    assert n >= N // 2, f"{name}: too few instances kept ({n})"
    r, J = ft.linearise(X, c)
    assert r.shape == (n, ft.res_dim)
    assert J.shape == (n, ft.res_dim, ft.dim)
    assert np.isfinite(r).all() and np.isfinite(J).all()
    Jn = numeric_jacobian(ft, X, c)
    scale = np.maximum(1.0, np.abs(Jn).max(axis=(1, 2)))
    err = float((np.abs(J - Jn).max(axis=(1, 2)) / scale).max())
    _MAX_ERR[name] = max(_MAX_ERR.get(name, 0.0), err)
    assert err < FD_TOL, f"{name}: max relative Jacobian error {err:.2e}"


@pytest.mark.parametrize("name", sorted(F.ALL))
def test_factor_metadata(name: str) -> None:
    ft = F.ALL[name]
    assert ft.name == name
    assert ft.dim == sum(sp.dim for sp in ft.slots)
    assert ft.robust == _is_rb(ft)  # DCS applies to range-bearing only


# ------------------------------------------------------------------ range-bearing wrap
@pytest.mark.parametrize(
    "ft",
    [F.RANGE_BEARING_3D, F.LANDMARK_RB_3D, F.RANGE_BEARING_2D, F.LANDMARK_RB_2D],
    ids=lambda f: f.name,
)
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_range_bearing_residual_wraps_azimuth(ft: FactorType, sign: float) -> None:
    """Measured azimuth pi - 0.01 against a predicted -pi + 0.01: residual 0.02, not 2 pi
    (and -0.02 the other way round)."""
    d = ft.res_dim if ft.res_dim == 3 else 2
    pred_az = sign * (-np.pi + 0.01)
    meas_az = sign * (np.pi - 0.01)
    m = np.zeros((1, d))
    m[0, :2] = 5.0 * np.cos(pred_az), 5.0 * np.sin(pred_az)
    T = (se3 if d == 3 else se2).identity((1,))
    z = np.zeros((1, ft.res_dim))
    z[0, 0] = 5.0
    z[0, 1] = meas_az
    c = {"z": z, "m": m} if ft.landmark else {"z": z}
    X = [T] if ft.landmark else [T, m]
    r, _ = ft.linearise(X, c)
    assert r[0, 0] == pytest.approx(0.0, abs=1e-12)
    assert r[0, 1] == pytest.approx(sign * 0.02, abs=1e-12)
    if ft.res_dim == 3:
        assert r[0, 2] == pytest.approx(0.0, abs=1e-12)


def test_range_bearing_residual_is_h_minus_z_in_front() -> None:
    """Away from the cut, r = (range, az, el) - z exactly, with the sensor's pose applied."""
    rng = np.random.default_rng(7)
    T = se3.random(rng, (5,), t_scale=3.0)
    p = _rb_local(rng, 5, 3) * 0.5
    p[:, 0] = np.abs(p[:, 0]) + 0.5  # in front
    m = np.einsum("nij,nj->ni", T[:, :3, :3], p) + T[:, :3, 3]
    z = _h(p) + 0.05
    r, _ = F.RANGE_BEARING_3D.linearise([T, m], {"z": z})
    np.testing.assert_allclose(r, np.full((5, 3), -0.05), atol=1e-12)


# ------------------------------------------------------------------ calibration
@pytest.mark.parametrize("g, sp", [(se3, SE3), (se2, SE2)], ids=["SE3", "SE2"])
def test_sensor_calibration_residual_zero_when_consistent(g, sp: Space) -> None:
    rng = np.random.default_rng(3)
    T_WB = _rand_point(rng, sp, 10)
    T_BS = _rand_point(rng, sp, 10)
    T_WS = T_WB @ T_BS
    free = F.SENSOR_CALIB_3D if sp is SE3 else F.SENSOR_CALIB_2D
    fixed = F.SENSOR_CALIB_FIXED_3D if sp is SE3 else F.SENSOR_CALIB_FIXED_2D
    r1, _ = free.linearise([T_WS, T_WB, T_BS], {})
    r2, _ = fixed.linearise([T_WS, T_WB], {"T_BS": T_BS})
    assert np.abs(r1).max() < 1e-12  # measured ~1e-15
    np.testing.assert_array_equal(r1, r2)
    # and not zero when T_WS is off by a known tangent
    d = rng.normal(size=(10, sp.dim)) * 0.1
    r3, _ = free.linearise([g.plus(T_WS, d), T_WB, T_BS], {})
    # r = (T_WB T_BS) (-) (T_WS Exp(d)) = -d exactly on the group (Log(Exp(-d)))
    np.testing.assert_allclose(r3, -d, atol=1e-12)


@pytest.mark.parametrize("sp, pt", [(SE3, R3), (SE2, R2)], ids=["SE3", "SE2"])
def test_marker_calibration_residual_zero_when_consistent(sp: Space, pt: Space) -> None:
    rng = np.random.default_rng(4)
    T_WB = _rand_point(rng, sp, 10)
    t_BM = rng.normal(size=(10, pt.dim))
    d = pt.dim
    t_WM = np.einsum("nij,nj->ni", T_WB[:, :d, :d], t_BM) + T_WB[:, :d, d]
    free = F.MARKER_CALIB_3D if sp is SE3 else F.MARKER_CALIB_2D
    fixed = F.MARKER_CALIB_FIXED_3D if sp is SE3 else F.MARKER_CALIB_FIXED_2D
    assert isinstance(free, MarkerCalib)
    r1, _ = free.linearise([t_WM, T_WB, t_BM], {})
    r2, _ = fixed.linearise([t_WM, T_WB], {"t_BM": t_BM})
    assert np.abs(r1).max() < 1e-12
    np.testing.assert_array_equal(r1, r2)


def test_odometry_and_prior_residuals_zero_when_consistent() -> None:
    rng = np.random.default_rng(5)
    X1, X2 = se3.random(rng, (6,)), se3.random(rng, (6,))
    r, _ = F.ODOMETRY_3D.linearise([X1, X2], {"Z": se3.inverse(X1) @ X2})
    assert np.abs(r).max() < 1e-12
    r, _ = F.POSE_PRIOR_3D.linearise([X1], {"Z": X1.copy()})
    assert np.abs(r).max() < 1e-12
    d = rng.normal(size=(6, 6)) * 0.1
    r, _ = F.POSE_PRIOR_3D.linearise([se3.plus(X1, d)], {"Z": X1})
    np.testing.assert_allclose(r, d, atol=1e-12)  # X (-) Z with X = Z (+) d


# ------------------------------------------------------------------ marginal prior
@pytest.mark.parametrize(
    "slots", [(SE2, SE2, R2), (SE2,), (SE3, SE3, R3)], ids=["SE2-SE2-R2", "SE2", "SE3-SE3-R3"]
)
def test_marginal_prior_jacobian_and_energy(slots) -> None:
    """The window's dense prior: ``J`` matches finite differences (points within 1 rad of
    the linearisation points), and at ``X = Z (+) delta`` its energy is
    ``(delta - mu)^T R^T R (delta - mu)``."""
    from agent.factors.marginal_prior import marginal_prior

    ft = marginal_prior(slots)
    assert ft is marginal_prior(slots) and ft.res_dim == sum(s.dim for s in slots)
    rng = np.random.default_rng(7)
    n, m = N, ft.res_dim
    c = {f"Z{k}": _rand_point(rng, sp, n) for k, sp in enumerate(slots)}
    deltas = [rng.uniform(-0.5, 0.5, size=(n, sp.dim)) for sp in slots]
    X = [sp.retract(c[f"Z{k}"], d) for k, (sp, d) in enumerate(zip(slots, deltas, strict=True))]
    c["R"] = rng.normal(size=(n, m, m))
    c["mu"] = rng.normal(size=(n, m)) * 0.3
    r, J = ft.linearise(X, c)
    Jn = numeric_jacobian(ft, X, c)
    err = np.abs(J - Jn).max() / max(1.0, np.abs(Jn).max())
    assert err < FD_TOL, err
    delta = np.concatenate(deltas, axis=-1)
    want = np.einsum("ni,nji,njk,nk->n", delta - c["mu"], c["R"], c["R"], delta - c["mu"])
    assert np.allclose(np.einsum("ni,ni->n", r, r), want, rtol=1e-10)

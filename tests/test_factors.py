"""Tests for agent.factors and agent.measurements: analytic Jacobians against manifold finite
differences, angle wrapping of range-bearing residuals, and consistency of the calibration
factors.

Finite differences: column ``i`` of slot ``k`` is
``(r(X_k (+) eps e_i) - r(X_k (+) -eps e_i)) / (2 eps)`` with the slot's own group
``plus``; angular residual components of range-bearing factors are wrapped before
dividing. With ``FD_EPS = 1e-6`` the truncation error is ~eps^2 |r'''| ~ 1e-12 and rounding
~1e-16 / eps ~ 1e-10; the measured maximum over every factor type and seeds 0-9 is 2.0e-9
(relative to max(1, |J|)), so ``FD_TOL = 1e-7`` leaves a factor of ~50.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agent.factors import Between, Observes, Prior, SensorCalib, for_group
from agent.factors.marginal_prior import marginal_prior
from agent.gbp.factor import FactorType
from agent.lie import GROUPS, R2, R3, SE2, SE3, LieGroup
from agent.lie.so2 import wrap
from agent.measurements import MODELS, model

FD_EPS = 1e-6
FD_TOL = 1e-7  # relative to max(1, |J|); measured max 2.0e-9 (range-bearing_SE2)
N = 24  # instances per batch
MAX_RES_ANGLE = 2.5  # keep Log away from its cut at pi (Jr^-1 blows up there)

# The components of each model's measurement that are angles (wrapped to (-pi, pi]).
ANGLES = {"range-bearing": slice(1, None), "range-only": slice(0, 0)}


def catalogue(group: LieGroup) -> list[FactorType]:
    """Every factor type of ``for_group(group)``: its fields, and the observation factors
    (peer and landmark) of every registered measurement model."""
    F = for_group(group)
    fts = [getattr(F, f.name) for f in dataclasses.fields(F) if f.name != "group"]
    return fts + [make(m) for m in MODELS for make in (F.observes, F.landmark)]


ALL = {ft.name: ft for group in (SE3, SE2) for ft in catalogue(group)}


# ------------------------------------------------------------------ random instances
def _rand_point(rng: np.random.Generator, sp: LieGroup, n: int) -> np.ndarray:
    if sp is SE3:
        return SE3.random(rng, (n,), t_scale=2.0)
    if sp is SE2:
        xy = rng.normal(size=(n, 2)) * 2.0
        return SE2.from_xytheta(xy[:, 0], xy[:, 1], rng.uniform(-np.pi, np.pi, n))
    return rng.normal(size=(n, sp.dim)) * 2.0


def _is_pose_residual(ft: FactorType) -> bool:
    return isinstance(ft, (Prior, Between, SensorCalib)) and not ft.slots[0].euclidean


def _local(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    """Points in the sensor frame: range 1..10 m, any azimuth (the residual wraps), and
    elevation within +-1.2 rad, away from the singular z axis (sqrt(x^2+y^2) >= 0.36 r)."""
    r = rng.uniform(1.0, 10.0, n)
    az = rng.uniform(-np.pi, np.pi, n)
    if dim == 2:
        return np.stack([r * np.cos(az), r * np.sin(az)], -1)
    el = rng.uniform(-1.2, 1.2, n)
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], -1)


def _h(name: str, p: np.ndarray) -> np.ndarray:
    """The measurement models written out independently of agent.measurements."""
    r = np.linalg.norm(p, axis=-1)
    if name == "range-only":
        return r[:, None]
    if p.shape[-1] == 2:
        return np.stack([r, np.arctan2(p[:, 1], p[:, 0])], -1)
    q = np.hypot(p[:, 0], p[:, 1])
    return np.stack([r, np.arctan2(p[:, 1], p[:, 0]), np.arctan2(p[:, 2], q)], -1)


def _to_world(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    d = p.shape[-1]
    return np.einsum("nij,nj->ni", T[:, :d, :d], p) + T[:, :d, d]


def instances(ft: FactorType, rng: np.random.Generator, n: int = N):
    """Random points for every slot and constants of the right shapes."""
    X = [_rand_point(rng, sp, n) for sp in ft.slots]
    c: dict[str, np.ndarray] = {}
    if isinstance(ft, Observes):
        p = _local(rng, n, ft.group.acts_on.dim)
        m = _to_world(X[0], p)
        if ft.landmark:
            c["m"] = m
        else:
            X[1] = m
        z = _h(ft.model.name, p) + rng.normal(size=(n, ft.res_dim)) * 0.1
        z[:, ANGLES[ft.model.name]] = wrap(z[:, ANGLES[ft.model.name]])
        c["z"] = z
        return X, c
    by_shape = {G.point_shape: G for G in GROUPS.values()}
    for name, shape in ft.consts.items():
        c[name] = _rand_point(rng, by_shape[shape], n)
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
    angles = ANGLES[ft.model.name] if isinstance(ft, Observes) else slice(0, 0)
    cols = []
    for k, sp in enumerate(ft.slots):
        for i in range(sp.dim):
            e = np.zeros((n, sp.dim))
            e[:, i] = eps
            Xp, Xm = list(X), list(X)
            Xp[k] = sp.plus(X[k], e)
            Xm[k] = sp.plus(X[k], -e)
            diff = ft.linearise(Xp, c)[0] - ft.linearise(Xm, c)[0]
            diff[:, angles] = wrap(diff[:, angles])
            cols.append(diff / (2.0 * eps))
    return np.stack(cols, -1)


def _fd_error(J: np.ndarray, Jn: np.ndarray) -> float:
    """Worst per-instance max |J - Jn| relative to max(1, |Jn|)."""
    scale = np.maximum(1.0, np.abs(Jn).max(axis=tuple(range(1, Jn.ndim))))
    return float((np.abs(J - Jn).max(axis=tuple(range(1, Jn.ndim))) / scale).max())


# ------------------------------------------------------------------ Jacobians
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("name", sorted(ALL))
def test_jacobian_matches_manifold_finite_differences(name: str, seed: int) -> None:
    ft = ALL[name]
    rng = np.random.default_rng([seed, sum(map(ord, name))])
    X, c = _keep(ft, *instances(ft, rng))
    n = X[0].shape[0]
    assert n >= N // 2, f"{name}: too few instances kept ({n})"
    r, J = ft.linearise(X, c)
    assert r.shape == (n, ft.res_dim)
    assert J.shape == (n, ft.res_dim, ft.dim)
    assert np.isfinite(r).all() and np.isfinite(J).all()
    err = _fd_error(J, numeric_jacobian(ft, X, c))
    assert err < FD_TOL, f"{name}: max relative Jacobian error {err:.2e}"


@pytest.mark.parametrize("group", [SE3, SE2], ids=str)
def test_factor_metadata(group: LieGroup) -> None:
    fts = catalogue(group)
    assert len({ft.name for ft in fts}) == len(fts) == 8 + 2 * len(MODELS)
    for ft in fts:
        assert ft.dim == sum(sp.dim for sp in ft.slots)
        assert ft.robust == isinstance(ft, Observes)  # DCS applies to observations only
        assert not ft.constant
    F = for_group(group)
    assert for_group(group) is F
    assert F.observes("range-bearing") is F.observes(model("range-bearing"))
    assert F.observes("range-only").res_dim == 1 and F.landmark("range-only").res_dim == 1
    with pytest.raises(ValueError, match="unknown measurement model"):
        F.observes("sonar")


# ------------------------------------------------------------------ measurement models
@pytest.mark.parametrize("d", [2, 3])
def test_range_only_model_is_the_distance(d: int) -> None:
    """``h(p) = |p|`` and ``dh/dp`` against central differences, batched and single."""
    rng = np.random.default_rng(11 + d)
    p = _local(rng, N, d)
    ro = model("range-only")
    assert ro.dim(d) == 1
    h, H = ro.predict(p)
    assert h.shape == (N, 1) and H.shape == (N, 1, d)
    np.testing.assert_allclose(h[:, 0], np.sqrt(np.sum(p * p, axis=-1)), rtol=1e-15)
    E = FD_EPS * np.eye(d)
    Hn = (ro.predict(p[:, None] + E)[0] - ro.predict(p[:, None] - E)[0]) / (2 * FD_EPS)
    assert _fd_error(H, np.swapaxes(Hn, -1, -2)) < FD_TOL
    h1, H1 = ro.predict(p[0])
    assert h1.shape == (1,) and H1.shape == (1, d)
    np.testing.assert_array_equal(H1, H[0])
    np.testing.assert_allclose(ro.residual(h, h + 0.25), np.full((N, 1), -0.25), atol=1e-14)


# ------------------------------------------------------------------ range-bearing wrap
RB = [for_group(G).observes("range-bearing") for G in (SE3, SE2)]
RB += [for_group(G).landmark("range-bearing") for G in (SE3, SE2)]


@pytest.mark.parametrize("ft", RB, ids=lambda f: f.name)
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_range_bearing_residual_wraps_azimuth(ft: Observes, sign: float) -> None:
    """Measured azimuth pi - 0.01 against a predicted -pi + 0.01: residual 0.02, not 2 pi
    (and -0.02 the other way round)."""
    d = ft.group.acts_on.dim
    pred_az = sign * (-np.pi + 0.01)
    meas_az = sign * (np.pi - 0.01)
    m = np.zeros((1, d))
    m[0, :2] = 5.0 * np.cos(pred_az), 5.0 * np.sin(pred_az)
    T = ft.group.identity((1,))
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


@pytest.mark.parametrize("name", sorted(MODELS))
def test_observation_residual_is_h_minus_z_in_front(name: str) -> None:
    """Away from the cut, r = h(p) - z exactly, with the sensor's pose applied."""
    rng = np.random.default_rng(7)
    T = SE3.random(rng, (5,), t_scale=3.0)
    p = _local(rng, 5, 3) * 0.5
    p[:, 0] = np.abs(p[:, 0]) + 0.5  # in front
    z = _h(name, p) + 0.05
    r, _ = for_group(SE3).observes(name).linearise([T, _to_world(T, p)], {"z": z})
    np.testing.assert_allclose(r, np.full(z.shape, -0.05), atol=1e-12)


# ------------------------------------------------------------------ calibration
@pytest.mark.parametrize("G", [SE3, SE2], ids=str)
def test_sensor_calibration_residual_zero_when_consistent(G: LieGroup) -> None:
    rng = np.random.default_rng(3)
    F = for_group(G)
    T_WB, T_BS = _rand_point(rng, G, 10), _rand_point(rng, G, 10)
    T_WS = T_WB @ T_BS
    r1, _ = F.sensor_calib.linearise([T_WS, T_WB, T_BS], {})
    r2, _ = F.sensor_calib_fixed.linearise([T_WS, T_WB], {"T_BS": T_BS})
    assert np.abs(r1).max() < 1e-12  # measured ~1e-15
    np.testing.assert_array_equal(r1, r2)
    # and not zero when T_WS is off by a known tangent
    d = rng.normal(size=(10, G.dim)) * 0.1
    r3, _ = F.sensor_calib.linearise([G.plus(T_WS, d), T_WB, T_BS], {})
    # r = (T_WB T_BS) (-) (T_WS Exp(d)) = -d exactly on the group (Log(Exp(-d)))
    np.testing.assert_allclose(r3, -d, atol=1e-12)


@pytest.mark.parametrize("G", [SE3, SE2], ids=str)
def test_marker_calibration_residual_zero_when_consistent(G: LieGroup) -> None:
    rng = np.random.default_rng(4)
    F = for_group(G)
    T_WB = _rand_point(rng, G, 10)
    t_BM = rng.normal(size=(10, G.acts_on.dim))
    t_WM = _to_world(T_WB, t_BM)
    r1, _ = F.marker_calib.linearise([t_WM, T_WB, t_BM], {})
    r2, _ = F.marker_calib_fixed.linearise([t_WM, T_WB], {"t_BM": t_BM})
    assert np.abs(r1).max() < 1e-12
    np.testing.assert_array_equal(r1, r2)


@pytest.mark.parametrize("G", [SE3, SE2], ids=str)
def test_odometry_and_prior_residuals_zero_when_consistent(G: LieGroup) -> None:
    rng = np.random.default_rng(5)
    F = for_group(G)
    X1, X2 = _rand_point(rng, G, 6), _rand_point(rng, G, 6)
    r, _ = F.odometry.linearise([X1, X2], {"Z": G.inverse(X1) @ X2})
    assert np.abs(r).max() < 1e-12
    r, _ = F.pose_prior.linearise([X1], {"Z": X1.copy()})
    assert np.abs(r).max() < 1e-12
    d = rng.normal(size=(6, G.dim)) * 0.1
    r, _ = F.pose_prior.linearise([G.plus(X1, d)], {"Z": X1})
    np.testing.assert_allclose(r, d, atol=1e-12)  # X (-) Z with X = Z (+) d


# ------------------------------------------------------------------ marginal prior
@pytest.mark.parametrize(
    "slots", [(SE2, SE2, R2), (SE2,), (SE3, SE3, R3)], ids=["SE2-SE2-R2", "SE2", "SE3-SE3-R3"]
)
def test_marginal_prior_jacobian_and_energy(slots) -> None:
    """The window's dense prior: ``J`` matches finite differences (points within 1 rad of
    the linearisation points), and at ``X = Z (+) delta`` its energy is
    ``(delta - mu)^T R^T R (delta - mu)``."""
    ft = marginal_prior(slots)
    assert ft is marginal_prior(slots) and ft.res_dim == sum(s.dim for s in slots)
    rng = np.random.default_rng(7)
    n, m = N, ft.res_dim
    c = {f"Z{k}": _rand_point(rng, sp, n) for k, sp in enumerate(slots)}
    deltas = [rng.uniform(-0.5, 0.5, size=(n, sp.dim)) for sp in slots]
    X = [sp.plus(c[f"Z{k}"], d) for k, (sp, d) in enumerate(zip(slots, deltas, strict=True))]
    c["R"] = rng.normal(size=(n, m, m))
    c["mu"] = rng.normal(size=(n, m)) * 0.3
    r, J = ft.linearise(X, c)
    Jn = numeric_jacobian(ft, X, c)
    err = np.abs(J - Jn).max() / max(1.0, np.abs(Jn).max())
    assert err < FD_TOL, err
    delta = np.concatenate(deltas, axis=-1)
    want = np.einsum("ni,nji,njk,nk->n", delta - c["mu"], c["R"], c["R"], delta - c["mu"])
    assert np.allclose(np.einsum("ni,ni->n", r, r), want, rtol=1e-10)

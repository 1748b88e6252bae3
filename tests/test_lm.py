"""The centralised LM baseline (coordinator.baselines.lm) against our conventions and GTSAM.

- GTSAM's Pose3 chart is the exponential map, so ``retract``/``localCoordinates`` equal our
  ``se3.plus``/``minus`` up to the tangent order ([r, t] vs our [t, r]); the built-in
  prior/between factors then compute our residuals and Jacobians exactly.
- Every CustomFactor's Jacobian (per-instance and batched paths) equals a central
  difference of its error through ``Values.retract``; its error-only residual equals the one
  of the linearisation.
- The Python-driven LM loop reproduces ``gtsam.LevenbergMarquardtOptimizer`` exactly.
- Accuracy: LM improves on dead reckoning, and calibrating beats fixed factory extrinsics.

Measured values the bounds come from are in the comments next to them.
"""

from __future__ import annotations

import numpy as np
import pytest

gtsam = pytest.importorskip("gtsam")

from agent import factors as F  # noqa: E402
from agent.gbp.settings import GBPSettings  # noqa: E402
from agent.lie import se3  # noqa: E402
from coordinator.baselines import lm  # noqa: E402
from coordinator.sim import RunConfig  # noqa: E402
from coordinator.world import World, WorldConfig  # noqa: E402

P = lm.POSE_PERM
FD_EPS = 1e-6
FD_TOL = 1e-7  # relative to max(1, |J|); measured max 9.3e-10 (run with -s)
EXACT_TOL = 1e-9  # two implementations of the same closed form


def poses(rng: np.random.Generator, n: int) -> np.ndarray:
    return se3.random(rng, (n,), t_scale=3.0)


# ----------------------------------------------------------------------------- charts
def test_pose3_chart_is_our_exp_map_reordered():
    rng = np.random.default_rng(1)
    X, Y = poses(rng, 50), poses(rng, 50)
    # large tangents too: a Cayley chart would differ at second order
    d = rng.normal(size=(50, 6)) * np.repeat([0.05, 0.5, 1.5], [17, 17, 16])[:, None]
    for k in range(50):
        PX = gtsam.Pose3(X[k])
        np.testing.assert_allclose(
            PX.retract(d[k][P]).matrix(), se3.plus(X[k], d[k]), atol=EXACT_TOL
        )
        np.testing.assert_allclose(
            PX.localCoordinates(gtsam.Pose3(Y[k]))[P], se3.minus(Y[k], X[k]), atol=EXACT_TOL
        )
        np.testing.assert_allclose(gtsam.Pose3.Expmap(d[k][P]).matrix(), se3.exp(d[k]), atol=1e-12)
    # Point3 values retract by addition
    v = gtsam.Values()
    v.insertPoint3(1, np.array([1.0, 2.0, 3.0]))
    dv = gtsam.VectorValues()
    dv.insert(1, np.array([0.1, -0.2, 0.3]))
    np.testing.assert_allclose(v.retract(dv).atPoint3(1), [1.1, 1.8, 3.3], atol=1e-15)


def unit(dim: int):
    return gtsam.noiseModel.Unit.Create(dim)


def jacobian(factor, values) -> tuple[np.ndarray, np.ndarray]:
    """(J, r) of a factor with unit noise, from GTSAM's linearisation (``A d - b``, b = -r)."""
    A, b = factor.linearize(values).jacobian()
    return A, -b


def test_builtin_prior_and_between_compute_our_factors():
    rng = np.random.default_rng(2)
    X1, X2, Z = poses(rng, 20), poses(rng, 20), poses(rng, 20)
    for k in range(20):
        v = gtsam.Values()
        v.insert(1, gtsam.Pose3(X1[k]))
        v.insert(2, gtsam.Pose3(X2[k]))
        prior = gtsam.PriorFactorPose3(1, gtsam.Pose3(Z[k]), unit(6))
        r, J = F.POSE_PRIOR_3D.linearise([X1[k][None]], {"Z": Z[k][None]})
        A, b = jacobian(prior, v)
        np.testing.assert_allclose(b[P], r[0], atol=EXACT_TOL)
        np.testing.assert_allclose(A, J[0][P][:, P], atol=EXACT_TOL)
        between = gtsam.BetweenFactorPose3(1, 2, gtsam.Pose3(Z[k]), unit(6))
        r, J = F.ODOMETRY_3D.linearise([X1[k][None], X2[k][None]], {"Z": Z[k][None]})
        A, b = jacobian(between, v)
        np.testing.assert_allclose(b[P], r[0], atol=EXACT_TOL)
        ours = np.concatenate([J[0][P][:, :6][:, P], J[0][P][:, 6:][:, P]], axis=1)
        np.testing.assert_allclose(A, ours, atol=EXACT_TOL)


# ----------------------------------------------------------------------------- custom factors
def tangent(values, key: int, e: np.ndarray):
    """A VectorValues that is ``e`` at ``key`` and zero elsewhere."""
    d = gtsam.VectorValues()
    for k, dim in values.dims().items():
        d.insert(k, e if k == key else np.zeros(dim))
    return d


def numerical_jacobian(factor, values) -> np.ndarray:
    """Central difference of the unwhitened error through ``Values.retract`` (GTSAM's chart
    and tangent order), columns in the factor's key order."""
    cols = []
    keys = factor.keys()
    for key in keys:
        for i in range(values.dims()[key]):
            e = np.zeros(values.dims()[key])
            e[i] = FD_EPS
            up = factor.unwhitenedError(values.retract(tangent(values, key, e)))
            down = factor.unwhitenedError(values.retract(tangent(values, key, -e)))
            cols.append((up - down) / (2 * FD_EPS))
    return np.stack(cols, axis=1)


def custom_cases(rng: np.random.Generator):
    """(factor type, slot values, constants, residual) for every CustomFactor kind."""
    out = []
    for _ in range(5):
        T_WB, T_BS = poses(rng, 1)[0], se3.random(rng, (), t_scale=0.2)
        T_WS = se3.plus(T_WB @ T_BS, rng.normal(size=6) * 0.05)
        t_BM = rng.uniform(-0.2, 0.2, 3)
        t_WM = T_WB[:3, :3] @ t_BM + T_WB[:3, 3] + rng.normal(size=3) * 0.05
        out += [
            (F.SENSOR_CALIB_3D, [T_WS, T_WB, T_BS], None, lm.sensor_calib_residual()),
            (F.SENSOR_CALIB_FIXED_3D, [T_WS, T_WB], {"T_BS": T_BS}, lm.sensor_calib_residual(T_BS)),
            (F.MARKER_CALIB_3D, [t_WM, T_WB, t_BM], None, lm.marker_calib_residual()),
            (F.MARKER_CALIB_FIXED_3D, [t_WM, T_WB], {"t_BM": t_BM}, lm.marker_calib_residual(t_BM)),
        ]
        # range-bearing: a marker 1-5 m away, mostly in front, and one behind the sensor with
        # a measurement across the azimuth wrap
        for behind in (False, True):
            T = poses(rng, 1)[0]
            p = np.array([rng.uniform(1, 5), rng.uniform(-2, 2), rng.uniform(-2, 2)])
            if behind:
                p = np.array([-3.0, 1e-3, 0.5])
            m = T[:3, :3] @ p + T[:3, 3]
            z = lm.range_bearing_residual(np.zeros(3))([gtsam.Pose3(T), m])
            z = z + rng.normal(size=3) * np.array([0.05, 0.08, 0.08])
            if behind:
                z[1] = -np.pi + 0.01  # h is about +pi - 3e-4: the residual must wrap
            z[1] = np.arctan2(np.sin(z[1]), np.cos(z[1]))
            out.append((F.RANGE_BEARING_3D, [T, m], {"z": z}, lm.range_bearing_residual(z)))
    return out


def make_values(ftype, X) -> gtsam.Values:
    v = gtsam.Values()
    for k, (space, x) in enumerate(zip(ftype.slots, X, strict=True)):
        if space.dim == 6:
            v.insert(k + 1, gtsam.Pose3(x))
        else:
            v.insertPoint3(k + 1, np.asarray(x, dtype=np.float64))
    return v


@pytest.mark.parametrize("primed", [False, True], ids=["per-instance", "batched"])
def test_custom_factor_jacobians_match_numerical(primed):
    rng = np.random.default_rng(3)
    worst = 0.0
    for ftype, X, consts, residual in custom_cases(rng):
        batch = lm.FactorBatch(ftype)
        keys = list(range(1, len(X) + 1))
        factor = batch.factor(keys, unit(ftype.res_dim), consts, residual)
        v = make_values(ftype, X)
        if primed:
            batch.prime(v)
        A, r = jacobian(factor, v)
        batch.release()
        N = numerical_jacobian(factor, v)
        scale = max(1.0, np.abs(A).max())
        worst = max(worst, np.abs(A - N).max() / scale)
        np.testing.assert_allclose(A, N, atol=FD_TOL * scale, err_msg=ftype.name)
        # the error-only path (GTSAM Pose3 operations) computes the same residual
        np.testing.assert_allclose(factor.unwhitenedError(v), r, atol=EXACT_TOL, err_msg=ftype.name)
        ours, _ = ftype.linearise(
            [np.asarray(x)[None] for x in X],
            {k: np.asarray(c)[None] for k, c in (consts or {}).items()},
        )
        np.testing.assert_allclose(r, ours[0], atol=EXACT_TOL, err_msg=ftype.name)
        if ftype is F.RANGE_BEARING_3D:
            assert np.all(np.abs(r[1:]) < 0.5), r  # wrapped
    print(f"max relative Jacobian error ({'batched' if primed else 'per instance'}): {worst:.1e}")


def test_batch_cache_is_only_used_for_the_primed_values():
    rng = np.random.default_rng(4)
    ftype, X, consts, residual = custom_cases(rng)[0]
    batch = lm.FactorBatch(ftype)
    factor = batch.factor([1, 2, 3], unit(6), consts, residual)
    v = make_values(ftype, X)
    w = make_values(ftype, [se3.plus(x, rng.normal(size=6) * 0.1) for x in X])
    batch.prime(v)
    A_w, r_w = jacobian(factor, w)  # not primed: computed for w itself
    batch.release()
    A_w2, r_w2 = jacobian(factor, w)
    np.testing.assert_array_equal(A_w, A_w2)
    np.testing.assert_array_equal(r_w, r_w2)


# ----------------------------------------------------------------------------- solver
@pytest.mark.parametrize(
    "calib, robust, ordering",
    [
        (True, False, "COLAMD"),
        (False, False, "COLAMD"),
        (True, True, "COLAMD"),
        (False, True, "COLAMD"),
        (True, False, "METIS"),
        (True, False, "auto"),
    ],
)
def test_python_lm_equals_gtsam_optimizer(calib, robust, ordering):
    # METIS needs a problem of some size (see lm.resolve_ordering): 12 robots, 20 steps
    robots, steps = (12, 20) if ordering != "COLAMD" else (6, 5)
    world = World(WorldConfig(robots=robots, steps=steps, seed=0))
    sensing = [world.advance() for _ in range(steps)]
    prob = lm.build_problem(world, sensing, calib=calib, robust=robust)
    settings = lm.LMSettings(ordering=ordering)
    ours = lm.levenberg_marquardt(prob.graph, prob.values, settings, prob.linearize)
    params = lm.lm_params(settings, prob.values.size())
    opt = gtsam.LevenbergMarquardtOptimizer(prob.graph, prob.values, params)
    theirs = opt.optimize()
    assert ours.iterations == opt.iterations()
    assert ours.error == pytest.approx(prob.graph.error(theirs), rel=1e-12)
    for key, dim in prob.values.dims().items():
        if dim == 6:
            a, b = ours.values.atPose3(key).matrix(), theirs.atPose3(key).matrix()
        else:
            a, b = ours.values.atPoint3(key), theirs.atPoint3(key)
        np.testing.assert_allclose(a, b, atol=1e-10)


def test_problem_structure():
    world = World(WorldConfig(robots=6, steps=5, seed=0))
    sensing = [world.advance() for _ in range(5)]
    prob = lm.build_problem(world, sensing, calib=True)
    n_obs = sum(len(s.observations) for step in sensing for s in step)
    n_ws = sum(bool(s.observations) for step in sensing for s in step)
    n_wm = sum(bool(s.observed_by) for step in sensing for s in step)
    assert len(prob.batches[F.RANGE_BEARING_3D.name]) == n_obs
    assert len(prob.batches[F.SENSOR_CALIB_3D.name]) == n_ws
    assert len(prob.batches[F.MARKER_CALIB_3D.name]) == n_wm
    assert prob.values.size() == 6 * 6 + 2 * 6 + n_ws + n_wm
    # start priors, calibration priors, odometry, calibration factors, range-bearing
    assert prob.graph.size() == 6 + 2 * 6 + 6 * 5 + n_ws + n_wm + n_obs
    fixed = lm.build_problem(world, sensing, calib=False)
    assert fixed.values.size() == 6 * 6 + n_ws + n_wm


def lm_run(n: int, steps: int, seed: int, calib: bool) -> dict:
    cfg = RunConfig(
        world=WorldConfig(robots=n, steps=steps, seed=seed),
        gbp=GBPSettings(calib=calib, robust=False),
        solver="lm",
    )
    return lm.run_lm(cfg)


def test_small_run_improves_on_dead_reckoning():
    r = lm_run(6, 5, 0, calib=True)
    assert set(r) >= {"config", "initial", "final", "history", "wall_s", "traffic"}
    assert r["config"]["solver"] == "lm"
    assert r["traffic"] == {}
    assert len(r["history"]) == 1 and r["history"][0]["step"] == 5
    assert r["history"][0]["metrics"] == r["final"]
    T_WB, T_BS, t_BM = r["_estimates"]
    assert T_WB.shape == (6, 6, 4, 4) and T_BS.shape == (6, 4, 4) and t_BM.shape == (6, 3)
    assert r["lm"]["error_final"] < 0.5 * r["lm"]["error_initial"]  # measured 74.9 / 217.2
    i, f = r["initial"]["T_WB"], r["final"]["T_WB"]
    assert f["ate_m"] < 0.85 * i["ate_m"]  # measured 0.0477 / 0.0606 = 0.79
    assert f["are_deg"] < 0.85 * i["are_deg"]  # measured 2.72 / 3.66 = 0.74


def test_calibrating_beats_factory_extrinsics():
    on, off = lm_run(16, 20, 0, calib=True), lm_run(16, 20, 0, calib=False)
    # measured: calib on 0.0462 m / 2.04 deg, off 0.0707 m / 2.69 deg
    assert on["final"]["T_WB"]["ate_m"] < 0.8 * off["final"]["T_WB"]["ate_m"]
    assert on["final"]["T_WB"]["are_deg"] < 0.9 * off["final"]["T_WB"]["are_deg"]
    # the extrinsics themselves: T_BS 0.096 m / 8.1 deg -> 0.028 m / 1.2 deg, t_BM 0.082 -> 0.029
    assert on["final"]["T_BS"]["ate_m"] < 0.5 * on["initial"]["T_BS"]["ate_m"]
    assert on["final"]["T_BS"]["are_deg"] < 0.25 * on["initial"]["T_BS"]["are_deg"]
    assert on["final"]["t_BM"]["ate_m"] < 0.5 * on["initial"]["t_BM"]["ate_m"]
    assert off["final"]["T_BS"] == off["initial"]["T_BS"]


def test_auto_ordering_is_colamd_on_small_problems():
    s = lm.LMSettings()
    assert lm.resolve_ordering(s, lm.METIS_MIN_VARIABLES - 1) == "COLAMD"
    assert lm.resolve_ordering(s, lm.METIS_MIN_VARIABLES) == "METIS"
    assert lm.resolve_ordering(lm.LMSettings(ordering="COLAMD"), 10**6) == "COLAMD"
    with pytest.raises(ValueError, match="ordering"):
        lm.resolve_ordering(lm.LMSettings(ordering="AMD"), 10)

"""The centralised LM baseline (coordinator.baselines.lm) against our conventions and GTSAM.

- GTSAM's Pose3 and Pose2 charts are the exponential map, so ``retract``/``localCoordinates``
  equal our ``SE3.plus``/``minus`` (Pose3 up to the tangent order: [r, t] vs our [t, r]);
  the built-in prior/between factors then compute our residuals and Jacobians exactly.
- Every CustomFactor's Jacobian (per-instance and batched paths) equals a central
  difference of its error through ``Values.retract``; its error-only residual equals the
  same residual written with GTSAM's own Pose3/Pose2 operations (:func:`reference`).
- The Python-driven LM loop reproduces ``gtsam.LevenbergMarquardtOptimizer`` exactly.
- ``Problem.of`` turns the robots' graph into GTSAM's: one factor per graph factor.
- Accuracy: LM improves on dead reckoning, and calibrating beats fixed factory extrinsics;
  with range-only sensing too, where GBP ends near LM's solution.

Measured values the bounds come from are in the comments next to them.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

gtsam = pytest.importorskip("gtsam")

from agent.factors import for_group  # noqa: E402
from agent.gbp.settings import GBPSettings  # noqa: E402
from agent.lie import SE2, SE3  # noqa: E402
from coordinator.baselines import lm  # noqa: E402
from coordinator.runs.config import RunConfig  # noqa: E402
from coordinator.runs.inproc import Swarm, run_gbp  # noqa: E402
from coordinator.world.simulated import World, WorldConfig  # noqa: E402

P = lm.PERM["SE3"]
FD_EPS = 1e-6
FD_TOL = 1e-7  # relative to max(1, |J|); measured max 9.5e-10 (run with -s)
EXACT_TOL = 1e-9  # two implementations of the same closed form
F3, F2 = for_group(SE3), for_group(SE2)


def poses(rng: np.random.Generator, n: int, group=SE3) -> np.ndarray:
    if group is SE2:
        return SE2.from_xytheta(*rng.normal(size=(3, n)) * [[3.0], [3.0], [2.0]])
    return SE3.random(rng, (n,), t_scale=3.0)


# ----------------------------------------------------------------------------- charts
def test_pose3_chart_is_our_exp_map_reordered():
    rng = np.random.default_rng(1)
    X, Y = poses(rng, 50), poses(rng, 50)
    # large tangents too: a Cayley chart would differ at second order
    d = rng.normal(size=(50, 6)) * np.repeat([0.05, 0.5, 1.5], [17, 17, 16])[:, None]
    for k in range(50):
        PX = gtsam.Pose3(X[k])
        np.testing.assert_allclose(
            PX.retract(d[k][P]).matrix(), SE3.plus(X[k], d[k]), atol=EXACT_TOL
        )
        np.testing.assert_allclose(
            PX.localCoordinates(gtsam.Pose3(Y[k]))[P], SE3.minus(Y[k], X[k]), atol=EXACT_TOL
        )
        np.testing.assert_allclose(gtsam.Pose3.Expmap(d[k][P]).matrix(), SE3.exp(d[k]), atol=1e-12)
    # Point3 values retract by addition
    v = gtsam.Values()
    v.insertPoint3(1, np.array([1.0, 2.0, 3.0]))
    dv = gtsam.VectorValues()
    dv.insert(1, np.array([0.1, -0.2, 0.3]))
    np.testing.assert_allclose(v.retract(dv).atPoint3(1), [1.1, 1.8, 3.3], atol=1e-15)


def test_pose2_chart_is_our_exp_map():
    """Pose2's tangent order is ours ([x, y, theta]); its chart the exponential map."""
    rng = np.random.default_rng(11)
    X, Y = poses(rng, 30, SE2), poses(rng, 30, SE2)
    d = rng.normal(size=(30, 3)) * np.repeat([0.05, 0.5, 1.5], 10)[:, None]
    for k in range(30):
        PX = lm_value(X[k])
        np.testing.assert_allclose(PX.retract(d[k]).matrix(), SE2.plus(X[k], d[k]), atol=EXACT_TOL)
        np.testing.assert_allclose(
            PX.localCoordinates(lm_value(Y[k])), SE2.minus(Y[k], X[k]), atol=EXACT_TOL
        )


def lm_value(x: np.ndarray):
    """GTSAM's value of a pose or point of ours."""
    if x.shape == (4, 4):
        return gtsam.Pose3(x)
    if x.shape == (3, 3):
        return gtsam.Pose2(x[0, 2], x[1, 2], math.atan2(x[1, 0], x[0, 0]))
    return np.asarray(x, dtype=np.float64)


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
        r, J = F3.pose_prior.linearise([X1[k][None]], {"Z": Z[k][None]})
        A, b = jacobian(prior, v)
        np.testing.assert_allclose(b[P], r[0], atol=EXACT_TOL)
        np.testing.assert_allclose(A, J[0][P][:, P], atol=EXACT_TOL)
        between = gtsam.BetweenFactorPose3(1, 2, gtsam.Pose3(Z[k]), unit(6))
        r, J = F3.odometry.linearise([X1[k][None], X2[k][None]], {"Z": Z[k][None]})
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


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def reference(ftype, X: list, consts: dict) -> np.ndarray:
    """The residual of ``ftype`` at ``X`` written with GTSAM's Pose3/Pose2 operations (an
    implementation independent of ``ftype.linearise``), in our tangent order."""
    V = [lm_value(x) for x in X]
    ours = (lambda r: r[P]) if X[0].shape == (4, 4) else (lambda r: r)  # noqa: E731
    if ftype is F2.odometry:
        return ours(lm_value(consts["Z"]).localCoordinates(V[0].between(V[1])))
    if ftype.name.startswith("sensor_calib"):
        bs = lm_value(consts["T_BS"]) if "T_BS" in consts else V[2]
        return ours(V[0].localCoordinates(V[1].compose(bs)))
    if ftype.name.startswith("marker_calib"):
        bm = np.asarray(consts["t_BM"]) if "t_BM" in consts else V[2]
        return V[1].transformFrom(bm) - V[0]
    m = np.asarray(consts["m"]) if "m" in consts else V[1]
    p = np.asarray(V[0].transformTo(m))
    r = np.linalg.norm(p)
    if ftype.model.name == "range-only":
        return np.array([r]) - consts["z"]
    h = [r, math.atan2(p[1], p[0])]
    if len(p) == 3:
        h.append(math.atan2(p[2], math.hypot(p[0], p[1])))
    e = np.array(h) - consts["z"]
    e[1:] = _wrap(e[1:])
    return e


def observation(rng: np.random.Generator, ftype, behind: bool):
    """(slots, constants) of an observation factor: a point 1-5 m away, mostly in front, or
    one behind the sensor with a measurement across the azimuth wrap."""
    group, point = ftype.group, ftype.group.acts_on
    T = poses(rng, 1, group)[0]
    p = np.array([rng.uniform(1, 5), rng.uniform(-2, 2), rng.uniform(-2, 2)])[: point.dim]
    if behind:
        p = np.array([-3.0, 1e-3, 0.5])[: point.dim]
    m = group.act(T[None], p[None])[0][0]
    z = ftype.model.predict(p)[0] + rng.normal(size=ftype.res_dim) * 0.05
    if behind and ftype.model.name == "range-bearing":
        z[1] = -np.pi + 0.01  # h is about +pi - 3e-4: the residual must wrap
    return ([T], {"z": z, "m": m}) if ftype.landmark else ([T, m], {"z": z})


def custom_cases(rng: np.random.Generator) -> list[tuple]:
    """(factor type, slot values, constants) for every factor type given to GTSAM as a
    CustomFactor: calibration and observation factors in 3-D, their planar counterparts
    and planar odometry."""
    out = []
    for _ in range(5):
        for F, group in ((F3, SE3), (F2, SE2)):
            d = group.dim
            T_WB = poses(rng, 1, group)[0]
            T_BS = group.plus(group.identity(()), rng.normal(size=d) * 0.2)
            T_WS = group.plus(T_WB @ T_BS, rng.normal(size=d) * 0.05)
            t_BM = rng.uniform(-0.2, 0.2, group.acts_on.dim)
            t_WM = group.act(T_WB[None], t_BM[None])[0][0] + rng.normal(size=len(t_BM)) * 0.05
            out += [
                (F.sensor_calib, [T_WS, T_WB, T_BS], {}),
                (F.sensor_calib_fixed, [T_WS, T_WB], {"T_BS": T_BS}),
                (F.marker_calib, [t_WM, T_WB, t_BM], {}),
                (F.marker_calib_fixed, [t_WM, T_WB], {"t_BM": t_BM}),
            ]
            for ftype in (F.observes("range-bearing"), F.observes("range-only")):
                out += [(ftype, *observation(rng, ftype, behind)) for behind in (False, True)]
        out.append(
            (F2.landmark("range-bearing"), *observation(rng, F2.landmark("range-bearing"), True))
        )
        Z, X1 = poses(rng, 2, SE2)
        out.append((F2.odometry, [X1, X1 @ SE2.plus(Z, rng.normal(size=3) * 0.05)], {"Z": Z}))
    return out


def make_values(ftype, X) -> gtsam.Values:
    v = gtsam.Values()
    for k, (group, x) in enumerate(zip(ftype.slots, X, strict=True)):
        lm._insert(v, group.name, k + 1, x)
    return v


def one_factor(ftype, consts: dict):
    """A FactorBatch of one instance on keys 1, 2, ..., and that instance."""
    batch = lm.FactorBatch(ftype)
    batch.consts = {k: np.asarray(c, dtype=np.float64)[None] for k, c in consts.items()}
    return batch, batch.factor(list(range(1, len(ftype.slots) + 1)), unit(ftype.res_dim), 0)


@pytest.mark.parametrize("primed", [False, True], ids=["per-instance", "batched"])
def test_custom_factor_jacobians_match_numerical(primed):
    rng = np.random.default_rng(3)
    worst = 0.0
    for ftype, X, consts in custom_cases(rng):
        assert lm._native(ftype) is None  # GTSAM has no factor of its own for these
        batch, factor = one_factor(ftype, consts)
        v = make_values(ftype, X)
        if primed:
            batch.prime(v)
        A, r = jacobian(factor, v)
        batch.release()
        N = numerical_jacobian(factor, v)
        scale = max(1.0, np.abs(A).max())
        worst = max(worst, np.abs(A - N).max() / scale)
        np.testing.assert_allclose(A, N, atol=FD_TOL * scale, err_msg=ftype.name)
        # the error-only path computes the residual GTSAM's own operations give
        np.testing.assert_allclose(factor.unwhitenedError(v), r, atol=EXACT_TOL, err_msg=ftype.name)
        np.testing.assert_allclose(
            r, reference(ftype, X, consts), atol=EXACT_TOL, err_msg=ftype.name
        )
        ours, _ = ftype.linearise(
            [np.asarray(x)[None] for x in X], {k: np.asarray(c)[None] for k, c in consts.items()}
        )
        np.testing.assert_allclose(r, ours[0], atol=EXACT_TOL, err_msg=ftype.name)
        if ftype.name.startswith(("range-bearing", "landmark_range-bearing")):
            assert np.all(np.abs(r[1:]) < 0.5), r  # wrapped
    print(f"max relative Jacobian error ({'batched' if primed else 'per instance'}): {worst:.1e}")


def test_batch_cache_is_only_used_for_the_primed_values():
    rng = np.random.default_rng(4)
    ftype, X, consts = custom_cases(rng)[0]
    batch, factor = one_factor(ftype, consts)
    v = make_values(ftype, X)
    w = make_values(ftype, [SE3.plus(x, rng.normal(size=6) * 0.1) for x in X])
    batch.prime(v)
    A_w, r_w = jacobian(factor, w)  # not primed: computed for w itself
    batch.release()
    A_w2, r_w2 = jacobian(factor, w)
    np.testing.assert_array_equal(A_w, A_w2)
    np.testing.assert_array_equal(r_w, r_w2)


# ----------------------------------------------------------------------------- solver
def swarm(robots: int, steps: int, calib: bool = True, sensor: str = "range-bearing") -> Swarm:
    """The whole graph of the simulated swarm (seed 0), every step sensed, no iteration."""
    world = World(WorldConfig(robots=robots, steps=steps, seed=0, sensor=sensor))
    return Swarm.of(world, GBPSettings(calib=calib)).sense_all()


@pytest.mark.parametrize(
    "calib, robust, ordering",
    [
        (True, False, "COLAMD"),
        (False, False, "COLAMD"),
        (True, True, "COLAMD"),
        (False, True, "COLAMD"),
        (True, False, "auto"),
    ],
)
def test_python_lm_equals_gtsam_optimizer(calib, robust, ordering):
    """Our loop as :func:`lm.solve_lm` drives it (batched linearisation and errors) against
    GTSAM's optimizer, which evaluates every factor on its own. "auto" at 12 robots and 20
    steps (666 variables) is METIS, for both (METIS needs a problem of some size, see
    lm.resolve_ordering; an explicit "METIS" resolves to the same, see the next test)."""
    robots, steps = (12, 20) if ordering != "COLAMD" else (6, 5)
    prob = lm.Problem.of(swarm(robots, steps, calib).graph, robust)
    settings = lm.LMSettings(ordering=ordering)
    if ordering == "auto":
        assert lm.resolve_ordering(settings, prob.values.size()) == "METIS"
    ours = lm.levenberg_marquardt(prob.graph, prob.values, settings, prob.linearize, prob.error)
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


@pytest.mark.parametrize("sensor", ["range-bearing", "range-only"])
def test_problem_structure(sensor):
    s = swarm(6, 5, sensor=sensor)
    prob = lm.Problem.of(s.graph, robust=False)
    sensing = s.sensing
    n_obs = sum(len(x.observations) for step in sensing for x in step)
    n_ws = sum(bool(x.observations) for step in sensing for x in step)
    n_wm = sum(bool(x.observed_by) for step in sensing for x in step)
    batches = {b.ftype.name: b for b in prob.batches}
    assert set(batches) == {F3.observes(sensor).name, F3.sensor_calib.name, F3.marker_calib.name}
    assert len(batches[F3.observes(sensor).name].keys) == n_obs
    assert batches[F3.observes(sensor).name].consts["z"].shape == (
        n_obs,
        3 if sensor == "range-bearing" else 1,
    )
    assert len(batches[F3.sensor_calib.name].keys) == n_ws
    assert len(batches[F3.marker_calib.name].keys) == n_wm
    assert prob.values.size() == 6 * 6 + 2 * 6 + n_ws + n_wm
    # start priors, calibration priors, odometry, calibration factors, observations
    assert prob.graph.size() == 6 + 2 * 6 + 6 * 5 + n_ws + n_wm + n_obs
    fixed = lm.Problem.of(swarm(6, 5, calib=False, sensor=sensor).graph, robust=False)
    assert fixed.values.size() == 6 * 6 + n_ws + n_wm
    assert {b.ftype.name for b in fixed.batches} == {
        F3.observes(sensor).name,
        F3.sensor_calib_fixed.name,
        F3.marker_calib_fixed.name,
    }


def lm_config(
    n: int, steps: int, seed: int, calib: bool, sensor: str = "range-bearing"
) -> RunConfig:
    return RunConfig(
        world=WorldConfig(robots=n, steps=steps, seed=seed, sensor=sensor),
        gbp=GBPSettings(calib=calib, robust=False),
        solver="lm",
    )


def test_small_run_improves_on_dead_reckoning():
    r = lm.run_lm(lm_config(6, 5, 0, calib=True))
    assert set(r.to_json()) >= {"config", "initial", "final", "history", "wall_s", "traffic"}
    assert r.config["solver"] == "lm"
    assert r.traffic == {}
    assert len(r.history) == 1 and r.history[0]["step"] == 5
    assert r.history[0]["metrics"] == r.final
    T_WB, T_BS, t_BM = r.estimates
    assert T_WB.shape == (6, 6, 4, 4) and T_BS.shape == (6, 4, 4) and t_BM.shape == (6, 3)
    assert (
        r.extra["lm"]["error_final"] < 0.5 * r.extra["lm"]["error_initial"]
    )  # measured 74.9 / 217.2
    i, f = r.initial["T_WB"], r.final["T_WB"]
    assert f["ate_m"] < 0.85 * i["ate_m"]  # measured 0.0477 / 0.0606 = 0.79
    assert f["are_deg"] < 0.85 * i["are_deg"]  # measured 2.72 / 3.66 = 0.74


def test_calibrating_beats_factory_extrinsics():
    on, off = (
        lm.run_lm(lm_config(16, 20, 0, calib=True)),
        lm.run_lm(lm_config(16, 20, 0, calib=False)),
    )
    # measured: calib on 0.0462 m / 2.04 deg, off 0.0707 m / 2.69 deg
    assert on.final["T_WB"]["ate_m"] < 0.8 * off.final["T_WB"]["ate_m"]
    assert on.final["T_WB"]["are_deg"] < 0.9 * off.final["T_WB"]["are_deg"]
    # the extrinsics themselves: T_BS 0.096 m / 8.1 deg -> 0.028 m / 1.2 deg, t_BM 0.082 -> 0.029
    assert on.final["T_BS"]["ate_m"] < 0.5 * on.initial["T_BS"]["ate_m"]
    assert on.final["T_BS"]["are_deg"] < 0.25 * on.initial["T_BS"]["are_deg"]
    assert on.final["t_BM"]["ate_m"] < 0.5 * on.initial["t_BM"]["ate_m"]
    assert off.final["T_BS"] == off.initial["T_BS"]


def test_range_only_lm_and_gbp_end_together():
    """Range-only sensing (N = 8, T = 10, seed 0, robust off): LM solves the whole graph and
    improves on dead reckoning; incremental GBP on the same graph ends at LM's accuracy.

    Measured: T_WB ATE 0.1220 m (dead reckoning), 0.0733 m (LM), 0.0718 m (GBP): GBP / LM
    0.980 (ARE 2.66 / 2.69 deg, 0.989); seeds 1 and 2: 1.002 and 1.004; LM's error 377 ->
    68.4. The bound, 5 % either way, is 2.5 times the largest gap measured. A range carries
    no bearing, so the sensor rotations stay at the factory values (10.33 deg both)."""
    lm_res = lm.run_lm(lm_config(8, 10, 0, calib=True, sensor="range-only"))
    gbp_res = run_gbp(replace(lm_config(8, 10, 0, calib=True, sensor="range-only"), solver="gbp"))
    assert gbp_res.config["sensor"] == lm_res.config["sensor"] == "range-only"
    assert lm_res.initial == gbp_res.initial  # the same world and dead reckoning
    assert lm_res.extra["lm"]["error_final"] < 0.25 * lm_res.extra["lm"]["error_initial"]
    ini, l_f, g_f = lm_res.initial["T_WB"], lm_res.final["T_WB"], gbp_res.final["T_WB"]
    assert l_f["ate_m"] < 0.7 * ini["ate_m"]  # measured 0.60
    for k in ("ate_m", "are_deg"):
        assert g_f[k] == pytest.approx(l_f[k], rel=0.05), k


def test_auto_ordering_is_colamd_on_small_problems():
    s = lm.LMSettings()
    assert lm.resolve_ordering(s, lm.METIS_MIN_VARIABLES - 1) == "COLAMD"
    assert lm.resolve_ordering(s, lm.METIS_MIN_VARIABLES) == "METIS"
    assert lm.resolve_ordering(lm.LMSettings(ordering="COLAMD"), 10**6) == "COLAMD"
    assert lm.resolve_ordering(lm.LMSettings(ordering="METIS"), 10) == "METIS"
    assert lm.lm_params(lm.LMSettings(ordering="METIS"), 10).getOrderingType() == "METIS"
    with pytest.raises(ValueError, match="ordering"):
        lm.resolve_ordering(lm.LMSettings(ordering="AMD"), 10)

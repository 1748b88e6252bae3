"""Centralised Levenberg-Marquardt (GTSAM) on the factor graph GBP solves, in batch.

Variables per robot ``i``: ``T_WB[i, t]`` (t = 0..T), ``T_BS[i]`` and ``t_BM[i]`` (only when
calibrating), ``T_WS[i, t]`` at steps where ``i`` observes a peer and ``t_WM[i, t]`` at steps
where a peer observes ``i`` -- the same variables and factors as :class:`agent.robot.Robot`.

Factors and how they are built:

- start-pose prior, factory sensor prior, odometry: GTSAM's ``PriorFactorPose3`` and
  ``BetweenFactorPose3``. Their residuals ``Log(Z^-1 X)`` and ``Log(Z^-1 X1^-1 X2)`` equal ours
  because the wheel's Pose3 chart is the exponential map (checked in ``tests/test_lm.py``);
  only the tangent order differs: GTSAM's is [rotation, translation], ours [translation,
  rotation], so the sigmas are reordered;
- marker prior: ``PriorFactorPoint3``;
- sensor and marker calibration (isotropic ``calib_sigma``) and range-bearing (sigma of the
  observation, DCS kernel with ``Phi = 10`` when ``robust``): ``gtsam.CustomFactor`` whose
  residual and Jacobian come from the ``linearise`` of :mod:`agent.factors`, with the Jacobian
  columns of each Pose3 slot reordered to [rotation, translation].

Speed: ``linearise`` is batched numpy, slow for one instance (~0.4 ms for the sensor
calibration). Before each linearisation the solver therefore evaluates every instance of a
factor type in one call (:meth:`Problem.prime`) and the callbacks return the cached rows;
without priming (any other caller of ``linearize``) each callback linearises its own
instance. Error-only evaluations (LM's trial steps) use the same residuals written with
GTSAM's Pose3 operations. The LM iteration itself is GTSAM's, driven from Python (see
:func:`levenberg_marquardt` for why).

Initial values are GBP's initial guesses: dead reckoning from the noisy start, factory
calibration, ``T_WS = T_WB T_BS`` and ``t_WM = T_WB t_BM``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import gtsam
import numpy as np

from agent import factors as F
from agent.factors.base import FactorType
from coordinator.metrics import metrics
from coordinator.sim import RunConfig, initial_estimates
from coordinator.world import Sensing, World

# column permutation from our [t, r] tangent to GTSAM's [r, t] (an involution)
POSE_PERM = np.array([3, 4, 5, 0, 1, 2])
DCS_PHI = 10.0

Residual = Callable[[list[Any]], np.ndarray]


def pose_sigmas(sigma: np.ndarray) -> np.ndarray:
    """Sigmas of a pose in our order [t, r] -> GTSAM's [r, t]."""
    return np.asarray(sigma, dtype=np.float64)[POSE_PERM]


def pose_jacobian(J: np.ndarray) -> np.ndarray:
    """Jacobian columns of a pose slot in our order [t, r] -> GTSAM's [r, t]."""
    return J[..., POSE_PERM]


# ----------------------------------------------------------------------------- keys
def k_wb(i: int, t: int) -> int:
    return gtsam.symbol("x", (i << 24) | t)


def k_ws(i: int, t: int) -> int:
    return gtsam.symbol("s", (i << 24) | t)


def k_wm(i: int, t: int) -> int:
    return gtsam.symbol("m", (i << 24) | t)


def k_bs(i: int) -> int:
    return gtsam.symbol("S", i)


def k_bm(i: int) -> int:
    return gtsam.symbol("M", i)


# ----------------------------------------------------------------------------- residuals
def sensor_calib_residual(T_BS: np.ndarray | None = None) -> Residual:
    """``Log(T_WS^-1 T_WB T_BS)`` in our order; slots (T_WS, T_WB[, T_BS])."""
    fixed = gtsam.Pose3(T_BS) if T_BS is not None else None

    def r(X: list[Any]) -> np.ndarray:
        bs = fixed if fixed is not None else X[2]
        return X[0].localCoordinates(X[1].compose(bs))[POSE_PERM]

    return r


def marker_calib_residual(t_BM: np.ndarray | None = None) -> Residual:
    """``T_WB t_BM - t_WM``; slots (t_WM, T_WB[, t_BM])."""
    fixed = np.asarray(t_BM, dtype=np.float64) if t_BM is not None else None

    def r(X: list[Any]) -> np.ndarray:
        bm = fixed if fixed is not None else X[2]
        return X[1].transformFrom(bm) - X[0]

    return r


def range_bearing_residual(z: np.ndarray) -> Residual:
    """``h(T_WS^-1 m) - z``, angles wrapped; slots (T_WS, t_WM)."""
    z = np.asarray(z, dtype=np.float64)

    def r(X: list[Any]) -> np.ndarray:
        x, y, w = X[0].transformTo(X[1])
        q = math.hypot(x, y)
        e = np.array(
            [math.sqrt(q * q + w * w) - z[0], math.atan2(y, x) - z[1], math.atan2(w, q) - z[2]]
        )
        e[1:] = np.arctan2(np.sin(e[1:]), np.cos(e[1:]))
        return e

    return r


# ----------------------------------------------------------------------------- factors
class FactorBatch:
    """Every ``CustomFactor`` instance of one :class:`FactorType`.

    :meth:`factor` makes an instance; :meth:`prime` linearises all instances at once for one
    ``Values`` (then the instances' callbacks read their rows while GTSAM linearises that
    same object); :meth:`release` drops the cache.
    """

    def __init__(self, ftype: FactorType) -> None:
        self.ftype = ftype
        self.is_pose = [s.dim == 6 for s in ftype.slots]
        self.offsets = np.cumsum([0] + [s.dim for s in ftype.slots])
        self.keys: list[list[int]] = []
        self.consts: dict[str, list[np.ndarray]] = {k: [] for k in ftype.consts}
        self._stacked: dict[str, np.ndarray] | None = None
        self._primed: gtsam.Values | None = None
        self._r: np.ndarray | None = None
        self._H: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self.keys)

    def _read(self, values: gtsam.Values, key: int, pose: bool) -> np.ndarray:
        return values.atPose3(key).matrix() if pose else np.asarray(values.atPoint3(key))

    def _gtsam_blocks(self, J: np.ndarray) -> list[np.ndarray]:
        """Per-slot Jacobian blocks (..., m, d) in GTSAM's tangent order."""
        out = []
        for s, pose in enumerate(self.is_pose):
            block = J[..., self.offsets[s] : self.offsets[s + 1]]
            out.append(np.ascontiguousarray(pose_jacobian(block) if pose else block))
        return out

    def factor(
        self,
        keys: list[int],
        noise: gtsam.noiseModel.Base,
        consts: dict[str, np.ndarray] | None = None,
        residual: Residual | None = None,
    ) -> gtsam.CustomFactor:
        """A new instance. ``residual`` (called with the slots' gtsam values) serves
        error-only evaluations; without it they go through ``linearise`` as well."""
        j = len(self.keys)
        keys = list(keys)
        self.keys.append(keys)
        own = {k: np.asarray(v, dtype=np.float64)[None] for k, v in (consts or {}).items()}
        if set(own) != set(self.consts):
            raise ValueError(f"{self.ftype.name}: constants {sorted(own)} != {sorted(self.consts)}")
        for k, v in own.items():
            self.consts[k].append(v[0])
        self._stacked = None
        is_pose = self.is_pose

        def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
            if H is None:
                if residual is not None:
                    X = [
                        values.atPose3(k) if p else values.atPoint3(k)
                        for k, p in zip(keys, is_pose, strict=True)
                    ]
                    return residual(X)
            elif self._primed is values:
                assert self._r is not None
                for s, blocks in enumerate(self._H):
                    H[s] = blocks[j]
                return self._r[j]
            X = [self._read(values, k, p)[None] for k, p in zip(keys, is_pose, strict=True)]
            r, J = self.ftype.linearise(X, own)
            if H is not None:
                for s, block in enumerate(self._gtsam_blocks(J[0])):
                    H[s] = block
            return np.asarray(r[0], dtype=np.float64)

        return gtsam.CustomFactor(noise, keys, error)

    def prime(self, values: gtsam.Values) -> None:
        if not self.keys:
            return
        if self._stacked is None:
            self._stacked = {k: np.stack(v) for k, v in self.consts.items()}
        X = [
            np.stack([self._read(values, ks[s], pose) for ks in self.keys])
            for s, pose in enumerate(self.is_pose)
        ]
        r, J = self.ftype.linearise(X, self._stacked)
        self._r = np.ascontiguousarray(r, dtype=np.float64)
        self._H = self._gtsam_blocks(J)
        self._primed = values

    def release(self) -> None:
        self._primed, self._r, self._H = None, None, []


@dataclass
class Problem:
    """The batch factor graph, its initial values and the custom-factor batches."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    batches: dict[str, FactorBatch] = field(default_factory=dict)

    def batch(self, ftype: FactorType) -> FactorBatch:
        if ftype.name not in self.batches:
            self.batches[ftype.name] = FactorBatch(ftype)
        return self.batches[ftype.name]

    def prime(self, values: gtsam.Values) -> None:
        for b in self.batches.values():
            b.prime(values)

    def release(self) -> None:
        for b in self.batches.values():
            b.release()

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        """``graph.linearize(values)`` with all custom factors evaluated in batches."""
        self.prime(values)
        try:
            return self.graph.linearize(values)
        finally:
            self.release()


def isotropic(dim: int, sigma: float) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Isotropic.Sigma(dim, sigma)


def diagonal(sigma: np.ndarray) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=np.float64))


def build_problem(
    world: World,
    sensing: list[list[Sensing]],
    calib: bool = True,
    robust: bool = False,
    calib_sigma: float = 1e-3,
) -> Problem:
    """The batch factor graph and its initial values (GBP's initial guesses).

    ``sensing[t-1][i]`` is robot ``i``'s sensing at step ``t``.
    """
    n, T = world.n, len(sensing)
    T_WB0, T_BS0, t_BM0 = initial_estimates(world, sensing)
    P = Problem(gtsam.NonlinearFactorGraph(), gtsam.Values())
    graph, values = P.graph, P.values
    calib6, calib3 = isotropic(6, calib_sigma), isotropic(3, calib_sigma)
    sensor = P.batch(F.SENSOR_CALIB_3D if calib else F.SENSOR_CALIB_FIXED_3D)
    marker = P.batch(F.MARKER_CALIB_3D if calib else F.MARKER_CALIB_FIXED_3D)
    rb = P.batch(F.RANGE_BEARING_3D)
    for i, s in enumerate(world.starts):
        values.insert(k_wb(i, 0), gtsam.Pose3(T_WB0[i, 0]))
        graph.add(
            gtsam.PriorFactorPose3(
                k_wb(i, 0), gtsam.Pose3(s.start_pose), diagonal(pose_sigmas(s.start_sigma))
            )
        )
        if calib:
            values.insert(k_bs(i), gtsam.Pose3(T_BS0[i]))
            values.insertPoint3(k_bm(i), np.asarray(t_BM0[i], dtype=np.float64))
            graph.add(
                gtsam.PriorFactorPose3(
                    k_bs(i), gtsam.Pose3(s.sensor_calib), diagonal(pose_sigmas(s.sensor_sigma))
                )
            )
            graph.add(
                gtsam.PriorFactorPoint3(
                    k_bm(i), np.asarray(s.marker_calib, dtype=np.float64), diagonal(s.marker_sigma)
                )
            )
    for t in range(1, T + 1):
        for i in range(n):
            s = sensing[t - 1][i]
            if s.robot != i or s.step != t:
                raise ValueError(f"sensing[{t - 1}][{i}] is robot {s.robot} step {s.step}")
            if s.odometry is None:
                raise ValueError(f"robot {i}: step {t} has no odometry")
            X = T_WB0[i, t]
            values.insert(k_wb(i, t), gtsam.Pose3(X))
            graph.add(
                gtsam.BetweenFactorPose3(
                    k_wb(i, t - 1),
                    k_wb(i, t),
                    gtsam.Pose3(s.odometry.T),
                    diagonal(pose_sigmas(s.odometry.sigma)),
                )
            )
            if s.observations:
                values.insert(k_ws(i, t), gtsam.Pose3(X @ T_BS0[i]))
                if calib:
                    f = sensor.factor(
                        [k_ws(i, t), k_wb(i, t), k_bs(i)], calib6, None, sensor_calib_residual()
                    )
                else:
                    f = sensor.factor(
                        [k_ws(i, t), k_wb(i, t)],
                        calib6,
                        {"T_BS": T_BS0[i]},
                        sensor_calib_residual(T_BS0[i]),
                    )
                graph.add(f)
                for o in sorted(s.observations, key=lambda o: o.target):
                    noise = diagonal(o.sigma)
                    if robust:
                        noise = gtsam.noiseModel.Robust.Create(
                            gtsam.noiseModel.mEstimator.DCS.Create(DCS_PHI), noise
                        )
                    graph.add(
                        rb.factor(
                            [k_ws(i, t), k_wm(o.target, t)],
                            noise,
                            {"z": o.z},
                            range_bearing_residual(o.z),
                        )
                    )
            if s.observed_by:
                values.insertPoint3(k_wm(i, t), X[:3, :3] @ t_BM0[i] + X[:3, 3])
                if calib:
                    f = marker.factor(
                        [k_wm(i, t), k_wb(i, t), k_bm(i)], calib3, None, marker_calib_residual()
                    )
                else:
                    f = marker.factor(
                        [k_wm(i, t), k_wb(i, t)],
                        calib3,
                        {"t_BM": t_BM0[i]},
                        marker_calib_residual(t_BM0[i]),
                    )
                graph.add(f)
    return P


# ----------------------------------------------------------------------------- solver
@dataclass(frozen=True)
class LMSettings:
    """GTSAM's ``LevenbergMarquardtParams`` defaults, except the iteration cap (100), the
    relative error tolerance (1e-6) and the ordering ("auto", see :func:`resolve_ordering`)."""

    max_iterations: int = 100
    relative_error_tol: float = 1e-6
    absolute_error_tol: float = 1e-5
    error_tol: float = 0.0
    lambda_initial: float = 1e-5
    lambda_factor: float = 10.0
    lambda_upper_bound: float = 1e5
    lambda_lower_bound: float = 0.0
    min_model_fidelity: float = 1e-3
    ordering: str = "auto"  # fill-reducing ordering: "auto", "METIS" or "COLAMD"


METIS_MIN_VARIABLES = 500


def resolve_ordering(s: LMSettings, n_variables: int) -> str:
    """The elimination ordering ``s.ordering`` names; ``"auto"`` is METIS from
    :data:`METIS_MIN_VARIABLES` variables up, else COLAMD (GTSAM's default).

    Why: one damped solve at N = 64 / 128, T = 50 took 2.4 s / 20 s with METIS against
    4.3 s / 40 s with COLAMD, the solutions equal to 1e-14 (same iterations and final error
    at N = 16, 32); but GTSAM's METIS ordering crashed the process (segmentation fault, double
    free) on problems of 2-8 robots and 2-5 steps (at most about 60 variables), while every
    size tried from 600 variables up (N = 6..20, T = 20..60) ran."""
    if s.ordering == "auto":
        return "METIS" if n_variables >= METIS_MIN_VARIABLES else "COLAMD"
    if s.ordering not in ("COLAMD", "METIS"):
        raise ValueError(f"ordering must be auto, COLAMD or METIS, got {s.ordering!r}")
    return s.ordering


def lm_params(s: LMSettings | None = None, n_variables: int = 0) -> gtsam.LevenbergMarquardtParams:
    """The same settings as GTSAM parameters (for ``gtsam.LevenbergMarquardtOptimizer``);
    ``n_variables`` resolves the ``"auto"`` ordering."""
    s = s or LMSettings()
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(s.max_iterations)
    p.setRelativeErrorTol(s.relative_error_tol)
    p.setAbsoluteErrorTol(s.absolute_error_tol)
    p.setErrorTol(s.error_tol)
    p.setlambdaInitial(s.lambda_initial)
    p.setlambdaFactor(s.lambda_factor)
    p.setlambdaUpperBound(s.lambda_upper_bound)
    p.setlambdaLowerBound(s.lambda_lower_bound)
    p.setOrderingType(resolve_ordering(s, n_variables))
    return p


@dataclass
class LMResult:
    values: gtsam.Values
    iterations: int  # accepted steps (GTSAM's ``iterations()``)
    inner_iterations: int  # linear solves, rejected ones included
    error: float


def levenberg_marquardt(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    s: LMSettings | None = None,
    linearize: Callable[[gtsam.Values], gtsam.GaussianFactorGraph] | None = None,
) -> LMResult:
    """GTSAM's Levenberg-Marquardt, driven from Python: ``LevenbergMarquardtOptimizer``'s
    ``iterate``/``tryLambda`` with its default damping (a prior ``sqrt(lambda) I`` on every
    variable), fixed lambda factor, model-fidelity test and ``checkConvergence``.

    Why not ``gtsam.LevenbergMarquardtOptimizer`` itself: its state ``Values`` live in C++,
    and pybind11 copies the whole ``Values`` into every ``CustomFactor`` callback made with
    them -- O(#variables) per factor evaluation, O(n^2) per iteration (6.7 s of copying per
    Gauss-Newton step at N=16, T=50). Here every ``Values`` is owned by Python, which
    pybind11 passes by reference. Linearisation, elimination (multifrontal Cholesky, COLAMD or
    METIS on the nonlinear graph), retraction and errors are GTSAM's; the tests check that the
    result equals ``gtsam.LevenbergMarquardtOptimizer``'s on small problems.
    ``linearize`` replaces ``graph.linearize`` (e.g. :meth:`Problem.linearize`).
    """
    s = s or LMSettings()
    lin = linearize or graph.linearize
    if resolve_ordering(s, values.size()) == "METIS":
        ordering = gtsam.Ordering.MetisNonlinearFactorGraph(graph)
    else:
        ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    dims = values.dims()
    eyes = {d: np.eye(d) for d in set(dims.values())}
    zeros = {d: np.zeros(d) for d in set(dims.values())}
    error = graph.error(values)
    lam = s.lambda_initial
    iterations = inner = 0
    if error <= s.error_tol or s.max_iterations <= 0:
        return LMResult(values, 0, 0, error)
    eps = np.finfo(np.float64).eps
    while True:
        current = error
        linear = lin(values)
        old_linear = linear.error(values.zeroVectors())
        while True:  # tryLambda until a step is accepted or the search gives up
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(linear)
            for key, d in dims.items():
                model = gtsam.noiseModel.Isotropic.Sigma(d, 1.0 / math.sqrt(lam))
                damped.push_back(gtsam.JacobianFactor(key, eyes[d], zeros[d], model))
            success = stop = False
            try:
                delta = damped.optimize(ordering)
            except RuntimeError:  # IndeterminateSystemException
                delta = None
            if delta is not None:
                linear_change = old_linear - linear.error(delta)
                if linear_change >= 0:
                    new_values = values.retract(delta)
                    new_error = graph.error(new_values)
                    cost_change = error - new_error
                    if linear_change > eps * old_linear:
                        success = cost_change / linear_change > s.min_model_fidelity
                    stop = abs(cost_change) < s.relative_error_tol * error
            inner += 1
            if success:
                values, error = new_values, new_error
                lam = max(s.lambda_lower_bound, lam / s.lambda_factor)
                iterations += 1
                break
            if stop:
                break
            lam *= s.lambda_factor
            if lam >= s.lambda_upper_bound:
                break
        converged = gtsam.checkConvergence(
            s.relative_error_tol, s.absolute_error_tol, s.error_tol, current, error
        )
        if iterations >= s.max_iterations or converged or not math.isfinite(current):
            return LMResult(values, iterations, inner, error)


def extract(
    values: gtsam.Values, world: World, steps: int, calib: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """T_WB (N, T+1, 4, 4), T_BS (N, 4, 4), t_BM (N, 3) from the solution."""
    n = world.n
    T_WB = np.stack(
        [
            np.stack([values.atPose3(k_wb(i, t)).matrix() for t in range(steps + 1)])
            for i in range(n)
        ]
    )
    if calib:
        T_BS = np.stack([values.atPose3(k_bs(i)).matrix() for i in range(n)])
        t_BM = np.stack([np.asarray(values.atPoint3(k_bm(i))) for i in range(n)])
    else:
        T_BS = np.stack([s.sensor_calib for s in world.starts])
        t_BM = np.stack([s.marker_calib for s in world.starts])
    return T_WB, T_BS, t_BM


def solve_lm(
    world: World,
    sensing: list[list[Sensing]],
    calib: bool = True,
    robust: bool = False,
    calib_sigma: float = 1e-3,
    settings: LMSettings | None = None,
) -> dict[str, Any]:
    """Batch LM over all robots and steps of ``sensing`` (``sensing[t-1][i]``: step t, robot i).

    Errors are GTSAM's ``0.5 * sum |r|^2_Sigma`` (robust-weighted when ``robust``);
    ``iterations`` counts accepted steps, ``inner_iterations`` linear solves.
    """
    t0 = time.perf_counter()
    P = build_problem(world, sensing, calib, robust, calib_sigma)
    res = levenberg_marquardt(P.graph, P.values, settings, P.linearize)
    T_WB, T_BS, t_BM = extract(res.values, world, len(sensing), calib)
    return {
        "T_WB": T_WB,
        "T_BS": T_BS,
        "t_BM": t_BM,
        "iterations": res.iterations,
        "inner_iterations": res.inner_iterations,
        "error_initial": float(P.graph.error(P.values)),
        "error_final": float(res.error),
        "wall_s": time.perf_counter() - t0,
    }


def run_lm(cfg: RunConfig) -> dict[str, Any]:
    """Generate ``cfg.world`` for its steps, then solve once; the results schema of
    :func:`coordinator.sim.run_gbp` (``history`` holds the final step only, ``traffic`` is
    empty, ``lm`` adds the solver's counters). ``calib``, ``robust`` and ``calib_sigma``
    come from ``cfg.gbp``."""
    t0 = time.perf_counter()
    world = World(cfg.world)
    sensing = [world.advance() for _ in range(cfg.world.steps)]
    sol = solve_lm(world, sensing, cfg.gbp.calib, cfg.gbp.robust, cfg.gbp.calib_sigma)
    gt = world.truth()
    est = (sol["T_WB"], sol["T_BS"], sol["t_BM"])
    final = metrics(*est, *gt)
    counters = ("iterations", "inner_iterations", "error_initial", "error_final", "wall_s")
    return {
        "config": replace(cfg, solver="lm").to_dict(),
        "initial": metrics(*initial_estimates(world, sensing), *gt),
        "final": final,
        "history": [{"step": cfg.world.steps, "metrics": final}],
        "wall_s": time.perf_counter() - t0,
        "traffic": {},
        "lm": {k: sol[k] for k in counters},
        "_estimates": est,
    }

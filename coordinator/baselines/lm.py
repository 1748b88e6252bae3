"""Centralised Levenberg-Marquardt (GTSAM) on the factor graph the robots build, in batch.

:func:`solve_lm` takes any :class:`agent.gbp.graph.FactorGraph` (every robot's, built
without iterating: its points are GBP's initial guesses) and solves it with GTSAM: priors
and relative motions on SE(3) and SE(2) are GTSAM's own ``PriorFactor``/``BetweenFactor``
(same residuals, tangent orders mapped), every other factor type a ``gtsam.CustomFactor``
whose residual and Jacobian are the factor's own ``linearise``, evaluated for all instances
of a type in one batch. Information ``L`` becomes GTSAM's noise model; factor types under
the DCS kernel get GTSAM's DCS when ``robust``. The LM iteration is GTSAM's, driven from
Python (:func:`levenberg_marquardt`). Why each choice: ``docs/design/baselines.md``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from agent.factors import Between, Prior
from agent.gbp.factor import FactorType
from agent.gbp.graph import FactorGraph
from coordinator.runs.config import RunConfig
from coordinator.runs.inproc import Swarm
from coordinator.runs.metrics import metrics
from coordinator.runs.observe import Observer
from coordinator.runs.result import RunResult
from coordinator.world.simulated import World

DCS_PHI = 10.0
#: Our tangent order [t, r] -> GTSAM's Pose3 [r, t] (an involution); Pose2 shares ours.
PERM = {"SE3": np.array([3, 4, 5, 0, 1, 2])}


# ----------------------------------------------------------------------------- values
def _insert(values: gtsam.Values, group: str, key: int, x: np.ndarray) -> None:
    if group == "SE3":
        values.insert(key, gtsam.Pose3(x))
    elif group == "SE2":
        values.insert(key, gtsam.Pose2(x[0, 2], x[1, 2], math.atan2(x[1, 0], x[0, 0])))
    elif group == "R3":
        values.insertPoint3(key, np.asarray(x, dtype=np.float64))
    else:  # Point2 is a 2-vector in GTSAM's Python API (there is no insertPoint2)
        values.insert(key, np.asarray(x, dtype=np.float64))


def _read(values: gtsam.Values, group: str, key: int) -> np.ndarray:
    if group == "SE3":
        return values.atPose3(key).matrix()
    if group == "SE2":
        return values.atPose2(key).matrix()
    if group == "R3":
        return np.asarray(values.atPoint3(key))
    return np.asarray(values.atPoint2(key))


def _perm(group: str, J: np.ndarray) -> np.ndarray:
    """Jacobian columns (or sigmas) of a slot in our tangent order -> GTSAM's."""
    p = PERM.get(group)
    return np.ascontiguousarray(J if p is None else J[..., p])


def _noise(L: np.ndarray, group: str | None, robust: bool) -> gtsam.noiseModel.Base:
    """GTSAM's noise model of information ``L`` (a residual in ``group``'s tangent order if
    given), with the DCS kernel when ``robust``."""
    if np.count_nonzero(L - np.diag(np.diagonal(L))) == 0:
        sigma = 1.0 / np.sqrt(np.diagonal(L))
        noise = gtsam.noiseModel.Diagonal.Sigmas(_perm(group, sigma) if group else sigma)
    else:
        if group in PERM:
            L = L[np.ix_(PERM[group], PERM[group])]
        noise = gtsam.noiseModel.Gaussian.Information(L)
    if robust:
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.DCS.Create(DCS_PHI), noise
        )
    return noise


# ----------------------------------------------------------------------------- factors
class FactorBatch:
    """Every ``CustomFactor`` instance of one :class:`FactorType`.

    :meth:`prime` evaluates all instances at once for one ``Values``; while it is primed,
    the instances' callbacks (linearisations and error-only evaluations alike) read their
    rows. Unprimed, each callback linearises its own instance."""

    def __init__(self, ftype: FactorType) -> None:
        self.ftype = ftype
        self.groups = [g.name for g in ftype.slots]
        self.offsets = np.cumsum([0] + [g.dim for g in ftype.slots])
        self.keys: list[list[int]] = []
        self.consts: dict[str, np.ndarray] = {}
        self._primed: gtsam.Values | None = None
        self._r: np.ndarray | None = None
        self._H: list[np.ndarray] = []

    def _blocks(self, J: np.ndarray) -> list[np.ndarray]:
        """Per-slot Jacobian blocks (..., m, d) in GTSAM's tangent order."""
        o = self.offsets
        return [_perm(g, J[..., o[s] : o[s + 1]]) for s, g in enumerate(self.groups)]

    def factor(self, keys: list[int], noise: gtsam.noiseModel.Base, j: int) -> gtsam.CustomFactor:
        """Instance ``j`` (its constants are row ``j`` of :attr:`consts`)."""
        keys = list(keys)
        self.keys.append(keys)

        def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
            if self._primed is values:
                assert self._r is not None
                if H is not None:
                    for s, blocks in enumerate(self._H):
                        H[s] = blocks[j]
                return self._r[j]
            X = [_read(values, g, k)[None] for g, k in zip(self.groups, keys, strict=True)]
            r, J = self.ftype.linearise(X, {k: v[j : j + 1] for k, v in self.consts.items()})
            if H is not None:
                for s, block in enumerate(self._blocks(J[0])):
                    H[s] = block
            return np.asarray(r[0], dtype=np.float64)

        return gtsam.CustomFactor(noise, keys, error)

    def prime(self, values: gtsam.Values) -> None:
        if not self.keys:
            return
        X = [
            np.stack([_read(values, g, ks[s]) for ks in self.keys])
            for s, g in enumerate(self.groups)
        ]
        r, J = self.ftype.linearise(X, self.consts)
        self._r = np.ascontiguousarray(r, dtype=np.float64)
        self._H = self._blocks(J)
        self._primed = values

    def release(self) -> None:
        self._primed, self._r, self._H = None, None, []


@dataclass
class Problem:
    """A factor graph as GTSAM's: the nonlinear graph, its values, the custom batches."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    batches: list[FactorBatch] = field(default_factory=list)

    def _primed(self, values: gtsam.Values, fn: Callable[[], Any]) -> Any:
        for b in self.batches:
            b.prime(values)
        try:
            return fn()
        finally:
            for b in self.batches:
                b.release()

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        """``graph.linearize(values)`` with every custom factor evaluated in batches."""
        return self._primed(values, lambda: self.graph.linearize(values))

    def error(self, values: gtsam.Values) -> float:
        """``graph.error(values)`` with every custom factor evaluated in batches."""
        return float(self._primed(values, lambda: self.graph.error(values)))

    @classmethod
    def of(cls, fg: FactorGraph, robust: bool) -> Problem:
        """GTSAM's problem of every variable and factor of ``fg`` (a whole graph: every
        factor's variables in it), starting at ``fg``'s current points."""
        P = cls(gtsam.NonlinearFactorGraph(), gtsam.Values())
        for name, vs in fg.vars.items():
            for key, x in zip(vs.t["key"].tolist(), vs.t["point"], strict=True):
                _insert(P.values, name, key, x)
        for blk in fg.blocks.values():
            ft, t = blk.ftype, blk.t
            if t.n == 0:
                continue
            if ft.constant:
                raise ValueError(f"factor type {ft.name}: constant factors are not supported")
            vkeys = np.stack(
                [fg.edges[g.name].t["var_key"][t["edges"][:, s]] for s, g in enumerate(ft.slots)],
                1,
            ).tolist()
            rob = robust and ft.robust
            native = _native(ft)
            batch = None if native else FactorBatch(ft)
            if batch is not None:
                batch.consts = {k: t["c_" + k].copy() for k in ft.consts}
                P.batches.append(batch)
            # GTSAM's own factors have residuals in GTSAM's tangent order, ours in ours
            g = ft.slots[0].name if native is not None else None
            for j, keys in enumerate(vkeys):
                noise = _noise(t["L"][j], g, rob)
                if native is not None:
                    P.graph.add(native(keys, t["c_Z"][j], noise))
                else:
                    P.graph.add(batch.factor(keys, noise, j))  # type: ignore[union-attr]
        return P

    def store(self, values: gtsam.Values, fg: FactorGraph) -> None:
        """Write a solution into ``fg``'s points."""
        for name, vs in fg.vars.items():
            for i, key in enumerate(vs.t["key"].tolist()):
                vs.t["point"][i] = _read(values, name, key)


def _native(ft: FactorType) -> Callable[[list[int], np.ndarray, Any], Any] | None:
    """GTSAM's own factor for a prior or a relative motion, if there is one."""
    g = ft.slots[0].name
    if isinstance(ft, Prior):
        make = {
            "SE3": lambda k, Z, n: gtsam.PriorFactorPose3(k[0], gtsam.Pose3(Z), n),
            "SE2": lambda k, Z, n: gtsam.PriorFactorPose2(
                k[0], gtsam.Pose2(Z[0, 2], Z[1, 2], math.atan2(Z[1, 0], Z[0, 0])), n
            ),
            "R3": lambda k, Z, n: gtsam.PriorFactorPoint3(k[0], np.asarray(Z, dtype=np.float64), n),
            "R2": lambda k, Z, n: gtsam.PriorFactorPoint2(k[0], np.asarray(Z, dtype=np.float64), n),
        }
        return make.get(g)
    if isinstance(ft, Between) and g == "SE3":
        return lambda k, Z, n: gtsam.BetweenFactorPose3(k[0], k[1], gtsam.Pose3(Z), n)
    return None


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
    error: Callable[[gtsam.Values], float] | None = None,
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
    ``linearize`` and ``error`` replace ``graph.linearize`` and ``graph.error`` (e.g.
    :meth:`Problem.linearize`, :meth:`Problem.error`).
    """
    s = s or LMSettings()
    lin = linearize or graph.linearize
    err = error or graph.error
    if resolve_ordering(s, values.size()) == "METIS":
        ordering = gtsam.Ordering.MetisNonlinearFactorGraph(graph)
    else:
        ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    dims = values.dims()
    eyes = {d: np.eye(d) for d in set(dims.values())}
    zeros = {d: np.zeros(d) for d in set(dims.values())}
    error = err(values)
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
                    new_error = err(new_values)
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


def solve_lm(
    fg: FactorGraph, robust: bool = False, settings: LMSettings | None = None
) -> dict[str, Any]:
    """Batch LM over every variable and factor of ``fg``, from its current points; writes
    the solution back. Errors are GTSAM's ``0.5 * sum |r|^2_Sigma`` (robust-weighted when
    ``robust``); ``iterations`` counts accepted steps, ``inner_iterations`` linear solves."""
    t0 = time.perf_counter()
    P = Problem.of(fg, robust)
    error_initial = P.error(P.values)
    res = levenberg_marquardt(P.graph, P.values, settings, P.linearize, P.error)
    P.store(res.values, fg)
    return {
        "iterations": res.iterations,
        "inner_iterations": res.inner_iterations,
        "error_initial": error_initial,
        "error_final": float(res.error),
        "wall_s": time.perf_counter() - t0,
    }


def run_lm(cfg: RunConfig, observer: Observer | None = None) -> RunResult:
    """The simulated world of ``cfg`` for all its steps, the robots' whole graph built
    without iterating, solved once; the results schema of
    :func:`coordinator.runs.inproc.run_gbp` (``history`` holds the final step only,
    ``traffic`` is empty, ``lm`` adds the solver's counters). ``calib``, ``robust`` and
    ``calib_sigma`` come from ``cfg.gbp``. ``observer`` is shown the start and the end."""
    t0 = time.perf_counter()
    if observer is not None:
        observer.start(cfg.to_dict() | {"solver": "lm"}, cfg.world.robots)
    swarm = Swarm.of(World(cfg.world), cfg.gbp).sense_all()
    init = swarm.initial()
    counters = solve_lm(swarm.graph, cfg.gbp.robust)
    gt = swarm.scenario.truth()
    est = swarm.estimates()
    final = metrics(*est, *gt)
    res = RunResult(
        config=cfg.to_dict() | {"solver": "lm"},
        initial=metrics(*init, *gt),
        final=final,
        history=[{"step": cfg.world.steps, "metrics": final}],
        wall_s=time.perf_counter() - t0,
        extra={"lm": counters},
        estimates=est,
    )
    if observer is not None:
        observer.close(res, gt)
    return res

"""Centralised batch MAP by Levenberg-Marquardt over the factors of a :class:`FactorGraph`.

The reference beside GBP for any graph the robots build, 3-D or planar (GTSAM's LM in
:mod:`coordinator.baselines.lm` solves the same graphs; tests/test_batch_map.py checks that
both end at the same solution): every
variable of the graph is unknown at once, and every factor enters with its own
``linearise`` (the residual ``r`` and the Jacobian ``J`` with respect to right-plus
increments of its slots that GBP linearises, eq. 5) and information ``L``.

Objective (the fixed point GBP converges to on the same factors):

    C(X) = sum_f rho_f(E_f),   E_f = r_f^T L_f r_f,

with ``rho(E) = E`` except, when ``robust``, for the factor types that GBP puts under the DCS
kernel: ``rho(E) = s^2 E + Phi (1 - s)^2``, ``s = min(1, 2 Phi / (Phi + E))`` (Agarwal et al.,
ICRA 2013). Its gradient is ``s^2 dE/dX``: the weight ``s^2`` GBP puts on the information.
The adaptive regulariser and message dropout change how GBP gets there, not the fixed point,
so they have no counterpart here.

Iteration: Gauss-Newton normal equations ``H d = -g`` with ``H = sum s^2 J^T L J`` and
``g = sum s^2 J^T L r``, Marquardt damping ``(H + mu diag(H)) d = -g``, solved by sparse LU
(``scipy.sparse.linalg.splu`` in symmetric mode with a minimum-degree ordering of
``A + A^T``: on dataset 6's whole graph, 21,871 unknowns, 0.13 s and 0.66 M factor entries,
against 8.6 s and 21 M with SuperLU's default COLAMD ordering). The step ``X (+) d`` (right
plus on SE(2)/SE(3), addition on points) is accepted when it lowers ``C``; ``mu`` then falls
tenfold, and rises tenfold after a rejected step (within ``[mu_min, mu_max]``).

Stopping: converged (``rel_tol``) when an accepted step lowers ``C`` by less than
``rel_tol`` of it, or the damped quadratic model predicts less than that; ``mu_max`` when
``mu`` would pass it (no step lowers ``C``); ``max_iterations`` after that many linear solves.

Constant factors (the window priors a sliding window leaves) are refused: this solver is
for whole graphs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from agent.gbp.graph import FactorGraph
from coordinator.baselines.normal_equations import NormalEquations
from coordinator.runs.inproc import Swarm
from coordinator.runs.mrclam import result
from coordinator.runs.result import RunResult
from coordinator.world.datasets.mrclam import PlanarDataset
from coordinator.world.mrclam import MrclamConfig, MrclamScenario, load
from coordinator.world.scenario import Estimates


@dataclass(frozen=True)
class MapSettings:
    robust: bool = True  # DCS on the factor types GBP applies it to
    dcs_phi: float = 10.0
    max_iterations: int = 200  # linear solves, rejected ones included
    mu_init: float = 1e-4
    mu_factor: float = 10.0
    mu_min: float = 1e-10
    mu_max: float = 1e8
    rel_tol: float = 1e-6  # as GTSAM's relative error tolerance in coordinator.baselines.lm

    def __post_init__(self) -> None:
        if not (self.dcs_phi > 0 and math.isfinite(self.dcs_phi)):
            raise ValueError(f"dcs_phi must be finite and > 0, got {self.dcs_phi!r}")
        if self.max_iterations < 0:
            raise ValueError(f"max_iterations must be >= 0, got {self.max_iterations!r}")
        if not (0 < self.mu_min <= self.mu_init < self.mu_max) or self.mu_factor <= 1:
            raise ValueError(
                "need 0 < mu_min <= mu_init < mu_max and mu_factor > 1, got "
                f"mu_min={self.mu_min!r}, mu_init={self.mu_init!r}, mu_max={self.mu_max!r}, "
                f"mu_factor={self.mu_factor!r}"
            )


@dataclass
class MapResult:
    cost_initial: float
    cost: float
    iterations: int  # linear solves
    accepted: int  # accepted steps
    stop: str  # "rel_tol" (converged), "mu_max" (no descent step found) or "max_iterations"
    wall_s: float


class GraphProblem:
    """The factors and variables of ``graph`` as one least-squares problem; the estimates
    are read from and written back to the graph's variable tables."""

    def __init__(self, graph: FactorGraph, s: MapSettings | None = None) -> None:
        self.graph, self.s = graph, s or MapSettings()
        self.offset: dict[str, int] = {}
        dim = 0
        for name, vs in graph.vars.items():
            self.offset[name] = dim
            dim += vs.t.n * vs.space.dim
        self.dim = dim
        # per factor block: (block, per-slot variable rows)
        self.blocks = []
        for blk in graph.blocks.values():
            if blk.t.n == 0:
                continue
            if blk.ftype.constant:
                raise ValueError(
                    f"factor type {blk.ftype.name}: constant (window prior) factors are not "
                    "supported; build the graph without a sliding window"
                )
            E = blk.t["edges"]
            rows = []
            for k, space in enumerate(blk.ftype.slots):
                v = graph.edges[space.name].t["var"][E[:, k]]
                if (v < 0).any():
                    raise ValueError(
                        f"factor type {blk.ftype.name}: slot {k} is on a variable that is "
                        "not in this graph"
                    )
                rows.append(v.copy())
            self.blocks.append((blk, rows))

    # ------------------------------------------------------------------ estimates
    def points(self) -> dict[str, np.ndarray]:
        return {name: vs.t["point"].copy() for name, vs in self.graph.vars.items()}

    def store(self, P: dict[str, np.ndarray]) -> None:
        for name, vs in self.graph.vars.items():
            vs.t["point"][:] = P[name]

    def retract(self, P: dict[str, np.ndarray], d: np.ndarray) -> dict[str, np.ndarray]:
        out = {}
        for name, vs in self.graph.vars.items():
            n, k = vs.t.n, vs.space.dim
            o = self.offset[name]
            out[name] = vs.space.plus(P[name], d[o : o + n * k].reshape(n, k)) if n else P[name]
        return out

    # ------------------------------------------------------------------ objective
    def _weights(self, robust: bool, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per factor: ``rho(E)`` and the gradient weight ``s^2``."""
        if not robust:
            return E, np.ones_like(E)
        phi = self.s.dcs_phi
        sc = np.minimum(1.0, 2.0 * phi / (phi + E))
        return sc**2 * E + phi * (1.0 - sc) ** 2, sc**2

    def cost(self, P: dict[str, np.ndarray]) -> float:
        total = 0.0
        for blk, rows in self.blocks:
            r, _ = self._linearise(blk, rows, P)
            E = np.einsum("ni,nij,nj->n", r, blk.t["L"], r)
            rho, _ = self._weights(self.s.robust and blk.ftype.robust, E)
            total += float(rho.sum())
        return total

    def _linearise(self, blk, rows, P):  # noqa: ANN001, ANN202
        ft = blk.ftype
        X = [P[space.name][r] for space, r in zip(ft.slots, rows, strict=True)]
        return ft.linearise(X, {k: blk.t["c_" + k] for k in ft.consts})

    def normal_equations(self, P: dict[str, np.ndarray]) -> tuple[sp.csc_matrix, np.ndarray, float]:
        """``H``, ``g`` and ``C`` at ``P``."""
        ne = NormalEquations(self.dim)
        total = 0.0
        for blk, rows in self.blocks:
            ft = blk.ftype
            r, J = self._linearise(blk, rows, P)
            L = blk.t["L"]
            E = np.einsum("ni,nij,nj->n", r, L, r)
            rho, w = self._weights(self.s.robust and ft.robust, E)
            total += float(rho.sum())
            offsets = [
                self.offset[space.name] + space.dim * r_
                for space, r_ in zip(ft.slots, rows, strict=True)
            ]
            ne.add(r, J, w[:, None, None] * L, offsets, [space.dim for space in ft.slots])
        return ne.H(), ne.g, total


def solve_graph(graph: FactorGraph, s: MapSettings | None = None) -> MapResult:
    """Levenberg-Marquardt from the graph's current estimates; writes the solution back."""
    t0 = time.perf_counter()
    prob = GraphProblem(graph, s)
    s = prob.s
    P = prob.points()
    H, g, cost = prob.normal_equations(P)
    cost0 = cost
    mu = s.mu_init
    iterations = accepted = 0
    stop = "max_iterations"
    while iterations < s.max_iterations and prob.dim:
        D = H.diagonal()
        A = (H + sp.diags(mu * np.maximum(D, 1e-12))).tocsc()
        iterations += 1
        try:
            lu = spla.splu(
                A,
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
            d = lu.solve(-g)
        except RuntimeError:  # singular: damp more
            d = None
        if d is not None and np.all(np.isfinite(d)):
            predicted = -(g @ d) - 0.5 * (d @ (H @ d))
            if predicted <= s.rel_tol * cost:  # no step can lower C by rel_tol: converged
                stop = "rel_tol"
                break
            Pn = prob.retract(P, d)
            new = prob.cost(Pn)
            if new < cost:
                accepted += 1
                drop = cost - new
                P, cost = Pn, new
                mu = max(mu / s.mu_factor, s.mu_min)
                if drop <= s.rel_tol * cost:
                    stop = "rel_tol"
                    break
                H, g, cost = prob.normal_equations(P)
                continue
        mu *= s.mu_factor
        if mu > s.mu_max:
            stop = "mu_max"
            break
    prob.store(P)
    return MapResult(cost0, cost, iterations, accepted, stop, time.perf_counter() - t0)


def run_map(
    cfg: MrclamConfig,
    ds: PlanarDataset | None = None,
    every: int = 10,
    progress: Callable[[int, int], None] | None = None,
    settings: MapSettings | None = None,
    lag: int | None = None,
) -> RunResult:
    """The centralised reference on MR.CLAM: the batch MAP of the same factors over the whole
    run (no window, nothing marginalised), solved from the current estimates every ``every``
    steps and after the last (so that each solve starts near its minimum; from dead
    reckoning over the whole run the DCS cost's local minima stop it higher).

    ``lag = W`` reports each ``T_WB[k]`` as the first solve at or after step ``k + W`` had
    it, as a window of ``W`` timesteps reports a pose when it leaves. ``settings`` default
    to the run's DCS kernel. The results schema of a MR.CLAM run; ``map`` lists each solve's
    counters. Measurements behind ``every``: ``docs/design/baselines.md``."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every!r}")
    if lag is not None and lag < 1:
        raise ValueError(f"lag must be >= 1 (or None), got {lag!r}")
    t0 = time.perf_counter()
    lagged: dict[int, np.ndarray] = {}  # k -> (N, 3, 3): T_WB[k] at the first solve >= k + lag
    sc = MrclamScenario(load(cfg) if ds is None else ds, cfg)
    swarm = Swarm.of(sc, cfg.settings, windowed=False)
    gbp = cfg.settings
    settings = settings or MapSettings(robust=gbp.robust, dcs_phi=gbp.dcs_phi)
    solves = []
    for t in range(1, sc.steps + 1):
        swarm.sense()
        if t % every == 0 or t == sc.steps:
            res = solve_graph(swarm.graph, settings)
            solves.append({"step": t} | asdict(res))
            if lag is not None:
                T_now = swarm.estimates().T_WB
                for k in range(max(0, t - lag - every + 1), t - lag + 1):
                    lagged.setdefault(k, T_now[:, k].copy())
        if progress is not None:
            progress(t, sc.steps)
    est = swarm.estimates()
    if lagged:
        T_WB = est.T_WB.copy()
        for k, T in lagged.items():
            T_WB[:, k] = T
        est = Estimates(T_WB, est.T_BS, est.t_BM)
    out = result(cfg, sc, est, swarm.initial(), [], time.perf_counter() - t0, {}, "inproc")
    out.config |= {"solver": "map", "map_every": every, "map_lag": lag}
    out.history = [{"step": sc.steps, "metrics": out.final}]
    out.extra["map"] = solves
    return out

"""Distributed block Gauss-Seidel (GS) and successive over-relaxation (SOR) over the robots.

The baselines of the paper's Fig. 4 (left), after Choudhary et al., "Distributed mapping with
privacy and communication constraints: lightweight algorithms and object-based models" (IJRR
2017), generalised from their linear (two-stage, chordal) pose-graph subproblems to the full
non-linear graph GBP solves.

The graph is the one :class:`agent.robot.Robot` builds and :func:`coordinator.baselines.lm.
build_problem` hands to GTSAM: the same variables, factor types (their ``linearise``), noise
models (information matrices) and, when ``robust``, the same DCS weight ``s^2`` with
``s = min(1, 2 Phi / (Phi + E))`` (applied as an iteratively re-weighted least-squares weight,
frozen at the linearisation point). The whole graph is given from the start (batch), as in
the paper's comparison.

Blocks and schedule. Robot ``i``'s block is its own variables: ``T_WB[t]``, ``T_BS``, ``t_BM``,
``T_WS[t]``, ``t_WM[t]``. One iteration is one ordered sweep over the robots ``0..N-1`` (the
paper "favours GS and SOR by counting each iteration as an ordered sweep"). Robot ``i``
linearises every factor that touches its block (its own factors and the range-bearing factors
of peers observing its markers) at the current estimates, the other robots' variables held
fixed at their latest values (already updated ones from this sweep: Gauss-Seidel), builds the
local normal equations ``H d = -g`` over its block (``scipy.sparse``), and takes a damped
Gauss-Newton step ``(H + mu diag(H)) d = -g``. The relaxed step ``X <- X (+) omega d`` is
accepted if the cost of the factors touching the block does not rise (with the others fixed,
that is the change of the global cost); otherwise ``mu`` grows tenfold and the robot tries
again (at most ``max_tries`` times, then it keeps its estimate for this sweep); on success
``mu`` shrinks tenfold. ``omega = 1`` is block GS, ``omega > 1`` block SOR: the update
``x <- (1 - omega) x + omega x_GS`` of Choudhary et al.'s DSOR, on the manifold.

The relaxation factor. Choudhary et al.'s reference implementation (github.com/CogRob/
distributed-mapper, ``DistributedMapper.h`` and ``scripts/runDistributedMapper.cpp``) sets
``gamma = 1.0`` by default, documents DSOR as "incUpdate, gamma != 1" with the update
``(1 - gamma) x + gamma x_new``, and their paper recommends the Distributed Gauss-Seidel
method, i.e. ``gamma = 1``. With ``gamma = 1`` SOR *is* GS, so that value cannot be the one
behind a separate SOR curve in the paper's Fig. 4, and the text of the IJRR paper on its
choice of ``gamma`` could not be retrieved here (only its abstract). :data:`SOR_OMEGA` is
therefore an explicit, documented choice rather than a quoted one: see its comment.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from agent import factors as F
from agent.factors.base import FactorType
from agent.gbp.spaces import SE3
from agent.robot import info
from coordinator.baselines.normal_equations import NormalEquations
from coordinator.metrics import metrics
from coordinator.sim import initial_estimates
from coordinator.world import Sensing, World

GS_OMEGA = 1.0  # block Gauss-Seidel (Choudhary et al.'s DGS, their default gamma = 1.0)
SOR_OMEGA = 1.5
"""Block SOR's over-relaxation. Choudhary et al.'s verifiable value is ``gamma = 1`` (which
makes SOR equal GS, see the module docstring); SOR needs ``1 < omega < 2`` to converge on a
positive-definite system, and 1.5 is the middle of that interval. ``experiments.fig4``
records the value it used and takes ``--omega`` to change it."""


BLOCKS = ("robot", "variable")


@dataclass(frozen=True)
class GSSettings:
    omega: float = GS_OMEGA
    calib: bool = True
    robust: bool = False
    calib_sigma: float = 1e-3
    dcs_phi: float = 10.0
    mu_init: float = 1e-4  # Marquardt damping, relative to diag(H)
    mu_factor: float = 10.0
    mu_min: float = 1e-9
    max_tries: int = 8
    relinearise: bool = True  # False: Choudhary et al.'s single linearisation
    blocks: str = "robot"  # robot | variable (variable: with relinearise=False only)

    def __post_init__(self) -> None:
        if not 0.0 < self.omega < 2.0:
            raise ValueError(f"omega must be in (0, 2), got {self.omega}")
        if self.blocks not in BLOCKS:
            raise ValueError(f"blocks must be one of {BLOCKS}, got {self.blocks!r}")
        if self.blocks == "variable" and self.relinearise:
            raise ValueError("blocks='variable' needs relinearise=False (one linearisation)")


@dataclass
class _Batch:
    """All instances of one factor type: per slot the variable rows (into the pose or the
    point table), information matrices and constants."""

    ftype: FactorType
    rows: list[list[int]] = field(default_factory=list)
    L: list[np.ndarray] = field(default_factory=list)
    consts: dict[str, list[np.ndarray]] = field(default_factory=dict)
    # filled by finalise()
    slot_rows: list[np.ndarray] = field(default_factory=list)
    L_arr: np.ndarray | None = None
    c_arr: dict[str, np.ndarray] = field(default_factory=dict)

    def add(self, rows: list[int], L: np.ndarray, **consts: np.ndarray) -> None:
        self.rows.append(rows)
        self.L.append(np.asarray(L, dtype=np.float64))
        for k, v in consts.items():
            self.consts.setdefault(k, []).append(np.asarray(v, dtype=np.float64))

    def finalise(self) -> None:
        k = len(self.ftype.slots)
        r = np.array(self.rows, dtype=np.int64).reshape(-1, k)
        self.slot_rows = [r[:, s] for s in range(k)]
        m = self.ftype.res_dim
        self.L_arr = np.stack(self.L) if self.L else np.zeros((0, m, m))
        self.c_arr = {name: np.stack(v) for name, v in self.consts.items()}


class BlockProblem:
    """The batch graph as numpy tables, with each robot's block and the factors touching it.

    Variables live in two tables: poses (SE(3), 6-dof) and points (R^3). ``owner`` says which
    robot each row belongs to; each robot's own rows get offsets in its local tangent vector
    (poses first, then points).
    """

    def __init__(
        self,
        world: World,
        sensing: list[list[Sensing]],
        calib: bool = True,
        calib_sigma: float = 1e-3,
    ) -> None:
        n, T = world.n, len(sensing)
        self.n, self.T, self.calib = n, T, calib
        T_WB0, T_BS0, t_BM0 = initial_estimates(world, sensing)
        self.T_BS0, self.t_BM0 = T_BS0, t_BM0
        poses: list[np.ndarray] = []
        points: list[np.ndarray] = []
        pose_owner: list[int] = []
        point_owner: list[int] = []

        def pose(i: int, X: np.ndarray) -> int:
            poses.append(np.asarray(X, dtype=np.float64))
            pose_owner.append(i)
            return len(poses) - 1

        def point(i: int, x: np.ndarray) -> int:
            points.append(np.asarray(x, dtype=np.float64))
            point_owner.append(i)
            return len(points) - 1

        self.batches: dict[str, _Batch] = {}

        def batch(ft: FactorType) -> _Batch:
            return self.batches.setdefault(ft.name, _Batch(ft))

        L6 = info(np.full(6, calib_sigma))
        L3 = info(np.full(3, calib_sigma))
        self.wb = np.zeros((n, T + 1), dtype=np.int64)
        self.bs = np.full(n, -1, dtype=np.int64)
        self.bm = np.full(n, -1, dtype=np.int64)
        for i, s in enumerate(world.starts):
            self.wb[i, 0] = pose(i, T_WB0[i, 0])
            batch(F.POSE_PRIOR_3D).add([self.wb[i, 0]], info(s.start_sigma), Z=s.start_pose)
            if calib:
                self.bs[i] = pose(i, T_BS0[i])
                self.bm[i] = point(i, t_BM0[i])
                batch(F.SENSOR_PRIOR_3D).add([self.bs[i]], info(s.sensor_sigma), Z=s.sensor_calib)
                batch(F.MARKER_PRIOR_3D).add([self.bm[i]], info(s.marker_sigma), z=s.marker_calib)
        wm: dict[tuple[int, int], int] = {}
        for t in range(1, T + 1):  # markers first: observers refer to them
            for i in range(n):
                s = sensing[t - 1][i]
                if s.observed_by:
                    X = T_WB0[i, t]
                    wm[(i, t)] = point(i, X[:3, :3] @ t_BM0[i] + X[:3, 3])
        for t in range(1, T + 1):
            for i in range(n):
                s = sensing[t - 1][i]
                if s.robot != i or s.step != t or s.odometry is None:
                    raise ValueError(f"sensing[{t - 1}][{i}] is not robot {i}'s step {t}")
                X = T_WB0[i, t]
                self.wb[i, t] = pose(i, X)
                batch(F.ODOMETRY_3D).add(
                    [self.wb[i, t - 1], self.wb[i, t]], info(s.odometry.sigma), Z=s.odometry.T
                )
                if s.observations:
                    ws = pose(i, X @ T_BS0[i])
                    if calib:
                        batch(F.SENSOR_CALIB_3D).add([ws, self.wb[i, t], self.bs[i]], L6)
                    else:
                        batch(F.SENSOR_CALIB_FIXED_3D).add([ws, self.wb[i, t]], L6, T_BS=T_BS0[i])
                    for o in sorted(s.observations, key=lambda o: o.target):
                        batch(F.RANGE_BEARING_3D).add([ws, wm[(o.target, t)]], info(o.sigma), z=o.z)
                if s.observed_by:
                    m = wm[(i, t)]
                    if calib:
                        batch(F.MARKER_CALIB_3D).add([m, self.wb[i, t], self.bm[i]], L3)
                    else:
                        batch(F.MARKER_CALIB_FIXED_3D).add([m, self.wb[i, t]], L3, t_BM=t_BM0[i])
        self.P = np.stack(poses)
        self.Q = np.stack(points) if points else np.zeros((0, 3))
        self.pose_owner = np.array(pose_owner, dtype=np.int64)
        self.point_owner = np.array(point_owner, dtype=np.int64)
        for b in self.batches.values():
            b.finalise()
        # local layout of each robot's block
        self.pose_off = np.full(len(self.P), -1, dtype=np.int64)
        self.point_off = np.full(len(self.Q), -1, dtype=np.int64)
        self.own_poses: list[np.ndarray] = []
        self.own_points: list[np.ndarray] = []
        self.dim = np.zeros(n, dtype=np.int64)
        for i in range(n):
            ps = np.flatnonzero(self.pose_owner == i)
            qs = np.flatnonzero(self.point_owner == i)
            self.pose_off[ps] = 6 * np.arange(len(ps))
            self.point_off[qs] = 6 * len(ps) + 3 * np.arange(len(qs))
            self.own_poses.append(ps)
            self.own_points.append(qs)
            self.dim[i] = 6 * len(ps) + 3 * len(qs)
        # factors touching each robot's block, per batch
        self.touch: list[dict[str, np.ndarray]] = [{} for _ in range(n)]
        for name, b in self.batches.items():
            owners = [
                self._owner(sp_, r) for sp_, r in zip(b.ftype.slots, b.slot_rows, strict=True)
            ]
            for i in range(n):
                hit = np.logical_or.reduce([o == i for o in owners])
                idx = np.flatnonzero(hit)
                if len(idx):
                    self.touch[i][name] = idx

    def _owner(self, space, rows: np.ndarray) -> np.ndarray:
        return self.pose_owner[rows] if space is SE3 else self.point_owner[rows]

    def _offsets(self, space, rows: np.ndarray) -> np.ndarray:
        return self.pose_off[rows] if space is SE3 else self.point_off[rows]

    def points_of(self, space, rows: np.ndarray, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
        return P[rows] if space is SE3 else Q[rows]

    def estimates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        T_WB = self.P[self.wb]
        if self.calib:
            return T_WB, self.P[self.bs], self.Q[self.bm]
        return T_WB, self.T_BS0.copy(), self.t_BM0.copy()


def _linearise(
    prob: BlockProblem, b: _Batch, idx: np.ndarray, P: np.ndarray, Q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    X = [prob.points_of(s, r[idx], P, Q) for s, r in zip(b.ftype.slots, b.slot_rows, strict=True)]
    return b.ftype.linearise(X, {k: v[idx] for k, v in b.c_arr.items()})


def normal_equations(
    prob: BlockProblem,
    items: dict[str, np.ndarray],
    P: np.ndarray,
    Q: np.ndarray,
    s: GSSettings,
    offsets: Callable[[Any, np.ndarray], np.ndarray],
    dim: int,
) -> tuple[sp.csc_matrix, np.ndarray, dict[str, np.ndarray], float]:
    """Gauss-Newton normal equations ``H d = -g`` of the factors ``items`` (factor name ->
    instance indices) at the estimates ``P, Q``: ``H = sum J^T W J``, ``g = sum J^T W r``
    with ``W = w L`` (``w`` the frozen DCS weight when robust). ``offsets(space, rows)`` places
    each slot's variable in the ``dim``-long tangent vector, ``-1`` for a variable held fixed.
    Returns ``(H, g, weights, cost)`` with ``cost = sum w r^T L r``."""
    ne = NormalEquations(dim)
    weights: dict[str, np.ndarray] = {}
    cost = 0.0
    for name, idx in items.items():
        b = prob.batches[name]
        r, J = _linearise(prob, b, idx, P, Q)
        L = b.L_arr[idx]
        E = np.einsum("ni,nij,nj->n", r, L, r)
        w = np.ones_like(E)
        if s.robust and b.ftype.robust:
            w = np.minimum(1.0, 2.0 * s.dcs_phi / (s.dcs_phi + E)) ** 2
        weights[name] = w
        cost += float(np.sum(w * E))
        offs = [offsets(sp_, b.slot_rows[k][idx]) for k, sp_ in enumerate(b.ftype.slots)]
        ne.add(r, J, w[:, None, None] * L, offs, [sp_.dim for sp_ in b.ftype.slots])
    return ne.H(), ne.g, weights, cost


class BlockSolver:
    """Sweeps of block GS / SOR on a :class:`BlockProblem` (the estimates are updated in it)."""

    def __init__(self, prob: BlockProblem, s: GSSettings) -> None:
        self.prob, self.s = prob, s
        self.mu = np.full(prob.n, s.mu_init)
        self.accepted = 0
        self.rejected = 0

    def _cost(self, i: int, P: np.ndarray, Q: np.ndarray, weights: dict[str, np.ndarray]) -> float:
        prob = self.prob
        c = 0.0
        for name, idx in prob.touch[i].items():
            b = prob.batches[name]
            r, _ = _linearise(prob, b, idx, P, Q)
            L = b.L_arr[idx]
            c += float(np.sum(weights[name] * np.einsum("ni,nij,nj->n", r, L, r)))
        return c

    def update_robot(self, i: int) -> bool:
        """One damped Gauss-Newton step on robot ``i``'s block; True if it was accepted."""
        prob, s = self.prob, self.s
        D = int(prob.dim[i])

        def local(space, rows: np.ndarray) -> np.ndarray:  # noqa: ANN001
            return np.where(prob._owner(space, rows) == i, prob._offsets(space, rows), -1)

        H, g, weights, cost0 = normal_equations(prob, prob.touch[i], prob.P, prob.Q, s, local, D)
        diag = H.diagonal().copy()
        diag[diag <= 0] = 1.0
        ps, qs = prob.own_poses[i], prob.own_points[i]
        for _ in range(s.max_tries):
            A = H + sp.diags(self.mu[i] * diag, format="csc")
            d = spla.spsolve(A, -g)
            if not np.all(np.isfinite(d)):
                self.mu[i] *= s.mu_factor
                continue
            d = s.omega * d
            P, Q = prob.P.copy(), prob.Q.copy()
            if len(ps):
                dp = d[prob.pose_off[ps][:, None] + np.arange(6)]
                P[ps] = SE3.retract(prob.P[ps], dp)
            if len(qs):
                Q[qs] = prob.Q[qs] + d[prob.point_off[qs][:, None] + np.arange(3)]
            cost1 = self._cost(i, P, Q, weights)
            if cost1 <= cost0:
                prob.P[ps] = P[ps]
                prob.Q[qs] = Q[qs]
                self.mu[i] = max(s.mu_min, self.mu[i] / s.mu_factor)
                self.accepted += 1
                return True
            self.mu[i] *= s.mu_factor
        self.rejected += 1
        return False

    def sweep(self) -> None:
        for i in range(self.prob.n):
            self.update_robot(i)


class LinearBlockSolver:
    """Choudhary et al.'s distributed Gauss-Seidel / SOR: one linearisation, linear sweeps.

    Their pose stage is a single Gauss-Newton step whose linear system is solved by block
    sweeps. Here the whole graph is linearised once at the initial guess (dead reckoning,
    factory calibration), ``H d = -g``, and sweep ``k`` updates the blocks in order (robot
    ``0``'s first),

        ``d_b <- (1 - omega) d_b + omega H_bb^-1 (-g_b - sum_{c != b} H_bc d_c)``

    with the latest ``d_c`` of every other block. The estimate after a sweep is ``X_0 (+) d``.
    The sweeps converge to the Gauss-Newton step, not to the non-linear optimum.

    ``blocks = "robot"``: one block per robot (its whole trajectory and calibration, solved
    exactly). ``blocks = "variable"``: one block per variable (a 6-dof pose or a point), the
    robots still taking their turns in order: the block Gauss-Seidel of Bertsekas and
    Tsitsiklis at the granularity of the factor graph.

    One sweep in closed form: with ``D`` the block diagonal of ``H`` and ``L``, ``U`` its
    strictly lower and upper block triangles, ``(D + omega L) d' = -omega g + ((1 - omega) D -
    omega U) d``; ``D + omega L`` is factorised once."""

    def __init__(self, prob: BlockProblem, s: GSSettings) -> None:
        self.prob, self.s = prob, s
        base = np.concatenate([[0], np.cumsum(prob.dim)])
        self.base = base

        def glob(space, rows: np.ndarray) -> np.ndarray:  # noqa: ANN001
            return base[prob._owner(space, rows)] + prob._offsets(space, rows)

        every = {name: np.arange(len(b.L_arr)) for name, b in prob.batches.items()}
        self.P0, self.Q0 = prob.P.copy(), prob.Q.copy()
        n_dof = int(base[-1])
        H, self.g, _, _ = normal_equations(prob, every, self.P0, self.Q0, s, glob, n_dof)
        self.H = H.tocsr()
        self.block_of = self._partition(s.blocks)
        self.n_blocks = int(self.block_of.max()) + 1 if len(self.block_of) else 0
        coo = self.H.tocoo()
        br, bc = self.block_of[coo.row], self.block_of[coo.col]
        w = s.omega

        def part(mask: np.ndarray, scale: float) -> sp.csc_matrix:
            return sp.csc_matrix(
                (scale * coo.data[mask], (coo.row[mask], coo.col[mask])), shape=self.H.shape
            )

        self.lu = spla.splu(part(br >= bc, 1.0) + part(br > bc, w - 1.0))  # D + omega L
        self.rhs_op = part(br == bc, 1.0 - w) + part(br < bc, -w)  # (1 - omega) D - omega U
        self.d = np.zeros(n_dof)
        self.accepted = self.rejected = 0  # no line search: every update is taken

    def _partition(self, blocks: str) -> np.ndarray:
        """Block index of every scalar unknown, increasing in sweep order (robot ``i``'s
        tangent vector is its poses, 6 entries each, then its points, 3 each)."""
        prob = self.prob
        if blocks == "robot":
            return np.repeat(np.arange(prob.n), prob.dim)
        sizes = [
            np.concatenate(
                [np.full(len(prob.own_poses[i]), 6), np.full(len(prob.own_points[i]), 3)]
            )
            for i in range(prob.n)
        ]
        sizes_all = np.concatenate(sizes).astype(np.int64)
        return np.repeat(np.arange(len(sizes_all)), sizes_all)

    def sweep(self) -> None:
        self.d = self.lu.solve(-self.s.omega * self.g + self.rhs_op @ self.d)
        self.accepted += self.n_blocks
        self._apply()

    def _apply(self) -> None:
        prob, d = self.prob, self.d
        for i in range(prob.n):
            ps, qs = prob.own_poses[i], prob.own_points[i]
            lo = self.base[i]
            if len(ps):
                dp = d[lo + prob.pose_off[ps][:, None] + np.arange(6)]
                prob.P[ps] = SE3.retract(self.P0[ps], dp)
            if len(qs):
                prob.Q[qs] = self.Q0[qs] + d[lo + prob.point_off[qs][:, None] + np.arange(3)]


def solve_block(
    world: World,
    sensing: list[list[Sensing]],
    sweeps: int,
    settings: GSSettings | None = None,
    on_sweep: Callable[[int, BlockProblem], None] | None = None,
) -> dict[str, Any]:
    """Run ``sweeps`` ordered sweeps of block GS (``omega = 1``) or SOR on the whole graph.

    ``on_sweep(k, problem)`` is called after sweep ``k`` (1-based) and once before the first
    with ``k = 0``. Returns the final estimates, per-sweep metrics against the ground truth
    (``history[k]`` after sweep ``k``, ``history[0]`` the initial guess) and counters."""
    s = settings or GSSettings()
    t0 = time.perf_counter()
    prob = BlockProblem(world, sensing, s.calib, s.calib_sigma)
    solver = BlockSolver(prob, s) if s.relinearise else LinearBlockSolver(prob, s)
    gt = world.truth()
    history = [metrics(*prob.estimates(), *gt)]
    if on_sweep is not None:
        on_sweep(0, prob)
    for k in range(1, sweeps + 1):
        solver.sweep()
        history.append(metrics(*prob.estimates(), *gt))
        if on_sweep is not None:
            on_sweep(k, prob)
    T_WB, T_BS, t_BM = prob.estimates()
    return {
        "T_WB": T_WB,
        "T_BS": T_BS,
        "t_BM": t_BM,
        "history": history,
        "accepted": solver.accepted,
        "rejected": solver.rejected,
        "omega": s.omega,
        "wall_s": time.perf_counter() - t0,
    }

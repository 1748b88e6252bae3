"""Distributed block Gauss-Seidel (GS) and successive over-relaxation (SOR) over the robots.

The baselines of the paper's Fig. 4 (left), after Choudhary et al. (IJRR 2017), on the full
non-linear graph the robots build (the same factor types, information and, when
``robust``, DCS weight, frozen at the linearisation point). One iteration is one ordered
sweep over the robots ``0..N-1``: robot ``i`` linearises every factor touching its block at
the current estimates, the others held at their latest values (Gauss-Seidel), and takes a
damped Gauss-Newton step ``(H + mu diag(H)) d = -g``, relaxed ``X <- X (+) omega d``,
accepted if the cost of the factors touching the block does not rise (else ``mu`` grows
tenfold and it tries again). ``omega = 1`` is block GS, ``omega > 1`` block SOR. The choice
of :data:`SOR_OMEGA` and what Choudhary et al.'s code does: ``docs/design/baselines.md``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from agent.gbp import keys
from agent.gbp.factor import FactorType
from agent.gbp.graph import FactorGraph
from coordinator.baselines.normal_equations import NormalEquations
from coordinator.runs.inproc import Swarm

GS_OMEGA = 1.0  # block Gauss-Seidel (Choudhary et al.'s DGS, their default gamma = 1.0)
SOR_OMEGA = 1.5
"""Block SOR's over-relaxation: the middle of the interval ``1 < omega < 2`` where SOR
converges on a positive-definite system (Choudhary et al.'s verifiable value, 1, makes SOR
equal GS). ``experiments.fig4`` records the value it used and takes ``--omega``."""


BLOCKS = ("robot", "variable")


@dataclass(frozen=True)
class GSSettings:
    omega: float = GS_OMEGA
    robust: bool = False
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
    """All instances of one factor type of the graph: per slot the variable rows, the
    information matrices and constants."""

    ftype: FactorType
    slot_rows: list[np.ndarray]
    L_arr: np.ndarray
    c_arr: dict[str, np.ndarray]


class BlockProblem:
    """The robots' whole graph, with each robot's block and the factors touching it.

    The estimates are the graph's own variable tables (``X[group]``, updated in place). Robot
    ``i``'s block is its variables (:func:`agent.gbp.keys.var_owner`); its local tangent
    vector holds them group by group, in table order.
    """

    def __init__(self, graph: FactorGraph) -> None:
        self.graph = graph
        self.groups = {name: vs.space for name, vs in graph.vars.items()}
        self.X = {name: vs.t["point"] for name, vs in graph.vars.items()}
        owner = {name: keys.var_owner(vs.t["key"]) for name, vs in graph.vars.items()}
        n = int(max((int(o.max()) for o in owner.values() if len(o)), default=-1)) + 1
        self.n, self.owner = n, owner
        self.batches: dict[str, _Batch] = {}
        for name, blk in graph.blocks.items():
            t = blk.t
            slots = enumerate(blk.ftype.slots)
            rows = [graph.edges[g.name].t["var"][t["edges"][:, k]] for k, g in slots]
            if any((r < 0).any() for r in rows):
                raise ValueError(f"factor type {name}: a slot's variable is not in the graph")
            self.batches[name] = _Batch(
                blk.ftype, rows, t["L"], {k: t["c_" + k] for k in blk.ftype.consts}
            )
        # local layout of each robot's block
        self.off = {name: np.full(len(o), -1, dtype=np.int64) for name, o in owner.items()}
        self.own: list[dict[str, np.ndarray]] = []
        self.dim = np.zeros(n, dtype=np.int64)
        for i in range(n):
            base = 0
            own = {}
            for name, o in owner.items():
                rows = np.flatnonzero(o == i)
                d = self.groups[name].dim
                self.off[name][rows] = base + d * np.arange(len(rows))
                base += d * len(rows)
                own[name] = rows
            self.own.append(own)
            self.dim[i] = base
        # factors touching each robot's block, per batch
        self.touch: list[dict[str, np.ndarray]] = [{} for _ in range(n)]
        for name, b in self.batches.items():
            owners = [owner[g.name][r] for g, r in zip(b.ftype.slots, b.slot_rows, strict=True)]
            for i in range(n):
                idx = np.flatnonzero(np.logical_or.reduce([o == i for o in owners]))
                if len(idx):
                    self.touch[i][name] = idx


def _linearise(
    prob: BlockProblem, b: _Batch, idx: np.ndarray, X: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    pts = [X[g.name][r[idx]] for g, r in zip(b.ftype.slots, b.slot_rows, strict=True)]
    return b.ftype.linearise(pts, {k: v[idx] for k, v in b.c_arr.items()})


def normal_equations(
    prob: BlockProblem,
    items: dict[str, np.ndarray],
    X: dict[str, np.ndarray],
    s: GSSettings,
    offsets: Callable[[str, np.ndarray], np.ndarray],
    dim: int,
) -> tuple[sp.csc_matrix, np.ndarray, dict[str, np.ndarray], float]:
    """Gauss-Newton normal equations ``H d = -g`` of the factors ``items`` (factor name ->
    instance indices) at the estimates ``X``: ``H = sum J^T W J``, ``g = sum J^T W r``
    with ``W = w L`` (``w`` the frozen DCS weight when robust). ``offsets(group, rows)``
    places each slot's variable in the ``dim``-long tangent vector, ``-1`` for a variable
    held fixed. Returns ``(H, g, weights, cost)`` with ``cost = sum w r^T L r``."""
    ne = NormalEquations(dim)
    weights: dict[str, np.ndarray] = {}
    cost = 0.0
    for name, idx in items.items():
        b = prob.batches[name]
        r, J = _linearise(prob, b, idx, X)
        L = b.L_arr[idx]
        E = np.einsum("ni,nij,nj->n", r, L, r)
        w = np.ones_like(E)
        if s.robust and b.ftype.robust:
            w = np.minimum(1.0, 2.0 * s.dcs_phi / (s.dcs_phi + E)) ** 2
        weights[name] = w
        cost += float(np.sum(w * E))
        offs = [offsets(g.name, b.slot_rows[k][idx]) for k, g in enumerate(b.ftype.slots)]
        ne.add(r, J, w[:, None, None] * L, offs, [g.dim for g in b.ftype.slots])
    return ne.H(), ne.g, weights, cost


class BlockSolver:
    """Sweeps of block GS / SOR on a :class:`BlockProblem` (the estimates are updated in it)."""

    def __init__(self, prob: BlockProblem, s: GSSettings) -> None:
        self.prob, self.s = prob, s
        self.mu = np.full(prob.n, s.mu_init)
        self.accepted = 0
        self.rejected = 0

    def _cost(self, i: int, X: dict[str, np.ndarray], weights: dict[str, np.ndarray]) -> float:
        prob = self.prob
        c = 0.0
        for name, idx in prob.touch[i].items():
            b = prob.batches[name]
            r, _ = _linearise(prob, b, idx, X)
            L = b.L_arr[idx]
            c += float(np.sum(weights[name] * np.einsum("ni,nij,nj->n", r, L, r)))
        return c

    def update_robot(self, i: int) -> bool:
        """One damped Gauss-Newton step on robot ``i``'s block; True if it was accepted."""
        prob, s = self.prob, self.s
        D = int(prob.dim[i])

        def local(group: str, rows: np.ndarray) -> np.ndarray:
            return np.where(prob.owner[group][rows] == i, prob.off[group][rows], -1)

        H, g, weights, cost0 = normal_equations(prob, prob.touch[i], prob.X, s, local, D)
        diag = H.diagonal().copy()
        diag[diag <= 0] = 1.0
        own = prob.own[i]
        for _ in range(s.max_tries):
            A = H + sp.diags(self.mu[i] * diag, format="csc")
            d = spla.spsolve(A, -g)
            if not np.all(np.isfinite(d)):
                self.mu[i] *= s.mu_factor
                continue
            d = s.omega * d
            X = {name: x.copy() for name, x in prob.X.items()}
            for name, rows in own.items():
                if len(rows):
                    grp = prob.groups[name]
                    step = d[prob.off[name][rows][:, None] + np.arange(grp.dim)]
                    X[name][rows] = grp.plus(prob.X[name][rows], step)
            if self._cost(i, X, weights) <= cost0:
                for name, rows in own.items():
                    prob.X[name][rows] = X[name][rows]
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

    The whole graph is linearised once at the initial guess, ``H d = -g``, and sweep ``k``
    updates the blocks in order (robot ``0``'s first),
    ``d_b <- (1 - omega) d_b + omega H_bb^-1 (-g_b - sum_{c != b} H_bc d_c)``; the estimate
    after a sweep is ``X_0 (+) d`` (the sweeps converge to the Gauss-Newton step). In closed
    form, with ``D``, ``L``, ``U`` the block diagonal and strict triangles of ``H``:
    ``(D + omega L) d' = -omega g + ((1 - omega) D - omega U) d``, ``D + omega L`` factorised
    once. ``blocks = "robot"``: one block per robot; ``"variable"``: one per variable."""

    def __init__(self, prob: BlockProblem, s: GSSettings) -> None:
        self.prob, self.s = prob, s
        base = np.concatenate([[0], np.cumsum(prob.dim)])
        self.base = base

        def glob(group: str, rows: np.ndarray) -> np.ndarray:
            return base[prob.owner[group][rows]] + prob.off[group][rows]

        every = {name: np.arange(len(b.L_arr)) for name, b in prob.batches.items()}
        self.X0 = {name: x.copy() for name, x in prob.X.items()}
        n_dof = int(base[-1])
        H, self.g, _, _ = normal_equations(prob, every, self.X0, s, glob, n_dof)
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
        """Block index of every scalar unknown, increasing in sweep order."""
        prob = self.prob
        if blocks == "robot":
            return np.repeat(np.arange(prob.n), prob.dim)
        sizes = [
            np.concatenate(
                [np.full(len(rows), prob.groups[name].dim) for name, rows in own.items()]
            )
            for own in prob.own
        ]
        sizes_all = np.concatenate(sizes).astype(np.int64)
        return np.repeat(np.arange(len(sizes_all)), sizes_all)

    def sweep(self) -> None:
        self.d = self.lu.solve(-self.s.omega * self.g + self.rhs_op @ self.d)
        self.accepted += self.n_blocks
        self._apply()

    def _apply(self) -> None:
        prob, d = self.prob, self.d
        for i, own in enumerate(prob.own):
            lo = self.base[i]
            for name, rows in own.items():
                if len(rows):
                    grp = prob.groups[name]
                    step = d[lo + prob.off[name][rows][:, None] + np.arange(grp.dim)]
                    prob.X[name][rows] = grp.plus(self.X0[name][rows], step)


def solve_block(
    swarm: Swarm,
    sweeps: int,
    settings: GSSettings | None = None,
    on_sweep: Callable[[int, BlockProblem], None] | None = None,
) -> dict[str, Any]:
    """Run ``sweeps`` ordered sweeps of block GS (``omega = 1``) or SOR on the swarm's whole
    graph (built without iterating; its estimates are updated).

    ``on_sweep(k, problem)`` is called after sweep ``k`` (1-based) and once before the first
    with ``k = 0``. Returns per-sweep metrics against the ground truth (``history[k]`` after
    sweep ``k``, ``history[0]`` the initial guess) and counters."""
    s = settings or GSSettings()
    t0 = time.perf_counter()
    prob = BlockProblem(swarm.graph)
    solver = BlockSolver(prob, s) if s.relinearise else LinearBlockSolver(prob, s)
    history = [swarm.metrics()]
    if on_sweep is not None:
        on_sweep(0, prob)
    for k in range(1, sweeps + 1):
        solver.sweep()
        history.append(swarm.metrics())
        if on_sweep is not None:
            on_sweep(k, prob)
    return {
        "history": history,
        "accepted": solver.accepted,
        "rejected": solver.rejected,
        "omega": s.omega,
        "wall_s": time.perf_counter() - t0,
    }

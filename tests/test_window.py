"""Sliding-window GBP: :func:`agent.window.messages.marginalise` on linear-Gaussian graphs
(exact on a tree), on a manifold (staying beliefs unchanged), and bounded graph size."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from agent.gbp import keys as K
from agent.gbp.graph import FactorGraph
from agent.gbp.settings import GBPSettings
from agent.lie import R2, SE2, LieGroup
from agent.window.messages import WINDOW_PRIOR, marginalise, window_prior_key
from tests.test_gbp import EXACT, PRIOR, REL, _spd


class GrowingChain:
    """A chain x_0 - x_1 - ... with a leaf y_t hanging off every x_t (a tree), grown one
    timestep at a time; also solved densely over every variable added so far."""

    def __init__(self, sp: LieGroup, seed: int, leaves: bool = True) -> None:
        self.sp, self.d = sp, sp.dim
        self.rng = np.random.default_rng(seed)
        self.leaves = leaves
        self.names: list[int] = []  # variable keys in dense order
        self.factors: list[tuple[list[int], np.ndarray, np.ndarray]] = []  # (keys, z, L)
        self.x_true: dict[int, np.ndarray] = {}

    @staticmethod
    def x(t: int) -> int:
        return K.var_key(K.V_T_WB, 0, t)

    @staticmethod
    def y(t: int) -> int:
        return K.var_key(K.V_T_WM, 0, t)

    def _rel(self, g, a, b, aux, sigma) -> None:
        z = self.x_true[b] - self.x_true[a] + self.rng.normal(size=self.d) * sigma
        L = _spd(self.rng, self.d, 1.0 / sigma**2)
        g.add_factor(REL[self.sp.name], K.factor_key(K.F_ODOMETRY, 0, aux, 0), [a, b], L, z=z)
        self.factors.append(([a, b], z, L))

    def _prior(self, g, a, aux, sigma) -> None:
        z = self.x_true[a] + self.rng.normal(size=self.d) * sigma
        L = _spd(self.rng, self.d, 1.0 / sigma**2)
        g.add_factor(PRIOR[self.sp.name], K.factor_key(K.F_PRIOR_MARKER, 0, aux, 0), [a], L, Z=z)
        self.factors.append(([a], z, L))

    def add_step(self, g: FactorGraph, t: int) -> None:
        xt = self.x(t)
        self.x_true[xt] = self.rng.normal(size=self.d) * 3.0
        g.add_variable(self.sp, xt, np.zeros(self.d))
        self.names.append(xt)
        if t == 0:
            self._prior(g, xt, 0, 0.5)
        else:
            self._rel(g, self.x(t - 1), xt, 2 * t, 0.3)
        if t % 4 == 2:
            self._prior(g, xt, t, 1.0)
        if self.leaves:
            yt = self.y(t)
            self.x_true[yt] = self.x_true[xt] + self.rng.normal(size=self.d)
            g.add_variable(self.sp, yt, np.zeros(self.d))
            self.names.append(yt)
            self._rel(g, xt, yt, 2 * t + 1, 0.5)
            self._prior(g, yt, 1000 + t, 2.0)

    def dense(self) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
        """Exact means and marginal precisions of every variable so far."""
        d, n = self.d, len(self.names)
        pos = {k: i for i, k in enumerate(self.names)}
        A = np.zeros((n * d, n * d))
        b = np.zeros(n * d)
        for ks, z, L in self.factors:
            if len(ks) == 1:
                i = pos[ks[0]] * d
                A[i : i + d, i : i + d] += L
                b[i : i + d] += L @ z
            else:
                i, j = pos[ks[0]] * d, pos[ks[1]] * d
                A[i : i + d, i : i + d] += L
                A[j : j + d, j : j + d] += L
                A[i : i + d, j : j + d] -= L
                A[j : j + d, i : i + d] -= L
                b[i : i + d] -= L @ z
                b[j : j + d] += L @ z
        mu = np.linalg.solve(A, b).reshape(n, d)
        cov = np.linalg.inv(A)
        prec = {
            k: np.linalg.inv(cov[p * d : (p + 1) * d, p * d : (p + 1) * d]) for k, p in pos.items()
        }
        return {k: mu[p] for k, p in pos.items()}, prec


def converge(
    g: FactorGraph, sp: LieGroup, keys: list[int], step: int, max_iters: int = 200
) -> None:
    prev = None
    for k in range(max_iters):
        g.iterate(step, k)
        x = np.stack([g.point(sp, v) for v in keys])
        if prev is not None and np.abs(x - prev).max() < 1e-13:
            return
        prev = x
    raise AssertionError("did not converge")


def belief_lam(g: FactorGraph, sp: LieGroup, key: int) -> np.ndarray:
    vs = g.vars[sp.name]
    return vs.t["b_lam"][vs.index[key]]


@pytest.mark.parametrize("window", [3, 6])
def test_window_on_a_tree_is_exact(window: int) -> None:
    """Grow a chain with leaves for 16 steps, converge after each, marginalise the step
    that leaves the window: the window's means and marginal precisions equal the dense
    solution of the *full* problem (every variable ever added), and the tables stay bounded.

    Measured: mean error <= 9e-9 and precision error <= 3e-8 relative. Not 1e-14 as on the
    full tree: a frozen message keeps the pull of the Schur complement's 1e-9 relative
    jitter toward the estimate at the time it was frozen, while later data move it."""
    sp = R2
    prob = GrowingChain(sp, seed=1)
    g = FactorGraph(EXACT)
    sizes, errs, perr = [], [], []
    for t in range(16):
        prob.add_step(g, t)
        if t >= window:
            old = t - window
            st = marginalise(g, [prob.x(old), prob.y(old)])
            assert st.vars_removed == 2
        in_window = [
            v for s in range(max(0, t - window + 1), t + 1) for v in (prob.x(s), prob.y(s))
        ]
        converge(g, sp, in_window, t)
        mu, prec = prob.dense()
        for v in in_window:
            errs.append(np.abs(g.point(sp, v) - mu[v]).max())
            assert errs[-1] < 1e-7, (t, v)
            got, want = belief_lam(g, sp, v), prec[v]
            perr.append(np.abs(got - want).max() / np.abs(want).max())
            assert perr[-1] < 1e-6, (t, v)
        assert set(g.vars[sp.name].index) == set(in_window)
        sizes.append(g.size())
    print(f"max mean error {max(errs):.2g}, precision {max(perr):.2g}")
    # bounded: once the window is full the tables repeat with the data's period (4 steps)
    assert all(sizes[t] == sizes[t - 4] for t in range(window + 5, 16))
    assert sizes[-1]["vars"] == 2 * window
    # one constant prior (on the oldest x), never more
    assert g.blocks[WINDOW_PRIOR["R2"].name].t.n == 1


def test_marginalising_a_converged_graph_keeps_the_rest_exact() -> None:
    """Build 12 steps at once, converge, marginalise the oldest 5 steps in one call,
    iterate on: the remaining means and marginals still equal the full graph's."""
    sp = R2
    prob = GrowingChain(sp, seed=4)
    g = FactorGraph(EXACT)
    for t in range(12):
        prob.add_step(g, t)
    every = list(g.vars["R2"].index)
    converge(g, sp, every, 0)
    mu, prec = prob.dense()
    gone = [v for s in range(5) for v in (prob.x(s), prob.y(s))]
    marginalise(g, gone)
    rest = [v for v in every if v not in gone]
    for k in range(30):
        g.iterate(1, k)
    for v in rest:
        assert np.abs(g.point(sp, v) - mu[v]).max() < 1e-9
        want = prec[v]
        assert np.abs(belief_lam(g, sp, v) - want).max() < 1e-6 * np.abs(want).max()
    assert len(g.vars["R2"].index) == len(rest)


def test_marginalise_does_not_move_staying_beliefs_on_a_manifold() -> None:
    """SE(2) chain with a shared 'extrinsic' tied to every step (loopy), mid-convergence
    with dropout: right after marginalising the oldest step, a variable phase gives the
    staying variables the same beliefs and steps as without marginalising (the constant
    priors are the very messages they already summed, moved to their current points).
    Repeated marginalisation merges into one prior per variable.

    Measured: max difference 1e-16 in the new points."""
    from agent.factors import for_group

    F = for_group(SE2)
    s = GBPSettings(seed=3, dropout_internal=0.3, dropout_external=0.3)
    rng = np.random.default_rng(0)
    g = FactorGraph(s)
    kb = K.var_key(K.V_T_BS, 0)
    g.add_variable(SE2, kb, SE2.exp(0.1 * rng.normal(size=3)))
    L3 = np.diag([100.0, 100.0, 400.0])
    g.add_factor(F.pose_prior, K.factor_key(K.F_PRIOR_SENSOR, 0), [kb], L3, Z=SE2.identity())
    T = SE2.identity()
    for t in range(10):
        kx, kw = K.var_key(K.V_T_WB, 0, t), K.var_key(K.V_T_WS, 0, t)
        g.add_variable(SE2, kx, T)
        g.add_variable(SE2, kw, T @ SE2.exp(0.05 * rng.normal(size=3)))
        if t == 0:
            g.add_factor(F.pose_prior, K.factor_key(K.F_PRIOR_POSE, 0), [kx], L3, Z=T)
        else:
            Z = SE2.exp(np.array([0.5, 0.1, 0.2]))
            g.add_factor(
                F.odometry,
                K.factor_key(K.F_ODOMETRY, 0, t),
                [K.var_key(K.V_T_WB, 0, t - 1), kx],
                L3,
                Z=Z @ SE2.exp(0.02 * rng.normal(size=3)),
            )
        g.add_factor(
            F.sensor_calib, K.factor_key(K.F_SENSOR_CALIB, 0, t), [kw, kx, kb], 1e4 * np.eye(3)
        )
        g.add_factor(F.pose_prior, K.factor_key(K.F_PRIOR_POSE, 0, t, 1), [kw], L3, Z=T)
        T = T @ SE2.exp(np.array([0.5, 0.1, 0.2]))
    for k in range(8):
        g.iterate(0, k)
    worst = 0.0
    for step in range(1, 4):
        old = step - 1
        full = copy.deepcopy(g, {id(b.ftype): b.ftype for b in g.blocks.values()})
        st = marginalise(g, [K.var_key(K.V_T_WB, 0, old), K.var_key(K.V_T_WS, 0, old)])
        assert st.vars_removed == 2
        # one new prior on T_WB[old + 1]; the extrinsic's prior is new once, then merged
        assert (st.priors_new, st.priors_merged) == ((2, 0) if step == 1 else (1, 1))
        full._variable_phase("SE2", step, 0)
        g._variable_phase("SE2", step, 0)
        for v in g.vars["SE2"].index:
            worst = max(worst, float(np.abs(g.point(SE2, v) - full.point(SE2, v)).max()))
            np.testing.assert_allclose(g.point(SE2, v), full.point(SE2, v), atol=1e-12)
            np.testing.assert_allclose(belief_lam(g, SE2, v), belief_lam(full, SE2, v), rtol=1e-10)
        for k in range(1, 5):
            g.iterate(step, k)
    print(f"max point difference {worst:.2g}")
    wp = g.blocks[WINDOW_PRIOR["SE2"].name].t
    assert wp.n == 2  # on T_BS and on the oldest T_WB
    assert sorted(wp["key"].tolist()) == sorted(
        [window_prior_key(kb), window_prior_key(K.var_key(K.V_T_WB, 0, 3))]
    )


def test_marginalise_nothing_and_unknown_keys() -> None:
    g = FactorGraph(EXACT)
    prob = GrowingChain(R2, seed=0, leaves=False)
    for t in range(3):
        prob.add_step(g, t)
    before = g.size()
    assert marginalise(g, []).vars_removed == 0
    assert marginalise(g, [K.var_key(K.V_T_WB, 7, 0)]).vars_removed == 0
    assert g.size() == before


class LoopyChain(GrowingChain):
    """:class:`GrowingChain` with one long-lived variable ``c`` (an extrinsic's stand-in)
    tied to every ``x_t``: the loops a robot's calibration makes through its trajectory."""

    def __init__(self, sp: LieGroup, seed: int) -> None:
        super().__init__(sp, seed)
        self.x_true[self.c] = self.rng.normal(size=self.d)
        self.c_added = False

    c = K.var_key(K.V_T_BS, 0)

    def add_step(self, g: FactorGraph, t: int) -> None:
        if not self.c_added:
            g.add_variable(self.sp, self.c, np.zeros(self.d))
            self.names.append(self.c)
            self._prior(g, self.c, 5000, 1.5)
            self.c_added = True
        super().add_step(g, t)
        self._rel(g, self.x(t), self.c, 6000 + t, 0.4)


def window_errors(prior: str, window: int = 4, steps: int = 14) -> tuple[float, float]:
    """Grow a :class:`LoopyChain`, converge after each step, slide; the largest error of
    the window's means and of ``c``'s mean against the dense solution of everything ever
    added, with ``prior`` = ``messages`` (constant messages) or ``joint`` (local
    marginal)."""
    from agent.factors.marginal_prior import marginal_prior_key
    from agent.window.joint import add_marginal_prior, local_marginal

    sp = R2
    prob = LoopyChain(sp, seed=2)
    g = FactorGraph(EXACT)
    worst, worst_c = 0.0, 0.0
    for t in range(steps):
        prob.add_step(g, t)
        if t >= window:
            old = t - window
            leaving = [prob.x(old), prob.y(old)]
            if prior == "joint":
                m = local_marginal(g, 0, leaving)
                marginalise(g, leaving, keep_messages=False)
                add_marginal_prior(g, marginal_prior_key(0, old + 1), m)
            else:
                marginalise(g, leaving)
        in_window = [prob.c] + [
            v for s in range(max(0, t - window + 1), t + 1) for v in (prob.x(s), prob.y(s))
        ]
        converge(g, sp, in_window, t, max_iters=2000)
        mu, _ = prob.dense()
        worst = max(worst, max(np.abs(g.point(sp, v) - mu[v]).max() for v in in_window))
        worst_c = max(worst_c, float(np.abs(g.point(sp, prob.c) - mu[prob.c]).max()))
    return worst, worst_c


def test_joint_window_prior_keeps_a_loopy_graph_exact() -> None:
    """On a linear-Gaussian graph with loops through a long-lived variable, eliminating
    each leaving timestep into one dense prior on its blanket (the next ``x`` and ``c``)
    is exact marginalisation, so the window's converged means (``c`` included) equal the
    dense solution of the full problem; the per-variable constant messages drop the
    correlation between ``x`` and ``c`` and do not.

    Measured (window 4, 14 steps): joint 7.3e-13 (c 6.1e-13); messages 0.23 (c 0.23).
    Windows 2, 3 and 6: joint at most 1.1e-12, messages 0.19-0.39."""
    err, err_c = window_errors("joint")
    assert err < 1e-8 and err_c < 1e-8, (err, err_c)
    err_m, err_mc = window_errors("messages")
    assert err_m > 1e-2 and err_mc > 1e-2, (err_m, err_mc)

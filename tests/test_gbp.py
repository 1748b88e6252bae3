"""Tests for the GBP engine (agent.gbp): transport of Gaussians between tangent spaces,
exactness on linear-Gaussian graphs, the adaptive regulariser (eq. 11), dropout, and the
equivalence of one shared graph with per-robot graphs joined by remote messages.
"""

from __future__ import annotations

import numpy as np
import pytest

from agent.factors import for_group
from agent.gbp import keys as K
from agent.gbp.factor import FactorType
from agent.gbp.gaussian import transport
from agent.gbp.graph import F2V, V2F, FactorGraph
from agent.gbp.settings import GBPSettings
from agent.lie import R2, R3, SE2, SE3, LieGroup
from agent.robot import Robot
from coordinator.world.channel import Channel, ChannelConfig
from coordinator.world.simulated import World, WorldConfig

EXACT = GBPSettings(dropout_internal=0, dropout_external=0, lambda_init=0, robust=False)


def _spd(rng: np.random.Generator, d: int, scale: float) -> np.ndarray:
    A = rng.normal(size=(d, d))
    return scale * (A @ A.T / d + 0.5 * np.eye(d))


# ====================================================================== transport
def _rand_spd_msg(rng, d):
    lam = _spd(rng, d, 1.0)
    return rng.normal(size=d), lam


@pytest.mark.parametrize("sp", [SE3, SE2], ids=lambda s: s.name)
def test_transport_round_trip_is_second_order(sp: LieGroup) -> None:
    """p -> X -> p recovers (eta, Lambda) up to O(|a|^2), a = X (-) p: the one-way change
    is first order (|eta' - eta| ~ |a|), the round trip's error second order because
    Jr(a)^-1 Jl(a)^-1 = I + O(|a|^2) and Jr(a)^-1 a = a.

    Measured: error / |a|^2 = 0.082, 0.091 (SE3) and 0.051, 0.013 (SE2) at |a| = 1e-2,
    1e-3; the error falls 90x (SE3) and 400x (SE2) per decade."""
    rng = np.random.default_rng(0)
    p = sp.exp(rng.normal(size=(1, sp.dim)))
    eta, lam = _rand_spd_msg(rng, sp.dim)
    errs = []
    for s in (1e-2, 1e-3):
        u = rng.normal(size=(1, sp.dim))
        a = s * u / np.linalg.norm(u)
        X = sp.plus(p, a)
        e1, l1 = transport(sp, p, eta[None], lam[None], X)
        e2, l2 = transport(sp, X, e1, l1, p)
        err = max(np.abs(e2[0] - eta).max(), np.abs(l2[0] - lam).max())
        errs.append(err)
        assert err < 0.5 * s**2, (s, err)  # measured err / s^2 <= 0.09
        # first-order change is present: the one-way transport is not the identity
        assert np.abs(e1[0] - eta).max() > 0.1 * s
    assert errs[1] < errs[0] / 30.0  # second order: ~100x per decade


@pytest.mark.parametrize("sp", [SE3, SE2], ids=lambda s: s.name)
def test_transport_preserves_the_mean_to_second_order(sp: LieGroup) -> None:
    """The transported mean reaches the same group element:
    ``X (+) Lambda'^-1 eta' ~= p (+) Lambda^-1 eta`` for offsets a (X = p (+) a) and means
    mu of size s. The transport is exact to second order (Jr(a)^-1 carries the BCH cross
    term), so the error is O(s^3).

    Measured (20 draws each): max error / s^3 = 0.094 at s = 1e-2 and 0.19 at s = 1e-3
    (SE3), 0.18 and 0.16 (SE2): 9e-8 -> 2e-10, falling ~500x per decade."""
    rng = np.random.default_rng(1)
    worst = {}
    for s in (1e-2, 1e-3):
        errs = []
        for _ in range(20):
            p = sp.exp(rng.normal(size=(1, sp.dim)))
            lam = _spd(rng, sp.dim, 1.0)
            mu = s * rng.normal(size=sp.dim) / np.sqrt(sp.dim)
            eta = lam @ mu
            a = s * rng.normal(size=(1, sp.dim)) / np.sqrt(sp.dim)
            X = sp.plus(p, a)
            e1, l1 = transport(sp, p, eta[None], lam[None], X)
            mu_x = np.linalg.solve(l1[0], e1[0])
            target = sp.plus(p, mu[None])
            reached = sp.plus(X, mu_x[None])
            errs.append(np.abs(sp.minus(reached, target)).max())
        worst[s] = max(errs)
        assert worst[s] < 1.0 * s**3, (s, worst[s])  # measured <= 0.19 s^3
    assert worst[1e-3] < worst[1e-2] / 100.0  # measured ~500x


def test_transport_uses_inverse_right_jacobian_exactly() -> None:
    """Lambda' = B^T Lambda B, eta' = B^T (eta - Lambda a) with B = Jr(a)^-1 (formula check
    at a large offset, where first- and second-order checks say nothing)."""
    rng = np.random.default_rng(2)
    p = SE3.random(rng, (3,))
    a = rng.normal(size=(3, 6)) * 0.7
    X = SE3.plus(p, a)
    eta = rng.normal(size=(3, 6))
    lam = np.stack([_spd(rng, 6, 2.0) for _ in range(3)])
    e1, l1 = transport(SE3, p, eta, lam, X)
    B = SE3.jr_inv(SE3.minus(X, p))
    Bt = np.swapaxes(B, -1, -2)
    np.testing.assert_allclose(l1, Bt @ lam @ B, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        e1, np.einsum("nij,nj->ni", Bt, eta - np.einsum("nij,nj->ni", lam, a)), atol=1e-12
    )


@pytest.mark.parametrize("sp", [R2, R3], ids=lambda s: s.name)
def test_transport_is_exact_in_euclidean_spaces(sp: LieGroup) -> None:
    rng = np.random.default_rng(3)
    n, d = 5, sp.dim
    p = rng.normal(size=(n, d))
    X = rng.normal(size=(n, d)) * 3.0
    eta = rng.normal(size=(n, d))
    lam = np.stack([_spd(rng, d, 1.0) for _ in range(n)])
    e1, l1 = transport(sp, p, eta, lam, X)
    np.testing.assert_array_equal(l1, lam)
    np.testing.assert_allclose(e1, eta - np.einsum("nij,nj->ni", lam, X - p), atol=1e-13)
    # the mean is the same point: X + Lam^-1 eta' == p + Lam^-1 eta (measured 2e-16)
    m0 = p + np.linalg.solve(lam, eta[..., None])[..., 0]
    m1 = X + np.linalg.solve(l1, e1[..., None])[..., 0]
    np.testing.assert_allclose(m1, m0, atol=1e-12)


# ====================================================================== linear graphs
class LinearRelative(FactorType):
    """Test-only linear factor ``r = x2 - x1 - z``, ``J = [-I, I]``."""

    def __init__(self, space: LieGroup) -> None:
        name = f"test_linear_relative_{space.name}"
        super().__init__(name, K.F_ODOMETRY, (space, space), space.dim, {"z": (space.dim,)})

    def linearise(self, X, c):
        n, d = X[0].shape
        eye = np.broadcast_to(np.eye(d), (n, d, d))
        return X[1] - X[0] - c["z"], np.concatenate([-eye, eye], -1)


REL = {"R2": LinearRelative(R2), "R3": LinearRelative(R3)}
PRIOR = {"R2": for_group(SE2).marker_prior, "R3": for_group(SE3).marker_prior}  # r = x - Z


class LinearProblem:
    """A linear-Gaussian problem, as a FactorGraph and as a dense least-squares problem."""

    def __init__(self, sp: LieGroup, n: int, seed: int) -> None:
        self.sp, self.n = sp, n
        self.rng = np.random.default_rng(seed)
        self.truth = self.rng.normal(size=(n, sp.dim)) * 3.0
        self.priors: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.rels: list[tuple[int, int, np.ndarray, np.ndarray]] = []

    def prior(self, i: int, sigma: float) -> None:
        z = self.truth[i] + self.rng.normal(size=self.sp.dim) * sigma
        self.priors.append((i, z, _spd(self.rng, self.sp.dim, 1.0 / sigma**2)))

    def rel(self, i: int, j: int, sigma: float) -> None:
        z = self.truth[j] - self.truth[i] + self.rng.normal(size=self.sp.dim) * sigma
        self.rels.append((i, j, z, _spd(self.rng, self.sp.dim, 1.0 / sigma**2)))

    @staticmethod
    def vkey(i: int) -> int:
        return K.var_key(K.V_T_WM, 0, i)

    def graph(self, settings: GBPSettings, x0: np.ndarray | None = None) -> FactorGraph:
        g = FactorGraph(settings)
        x0 = np.zeros((self.n, self.sp.dim)) if x0 is None else x0
        for i in range(self.n):
            g.add_variable(self.sp, self.vkey(i), x0[i])
        for a, (i, z, L) in enumerate(self.priors):
            g.add_factor(
                PRIOR[self.sp.name], K.factor_key(K.F_PRIOR_MARKER, 0, i, a), [self.vkey(i)], L, Z=z
            )
        for a, (i, j, z, L) in enumerate(self.rels):
            g.add_factor(
                REL[self.sp.name],
                K.factor_key(K.F_ODOMETRY, 0, a),
                [self.vkey(i), self.vkey(j)],
                L,
                z=z,
            )
        return g

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact means and the information matrix of the normal equations."""
        d = self.sp.dim
        A = np.zeros((self.n * d, self.n * d))
        b = np.zeros(self.n * d)

        def blk(i):
            return slice(i * d, (i + 1) * d)

        for i, z, L in self.priors:
            A[blk(i), blk(i)] += L
            b[blk(i)] += L @ z
        for i, j, z, L in self.rels:
            A[blk(i), blk(i)] += L
            A[blk(j), blk(j)] += L
            A[blk(i), blk(j)] -= L
            A[blk(j), blk(i)] -= L
            b[blk(i)] -= L @ z
            b[blk(j)] += L @ z
        return np.linalg.solve(A, b).reshape(self.n, d), A

    def points(self, g: FactorGraph) -> np.ndarray:
        return np.stack([g.point(self.sp, self.vkey(i)) for i in range(self.n)])


def run_to_convergence(prob: LinearProblem, g: FactorGraph, iters: int) -> tuple[np.ndarray, float]:
    """Iterate; returns the points and the last iteration's largest change."""
    x = prob.points(g)
    change = np.inf
    for k in range(iters):
        g.iterate(0, k)
        xn = prob.points(g)
        change = float(np.abs(xn - x).max())
        x = xn
    return x, change


def converged(prob: LinearProblem, iters: int, tol: float) -> tuple[FactorGraph, np.ndarray]:
    """Run exact GBP on ``prob`` for ``iters`` iterations: it must have converged (last
    change < 1e-12) on the dense solution within ``tol``. Returns the graph and the dense
    information matrix."""
    exact, A = prob.dense()
    g = prob.graph(EXACT)
    x, change = run_to_convergence(prob, g, iters)
    assert change < 1e-12
    assert np.abs(x - exact).max() < tol
    return g, A


def tree_problem(sp: LieGroup, seed: int = 0, n: int = 14) -> LinearProblem:
    prob = LinearProblem(sp, n, seed)
    for i in range(1, n):
        prob.rel(int(prob.rng.integers(0, i)), i, 0.3)
    for i in (0, 5, 9):
        prob.prior(i, 1.0)
    return prob


def loopy_problem(sp: LieGroup, seed: int = 0, side: int = 4) -> LinearProblem:
    """A side x side grid (right and down neighbours) with diagonal chords; priors on all
    nodes, stronger on the corners."""
    prob = LinearProblem(sp, side * side, seed)

    def v(r, c):
        return r * side + c

    for r in range(side):
        for c in range(side):
            if c + 1 < side:
                prob.rel(v(r, c), v(r, c + 1), 0.5)
            if r + 1 < side:
                prob.rel(v(r, c), v(r + 1, c), 0.5)
            if r + 1 < side and c + 1 < side and (r + c) % 2 == 0:
                prob.rel(v(r, c), v(r + 1, c + 1), 0.7)
            prob.prior(v(r, c), 0.3 if (r in (0, side - 1) and c in (0, side - 1)) else 2.0)
    return prob


def _two_priors() -> tuple[FactorGraph, int]:
    """Two priors on one R^2 variable: L1 = I at (1, 0), L2 = 3I at (0, 1)."""
    g = FactorGraph(EXACT)
    v = LinearProblem.vkey(0)
    g.add_variable(R2, v, np.zeros(2))
    for aux, (L, z) in enumerate(((np.eye(2), [1.0, 0.0]), (3 * np.eye(2), [0.0, 1.0]))):
        g.add_factor(PRIOR["R2"], K.factor_key(K.F_PRIOR_MARKER, 0, 0, aux), [v], L, Z=np.array(z))
    return g, v


def test_unary_factor_message_is_its_potential_only() -> None:
    """Two priors on one variable (L1 = I at (1, 0), L2 = 3I at (0, 1)): the belief is
    their product, mean (0.25, 0.75), information 4I, at every iteration."""
    g, v = _two_priors()
    g.iterate(0, 0)  # first iteration: incoming variable-to-factor messages are still zero
    np.testing.assert_allclose(g.point(R2, v), [0.25, 0.75], atol=1e-12)
    np.testing.assert_allclose(g.vars["R2"].t["b_lam"][0], 4 * np.eye(2), atol=1e-9)


def test_unary_factor_message_does_not_double_count() -> None:
    """Same graph, later iterations: with the bug the belief's information grows by 4I per
    iteration (8I, 12I, ...) and the mean drifts, since each prior's message echoes back the
    other's."""
    g, v = _two_priors()
    for k in range(5):
        g.iterate(0, k)
        np.testing.assert_allclose(g.vars["R2"].t["b_lam"][0], 4 * np.eye(2), atol=1e-9)
        np.testing.assert_allclose(g.point(R2, v), [0.25, 0.75], atol=1e-12)
        # the message of a unary factor is its potential: L (regulariser 0)
        f2v = g.edges["R2"].t["f2v_in_lam"]
        np.testing.assert_allclose(np.sort(f2v[:, 0, 0]), [1.0, 3.0], atol=1e-12)


@pytest.mark.parametrize("sp", [R2, R3], ids=lambda s: s.name)
def test_tree_means_and_marginals_are_exact(sp: LieGroup) -> None:
    """Tree of 14 variables, 13 relative factors, 3 priors, random full information
    matrices: GBP means equal the dense solve and belief precisions equal the exact
    marginal precisions (inverse diagonal blocks of the covariance).

    Measured: converged after 11 iterations, mean error
    5e-14, precision error 5e-8 relative to the largest entry (the 1e-9 relative jitter
    of every Schur complement, accumulated along the tree). Without the fix: mean error
    0.07-0.11, precisions off by 130-170 %."""
    prob = tree_problem(sp)
    g, A = converged(prob, 40, 1e-9)
    cov = np.linalg.inv(A)
    d = sp.dim
    vs = g.vars[sp.name]
    for i in range(prob.n):
        want = np.linalg.inv(cov[i * d : (i + 1) * d, i * d : (i + 1) * d])
        got = vs.t["b_lam"][vs.index[prob.vkey(i)]]
        assert np.abs(got - want).max() < 1e-6 * np.abs(want).max(), i


@pytest.mark.parametrize("sp", [R2, R3], ids=lambda s: s.name)
def test_loopy_means_are_exact_at_convergence(sp: LieGroup) -> None:
    """4 x 4 grid with chords (16 variables, 24 + 5 relative factors, 16 priors): at
    convergence loopy GBP means are exact for Gaussians (Weiss & Freeman 2001).

    Measured with the unary fix (seeds 0-2): converged (change < 1e-13) after 114-146
    iterations, mean error 7e-15. Without the fix: mean error 0.11-0.33."""
    converged(loopy_problem(sp), 200, 1e-6)


def test_regulariser_does_not_change_the_fixed_point() -> None:
    """lambda_init = 10 (capped at 10) on the loopy graph, from a start 5 m off: lambda
    decays by /9 whenever the energy does not rise, and the means converge to the exact
    answer. Measured with the unary fix: converged after 209 iterations, error 4e-15 after
    300, largest final lambda 1e-164 (without the fix: error 0.33)."""
    prob = loopy_problem(R2, seed=1)
    exact, _ = prob.dense()
    x0 = exact + 5.0
    g = prob.graph(EXACT.model_copy(update={"lambda_init": 10.0}), x0)
    x, change = run_to_convergence(prob, g, 300)
    assert change < 1e-12
    assert np.abs(x - exact).max() < 1e-6
    lam = np.concatenate([b.t["lam"] for b in g.blocks.values()])
    assert lam.max() < 1e-6


def test_tree_is_exact_when_measurements_are_consistent() -> None:
    """Noise-free measurements: every factor agrees, so even the double counting of
    GBP must land on the truth.
    Measured after 100 iterations: 3.5e-9 (as is), 1.2e-15 (with the unary fix, converged
    after ~20 iterations)."""
    prob = tree_problem(R2, 3)
    prob.priors = [(i, prob.truth[i], L) for i, _, L in prob.priors]
    prob.rels = [(i, j, prob.truth[j] - prob.truth[i], L) for i, j, _, L in prob.rels]
    g = prob.graph(EXACT)
    x, change = run_to_convergence(prob, g, 100)
    assert change < 1e-8
    assert np.abs(x - prob.truth).max() < 1e-7


# ====================================================================== regulariser
def _single_prior(settings: GBPSettings):
    g = FactorGraph(settings)
    v = LinearProblem.vkey(0)
    g.add_variable(R2, v, np.zeros(2))
    g.add_factor(
        PRIOR["R2"], K.factor_key(K.F_PRIOR_MARKER, 0, 0), [v], np.eye(2), Z=np.array([1.0, 1.0])
    )
    return g, v, g.blocks[PRIOR["R2"].name].t


def _set_next_energy(g, v, t, target: float) -> None:
    """Move the prior's measurement so that the next linearisation (at the variable's
    current point, L = I) has energy exactly ``target``."""
    x = g.point(R2, v)
    t["c_Z"][0] = x - np.array([0.6, 0.8]) * np.sqrt(target)


@pytest.mark.parametrize("lambda_max", [10.0, None], ids=["capped", "paper"])
def test_regulariser_rule(lambda_max: float | None) -> None:
    """Eq. 11: lambda *= 11 when the energy rises by more than 1e-4, else lambda /= 9;
    capped at lambda_max when set, unbounded when lambda_max is None. The factor's
    message carries Lambda = J^T L J + lambda I."""
    s = EXACT.model_copy(update={"lambda_init": 10.0, "lambda_max": lambda_max})
    g, v, t = _single_prior(s)
    cap = np.inf if lambda_max is None else lambda_max
    edges = g.edges["R2"].t

    g.iterate(0, 0)  # no previous energy: lambda stays at its initial value
    assert t["lam"][0] == 10.0
    assert t["E"][0] == pytest.approx(2.0, abs=1e-15)
    np.testing.assert_allclose(edges["f2v_in_lam"][0], 11.0 * np.eye(2), atol=1e-15)

    expect = 10.0
    schedule = [
        (None, False),  # the variable moved towards z: energy falls
        (2e-4, True),  # rises by 2e-4 > 1e-4
        (5e-5, False),  # rises by 5e-5 < 1e-4: counts as no rise
        (1.0, True),
        (3.0, True),
        (10.0, True),
        (-0.1, False),
    ]
    for k, (delta, rises) in enumerate(schedule, start=1):
        E_prev = float(t["E"][0])
        if delta is not None:
            _set_next_energy(g, v, t, E_prev + delta)
        g.iterate(0, k)
        if delta is not None:
            assert t["E"][0] == pytest.approx(E_prev + delta, abs=1e-12)
        else:
            assert t["E"][0] < E_prev
        expect = min(expect * 11.0, cap) if rises else min(expect / 9.0, cap)
        assert t["lam"][0] == pytest.approx(expect, rel=1e-14), (k, delta)
        np.testing.assert_allclose(edges["f2v_in_lam"][0], (1.0 + expect) * np.eye(2), rtol=1e-14)
    if lambda_max is None:  # four rises, three falls: 10 * 11^4 / 9^3 = 200.8, above the cap
        assert t["lam"][0] == pytest.approx(10.0 * 11.0**4 / 9.0**3, rel=1e-14)
    else:  # every rise is clipped to the cap: 10 / 9 at the end
        assert t["lam"][0] == pytest.approx(10.0 / 9.0, rel=1e-14)


# ====================================================================== dropout
def test_dropped_messages_reuse_the_last_delivered() -> None:
    """After one full iteration, internal dropout 1.0: no message is delivered again, the
    stored factor-to-variable messages stay bit for bit, beliefs are their (non-zero) sum
    and the points settle on the product of the held messages."""
    prob = loopy_problem(R2, seed=2, side=3)
    g = prob.graph(EXACT)
    g.iterate(0, 0)
    g.iterate(0, 1)
    es = g.edges["R2"].t
    cols = [d + f for d in ("f2v_in", "v2f_in") for f in ("_pt", "_eta", "_lam", "_ok")]
    held = {c: es[c].copy() for c in cols}
    g.s = EXACT.model_copy(update={"dropout_internal": 1.0})
    out_before = es["f2v_out_eta"].copy()
    for k in range(2, 8):
        g.iterate(0, k)
        for c, v in held.items():
            np.testing.assert_array_equal(es[c], v, err_msg=c)
    assert np.abs(es["f2v_out_eta"] - out_before).max() > 1e-3  # new messages were dropped
    vs = g.vars["R2"]
    var = es["var"]
    for i in range(prob.n):
        j = vs.index[prob.vkey(i)]
        mine = var == j
        lam_sum = es["f2v_in_lam"][mine].sum(0)
        np.testing.assert_allclose(vs.t["b_lam"][j], lam_sum, rtol=1e-12)
        assert np.linalg.eigvalsh(vs.t["b_lam"][j]).min() > 0.1
        # product of the held messages (Euclidean: each is N over x - pt)
        eta_abs = es["f2v_in_eta"][mine] + np.einsum(
            "nij,nj->ni", es["f2v_in_lam"][mine], es["f2v_in_pt"][mine]
        )
        mean = np.linalg.solve(lam_sum, eta_abs.sum(0))
        np.testing.assert_allclose(vs.t["point"][j], mean, atol=1e-9)


def test_dropped_messages_are_transported_on_a_manifold() -> None:
    """The same on SE(3) robots (world N=3): with every internal message dropped, the
    variables converge on the product of the held messages, each transported from its own
    point to the current one; a zero or untransported message would not settle.
    Measured: the largest step per iteration is 3.2e-2, then 2.9e-11, then ~5e-15."""
    world = World(WorldConfig(robots=3, steps=2, seed=2))
    s = GBPSettings(dropout_internal=0, dropout_external=0, robust=False)
    g = FactorGraph(s)
    robots = [Robot(i, world.priors[i], s, g) for i in range(3)]
    for t in (1, 2):
        step = world.advance()
        for r in robots:
            r.sense(step[r.id])
        for k in range(3):
            g.iterate(t, k)
            g.deliver_local(t, k, lambda a, b, *_: np.ones(len(a), bool))
    g.s = s.model_copy(update={"dropout_internal": 1.0, "dropout_external": 1.0})
    pts = {n: vs.t["point"].copy() for n, vs in g.vars.items()}
    held = g.edges["SE3"].t["f2v_in_eta"].copy()
    steps = []
    for k in range(3, 12):
        g.iterate(2, k)
        steps.append(max(float(np.abs(g.vars[n].t["point"] - pts[n]).max()) for n in pts))
        pts = {n: vs.t["point"].copy() for n, vs in g.vars.items()}
    np.testing.assert_array_equal(g.edges["SE3"].t["f2v_in_eta"], held)
    assert steps[0] > 1e-4  # the first step moves onto the held messages' mean
    assert steps[-1] < 1e-12, steps
    for vs in g.vars.values():
        assert np.linalg.eigvalsh(vs.t["b_lam"]).min() > 0.0


def _count_drops(g: FactorGraph, prob: LinearProblem, p: float, iters: int, step: int):
    """Run with perturbed priors (so every message changes) and classify each edge
    direction as delivered or kept; compare with the keyed decision of agent.gbp.keys."""
    es = g.edges[prob.sp.name].t
    pb = g.blocks[PRIOR[prob.sp.name].name].t
    n_drop = n_all = 0
    for it in range(iters):
        pb["c_Z"][:] += prob.rng.normal(size=pb["c_Z"].shape) * 0.1
        before = {c: es[c].copy() for c in ("f2v_in_eta", "v2f_in_eta")}
        g.iterate(step, it)
        for direction, pre in ((F2V, "f2v"), (V2F, "v2f")):
            new_out = es[pre + "_out_eta"]
            old_in = before[pre + "_in_eta"]
            now_in = es[pre + "_in_eta"]
            valid = np.any(new_out != old_in, axis=-1)  # otherwise kept == delivered
            kept = np.all(now_in == old_in, axis=-1)
            delivered = np.all(now_in == new_out, axis=-1)
            assert np.all(kept | delivered)
            want = K.uniform(g.s.seed, es["key"], direction, step, it) < p
            np.testing.assert_array_equal(kept[valid], want[valid])
            n_drop += int(kept[valid].sum())
            n_all += int(valid.sum())
    return n_drop, n_all


def test_dropout_fraction_and_keyed_decisions() -> None:
    """p = 0.3 internal dropout: each message is dropped iff uniform(seed, edge key,
    direction, step, iteration) < p, and the dropped fraction is p within 4 binomial
    sigmas. Measured: 0.3001 of 7,184 counted decisions (sigma 0.0054); the keyed
    prediction matched every one."""
    p = 0.3
    prob = loopy_problem(R2, seed=4, side=4)
    g = prob.graph(EXACT.model_copy(update={"dropout_internal": p, "seed": 11}))
    g.iterate(0, 0)
    n_drop, n_all = _count_drops(g, prob, p, 50, step=1)
    assert n_all > 5000
    frac = n_drop / n_all
    sigma = np.sqrt(p * (1 - p) / n_all)
    assert abs(frac - p) < 4 * sigma, (frac, n_all)


def _noisy_run(seed: int, iters: int = 8) -> np.ndarray:
    prob = loopy_problem(R2, seed=5)
    g = prob.graph(
        EXACT.model_copy(update={"dropout_internal": 0.3, "seed": seed, "lambda_init": 10.0})
    )
    x, _ = run_to_convergence(prob, g, iters)
    return x


def test_dropout_is_deterministic_per_seed() -> None:
    a, b, c = _noisy_run(7), _noisy_run(7), _noisy_run(8)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3  # measured 0.90 after 8 iterations


# ====================================================================== remote edges
def _lossy_channel() -> Channel:
    return Channel(ChannelConfig(loss=0.25, seed=3))


def _hand_deliver(graphs: dict[int, FactorGraph], t: int, k: int, link_ok) -> int:
    """Move each graph's remote messages to the graph that owns the other side, subject
    to the channel, exactly as FactorGraph.deliver_local does inside one graph."""
    batch = []
    for gid, g in graphs.items():
        for name, direction, idx in g.remote_out(t, k):
            et = g.edges[name].t
            pre = "f2v_out" if direction == F2V else "v2f_out"
            for j in idx:
                ekey = int(et["key"][j])
                fo = int(K.factor_owner(ekey))
                vo = int(K.var_owner(int(et["var_key"][j])))
                assert gid == (fo if direction == F2V else vo)
                snd, rcv = (fo, vo) if direction == F2V else (vo, fo)
                batch.append(
                    (
                        snd,
                        rcv,
                        name,
                        direction,
                        ekey,
                        et[pre + "_pt"][j].copy(),
                        et[pre + "_eta"][j].copy(),
                        et[pre + "_lam"][j].copy(),
                    )
                )
    n = 0
    for snd, rcv, name, direction, ekey, pt, eta, lam in batch:
        if not link_ok(np.array([snd]), np.array([rcv]), t, k)[0]:
            continue
        assert graphs[rcv].receive(name, direction, ekey, pt, eta, lam)
        n += 1
    return n


RB = for_group(SE3).observes("range-bearing").name


def test_shared_graph_equals_per_robot_graphs_with_remote_messages() -> None:
    """N = 4 robots, 3 steps, 10 iterations per step, paper settings (30 % internal and
    external dropout, DCS, capped regulariser) and a lossy channel (25 %): one shared
    FactorGraph with deliver_local vs one FactorGraph per robot with remote_out/receive
    by hand. Every variable of every robot must agree. Measured: max abs diff 0.0 over all
    43 variables (bit for bit); 276 messages delivered on both sides; 17 observations, all
    17 range-bearing factors active."""
    n, steps, iters = 4, 3, 10
    world = World(WorldConfig(robots=n, steps=steps, seed=4))
    s = GBPSettings(seed=5)
    shared = FactorGraph(s)
    robots_sh = [Robot(i, world.priors[i], s, shared) for i in range(n)]
    robots_sep = [Robot(i, world.priors[i], s) for i in range(n)]
    graphs = {r.id: r.graph for r in robots_sep}
    ch_sh, ch_sep = _lossy_channel(), _lossy_channel()
    n_sh = n_sep = n_obs = 0
    active = 0
    for t in range(1, steps + 1):
        sensing = world.advance()
        n_obs += sum(len(x.observations) for x in sensing)
        for r_sh, r_sep in zip(robots_sh, robots_sep, strict=True):
            r_sh.sense(sensing[r_sh.id])
            r_sep.sense(sensing[r_sep.id])
        pos = world.T_WB[-1][:, :3, 3]
        ch_sh.update(pos)
        ch_sep.update(pos)
        for k in range(iters):
            shared.iterate(t, k)
            n_sh += shared.deliver_local(t, k, ch_sh.delivered)
            for g in graphs.values():
                g.iterate(t, k)
            rb = [g.blocks[RB] for g in graphs.values() if RB in g.blocks]
            active = max(active, sum(int(np.isfinite(b.t["E"]).sum()) for b in rb))
            n_sep += _hand_deliver(graphs, t, k, ch_sep.delivered)
    assert n_obs >= 10  # measured 17 observations in 3 steps
    assert n_sh > 100 and active > 0  # remote messages flowed and range-bearing factors ran
    assert n_sep == n_sh
    worst = 0.0
    n_vars = 0
    for g in graphs.values():
        for vs in g.vars.values():
            for key, i in vs.index.items():
                sp = vs.space
                worst = max(worst, float(np.abs(vs.t["point"][i] - shared.point(sp, key)).max()))
                n_vars += 1
    assert n_vars == sum(len(vs.index) for vs in shared.vars.values())
    assert worst < 1e-9, worst
    for r_sh, r_sep in zip(robots_sh, robots_sep, strict=True):
        assert np.abs(r_sh.T_WB() - r_sep.T_WB()).max() < 1e-9
        assert np.abs(r_sh.T_BS() - r_sep.T_BS()).max() < 1e-9
        assert np.abs(r_sh.t_BM() - r_sep.t_BM()).max() < 1e-9

"""The numba kernels (agent.kernels, dispatched by agent.gbp.gaussian and agent.lie) against
the numpy reference (``gaussian.*_numpy``, agent.lie's numpy code, agent.gbp.keys).

Tolerances: on well-conditioned inputs the kernels agree with numpy to rounding
(measured <= ~1e-15 relative, normwise); ``TOL = 1e-12``. On rank-deficient blocks
(condition ~1e9 and more after the jitter) no two LU implementations agree better than
~eps * cond: the kernel-vs-numpy difference is the same as numpy's against itself on a
symmetrically permuted copy of the same system. Measured maxima (kernel vs numpy | numpy vs
permuted numpy): Schur complements of rank-deficient joints 4e-11 | 5e-11 (bound
``RANK_TOL = 1e-8``); factor messages with rank-1 parts over six decades of scale 1.9e-7
over 45,500 random draws of seed and rank for the seven slot layouts (kernel vs numpy;
``RANK_TOL_HARSH = 1e-6``; a sample of 30 per layout had shown 3e-8); raw solves of
singular information 4e-6 | 3e-6 (bounded by ``8 eps cond`` plus a backward-error check).
Rank-deficient inputs are consistent (eta in the range of Lambda, as every message of the
engine): otherwise the result is set by the jitter alone and is arbitrary for any
implementation.

Determinism: element i's result must be bitwise the same computed alone, in a batch of
1000, or at another position in a shuffled batch.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from agent.gbp import gaussian as g
from agent.gbp import keys
from agent.kernels import lie as KL
from agent.kernels import rng as KR
from agent.lie import R2, R3, SE2, SE3, se2, se3, so3

TOL = 1e-12
RANK_TOL = 1e-8
RANK_TOL_HARSH = 1e-6
EPS = np.finfo(np.float64).eps
FAST = settings(max_examples=30, deadline=None)

# rotation angles at and around every branch switch of agent.lie, and near pi
SO3_ANGLES = [
    0.0,
    1e-12,
    1e-8,
    so3._SMALL * (1 - 1e-6),
    so3._SMALL * (1 + 1e-6),
    1e-3 * (1 - 1e-6),
    1e-3 * (1 + 1e-6),
    se3._SMALL * (1 - 1e-6),
    se3._SMALL * (1 + 1e-6),
    0.3,
    1.0,
    2.5,
    math.acos(-0.99) - 1e-7,
    math.acos(-0.99) + 1e-7,
    math.pi - 1e-3,
    math.pi - 1e-6,
]
SE2_ANGLES = [0.0, 1e-12, 1e-6, se2._SMALL * (1 + 1e-6), 1e-2 * (1 + 1e-6), 1.0, -2.0]
SE2_ANGLES += [math.pi - 1e-6, -math.pi + 1e-6]


def rel(a: np.ndarray, b: np.ndarray, *inputs: np.ndarray) -> float:
    """max |a - b| per leading element relative to the largest magnitude of the reference b
    and of the given inputs (normwise: a result that cancels to below its inputs is
    measured against them); worst case over the batch."""
    n = len(b)
    if n == 0:
        return 0.0
    a = np.asarray(a).reshape(n, -1)
    b = np.asarray(b).reshape(n, -1)
    scale = np.abs(b).max(axis=1)
    for x in inputs:
        scale = np.maximum(scale, np.abs(np.asarray(x).reshape(n, -1)).max(axis=1))
    return float((np.abs(a - b).max(axis=1) / np.maximum(scale, 1e-300)).max())


def spd(
    rng: np.random.Generator, n: int, D: int, cond: float = 1e3, decades: float = 3.0
) -> np.ndarray:
    """Random SPD matrices with eigenvalues log-uniform in [1, cond], times a random scale
    in [10^-decades, 10^decades]."""
    Q, _ = np.linalg.qr(rng.normal(size=(n, D, D)))
    ev = np.exp(rng.uniform(0.0, math.log(cond), size=(n, D)))
    scale = 10.0 ** rng.uniform(-decades, decades, size=(n, 1, 1))
    return scale * (Q * ev[:, None, :]) @ np.swapaxes(Q, -1, -2)


def psd_lowrank(rng: np.random.Generator, n: int, D: int, r: int) -> tuple[np.ndarray, ...]:
    """Rank-r PSD information (a linearised factor) with eta in its range."""
    G = rng.normal(size=(n, D, r)) * 10.0 ** rng.uniform(-3, 3, size=(n, 1, 1))
    return G @ np.swapaxes(G, -1, -2), (G @ rng.normal(size=(n, r, 1)))[..., 0]


def axis_angle(rng: np.random.Generator, n: int, angles: list[float]) -> np.ndarray:
    ax = rng.normal(size=(n, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    return ax * np.asarray(angles)[rng.integers(0, len(angles), n), None]


def se3_pairs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Points P and X = P Exp(a) with Log(P^-1 X) at every branch of so3/se3."""
    P = SE3.random(rng, (n,), t_scale=3.0)
    a = np.concatenate([rng.normal(size=(n, 3)) * 2.0, axis_angle(rng, n, SO3_ANGLES)], 1)
    return P, P @ SE3.exp(a)


def se2_pairs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    P = SE2.exp(rng.normal(size=(n, 3)) * 2.0)
    th = np.asarray(SE2_ANGLES)[rng.integers(0, len(SE2_ANGLES), n)]
    a = np.concatenate([rng.normal(size=(n, 2)) * 2.0, th[:, None]], 1)
    return P, P @ SE2.exp(a)


def pairs(space, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    if space is SE3:
        return se3_pairs(rng, n)
    if space is SE2:
        return se2_pairs(rng, n)
    return rng.normal(size=(n, space.dim)), rng.normal(size=(n, space.dim))


def message(rng: np.random.Generator, n: int, D: int) -> tuple[np.ndarray, np.ndarray]:
    return rng.normal(size=(n, D)) * 10.0, spd(rng, n, D, 1e6)


# ------------------------------------------------------------------------------ constants
def test_constants_match_reference() -> None:
    assert g.JITTER == 1e-9 and g.JITTER_ABS == 1e-12
    assert KL.SO3_SMALL == so3._SMALL
    assert KL.SE3_SMALL == se3._SMALL
    assert KL.SE2_SMALL == se2._SMALL
    assert KL.SE2_MID == se2._MID
    # SO3_ANGLES above straddles both (Jr^-1's series, Log's symmetric branch)
    assert KL.SO3_JRINV_SMALL == so3._JRINV_SMALL and KL.SO3_LOG_NEAR_PI == so3._LOG_NEAR_PI
    assert g.USE_KERNELS


# ------------------------------------------------------------------------------ marginal
@FAST
@given(
    seed=st.integers(0, 2**32 - 1),
    D=st.integers(2, 18),
    data=st.data(),
)
def test_marginal_spd(seed: int, D: int, data) -> None:
    rng = np.random.default_rng(seed)
    nk = data.draw(st.integers(1, D - 1))
    k0 = data.draw(st.integers(0, D - nk))
    keep, out = slice(k0, k0 + nk), np.r_[0:k0, k0 + nk : D]
    lam, eta = spd(rng, 40, D), rng.normal(size=(40, D))
    e1, l1 = g.marginal(lam, eta, keep, out)
    e0, l0 = g.marginal_numpy(lam, eta, keep, out)
    assert l1.shape == l0.shape and e1.shape == e0.shape
    assert rel(l1, l0, lam) < TOL and rel(e1, e0, eta) < TOL
    assert np.array_equal(l1, np.swapaxes(l1, -1, -2))  # symmetrised exactly


@FAST
@given(seed=st.integers(0, 2**32 - 1), D=st.integers(3, 18), data=st.data())
def test_marginal_rank_deficient(seed: int, D: int, data) -> None:
    """PSD joints of rank < D (and all-zero blocks): the jitter makes the eliminated block
    solvable; agreement is limited by its conditioning (see the module docstring)."""
    rng = np.random.default_rng(seed)
    r = data.draw(st.integers(1, D - 1))
    nk = data.draw(st.integers(1, D - 1))
    k0 = data.draw(st.integers(0, D - nk))
    keep, out = slice(k0, k0 + nk), np.r_[0:k0, k0 + nk : D]
    lam, eta = psd_lowrank(rng, 40, D, r)
    lam[:5, out[:, None], out] = 0.0  # no information on the eliminated variables
    lam[:5, keep, out] = 0.0
    lam[:5, out, keep] = 0.0
    eta[:5, out] = 0.0
    e1, l1 = g.marginal(lam, eta, keep, out)
    e0, l0 = g.marginal_numpy(lam, eta, keep, out)
    s = np.abs(lam).max(axis=(1, 2))[:, None]
    assert (np.abs(l1 - l0).reshape(40, -1) / s).max() < RANK_TOL
    assert rel(e1, e0, eta) < RANK_TOL
    assert np.array_equal(l1[:5], lam[:5, keep, keep])  # Lkk - 0 exactly


def test_marginal_general_indices() -> None:
    """``out`` need not be the complement of ``keep``; leading axes are kept."""
    rng = np.random.default_rng(1)
    lam, eta = spd(rng, 12, 9).reshape(3, 4, 9, 9), rng.normal(size=(3, 4, 9))
    for keep, out in ((slice(3, 6), np.array([0, 2, 7])), (slice(0, 2), [8, 4, 5])):
        e1, l1 = g.marginal(lam, eta, keep, np.asarray(out))
        e0, l0 = g.marginal_numpy(lam, eta, keep, np.asarray(out))
        nk = keep.stop - keep.start
        assert l1.shape == l0.shape == (3, 4, nk, nk) and e1.shape == e0.shape == (3, 4, nk)
        assert rel(l1.reshape(12, -1), l0.reshape(12, -1), lam.reshape(12, -1)) < TOL
        assert rel(e1.reshape(12, -1), e0.reshape(12, -1), eta.reshape(12, -1)) < TOL
    e1, l1 = g.marginal(np.zeros((0, 6, 6)), np.zeros((0, 6)), slice(0, 3), np.r_[3:6])
    assert e1.shape == (0, 3) and l1.shape == (0, 3, 3)
    lam2, eta2 = lam.reshape(12, 9, 9), eta.reshape(12, 9)
    e1, l1 = g.marginal(lam2, eta2, slice(-3, None), np.array([-9, 1, -5]))  # negative: wrap
    e0, l0 = g.marginal_numpy(lam2, eta2, slice(-3, None), np.array([-9, 1, -5]))
    assert rel(l1, l0, lam2) < TOL and rel(e1, e0, eta2) < TOL
    with pytest.raises(IndexError):
        g.marginal(lam2, eta2, slice(0, 3), np.array([3, 9]))  # out of range: no UB


# ------------------------------------------------------------------------------ solve
@FAST
@given(seed=st.integers(0, 2**32 - 1), D=st.integers(1, 18))
def test_solve_spd(seed: int, D: int) -> None:
    rng = np.random.default_rng(seed)
    lam, eta = spd(rng, 50, D), rng.normal(size=(50, D))
    assert rel(g.solve(lam, eta), g.solve_numpy(lam, eta)) < TOL


@FAST
@given(seed=st.integers(0, 2**32 - 1), D=st.integers(2, 18), data=st.data())
def test_solve_rank_deficient(seed: int, D: int, data) -> None:
    rng = np.random.default_rng(seed)
    lam, eta = psd_lowrank(rng, 50, D, data.draw(st.integers(1, D - 1)))
    x1, x0 = g.solve(lam, eta), g.solve_numpy(lam, eta)
    R = g.regularised(lam)
    cond = np.linalg.cond(R)
    fwd = np.abs(x1 - x0).max(axis=1) / np.abs(x0).max(axis=1)
    assert (fwd <= 8.0 * EPS * cond).all()
    back = np.abs(np.einsum("nij,nj->ni", R, x1) - eta).max(axis=1)
    assert (back <= 1e-13 * np.abs(R).max(axis=(1, 2)) * np.abs(x1).max(axis=1)).all()


def test_singular_raises_like_numpy() -> None:
    d = -1.000000001e-12  # d + (JITTER |d| + JITTER_ABS) == 0 exactly
    lam = np.array([[[1.0, 0.0], [0.0, d]]])
    with pytest.raises(np.linalg.LinAlgError):
        g.solve_numpy(lam, np.ones((1, 2)))
    with pytest.raises(np.linalg.LinAlgError):
        g.solve(lam, np.ones((1, 2)))
    big = np.zeros((1, 3, 3))
    big[0, 0, 0], big[0, 1, 1], big[0, 2, 2] = 1.0, d, 2.0
    with pytest.raises(np.linalg.LinAlgError):
        g.marginal(big, np.ones((1, 3)), slice(0, 1), np.r_[1:3])


# ------------------------------------------------------------------------------ transport
@pytest.mark.parametrize("space", [SE3, SE2, R3, R2], ids=lambda s: s.name)
@FAST
@given(seed=st.integers(0, 2**32 - 1))
def test_transport(space, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 64
    P, X = pairs(space, rng, n)
    eta, lam = message(rng, n, space.dim)
    e1, l1 = g.transport(space, P, eta, lam, X)
    e0, l0 = g.transport_numpy(space, P, eta, lam, X)
    assert rel(e1, e0, eta) < TOL and rel(l1, l0, lam) < TOL
    if space.euclidean:
        assert l1 is lam  # information unchanged, as the reference


def test_transport_broadcast_and_leading_axes() -> None:
    rng = np.random.default_rng(3)
    P, X = se3_pairs(rng, 6)
    eta, lam = message(rng, 6, 6)
    P1 = P[0]  # one point for all messages
    e1, l1 = g.transport(
        SE3, P1, eta.reshape(2, 3, 6), lam.reshape(2, 3, 6, 6), X.reshape(2, 3, 4, 4)
    )
    e0, l0 = g.transport_numpy(
        SE3, P1, eta.reshape(2, 3, 6), lam.reshape(2, 3, 6, 6), X.reshape(2, 3, 4, 4)
    )
    assert e1.shape == (2, 3, 6) and l1.shape == (2, 3, 6, 6)
    assert rel(e1.reshape(6, -1), e0.reshape(6, -1)) < TOL
    assert rel(l1.reshape(6, -1), l0.reshape(6, -1)) < TOL


@pytest.mark.parametrize("space", [SE3, SE2, R3], ids=lambda s: s.name)
@FAST
@given(seed=st.integers(0, 2**32 - 1))
def test_transport_by_step(space, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, ng = 60, 7
    eta, lam = message(rng, n, space.dim)
    d = rng.normal(size=(ng, space.dim)) * 0.3
    B = np.ascontiguousarray(space.jr_inv(d))
    seg = rng.integers(0, ng, n)
    e0, l0 = g.transport_by_step_numpy(space, eta, lam, B[seg], d[seg])
    for kw in ({}, {"seg": seg}):
        Bs, ds = (B, d) if kw else (B[seg], d[seg])
        e1, l1 = g.transport_by_step(space, eta, lam, Bs, ds, **kw)
        assert rel(e1, e0, eta) < TOL and rel(l1, l0, lam) < TOL


# ------------------------------------------------------------------------------ factors
SLOTS = [(3,), (6,), (6, 3), (6, 6), (3, 2), (6, 6, 6), (3, 6, 3)]


def factor_inputs(
    rng: np.random.Generator, n: int, dims: tuple[int, ...], m: int, well: bool = True
):
    """A batch of k-slot factors. ``well``: unit scales, ``lam >= 1`` and full-rank
    incoming messages (the joint's blocks have condition <~1e3); otherwise scales over
    six decades, ``lam`` down to 0 and rank-1 incoming messages (rank-deficient joints,
    every eta in the range of its Lambda)."""
    offs = np.cumsum((0,) + dims)
    D = int(offs[-1])
    J = rng.normal(size=(n, m, D))
    L = spd(rng, n, m, 1e2 if well else 1e4, 0.0 if well else 3.0)
    Lr = rng.normal(size=(n, m))
    w = rng.uniform(0.1, 1.0, n)
    lam = rng.uniform(1.0, 10.0, n) if well else rng.uniform(0.0, 1.0, n) * (rng.random(n) < 0.5)
    if well:
        in_lam = [spd(rng, n, d, 1e2, 0.0) for d in dims]
        in_eta = [rng.normal(size=(n, d)) for d in dims]
    else:  # consistent: eta in the range of Lambda, as every message of the engine
        in_lam, in_eta = map(list, zip(*[psd_lowrank(rng, n, d, 1) for d in dims], strict=True))
    return J, L, Lr, w, lam, in_lam, in_eta, offs


@pytest.mark.parametrize("dims", SLOTS, ids=str)
@FAST
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(2, 6))
def test_factor_joint_and_messages(dims, seed: int, m: int) -> None:
    rng = np.random.default_rng(seed)
    args = factor_inputs(rng, 30, dims, m)
    lj1, ej1 = g.factor_joint(*args)
    lj0, ej0 = g.factor_joint_numpy(*args)
    assert rel(lj1, lj0) < TOL and rel(ej1, ej0) < TOL  # no cancellation: sums of products
    in_lam, in_eta, offs = args[5], args[6], args[7]
    m1 = g.factor_messages(lj0, ej0, in_lam, in_eta, offs)
    m0 = g.factor_messages_numpy(lj0, ej0, in_lam, in_eta, offs)
    assert len(m1) == len(m0) == len(dims)
    for (e1, l1), (e0, l0) in zip(m1, m0, strict=True):
        assert rel(e1, e0, ej0) < TOL and rel(l1, l0, lj0) < TOL


@pytest.mark.parametrize("dims", SLOTS, ids=str)
@FAST
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 6))
@example(seed=153011, m=1)  # 1.24e-7 on (6, 6): found by hypothesis above the old 1e-7 bound
def test_factor_messages_rank_deficient(dims, seed: int, m: int) -> None:
    """Rank-deficient joints: conditioning-limited agreement, as test_marginal_rank_deficient."""
    rng = np.random.default_rng(seed)
    args = factor_inputs(rng, 30, dims, m, well=False)
    lj0, ej0 = g.factor_joint_numpy(*args)
    lj1, ej1 = g.factor_joint(*args)
    assert rel(lj1, lj0) < TOL and rel(ej1, ej0) < TOL
    in_lam, in_eta, offs = args[5], args[6], args[7]
    m1 = g.factor_messages(lj0, ej0, in_lam, in_eta, offs)
    m0 = g.factor_messages_numpy(lj0, ej0, in_lam, in_eta, offs)
    for (e1, l1), (e0, l0) in zip(m1, m0, strict=True):
        assert rel(e1, e0, ej0) < RANK_TOL_HARSH and rel(l1, l0, lj0) < RANK_TOL_HARSH


def test_unary_factor_sends_its_potential() -> None:
    """One slot: ``(eta_j - in_eta, lam_j - in_lam)``, as graph._factor_phase."""
    rng = np.random.default_rng(4)
    J, L, Lr, w, lam, in_lam, in_eta, offs = factor_inputs(rng, 20, (6,), 6)
    lj, ej = g.factor_joint(J, L, Lr, w, lam, in_lam, in_eta, offs)
    ((e1, l1),) = g.factor_messages(lj, ej, in_lam, in_eta, offs)
    assert np.array_equal(e1, ej - in_eta[0]) and np.array_equal(l1, lj - in_lam[0])


def test_factor_messages_match_engine_loop() -> None:
    """The fused kernel equals what graph._factor_phase computes slot by slot today."""
    rng = np.random.default_rng(5)
    J, L, Lr, w, lam, in_lam, in_eta, offs = factor_inputs(rng, 40, (6, 6, 6), 6)
    Jt = np.swapaxes(J, -1, -2)
    D = int(offs[-1])
    lam_j = w[:, None, None] * (Jt @ L @ J) + lam[:, None, None] * np.eye(D)
    eta_j = -w[:, None] * np.einsum("nij,nj->ni", Jt, Lr)
    sl = [slice(offs[k], offs[k + 1]) for k in range(3)]
    for k in range(3):
        lam_j[:, sl[k], sl[k]] += in_lam[k]
        eta_j[:, sl[k]] += in_eta[k]
    fused = g.factor_messages(lam_j, eta_j, in_lam, in_eta, offs)
    for k in range(3):
        lk, ek = lam_j.copy(), eta_j.copy()
        lk[:, sl[k], sl[k]] -= in_lam[k]
        ek[:, sl[k]] -= in_eta[k]
        e0, l0 = g.marginal_numpy(lk, ek, sl[k], np.r_[0 : offs[k], offs[k + 1] : D])
        assert rel(fused[k][0], e0, eta_j) < TOL and rel(fused[k][1], l0, lam_j) < TOL


# ------------------------------------------------------------------------------ Lie helpers
@pytest.mark.parametrize("group", [SE3, SE2], ids=lambda s: s.name)
@FAST
@given(seed=st.integers(0, 2**32 - 1))
def test_lie_kernels(group, seed: int) -> None:
    """The compiled plus, minus and Jr^-1 (what the groups dispatch (n, ...) stacks to, as
    compared here) against the groups' numpy code: ``Log(X^-1 Y)``, ``X Exp(d)`` and the
    closed-form (SE(3)) or inverted (SE(2)) ``Jr^-1``."""
    rng = np.random.default_rng(seed)
    P, X = pairs(group, rng, 64)
    a = group.log(group.inverse(P) @ X)
    assert rel(KL.minus(group.dim, X, P), a) < TOL
    assert rel(group.minus(X, P), a) < TOL
    assert rel(KL.jr_inv(group.dim, a), group._jr_inv(a)) < TOL
    assert rel(group.jr_inv(a), group._jr_inv(a)) < TOL
    assert rel(KL.plus(P, a), P @ group.exp(a)) < TOL
    assert rel(group.plus(P, a), P @ group.exp(a)) < TOL


def test_uniform_bitwise() -> None:
    rng = np.random.default_rng(0)
    ek = rng.integers(-(2**62), 2**62, 5000)
    cases = [(7, ek, 1, 3, 29), (0, ek), (ek, ek[::-1], 2), (1, 2, 3), (ek.reshape(50, 100), 5)]
    cases += [(ek[:, None], ek[None, :10]), (np.uint64(2**63 + 5), ek), (ek[::2],)]
    for parts in cases:
        a, b = KR.uniform(*parts), keys.uniform(*parts)
        assert a.shape == b.shape and np.array_equal(a, b)
    for seed, direction, step, it in ((7, 1, 3, 29), (-3, 0, 0, 0), (2**40, 1, 10**6, 5)):
        for e in (ek, ek[::3], ek[:0]):
            a = KR.uniform_edges(seed, e, direction, step, it)
            assert np.array_equal(a, keys.uniform(seed, e, direction, step, it))


# ------------------------------------------------------------------------------ determinism
def _check_batch_invariant(fn, inputs: list[np.ndarray], n: int) -> None:
    """fn(*inputs) must give element i bitwise the same alone, in the batch and shuffled."""
    full = fn(*inputs)
    perm = np.random.default_rng(1).permutation(n)
    shuffled = fn(*[x[perm] for x in inputs])
    for o, s in zip(full, shuffled, strict=True):
        assert np.array_equal(o[perm], s, equal_nan=True)
    for i in range(0, n, 7):
        one = fn(*[x[i : i + 1] for x in inputs])
        for o, s in zip(full, one, strict=True):
            assert np.array_equal(o[i : i + 1], s, equal_nan=True)


def test_determinism_batch_size_and_position() -> None:
    rng = np.random.default_rng(42)
    n = 1000
    lam18, eta18 = spd(rng, n, 18), rng.normal(size=(n, 18))
    half = n // 2
    lam18[:half], eta18[:half] = psd_lowrank(rng, half, 18, 5)
    rest = np.r_[0:6, 12:18]
    _check_batch_invariant(lambda L, e: g.marginal(L, e, slice(6, 12), rest), [lam18, eta18], n)
    _check_batch_invariant(lambda L, e: (g.solve(L, e),), [lam18, eta18], n)
    for space in (SE3, SE2, R3):
        P, X = pairs(space, rng, n)
        eta, lam = message(rng, n, space.dim)
        _check_batch_invariant(
            lambda P, e, L, X, sp=space: g.transport(sp, P, e, L, X), [P, eta, lam, X], n
        )
        d = rng.normal(size=(n, space.dim)) * 0.3
        B = np.ascontiguousarray(space.jr_inv(d))
        _check_batch_invariant(
            lambda e, L, B, d, sp=space: g.transport_by_step(sp, e, L, B, d), [eta, lam, B, d], n
        )
    J, L, Lr, w, lam, in_lam, in_eta, offs = factor_inputs(rng, n, (6, 6, 6), 6)

    def fused(J, L, Lr, w, lam, *inc):
        lj, ej = g.factor_joint(J, L, Lr, w, lam, inc[:3], inc[3:], offs)
        return [lj, ej] + [x for m in g.factor_messages(lj, ej, inc[:3], inc[3:], offs) for x in m]

    _check_batch_invariant(fused, [J, L, Lr, w, lam, *in_lam, *in_eta], n)
    P, X = se3_pairs(rng, n)
    a = SE3.minus(X, P)
    _check_batch_invariant(lambda a: (KL.jr_inv(6, a),), [a], n)
    _check_batch_invariant(lambda X, P: (KL.minus(6, X, P),), [X, P], n)
    _check_batch_invariant(lambda P, a: (KL.plus(P, a),), [P, a], n)


@FAST
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 6), robust=st.booleans())
def test_energy_regulariser(seed: int, m: int, robust: bool) -> None:
    """Energy, eq. 11 regulariser and DCS weight: kernel equal to the numpy reference (to
    rounding), including the nan ``prev`` of a factor's first iteration, the cap and a
    factor whose energy rises."""
    from agent.gbp.settings import GBPSettings

    rng = np.random.default_rng(seed)
    n = 40
    A = rng.normal(size=(n, m, m))
    L = A @ np.swapaxes(A, -1, -2) + np.eye(m)
    r = rng.normal(size=(n, m)) * rng.choice([0.01, 1.0, 30.0], size=(n, 1))
    prev = np.einsum("ni,nij,nj->n", r, L, r) * rng.choice([0.5, 1.0, 2.0, np.nan], size=n)
    lam = rng.choice([1e-3, 1.0, 9.99, 10.0], size=n)
    lam0 = lam.copy()
    for s in (GBPSettings(), GBPSettings(lambda_max=None)):
        got = g.energy_regulariser(L, r, prev, lam, s, robust)
        ref = g.energy_regulariser_numpy(L, r, prev, lam, s, robust)
        for a, b in zip(got, ref, strict=True):
            assert rel(a, b) < TOL
    assert np.array_equal(lam, lam0)  # inputs untouched: the kernel updates a copy

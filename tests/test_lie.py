"""Property tests for agent.lie: SO(2), SO(3), SE(2), SE(3) and R^3, through the one
interface of :class:`agent.lie.base.LieGroup` (each property is one test parametrized over
the groups it applies to).

Conventions under test: tangent order [translation, rotation]; right plus
``X (+) d = X Exp(d)``; right minus ``Y (-) X = Log(X^-1 Y)``; Jacobians returned as
outputs, as in manif (right Jacobians, right perturbations).

Every numerical Jacobian is a central difference on the manifold with ``FD_EPS = 1e-6``:
column i is ``[f(x (+) eps e_i) (-) f(x) - f(x (+) -eps e_i) (-) f(x)] / (2 eps)``. Its error
is dominated by rounding, ~1e-16 / eps ~ 1e-10 relative; the measured maximum over all
tests is ~1e-9 (run with ``-s`` to print the maxima), so ``FD_TOL = 1e-7`` leaves a
factor of ~100 of margin. The values of compose, between, act, act_inv and inverse are
checked against references written out here (matrix products and inverses, ``R p + t``),
and their Jacobians are differences of those references, not of the methods under test.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from agent.lie import R3, SE2, SE3, SO2, SO3, LieGroup, se2, se3, so3

FD_EPS = 1e-6
FD_TOL = 1e-7  # relative to max(1, |J|); measured max ~1e-9
EXACT_TOL = 1e-12  # identities that only involve a few float64 products
SWITCH_TOL = 5e-12  # continuity across Taylor thresholds, relative to 1 + |rho|; measured ~1e-12

# All branch switch points in agent.lie (angles): series below, closed form above.
THRESHOLDS = sorted({so3._SMALL, se3._SMALL, se2._SMALL, se2._MID, 1e-3, 1e-2})
SO3_LOG_PI_SWITCH = math.acos(-0.99)  # SO3.log uses the symmetric part when cos(t) < -0.99

FAST = settings(max_examples=40, deadline=None)
SLOW = settings(max_examples=15, deadline=None)


@dataclass(frozen=True)
class Spec:
    """How a group's tangent is laid out, and the tolerances of its checks."""

    n_trans: int  # leading translation components of a tangent vector
    rot: int  # rotation components after them: 0 (R^3), 1 (planar), 3 (spatial)
    point: int  # dimension of the points it acts on (0: none)
    log_tol: float  # Log(Exp(xi)) vs xi, relative to 1 + |rho|
    pi_tol: float  # | |Log(Exp(xi)) rotation| - t | at t = pi
    pi_exp_tol: float  # Exp(Log(X)) vs X at pi


SPECS: dict[LieGroup, Spec] = {
    SO2: Spec(0, 1, 2, 1e-13, 1e-15, 1e-14),
    SO3: Spec(0, 3, 3, 1e-13, 1e-14, 1e-14),
    SE2: Spec(2, 1, 2, 1e-13, 1e-15, 1e-14),
    SE3: Spec(3, 3, 3, 1e-12, 1e-14, 1e-13),
    R3: Spec(3, 0, 0, 0.0, 0.0, 0.0),
}
ALL = list(SPECS)
ROTATING = [G for G in ALL if SPECS[G].rot]
CURVED = [SO3, SE2, SE3]  # the groups with Taylor branches
ACTING = [G for G in ALL if SPECS[G].point]

# --------------------------------------------------------------------------------------
# Error bookkeeping: every check records its error so that `pytest -s` prints the maxima.

_MAX_ERR: dict[str, float] = {}


def _close(name: str, got, want, tol: float, scale: float | None = None) -> float:
    got, want = np.asarray(got, float), np.asarray(want, float)
    assert got.shape == want.shape, (name, got.shape, want.shape)
    s = max(1.0, float(np.abs(want).max(initial=0.0))) if scale is None else scale
    err = float(np.abs(got - want).max(initial=0.0)) / s
    _MAX_ERR[name] = max(_MAX_ERR.get(name, 0.0), err)
    assert err <= tol, f"{name}: error {err:.3e} > {tol:.1e}\ngot\n{got}\nwant\n{want}"
    return err


@pytest.fixture(scope="module", autouse=True)
def _report_max_errors():
    yield
    if _MAX_ERR:
        print("\n[test_lie] measured max errors (relative to max(1, |ref|)):")
        for k in sorted(_MAX_ERR):
            print(f"  {k:40s} {_MAX_ERR[k]:.2e}")


# --------------------------------------------------------------------------------------
# Strategies

_f = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@st.composite
def unit3(draw):
    v = np.array([draw(_f), draw(_f), draw(_f)])
    n = np.linalg.norm(v)
    assume(n > 0.1)
    return v / n


def vec(n: int, lim: float = 2.0):
    return st.lists(
        st.floats(-lim, lim, allow_nan=False, allow_infinity=False), min_size=n, max_size=n
    ).map(np.array)


generic_angle = st.floats(0.05, 3.0)
small_angle = st.floats(-9.0, -4.0).map(lambda e: 10.0**e)  # 1e-9 .. 1e-4
tiny_angle = st.floats(0.5e-6, 2e-6)  # |theta| ~ 1e-6 (Taylor branches)
smallish_angle = st.floats(-5.0, -1.0).map(lambda e: 10.0**e)  # 1e-5 .. 1e-1, across switches
# Angle regimes for the finite-difference Jacobian tests (parametrized so each one always runs).
FD_REGIMES = {"generic": generic_angle, "tiny": tiny_angle, "smallish": smallish_angle}
# (group, angle regime) for the finite-difference tests; R^3 has no angle: one regime
FD_CASES = [(G, r) for G in ALL for r in FD_REGIMES if SPECS[G].rot or r == "generic"]
near_pi_angle = st.floats(-9.0, -3.0).map(lambda e: math.pi - 10.0**e)  # pi-1e-9 .. pi-1e-3
any_angle = st.one_of(generic_angle, small_angle, near_pi_angle, st.just(0.0))
any_angle_or_pi = st.one_of(any_angle, st.just(math.pi))
AT_PI = {t: st.just(t) for t in (math.pi, float(np.nextafter(math.pi, 0.0)))}
sign = st.sampled_from([-1.0, 1.0])


def with_angle(G: LieGroup, rho: np.ndarray, n: np.ndarray, s: float, t: float) -> np.ndarray:
    """The tangent of ``G`` with translation ``rho`` (its first components) and a rotation by
    ``t`` about the axis ``n`` (spatial) or by ``s * t`` (planar)."""
    sp = SPECS[G]
    rot = n * t if sp.rot == 3 else np.array([s * t] if sp.rot else [])
    return np.concatenate([rho[: sp.n_trans], rot])


@st.composite
def _tangent(draw, G: LieGroup, angle, lim: float):
    sp = SPECS[G]
    rho = draw(vec(sp.n_trans, lim)) if sp.n_trans else np.zeros(0)
    n = draw(unit3()) if sp.rot == 3 else None
    s = draw(sign) if sp.rot == 1 else 1.0
    return with_angle(G, rho, n, s, draw(angle) if sp.rot else 0.0)


@functools.cache
def tangent(G: LieGroup, angle=generic_angle, lim: float = 2.0):
    """Tangents of ``G`` with a rotation angle drawn from ``angle`` and translations within
    ``+-lim`` (one strategy object per arguments: hypothesis validates each once)."""
    return _tangent(G, angle, lim)


@functools.cache
def element(G: LieGroup):
    return tangent(G, st.floats(0.0, math.pi)).map(G.exp)


@functools.cache
def elements_and_step(G: LieGroup):
    """Two elements and a tangent within +-1."""
    return st.tuples(element(G), element(G), vec(G.dim, 1.0))


def over(cases, names: str = "G", cfg=FAST):
    """A test ``f(<names>, data)`` drawing from hypothesis, parametrized over ``cases``."""

    def wrap(f):
        return pytest.mark.parametrize(names, cases, ids=str)(cfg(given(data=st.data())(f)))

    return wrap


def _scale(G: LieGroup, xi: np.ndarray) -> float:
    """1 + |rho|: tangents with a translation are compared relative to it."""
    return 1.0 + float(np.abs(xi[: SPECS[G].n_trans]).max(initial=0.0))


# --------------------------------------------------------------------------------------
# References written out, and numerical Jacobians (central differences on the manifold,
# batched over the columns)


def _mul(G: LieGroup, X, Y):
    return X + Y if G.euclidean else X @ Y


def _inv(G: LieGroup, X):
    return -X if G.euclidean else np.linalg.inv(X)


def _act(X, p):
    """``R p (+ t)`` for rotation or homogeneous matrices, broadcast over p's batch."""
    d = p.shape[-1]
    y = np.einsum("...ij,...j->...i", X[..., :d, :d], p)
    return y + X[..., :d, d] if X.shape[-1] > d else y


def _vadd(x, d):
    return np.asarray(x, float) + d


def _vsub(y, y0):
    return y - y0


def num_jac(f, x0, dim: int, plus=_vadd, minus=_vsub, eps: float = FD_EPS) -> np.ndarray:
    """d f(x0 (+) d) (-) f(x0) / d d at d = 0, with user plus/minus (batched over columns)."""
    E = eps * np.eye(dim)
    y0 = f(x0)
    yp = minus(f(plus(x0, E)), y0)  # (dim, m)
    ym = minus(f(plus(x0, -E)), y0)
    return np.swapaxes((yp - ym) / (2.0 * eps), -1, -2)


def manifold_jac(G: LieGroup, f, X) -> np.ndarray:
    """d f(X (+) d) (-) f(X) / d d for f from G to G."""
    return num_jac(f, X, G.dim, G.plus, G.minus)


def _check_element(G: LieGroup, X: np.ndarray) -> None:
    """A rotation block that is orthonormal with det 1; homogeneous last row exactly."""
    d = SPECS[G].point
    if G.euclidean:
        return
    R = X[..., :d, :d]
    _close(f"{G} R orthonormal", np.swapaxes(R, -1, -2) @ R, np.eye(d), EXACT_TOL)
    assert abs(np.linalg.det(R) - 1.0) < EXACT_TOL
    if X.shape[-1] > d:
        np.testing.assert_array_equal(X[..., d, :], np.eye(d + 1)[d])


# --------------------------------------------------------------------------------------
# SO(2) angles


@FAST
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_so2_wrap_range_and_equivalence(a):
    w = float(SO2.wrap(a))
    assert -math.pi < w <= math.pi
    # Same angle: differs from a by a multiple of 2 pi (up to the rounding of a itself).
    k = (a - w) / (2.0 * math.pi)
    assert abs(k - round(k)) < 1e-12 * max(1.0, abs(a))
    _close("SO2.wrap rotation", SO2.rotation(w), SO2.rotation(a), 1e-11 * max(1.0, abs(a)))


def test_so2_wrap_edges():
    edges = np.array(
        [
            math.pi,
            -math.pi,
            3 * math.pi,
            -3 * math.pi,
            np.nextafter(math.pi, 4.0),
            np.nextafter(-math.pi, -4.0),
            np.nextafter(math.pi, 0.0),
            np.nextafter(-math.pi, 0.0),
            np.nextafter(3 * math.pi, 10.0),
            0.0,
            -0.0,
            1e-300,
        ]
    )
    w = SO2.wrap(edges)
    assert w.shape == edges.shape
    assert np.all(w > -math.pi) and np.all(w <= math.pi), w
    assert SO2.wrap(math.pi) == math.pi and SO2.wrap(-math.pi) == math.pi
    assert np.ndim(SO2.wrap(1.0)) == 0


@FAST
@given(st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi))
def test_so2_angle_and_minus(a, b):
    assume(a > -math.pi)
    Ra, Rb = SO2.rotation(a), SO2.rotation(b)
    _close("SO2 angle(rotation)", SO2.angle(Ra), a, EXACT_TOL)
    d = SO2.minus(Rb, Ra)
    assert d.shape == (1,) and -math.pi < d[0] <= math.pi
    _close("SO2 minus = log(Ra^T Rb)", Ra @ SO2.exp(d), Rb, EXACT_TOL)


# --------------------------------------------------------------------------------------
# Exp / Log


@over(ALL)
def test_exp_log_round_trip(G, data):
    xi = data.draw(tangent(G, any_angle))
    X = G.exp(xi)
    assert X.shape == G.point_shape
    _check_element(G, X)
    _close(f"{G} log(exp(xi))", G.log(X), xi, SPECS[G].log_tol, scale=_scale(G, xi))
    _close(f"{G} exp(log(X))", G.exp(G.log(X)), X, 1e-13)


@over(ROTATING)
def test_exp_log_at_pi(G, data):
    t = data.draw(st.sampled_from(list(AT_PI)))
    X = G.exp(data.draw(tangent(G, AT_PI[t])))
    xi = G.log(X)
    # the angle is kept (a rotation by pi about n is one by -pi: either axis sign is right)
    assert abs(np.linalg.norm(xi[SPECS[G].n_trans :]) - t) <= SPECS[G].pi_tol
    _close(f"{G} exp(log(X)) at pi", G.exp(xi), X, SPECS[G].pi_exp_tol)


@FAST
@given(rotvec=tangent(SO3, st.floats(0.0, math.pi)))
def test_so3_against_scipy(rotvec):
    R = SO3.exp(rotvec)
    _close("SO3.exp vs scipy", R, Rotation.from_rotvec(rotvec).as_matrix(), 1e-14, scale=1.0)
    ref = Rotation.from_matrix(R).as_rotvec()
    if np.linalg.norm(rotvec) < math.pi - 1e-6:
        _close("SO3.log vs scipy", SO3.log(R), ref, 1e-12, scale=1.0)
    else:  # sign of the axis is ambiguous at pi: compare the rotations
        _close("SO3.log vs scipy (pi)", SO3.exp(SO3.log(R)), SO3.exp(ref), 1e-12, scale=1.0)


@FAST
@given(tangent(SO3, st.floats(0.0, math.pi)), vec(3))
def test_so3_hat_vee(w, v):
    W = SO3.hat(w)
    _close("SO3 hat antisym", W, -W.T, 0.0)
    _close("SO3 vee(hat)", SO3.vee(W), w, 0.0)
    _close("SO3 hat = cross", W @ v, np.cross(w, v), EXACT_TOL)
    assert so3.hat is SO3.hat


@FAST
@given(tangent(SE2, any_angle))
def test_se2_xytheta(xi):
    T = SE2.exp(xi)
    _close("SE2 xytheta", SE2.from_xytheta(*SE2.to_xytheta(T)), T, 1e-15)


# --------------------------------------------------------------------------------------
# Group axioms and the adjoint


def _compose(G, X, Y):
    return G.compose(X, Y)[0]


@over(ALL)
def test_group_axioms(G, data):
    X, Y, Z = (data.draw(element(G)) for _ in range(3))
    eye = G.identity()
    _close(f"{G} X X^-1", _compose(G, X, G.inverse(X)), eye, EXACT_TOL)
    _close(f"{G} X^-1 X", _compose(G, G.inverse(X), X), eye, EXACT_TOL)
    _close(f"{G} (X^-1)^-1", G.inverse(G.inverse(X)), X, EXACT_TOL)
    _close(
        f"{G} associativity",
        _compose(G, _compose(G, X, Y), Z),
        _compose(G, X, _compose(G, Y, Z)),
        EXACT_TOL,
    )
    _close(f"{G} I X", _compose(G, eye, X), X, 0.0)
    _close(f"{G} X I", _compose(G, X, eye), X, 0.0)
    _close(f"{G} (XY)^-1", G.inverse(_mul(G, X, Y)), _mul(G, _inv(G, Y), _inv(G, X)), EXACT_TOL)


@pytest.mark.parametrize("G", ALL, ids=str)
def test_identity_exp_log(G):
    eye = G.identity()
    assert eye.shape == G.point_shape
    _close(f"{G} identity", eye, np.zeros(G.dim) if G.euclidean else np.eye(len(eye)), 0.0)
    _close(f"{G} exp(0)", G.exp(np.zeros(G.dim)), eye, 0.0)
    _close(f"{G} log(I)", G.log(eye), np.zeros(G.dim), 0.0)
    assert G.identity((2, 3)).shape == (2, 3) + G.point_shape
    assert G.identity(4).shape == (4,) + G.point_shape


@over(ALL)
def test_plus_minus(G, data):
    X, Y, d = data.draw(elements_and_step(G))
    _close(f"{G} plus", G.plus(X, d), _mul(G, X, G.exp(d)), EXACT_TOL)
    _close(f"{G} (X+d)-X", G.minus(G.plus(X, d), X), d, 1e-12)
    _close(f"{G} X+(Y-X)", G.plus(X, G.minus(Y, X)), Y, 1e-12)


@over(ALL)
def test_adjoint(G, data):
    X, Y, d = data.draw(elements_and_step(G))
    Ad = G.adjoint(X)
    rhs = _mul(G, _mul(G, X, G.exp(d)), _inv(G, X))
    _close(f"{G} Exp(Ad d) = X Exp(d) X^-1", G.exp(Ad @ d), rhs, 1e-12)
    # Ad is a homomorphism: Ad(XY) = Ad(X) Ad(Y), Ad(X^-1) = Ad(X)^-1.
    _close(f"{G} Ad(XY)", G.adjoint(_mul(G, X, Y)), Ad @ G.adjoint(Y), 1e-12)
    _close(f"{G} Ad(X^-1)", G.adjoint(G.inverse(X)), np.linalg.inv(Ad), 1e-11)


# --------------------------------------------------------------------------------------
# Batching over leading axes


@pytest.mark.parametrize("G", ALL, ids=str)
def test_batched_matches_loop(G):
    rng = np.random.default_rng(7)
    shape = (3, 4)
    a, b = rng.normal(size=shape + (G.dim,)), rng.normal(size=shape + (G.dim,))
    X, Y = G.exp(a), G.exp(b)
    p = rng.normal(size=shape + (SPECS[G].point,))
    fns = {
        "exp": lambda i: (G.exp(a[i]),),
        "log": lambda i: (G.log(X[i]),),
        **{f: lambda i, f=f: (getattr(G, f)(a[i]),) for f in ("jr", "jr_inv", "jl", "jl_inv")},
        "inverse": lambda i: (G.inverse(X[i]),),
        "adjoint": lambda i: (G.adjoint(X[i]),),
        "minus": lambda i: (G.minus(X[i], Y[i]),),
        "plus": lambda i: (G.plus(X[i], b[i]),),
        "compose": lambda i: G.compose(X[i], Y[i]),
        "between": lambda i: G.between(X[i], Y[i]),
        "minus_j": lambda i: G.minus_j(Y[i], X[i]),
        "inverse_j": lambda i: G.inverse_j(X[i]),
    }
    if SPECS[G].point:
        fns["act"] = lambda i: G.act(X[i], p[i])
        fns["act_inv"] = lambda i: G.act_inv(X[i], p[i])
    for fname, f in fns.items():
        full = f(Ellipsis)
        for idx in np.ndindex(*shape):
            for u, v in zip(full, f(idx), strict=True):
                np.testing.assert_allclose(u[idx], v, rtol=0, atol=1e-14, err_msg=f"{G}.{fname}")


# --------------------------------------------------------------------------------------
# Right / left Jacobians of Exp, and their inverses, against finite differences


@over(FD_CASES, "G, regime")
def test_exp_jacobians_fd(G, regime, data):
    """Jr(xi) = d Log(Exp(xi)^-1 Exp(xi + d)) / d d, Jl(xi) = d Log(Exp(xi + d) Exp(xi)^-1)
    / d d, Jr^-1(xi) = d Log(Exp(xi) Exp(d)) / d d, Jl^-1(xi) = d Log(Exp(d) Exp(xi)) / d d."""
    xi = data.draw(tangent(G, FD_REGIMES[regime]))
    left_minus = lambda Y, X: G.log(_mul(G, Y, _inv(G, X)))  # noqa: E731
    left_plus = lambda X, d: _mul(G, G.exp(d), X)  # noqa: E731
    _close(f"{G}.jr FD", G.jr(xi), num_jac(G.exp, xi, G.dim, minus=G.minus), FD_TOL)
    _close(f"{G}.jl FD", G.jl(xi), num_jac(G.exp, xi, G.dim, minus=left_minus), FD_TOL)
    _close(f"{G}.jr_inv FD", G.jr_inv(xi), num_jac(G.log, G.exp(xi), G.dim, G.plus), FD_TOL)
    _close(f"{G}.jl_inv FD", G.jl_inv(xi), num_jac(G.log, G.exp(xi), G.dim, left_plus), FD_TOL)


@over(ALL)
def test_jacobian_inverses(G, data):
    xi = data.draw(tangent(G, any_angle_or_pi))
    s = _scale(G, xi)
    Jr, Jl = G.jr(xi), G.jl(xi)
    _close(f"{G} jr_inv = inv(jr)", G.jr_inv(xi), np.linalg.inv(Jr), 1e-13, scale=s)
    _close(f"{G} jl_inv = inv(jl)", G.jl_inv(xi), np.linalg.inv(Jl), 1e-13, scale=s)
    _close(f"{G} jr_inv @ jr = I", G.jr_inv(xi) @ Jr, np.eye(G.dim), 1e-13, scale=s)
    _close(f"{G} jl = Ad jr", Jl, G.adjoint(G.exp(xi)) @ Jr, 1e-13, scale=s)  # Jl = Ad(Exp) Jr


# Reference values for small angles, from series carried far enough to be exact in float64
# (used to catch loss of precision that the FD tolerance would not see).


def _se2_jr_series(xi):
    r1, r2, t = xi
    t2 = t * t
    a = 1 - t2 / 6 + t2 * t2 / 120
    b = t * (0.5 - t2 / 24 + t2 * t2 / 720)
    tms = t * (1 / 6 - t2 / 120 + t2 * t2 / 5040)  # (t - sin t) / t^2
    omc = 0.5 - t2 / 24 + t2 * t2 / 720 - t2**3 / 40320  # (1 - cos t) / t^2
    return np.array([[a, b, r1 * tms - r2 * omc], [-b, a, r1 * omc + r2 * tms], [0, 0, 1]])


@FAST
@given(tangent(SE2, st.floats(-9.0, -2.0).map(lambda e: 10.0**e)))
def test_se2_jr_small_angle_series(xi):
    _close("SE2.jr vs series", SE2.jr(xi), _se2_jr_series(xi), 1e-14, scale=1 + np.abs(xi).max())


# --------------------------------------------------------------------------------------
# Continuity across the Taylor thresholds (near 0) and the branch of Log near pi


@pytest.mark.parametrize("thr", THRESHOLDS)
@pytest.mark.parametrize("G", CURVED, ids=str)
@SLOW
@given(n=unit3(), rho=vec(3), s=sign)
def test_continuity_across_thresholds(G, thr, n, rho, s):
    # Every switch is `angle < thr`: the previous float is in the series branch, thr is not.
    lo, hi = (with_angle(G, rho, n, s, t) for t in (float(np.nextafter(thr, 0.0)), thr))
    sc = 1.0 + float(np.abs(rho).max())
    for fname in ("exp", "jr", "jl", "jr_inv", "jl_inv"):
        f = getattr(G, fname)
        _close(f"{G}.{fname} switch", f(lo), f(hi), SWITCH_TOL, scale=sc)
    _close(f"{G}.log switch", G.log(G.exp(lo)), G.log(G.exp(hi)), SWITCH_TOL, sc)


@pytest.mark.parametrize("G, tol", [(SO3, 1e-14), (SE3, 1e-13)], ids=str)
@SLOW
@given(n=unit3(), rho=vec(3))
def test_log_near_pi_branch_switch(G, tol, n, rho):
    for t in (SO3_LOG_PI_SWITCH - 1e-9, SO3_LOG_PI_SWITCH + 1e-9):
        xi = with_angle(G, rho, n, 1.0, t)
        _close(f"{G}.log near-pi switch", G.log(G.exp(xi)), xi, tol, scale=1.0)


# --------------------------------------------------------------------------------------
# Jacobians of the group operations


@over(ALL)
def test_compose_between_jacobians(G, data):
    X, Y = data.draw(element(G)), data.draw(element(G))
    Z, JX, JY = G.compose(X, Y)
    _close(f"{G}.compose value", Z, _mul(G, X, Y), 0.0)
    _close(f"{G}.compose J_X", JX, manifold_jac(G, lambda A: _mul(G, A, Y), X), FD_TOL)
    _close(f"{G}.compose J_Y", JY, manifold_jac(G, lambda B: _mul(G, X, B), Y), FD_TOL)
    D, JX, JY = G.between(X, Y)
    _close(f"{G}.between value", D, _mul(G, _inv(G, X), Y), EXACT_TOL)
    _close(f"{G}.between J_X", JX, manifold_jac(G, lambda A: _mul(G, _inv(G, A), Y), X), FD_TOL)
    _close(f"{G}.between J_Y", JY, manifold_jac(G, lambda B: _mul(G, _inv(G, X), B), Y), FD_TOL)


@pytest.mark.parametrize("inv", [False, True], ids=["act", "act_inv"])
@over(ACTING)
def test_act_jacobians(G, inv, data):
    """``act``: ``y = X p``; ``act_inv``: ``q = X^-1 p``."""
    X = data.draw(element(G))
    p = data.draw(vec(SPECS[G].point, 3.0))
    name = f"{G}.{'act_inv' if inv else 'act'}"
    ref = lambda A, q: _act(_inv(G, A) if inv else A, q)  # noqa: E731
    y, JX, Jp = (G.act_inv if inv else G.act)(X, p)
    _close(f"{name} value", y, ref(X, p), EXACT_TOL)
    _close(f"{name} J_X", JX, num_jac(lambda A: ref(A, p), X, G.dim, plus=G.plus), FD_TOL)
    _close(f"{name} J_p", Jp, num_jac(lambda q: ref(X, q), p, len(p)), FD_TOL)


@over(FD_CASES, "G, regime")
def test_minus_jacobians(G, regime, data):
    X = data.draw(element(G))
    d = data.draw(tangent(G, FD_REGIMES[regime]))
    Y = _mul(G, X, G.exp(d))  # keeps |Y (-) X| < pi - 0.1 so Log is smooth around the point
    tau, JY, JX = G.minus_j(Y, X)
    _close(f"{G}.minus_j value", tau, d, 1e-12, scale=1.0 + np.abs(d).max())
    _close(f"{G}.minus_j J_Y", JY, num_jac(lambda B: G.minus(B, X), Y, G.dim, G.plus), FD_TOL)
    _close(f"{G}.minus_j J_X", JX, num_jac(lambda A: G.minus(Y, A), X, G.dim, G.plus), FD_TOL)


@over(ALL)
def test_inverse_jacobian(G, data):
    X = data.draw(element(G))
    Xi, J = G.inverse_j(X)
    _close(f"{G}.inverse_j value", Xi, _inv(G, X), EXACT_TOL)
    _close(f"{G}.inverse_j J", J, manifold_jac(G, lambda A: _inv(G, A), X), FD_TOL)


# --------------------------------------------------------------------------------------
# Cross-check against GTSAM (tangent order [rotation, translation] there)
#
# GTSAM switches to a low-order expansion within ~1e-3 of pi in Rot3/Pose3 LogmapDerivative
# and in the translation part of Pose3.Logmap (errors ~5e-8 at pi - 1e-3, measured against
# inv(ExpmapDerivative)); there our closed forms are the more accurate ones, so those three
# are only compared below GTSAM_PI_ZONE. Exp, Jr and Rot3.Logmap are compared everywhere.

GTSAM_PI_ZONE = math.pi - 2e-3
gtsam_angle = st.one_of(generic_angle, small_angle, st.floats(3.0, math.pi - 1e-6))
_P6 = np.block([[np.zeros((3, 3)), np.eye(3)], [np.eye(3), np.zeros((3, 3))]])  # swap halves
# group -> GTSAM class, tangent permutation, Exp tolerance; SE(3) is compared relative to
# 1 + |rho|, SO(3) to max(1, |ref|)
GTSAM = {SO3: ("Rot3", np.eye(3), 1e-14), SE3: ("Pose3", _P6, 1e-13)}


@over(list(GTSAM))
def test_against_gtsam(G, data):
    gtsam = pytest.importorskip("gtsam")
    name, P, exp_tol = GTSAM[G]
    cls = getattr(gtsam, name)
    xi = data.draw(tangent(G, gtsam_angle))
    X = G.exp(xi)
    s = _scale(G, xi) if G is SE3 else None
    _close(f"{G}.exp vs gtsam", X, cls.Expmap(P @ xi).matrix(), exp_tol, scale=s)
    J = P @ cls.ExpmapDerivative(P @ xi) @ P.T
    _close(f"{G}.jr vs gtsam", G.jr(xi), J, 1e-13, scale=s)
    below = np.linalg.norm(xi[-3:]) < GTSAM_PI_ZONE
    if below or G is SO3:
        _close(f"{G}.log vs gtsam", G.log(X), P @ cls.Logmap(cls(X)), 1e-13, scale=s)
    if below:
        Ji = cls.LogmapDerivative(xi if G is SO3 else cls(X))
        _close(f"{G}.jr_inv vs gtsam", G.jr_inv(xi), P @ Ji @ P.T, 1e-13, scale=s)

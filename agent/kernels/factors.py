"""Compiled linearisations of the factor types (:mod:`agent.factors`), one instance at a time.

Each ``lin_*`` function fills the residual ``r`` (m,) and Jacobian ``J`` (m, D) of one
factor at its slots' points, with the formulas of the numpy ``linearise`` it mirrors (the
module docstrings of :mod:`agent.factors` give them); the two agree to rounding
(``tests/test_factor_kernels.py``). Points arrive flattened (an SE(3) element as 16
numbers, row-major); a group code selects the group: :data:`G_SE3`, :data:`G_SE2` or
:data:`G_RN` (``R^n``, n from the slot's dimension).

:func:`linearise` dispatches on a factor code (:data:`PRIOR` ... :data:`MARGINAL`);
``NUMPY`` (0) means "no compiled linearisation": the engine runs the factor type's numpy
``linearise`` and hands its result to the factor-phase kernel.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np

from agent.kernels import jit, jit_inline
from agent.kernels.lie import (
    _hat,
    inv_compose,
    se2_jr_inv,
    se2_log,
    se3_jr_inv,
    se3_log,
)
from agent.kernels.linalg import mm

# group codes
G_RN, G_SE3, G_SE2 = 0, 1, 2
# factor codes
NUMPY, PRIOR, BETWEEN, SENSOR_CALIB, MARKER_CALIB, OBSERVES, MARGINAL = 0, 1, 2, 3, 4, 5, 6
# measurement model codes (agent.measurements)
H_RANGE_BEARING, H_RANGE = 1, 2

#: Scratch of one thread (every field fully overwritten before it is read).
Work = namedtuple("Work", "M M2 S A3 piv B B2 Ad a q h H delta")


@jit_inline
def work(D):
    """A :data:`Work` for factors of joint dimension up to ``D``."""
    return Work(
        np.empty((4, 4)),
        np.empty((4, 4)),
        np.empty((14, 3, 3)),
        np.empty((3, 3)),
        np.empty(max(D, 6), np.int64),
        np.empty((6, 6)),
        np.empty((6, 6)),
        np.empty((6, 6)),
        np.empty(6),
        np.empty(3),
        np.empty(3),
        np.empty((3, 3)),
        np.empty(max(D, 6)),
    )


_PI = math.pi
_TWO_PI = 2.0 * math.pi


@jit_inline
def _mod(a, b):
    """``np.mod`` of floats: Python's ``%`` (fmod, then the sign of the divisor)."""
    return a % b


@jit_inline
def wrap(a):
    """``agent.lie.so2.wrap``: an angle in (-pi, pi]."""
    w = _PI - _mod(_PI - a, _TWO_PI)
    return _PI if w <= -_PI else w


@jit_inline
def _n(g):
    """Side of the homogeneous matrix of group ``g``."""
    return 4 if g == G_SE3 else 3


@jit
def group_minus(g, d, Y, X, a, M, S, piv):
    """``a = Y (-) X`` (``Log(X^-1 Y)``; ``Y - X`` on R^n) for flat points; returns 0."""
    if g == G_RN:
        for i in range(d):
            a[i] = Y[i] - X[i]
        return 0
    n = _n(g)
    inv_compose(X.reshape((n, n)), Y.reshape((n, n)), M, n)
    if g == G_SE3:
        se3_log(M, a, S)
    else:
        se2_log(M, a)
    return 0


@jit
def group_jr_inv(g, d, a, B, S, A, piv):
    """``B = Jr^-1(a)`` (the identity on R^n); returns 1 if singular (SE(2)'s LU)."""
    if g == G_SE3:
        se3_jr_inv(a, B, S)
        return 0
    if g == G_SE2:
        return se2_jr_inv(a, B, A, piv)
    for i in range(d):
        for j in range(d):
            B[i, j] = 1.0 if i == j else 0.0
    return 0


@jit
def _ad_inv(g, T, Ad, S):
    """``Ad(T^-1)`` with ``T^-1 = [R^T, -R^T t]``: SE(3) ``[[R', [t']x R'], [0, R']]``,
    SE(2) ``[[R', (t'_y, -t'_x)], [0, 1]]``. Uses ``S[0]``."""
    if g == G_SE3:
        t0 = -(T[0, 0] * T[0, 3] + T[1, 0] * T[1, 3] + T[2, 0] * T[2, 3])
        t1 = -(T[0, 1] * T[0, 3] + T[1, 1] * T[1, 3] + T[2, 1] * T[2, 3])
        t2 = -(T[0, 2] * T[0, 3] + T[1, 2] * T[1, 3] + T[2, 2] * T[2, 3])
        _hat(S, 0, t0, t1, t2)
        for i in range(3):
            for j in range(3):
                Ad[i, j] = T[j, i]
                Ad[i + 3, j + 3] = T[j, i]
                Ad[i + 3, j] = 0.0
                s = 0.0
                for q in range(3):
                    s += S[0, i, q] * T[j, q]
                Ad[i, j + 3] = s
    else:
        t0 = -(T[0, 0] * T[0, 2] + T[1, 0] * T[1, 2])
        t1 = -(T[0, 1] * T[0, 2] + T[1, 1] * T[1, 2])
        for i in range(2):
            for j in range(2):
                Ad[i, j] = T[j, i]
        Ad[0, 2] = t1
        Ad[1, 2] = -t0
        Ad[2, 0] = 0.0
        Ad[2, 1] = 0.0
        Ad[2, 2] = 1.0
    return 0


@jit_inline
def _put(J, B, r0, c0, nr, nc, sign):
    """``J[r0:r0+nr, c0:c0+nc] = sign * B[:nr, :nc]``."""
    for i in range(nr):
        for j in range(nc):
            J[r0 + i, c0 + j] = sign * B[i, j]


@jit_inline
def _put_prod(J, A, B, c0, nr, k, nc):
    """``J[:nr, c0:c0+nc] = A[:nr, :k] @ B[:k, :nc]``."""
    for i in range(nr):
        for j in range(nc):
            s = 0.0
            for q in range(k):
                s += A[i, q] * B[q, j]
            J[i, c0 + j] = s


@jit
def lin_prior(g, d, X, Z, r, J, W):
    """``r = X (-) Z``, ``J = Jr^-1(r)``."""
    group_minus(g, d, X, Z, r, W.M, W.S, W.piv)
    return group_jr_inv(g, d, r, J, W.S, W.A3, W.piv)


@jit
def lin_between(g, d, X1, X2, Z, r, J, W):
    """``D = X1^-1 X2``, ``r = D (-) Z``; ``J = [-Jr^-1(r) Ad(D^-1), Jr^-1(r)]``."""
    if g == G_RN:
        for i in range(d):
            r[i] = (X2[i] - X1[i]) - Z[i]
            for j in range(d):
                e = 1.0 if i == j else 0.0
                J[i, j] = -e
                J[i, d + j] = e
        return 0
    n = _n(g)
    D = W.M2[:n, :n]
    inv_compose(X1.reshape((n, n)), X2.reshape((n, n)), D, n)
    inv_compose(Z.reshape((n, n)), D, W.M, n)
    if g == G_SE3:
        se3_log(W.M, r, W.S)
    else:
        se2_log(W.M, r)
    bad = group_jr_inv(g, d, r, W.B, W.S, W.A3, W.piv)
    _ad_inv(g, D, W.Ad, W.S)
    for i in range(d):
        for j in range(d):
            s = 0.0
            for q in range(d):
                s += W.B[i, q] * -W.Ad[q, j]
            J[i, j] = s
            J[i, d + j] = W.B[i, j]
    return bad


@jit
def lin_sensor_calib(g, d, T_WS, T_WB, T_BS, fixed, r, J, W):
    """``C = T_WB T_BS``, ``r = C (-) T_WS``; ``J = [-Jl^-1(r), Jr^-1(r) Ad(T_BS^-1),
    Jr^-1(r)]`` (without the last block when ``fixed``)."""
    n = _n(g)
    C = W.M2[:n, :n]
    mm(T_WB.reshape((n, n)), T_BS.reshape((n, n)), C, n, n, n)
    inv_compose(T_WS.reshape((n, n)), C, W.M, n)
    if g == G_SE3:
        se3_log(W.M, r, W.S)
    else:
        se2_log(W.M, r)
    bad = group_jr_inv(g, d, r, W.B, W.S, W.A3, W.piv)
    for i in range(d):
        W.a[i] = -r[i]
    bad += group_jr_inv(g, d, W.a, W.B2, W.S, W.A3, W.piv)  # Jl^-1(r) = Jr^-1(-r)
    _ad_inv(g, T_BS.reshape((n, n)), W.Ad, W.S)
    for i in range(d):
        for j in range(d):
            J[i, j] = -W.B2[i, j]
            s = 0.0
            for q in range(d):
                s += W.B[i, q] * W.Ad[q, j]
            J[i, d + j] = s
            if not fixed:
                J[i, 2 * d + j] = W.B[i, j]
    return bad


@jit
def lin_marker_calib(g, d, t_WM, T_WB, t_BM, fixed, r, J, W):
    """``y = R t_BM + t``, ``r = y - t_WM``; ``J = [-I, J_X, R]`` with SE(3)'s
    ``J_X = [R, -R [p]x]`` or SE(2)'s ``[R, R (-p_y, p_x)]`` (no last block when
    ``fixed``). ``d`` is the point's dimension."""
    n = d + 1
    T = T_WB.reshape((n, n))
    dT = 6 if g == G_SE3 else 3
    for i in range(d):
        s = 0.0
        for q in range(d):
            s += T[i, q] * t_BM[q]
        r[i] = (s + T[i, d]) - t_WM[i]
    for i in range(d):
        for j in range(d):
            J[i, j] = -1.0 if i == j else 0.0
            J[i, d + j] = T[i, j]
            if not fixed:
                J[i, d + dT + j] = T[i, j]
    if g == G_SE3:
        _hat(W.S, 0, t_BM[0], t_BM[1], t_BM[2])
        for i in range(3):
            for j in range(3):
                s = 0.0
                for q in range(3):
                    s += T[i, q] * W.S[0, q, j]
                J[i, d + 3 + j] = -s
    else:
        p0 = -t_BM[1]
        p1 = t_BM[0]
        for i in range(2):
            J[i, d + 2] = T[i, 0] * p0 + T[i, 1] * p1
    return 0


@jit
def _predict(model, q, d, h, H):
    """``h(q)`` and ``dh/dq`` of a measurement model (see :mod:`agent.measurements`)."""
    if model == H_RANGE:
        s = 0.0
        for i in range(d):
            s += q[i] * q[i]
        rr = math.sqrt(s)
        h[0] = rr
        for i in range(d):
            H[0, i] = q[i] / rr
        return 1
    x = q[0]
    y = q[1]
    if d == 2:
        r2 = x * x + y * y
        rr = math.sqrt(r2)
        h[0] = rr
        h[1] = math.atan2(y, x)
        H[0, 0] = x / rr
        H[0, 1] = y / rr
        H[1, 0] = -y / r2
        H[1, 1] = x / r2
        return 2
    z = q[2]
    q2 = x * x + y * y
    qq = math.sqrt(q2)
    r2 = q2 + z * z
    rr = math.sqrt(r2)
    h[0] = rr
    h[1] = math.atan2(y, x)
    h[2] = math.atan2(z, qq)
    H[0, 0] = x / rr
    H[0, 1] = y / rr
    H[0, 2] = z / rr
    H[1, 0] = -y / q2
    H[1, 1] = x / q2
    H[1, 2] = 0.0
    H[2, 0] = -x * z / (r2 * qq)
    H[2, 1] = -y * z / (r2 * qq)
    H[2, 2] = qq / r2
    return 3


@jit
def lin_observes(g, d, model, T_WS, m, z, landmark, r, J, W):
    """``q = R^T (m - t)``, ``r = residual(h(q), z)``; ``J = [H J_T, H R^T]`` with
    ``J_T = [-I, [q]x]`` (SE(3)) or ``[-I, (q_y, -q_x)]`` (SE(2)); ``d`` the point's
    dimension. Range-bearing wraps its angles."""
    n = d + 1
    T = T_WS.reshape((n, n))
    q = W.q
    for i in range(d):
        s = 0.0
        for k in range(d):
            s += T[k, i] * (m[k] - T[k, d])
        q[i] = s
    mdim = _predict(model, q, d, W.h, W.H)
    for i in range(mdim):
        v = W.h[i] - z[i]
        r[i] = wrap(v) if (model == H_RANGE_BEARING and i > 0) else v
    dT = 6 if g == G_SE3 else 3
    # J_T (d, dT) into W.B rows 0..d-1
    for i in range(d):
        for j in range(dT):
            W.B[i, j] = 0.0
        W.B[i, i] = -1.0
    if g == G_SE3:
        W.B[0, 4] = -q[2]
        W.B[0, 5] = q[1]
        W.B[1, 3] = q[2]
        W.B[1, 5] = -q[0]
        W.B[2, 3] = -q[1]
        W.B[2, 4] = q[0]
    else:
        W.B[0, 2] = q[1]
        W.B[1, 2] = -q[0]
    for i in range(mdim):
        for j in range(dT):
            s = 0.0
            for k in range(d):
                s += W.H[i, k] * W.B[k, j]
            J[i, j] = s
        if not landmark:
            for j in range(d):
                s = 0.0
                for k in range(d):
                    s += W.H[i, k] * T[j, k]
                J[i, dT + j] = s
    return 0


@jit
def lin_marginal(groups, dims, offs, k, pts, erow, C, b, m, r, J, W):
    """``delta_s = X_s (-) Z_s``, ``r = R (delta - mu)``,
    ``J = R diag(Jr^-1(delta_1), ..., Jr^-1(delta_k))``; ``X_s = pts[s][erow[s]]``,
    ``Z_s = C[s][b]``, ``R = C[k][b]`` (m, m), ``mu = C[k + 1][b]``."""
    bad = 0
    dl = W.delta
    R = C[k][b].reshape((m, m))
    mu = C[k + 1][b]
    for s in range(k):
        o = offs[s]
        ds = dims[s]
        group_minus(groups[s], ds, pts[s][erow[s]], C[s][b], dl[o : o + ds], W.M, W.S, W.piv)
    for i in range(m):
        acc = 0.0
        for j in range(m):
            acc += R[i, j] * (dl[j] - mu[j])
        r[i] = acc
    for s in range(k):
        o = offs[s]
        ds = dims[s]
        bad += group_jr_inv(groups[s], ds, dl[o : o + ds], W.B, W.S, W.A3, W.piv)
        for i in range(m):
            for j in range(ds):
                acc = 0.0
                for q in range(ds):
                    acc += R[i, o + q] * W.B[q, j]
                J[i, o + j] = acc
    return bad

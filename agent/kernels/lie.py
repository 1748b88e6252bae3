"""SO(3), SE(3) and SE(2) maps in scalar code (the same branches as :mod:`agent.lie`), and
the batched entry points :mod:`agent.lie` calls: ``jr_inv``, ``minus``, ``plus``.

3x3 temporaries live in one scratch array ``S`` (k, 3, 3) addressed by index; products
accumulate in the order ``((0 + a_i0 b_0j) + a_i1 b_1j) + a_i2 b_2j``.
"""

from __future__ import annotations

import math

import numpy as np

from agent.kernels import jit
from agent.kernels.linalg import lu_factor, lu_solve, mm

# Taylor thresholds of agent.lie (tests/test_kernels.py checks they match).
SO3_SMALL = 1e-5
SO3_JRINV_SMALL = 1e-3
SO3_LOG_NEAR_PI = -0.99
SE3_SMALL = 1e-2
SE2_SMALL = 1e-5
SE2_MID = 1e-2


@jit
def _hat(S, z, w0, w1, w2):
    """``S[z] = [w]x``."""
    S[z, 0, 0] = 0.0
    S[z, 0, 1] = -w2
    S[z, 0, 2] = w1
    S[z, 1, 0] = w2
    S[z, 1, 1] = 0.0
    S[z, 1, 2] = -w0
    S[z, 2, 0] = -w1
    S[z, 2, 1] = w0
    S[z, 2, 2] = 0.0


@jit
def _mm3(S, x, y, z):
    """``S[z] = S[x] @ S[y]`` (z distinct from x and y)."""
    for i in range(3):
        a0 = S[x, i, 0]
        a1 = S[x, i, 1]
        a2 = S[x, i, 2]
        c0 = 0.0 + a0 * S[y, 0, 0]
        c1 = 0.0 + a0 * S[y, 0, 1]
        c2 = 0.0 + a0 * S[y, 0, 2]
        c0 += a1 * S[y, 1, 0]
        c1 += a1 * S[y, 1, 1]
        c2 += a1 * S[y, 1, 2]
        c0 += a2 * S[y, 2, 0]
        c1 += a2 * S[y, 2, 1]
        c2 += a2 * S[y, 2, 2]
        S[z, i, 0] = c0
        S[z, i, 1] = c1
        S[z, i, 2] = c2


@jit
def _so3_jr_inv(S, z, w0, w1, w2, tw, tww):
    """``S[z] = so3.jr_inv(w) = I + 1/2 [w]x + d [w]x^2``; uses S[tw], S[tww]."""
    theta = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if theta < SO3_JRINV_SMALL:
        d = 1.0 / 12.0 + theta * theta / 720.0
    else:
        d = 1.0 / (theta * theta) - 1.0 / (2.0 * theta * math.tan(0.5 * theta))
    _hat(S, tw, w0, w1, w2)
    _mm3(S, tw, tw, tww)
    for i in range(3):
        for j in range(3):
            e = 1.0 if i == j else 0.0
            S[z, i, j] = (e + 0.5 * S[tw, i, j]) + d * S[tww, i, j]


@jit
def _so3_log(M, a, o):
    """``a[o:o+3] = so3.log(M[:3, :3])``: series near 0, bulk, symmetric part near pi."""
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    cos_t = min(max((tr - 1.0) * 0.5, -1.0), 1.0)
    v0 = (M[2, 1] - M[1, 2]) * 0.5
    v1 = (M[0, 2] - M[2, 0]) * 0.5
    v2 = (M[1, 0] - M[0, 1]) * 0.5
    sin_t = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    theta = math.atan2(sin_t, cos_t)
    if cos_t < SO3_LOG_NEAR_PI:
        # R + R^T = 2 cos(t) I + 2 (1 - cos t) n n^T: take the largest column for n.
        s00 = (M[0, 0] + M[0, 0]) * 0.5 - cos_t
        s11 = (M[1, 1] + M[1, 1]) * 0.5 - cos_t
        s22 = (M[2, 2] + M[2, 2]) * 0.5 - cos_t
        k = 0
        if s11 > s00:
            k = 1
        if s22 > (s11 if k == 1 else s00):
            k = 2
        c0 = (M[0, k] + M[k, 0]) * 0.5 - (cos_t if k == 0 else cos_t * 0.0)
        c1 = (M[1, k] + M[k, 1]) * 0.5 - (cos_t if k == 1 else cos_t * 0.0)
        c2 = (M[2, k] + M[k, 2]) * 0.5 - (cos_t if k == 2 else cos_t * 0.0)
        nn = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        n0 = c0 / nn
        n1 = c1 / nn
        n2 = c2 / nn
        sgn = -1.0 if (n0 * v0 + n1 * v1 + n2 * v2) < 0.0 else 1.0
        st = sgn * theta
        a[o] = n0 * st
        a[o + 1] = n1 * st
        a[o + 2] = n2 * st
        return
    scale = 1.0 + theta * theta / 6.0 if theta < SO3_SMALL else theta / sin_t
    a[o] = v0 * scale
    a[o + 1] = v1 * scale
    a[o + 2] = v2 * scale


@jit
def se3_log(M, a, S):
    """``a = se3.log(M)`` = [rho, theta] for M (4, 4); uses S[0..2]."""
    _so3_log(M, a, 3)
    _so3_jr_inv(S, 2, -a[3], -a[4], -a[5], 0, 1)  # Jl^-1(theta) = Jr^-1(-theta)
    t0 = M[0, 3]
    t1 = M[1, 3]
    t2 = M[2, 3]
    for i in range(3):
        a[i] = S[2, i, 0] * t0 + S[2, i, 1] * t1 + S[2, i, 2] * t2


@jit
def _q_left(S, r0, r1, r2, t0, t1, t2):
    """``S[10] = se3._q_left(rho, theta)``; uses S[0..9]."""
    t = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    tt = t * t
    if t < SE3_SMALL:
        c1 = 1.0 / 6.0 - tt / 120.0
        c2 = 1.0 / 24.0 - tt / 720.0
        c3 = 1.0 / 120.0 - tt / 2520.0
    else:
        s = math.sin(t)
        c = math.cos(t)
        c1 = (t - s) / t**3.0
        c2 = (t * t + 2.0 * c - 2.0) / (2.0 * t**4.0)
        c3 = (2.0 * t - 3.0 * s + t * c) / (2.0 * t**5.0)
    P, W, WP, PW, WPW, WW, WWP, PWW, WPWW, WWPW = 0, 1, 2, 3, 4, 5, 6, 7, 8, 9
    _hat(S, P, r0, r1, r2)
    _hat(S, W, t0, t1, t2)
    _mm3(S, W, P, WP)
    _mm3(S, P, W, PW)
    _mm3(S, WP, W, WPW)
    _mm3(S, W, W, WW)
    _mm3(S, WW, P, WWP)
    _mm3(S, P, WW, PWW)
    _mm3(S, WPW, W, WPWW)
    _mm3(S, W, WPW, WWPW)
    for i in range(3):
        for j in range(3):
            S[10, i, j] = (
                (0.5 * S[P, i, j] + c1 * ((S[WP, i, j] + S[PW, i, j]) + S[WPW, i, j]))
                + c2 * ((S[WWP, i, j] + S[PWW, i, j]) - 3.0 * S[WPW, i, j])
            ) + c3 * (S[WPWW, i, j] + S[WWPW, i, j])


@jit
def se3_jr_inv(a, B, S):
    """``B = se3.jr_inv(a) = [[A, -A Q A], [0, A]]`` (6, 6); uses S[0..13]."""
    _so3_jr_inv(S, 11, a[3], a[4], a[5], 0, 1)  # A
    _q_left(S, -a[0], -a[1], -a[2], -a[3], -a[4], -a[5])  # Q = Q(-rho, -theta) in S[10]
    for i in range(3):
        for j in range(3):
            S[12, i, j] = -S[11, i, j]
    _mm3(S, 12, 10, 13)  # (-A) Q
    _mm3(S, 13, 11, 0)  # ((-A) Q) A
    for i in range(3):
        for j in range(3):
            B[i, j] = S[11, i, j]
            B[i + 3, j + 3] = S[11, i, j]
            B[i, j + 3] = S[0, i, j]
            B[i + 3, j] = 0.0


@jit
def _so3_exp(S, z, w0, w1, w2, tw, tww):
    """``S[z] = so3.exp(w) = I + a [w]x + b [w]x^2``."""
    theta = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    tt = theta * theta
    if theta < SO3_SMALL:
        a = 1.0 - tt / 6.0
        b = 0.5 - tt / 24.0
    else:
        a = math.sin(theta) / theta
        sh = math.sin(0.5 * theta)
        b = 2.0 * (sh * sh) / (theta * theta)
    _hat(S, tw, w0, w1, w2)
    _mm3(S, tw, tw, tww)
    for i in range(3):
        for j in range(3):
            e = 1.0 if i == j else 0.0
            S[z, i, j] = (e + a * S[tw, i, j]) + b * S[tww, i, j]


@jit
def _so3_jr(S, z, w0, w1, w2, tw, tww):
    """``S[z] = so3.jr(w) = I - b [w]x + c [w]x^2``."""
    theta = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    tt = theta * theta
    if theta < SO3_SMALL:
        b = 0.5 - tt / 24.0
        c = 1.0 / 6.0 - tt / 120.0
    else:
        sh = math.sin(0.5 * theta)
        b = 2.0 * (sh * sh) / (theta * theta)
        c = (theta - math.sin(theta)) / (theta * theta * theta)
    _hat(S, tw, w0, w1, w2)
    _mm3(S, tw, tw, tww)
    for i in range(3):
        for j in range(3):
            e = 1.0 if i == j else 0.0
            S[z, i, j] = (e - b * S[tw, i, j]) + c * S[tww, i, j]


@jit
def _se3_exp(d, T, S):
    """``T = se3.exp(d)`` (4, 4); uses S[0..3]."""
    _so3_exp(S, 0, d[3], d[4], d[5], 2, 3)
    _so3_jr(S, 1, -d[3], -d[4], -d[5], 2, 3)  # Jl(theta) = Jr(-theta)
    for i in range(3):
        for j in range(3):
            T[i, j] = S[0, i, j]
        T[i, 3] = S[1, i, 0] * d[0] + S[1, i, 1] * d[1] + S[1, i, 2] * d[2]
        T[3, i] = 0.0
    T[3, 3] = 1.0


@jit
def inv_compose(P, X, M, n):
    """``M = inverse(P) @ X`` for homogeneous (n, n) matrices (n = 3 or 4), with the
    inverse built as ``[[R^T, -R^T t], [0, 1]]`` as in agent.lie."""
    k = n - 1
    for i in range(n):
        ti = 0.0
        if i < k:
            s = 0.0
            for q in range(k):
                s += P[q, i] * P[q, k]
            ti = -s
        for j in range(n):
            if i < k:
                s = 0.0
                for q in range(k):
                    s += P[q, i] * X[q, j]
                s += ti * X[k, j]
            else:
                s = 0.0
                for q in range(k):
                    s += 0.0 * X[q, j]
                s += X[k, j]
            M[i, j] = s


@jit
def _se2_ab(th):
    """``se2._ab``: a = sin(t)/t, b = (1 - cos t)/t."""
    if abs(th) < SE2_SMALL:
        return 1.0 - th * th / 6.0, th / 2.0 - th**3.0 / 24.0
    sh = math.sin(0.5 * th)
    return math.sin(th) / th, 2.0 * (sh * sh) / th


@jit
def se2_log(M, a):
    """``se2.log`` of M (3, 3) into a (3,)."""
    th = math.atan2(M[1, 0], M[0, 0])
    aa, bb = _se2_ab(th)
    det = aa * aa + bb * bb
    v00 = aa / det
    v01 = bb / det
    v10 = -bb / det
    v11 = aa / det
    a[0] = v00 * M[0, 2] + v01 * M[1, 2]
    a[1] = v10 * M[0, 2] + v11 * M[1, 2]
    a[2] = th


@jit
def _se2_jr(xi, J):
    r1 = xi[0]
    r2 = xi[1]
    th = xi[2]
    aa, bb = _se2_ab(th)
    t2 = th * th
    if abs(th) < SE2_MID:
        tms = th * ((1.0 / 6.0 - t2 / 120.0) + t2 * t2 / 5040.0)
    else:
        tms = (th - math.sin(th)) / (th * th)
    if abs(th) < SE2_SMALL:
        omc = 0.5 - t2 / 24.0
    else:
        sh = math.sin(0.5 * th)
        omc = 2.0 * (sh * sh) / (th * th)
    J[0, 0] = aa
    J[0, 1] = bb
    J[0, 2] = r1 * tms - r2 * omc
    J[1, 0] = -bb
    J[1, 1] = aa
    J[1, 2] = r1 * omc + r2 * tms
    J[2, 0] = 0.0
    J[2, 1] = 0.0
    J[2, 2] = 1.0


@jit
def se2_jr_inv(xi, B, A, piv):
    """``se2.jr_inv = inv(jr)``: LU with partial pivoting against the identity (what
    ``np.linalg.inv`` does). Returns 1 if singular."""
    _se2_jr(xi, A)
    for i in range(3):
        for j in range(3):
            B[i, j] = 1.0 if i == j else 0.0
    if lu_factor(A, piv, 3):
        return 1
    lu_solve(A, piv, 3, B, 3)
    return 0


@jit
def _se2_exp(d, T):
    th = d[2]
    aa, bb = _se2_ab(th)
    c = math.cos(th)
    s = math.sin(th)
    T[0, 0] = c
    T[0, 1] = -s
    T[1, 0] = s
    T[1, 1] = c
    T[0, 2] = aa * d[0] + -bb * d[1]
    T[1, 2] = bb * d[0] + aa * d[1]
    T[2, 0] = 0.0
    T[2, 1] = 0.0
    T[2, 2] = 1.0


@jit
def se3_jr_inv_kernel(a, B):
    S = np.empty((14, 3, 3))
    for b in range(a.shape[0]):
        se3_jr_inv(a[b], B[b], S)
    return 0


@jit
def se2_jr_inv_kernel(a, B):
    A = np.empty((3, 3))
    piv = np.empty(3, np.int64)
    bad = 0
    for b in range(a.shape[0]):
        bad += se2_jr_inv(a[b], B[b], A, piv)
    return bad


@jit
def se3_minus_kernel(Y, X, a):
    """``a = Y (-) X = Log(X^-1 Y)``."""
    S = np.empty((3, 3, 3))
    M = np.empty((4, 4))
    for b in range(Y.shape[0]):
        inv_compose(X[b], Y[b], M, 4)
        se3_log(M, a[b], S)
    return 0


@jit
def se2_minus_kernel(Y, X, a):
    M = np.empty((3, 3))
    for b in range(Y.shape[0]):
        inv_compose(X[b], Y[b], M, 3)
        se2_log(M, a[b])
    return 0


@jit
def plus_kernel(X, d, out):
    """``out = X Exp(d)`` for SE(3) (X (n, 4, 4), d (n, 6)) or SE(2) ((n, 3, 3), (n, 3))."""
    n = X.shape[1]
    S = np.empty((4, 3, 3))
    E = np.empty((n, n))
    for b in range(X.shape[0]):
        if n == 4:
            _se3_exp(d[b], E, S)
        else:
            _se2_exp(d[b], E)
        mm(X[b], E, out[b], n, n, n)
    return 0


def _f64(a) -> np.ndarray:
    return np.require(a, np.float64, ("C", "W"))


def jr_inv(dim: int, a: np.ndarray) -> np.ndarray:
    """``se3.jr_inv`` (dim 6) or ``se2.jr_inv`` (dim 3) of a (n, dim) batch."""
    a = _f64(a)
    B = np.empty(a.shape + (dim,))
    if dim == 6:
        se3_jr_inv_kernel(a, B)
    elif se2_jr_inv_kernel(a, B):
        raise np.linalg.LinAlgError("Singular matrix")
    return B


def minus(dim: int, Y: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``Y (-) X = Log(X^-1 Y)`` for SE(3) (dim 6) or SE(2) (dim 3), (n, k, k) batches."""
    Y, X = _f64(Y), _f64(X)
    a = np.empty((Y.shape[0], dim))
    (se3_minus_kernel if dim == 6 else se2_minus_kernel)(Y, X, a)
    return a


def plus(X: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``X Exp(d)`` for SE(3) ((n, 4, 4), (n, 6)) or SE(2) ((n, 3, 3), (n, 3))."""
    X, d = _f64(X), _f64(d)
    out = np.empty_like(X)
    plus_kernel(X, d, out)
    return out

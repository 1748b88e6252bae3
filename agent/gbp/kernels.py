"""Numba kernels for the hot paths of :mod:`agent.gbp.gaussian` (and a few neighbours).

Every kernel is a scalar loop over a batch of small matrices, compiled once with
``cache=True`` (``python -m agent.warmup`` fills the cache; ``NUMBA_CACHE_DIR`` moves it).
They follow the numpy reference of :mod:`agent.gbp.gaussian` and :mod:`agent.lie` operation
by operation -- same jitter, same Taylor branches, same order of the elementwise steps,
LU with partial pivoting as LAPACK -- so the two agree to rounding on well-conditioned
inputs (~1e-15 relative; BLAS/LAPACK may sum in another order or use FMA, and numpy may
use SVML for sin/pow, so not bitwise). On rank-deficient blocks they agree as closely as
any two LU implementations can (~eps * condition; see tests/test_kernels.py).

Determinism: element ``b`` of a batch is computed from element ``b`` of the inputs only,
by the same code (no reductions across the batch, ``fastmath=False`` so no reassociation
or FMA contraction, scratch buffers fully overwritten before use). Hence its result is
bitwise the same whatever the batch size or its position in the batch: a robot's
arithmetic is identical in a shared in-process graph and in its own process.

Conventions: all arrays are C-contiguous float64 with the batch as the first axis; the
thin wrappers in :mod:`agent.gbp.gaussian` reshape and make them contiguous. Kernels
that solve linear systems return the number of exactly singular systems (the wrapper
raises ``LinAlgError`` as ``np.linalg.solve`` would).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# Jitter of :func:`agent.gbp.gaussian.regularised` (defined here because numba freezes
# globals at compile time and the cache is keyed on this file).
JITTER = 1e-9  # relative, per diagonal element
JITTER_ABS = 1e-12

# Taylor thresholds of agent.lie (kept equal to so3._SMALL, so3.jr_inv's 1e-3, se3._SMALL,
# se2._SMALL and se2.jr's 1e-2; tests/test_kernels.py checks they match).
SO3_SMALL = 1e-5
SO3_JRINV_SMALL = 1e-3
SO3_LOG_NEAR_PI = -0.99
SE3_SMALL = 1e-2
SE2_SMALL = 1e-5
SE2_MID = 1e-2

_jit = nb.njit(cache=True, fastmath=False, error_model="numpy", nogil=True)
# Inlined into the caller's IR: a literal size at the call site becomes a constant, so
# LLVM fully unrolls the small loops (bitwise the same arithmetic, ~1.5-2x faster).
_jit_inline = nb.njit(cache=True, fastmath=False, error_model="numpy", nogil=True, inline="always")


# ------------------------------------------------------------------------------------
# Small dense linear algebra on (sub-)arrays


@_jit_inline
def _lu_factor(A, piv, n):
    """In-place LU with partial pivoting (as LAPACK/OpenBLAS dgetf2: first largest |pivot|,
    full row swaps, column scaled by the reciprocal pivot). Returns 1 if a pivot is
    exactly zero (singular), else 0."""
    for j in range(n):
        p = j
        amax = abs(A[j, j])
        for i in range(j + 1, n):
            v = abs(A[i, j])
            if v > amax:
                amax = v
                p = i
        piv[j] = p
        if A[p, j] == 0.0:
            return 1
        if p != j:
            for c in range(n):
                t = A[j, c]
                A[j, c] = A[p, c]
                A[p, c] = t
        rd = 1.0 / A[j, j]
        for i in range(j + 1, n):
            A[i, j] = A[i, j] * rd
        for i in range(j + 1, n):
            lij = A[i, j]
            for c in range(j + 1, n):
                A[i, c] = A[i, c] - lij * A[j, c]
    return 0


@_jit_inline
def _lu_solve(A, piv, n, B, m):
    """Solve in place ``B[:n, :m] <- A^-1 B`` with the factors of :func:`_lu_factor`.

    Loops run over the right-hand sides innermost (independent, so vectorisable); each
    entry still sees the textbook order ``b_i - sum_k a_ik x_k`` with k ascending, then a
    product with the reciprocal diagonal (as OpenBLAS's trsm kernels)."""
    for j in range(n):
        p = piv[j]
        if p != j:
            for c in range(m):
                t = B[j, c]
                B[j, c] = B[p, c]
                B[p, c] = t
    for i in range(1, n):
        for k in range(i):
            lik = A[i, k]
            for c in range(m):
                B[i, c] = B[i, c] - lik * B[k, c]
    for i in range(n - 1, -1, -1):
        for k in range(i + 1, n):
            uik = A[i, k]
            for c in range(m):
                B[i, c] = B[i, c] - uik * B[k, c]
        rd = 1.0 / A[i, i]
        for c in range(m):
            B[i, c] = B[i, c] * rd


@_jit_inline
def _regularise_diag(A, n):
    """``A + diag(JITTER |diag A| + JITTER_ABS)`` in place (as ``gaussian.regularised``)."""
    for i in range(n):
        A[i, i] = A[i, i] + (JITTER * abs(A[i, i]) + JITTER_ABS)


# Products accumulate each output as ``((0 + x_0) + x_1) + ...`` (q ascending) with the
# output index innermost, which LLVM may vectorise without reassociating anything.


@_jit_inline
def _mm(A, B, C, n, k, m):
    """``C[:n, :m] = A[:n, :k] @ B[:k, :m]``."""
    for i in range(n):
        for j in range(m):
            C[i, j] = 0.0
        for q in range(k):
            a = A[i, q]
            for j in range(m):
                C[i, j] += a * B[q, j]


@_jit_inline
def _mtm(A, B, C, n, k, m):
    """``C[:n, :m] = A[:k, :n]^T @ B[:k, :m]``."""
    for i in range(n):
        for j in range(m):
            C[i, j] = 0.0
        for q in range(k):
            a = A[q, i]
            for j in range(m):
                C[i, j] += a * B[q, j]


@_jit_inline
def _mtv(A, x, y, n, k):
    """``y[:n] = A[:k, :n]^T @ x[:k]``."""
    for i in range(n):
        y[i] = 0.0
    for q in range(k):
        xq = x[q]
        for i in range(n):
            y[i] += A[q, i] * xq


# ------------------------------------------------------------------------------------
# Schur complement, solve


@_jit_inline
def _schur(L, e, keep, out, nk, no, sub_lam, sub_eta, do_sub, A, Bm, piv, acc, eta_m, lam_m):
    """One Schur complement of ``(L, e)`` onto ``keep`` (nk) given ``out`` (no), as
    ``gaussian.marginal``. Returns 1 if the jittered eliminated block is singular.

    With ``do_sub``, the keep block is first reduced by ``(sub_lam, sub_eta)`` (a slot's own
    incoming message), exactly as ``lk[keep, keep] -= sub_lam`` on a copy would."""
    for i in range(no):
        oi = out[i]
        for j in range(no):
            A[i, j] = L[oi, out[j]]
        for c in range(nk):
            Bm[i, c] = L[keep[c], oi]
        Bm[i, nk] = e[oi]
    _regularise_diag(A, no)
    if _lu_factor(A, piv, no):
        return 1
    _lu_solve(A, piv, no, Bm, nk + 1)
    for r in range(nk):
        kr = keep[r]
        # acc = L_ko[r] @ [sol_lam, sol_eta], each entry summed over i ascending
        for c in range(nk + 1):
            acc[c] = 0.0
        for i in range(no):
            l_ri = L[kr, out[i]]
            for c in range(nk + 1):
                acc[c] += l_ri * Bm[i, c]
        for c in range(nk):
            lkk = L[kr, keep[c]]
            if do_sub:
                lkk = lkk - sub_lam[r, c]
            lam_m[r, c] = lkk - acc[c]
        ek = e[kr]
        if do_sub:
            ek = ek - sub_eta[r]
        eta_m[r] = ek - acc[nk]
    for r in range(nk):
        for c in range(r, nk):
            v = 0.5 * (lam_m[r, c] + lam_m[c, r])
            lam_m[r, c] = v
            lam_m[c, r] = v
    return 0


@_jit
def _schur_sized(L, e, keep, out, sub_lam, sub_eta, do_sub, A, Bm, piv, acc, eta_m, lam_m):
    """:func:`_schur` with constant sizes for the engine's common blocks: (kept,
    eliminated) = (6, 6), (6, 12), (6, any), (3, any); generic otherwise. (Each
    specialisation costs ~2 s of compile time; these measured 1.4-1.8x.)"""
    nk = keep.shape[0]
    no = out.shape[0]
    if nk == 6:
        if no == 6:
            return _schur(
                L, e, keep, out, 6, 6, sub_lam, sub_eta, do_sub, A, Bm, piv, acc, eta_m, lam_m
            )
        if no == 12:
            return _schur(
                L, e, keep, out, 6, 12, sub_lam, sub_eta, do_sub, A, Bm, piv, acc, eta_m, lam_m
            )
        return _schur(
            L, e, keep, out, 6, no, sub_lam, sub_eta, do_sub, A, Bm, piv, acc, eta_m, lam_m
        )
    if nk == 3:
        return _schur(
            L, e, keep, out, 3, no, sub_lam, sub_eta, do_sub, A, Bm, piv, acc, eta_m, lam_m
        )
    return _schur(L, e, keep, out, nk, no, sub_lam, sub_eta, do_sub, A, Bm, piv, acc, eta_m, lam_m)


@_jit
def _wrap_indices(ix, D):
    """Indices in [0, D) (negative ones wrapped, as numpy), or an empty array if any is
    out of range (the kernels do no bounds checks)."""
    r = np.empty(ix.shape[0], np.int64)
    for i in range(ix.shape[0]):
        v = ix[i] + D if ix[i] < 0 else ix[i]
        if v < 0 or v >= D:
            return np.empty(0, np.int64), False
        r[i] = v
    return r, True


@_jit
def marginal_kernel(lam, eta, keep, out, eta_m, lam_m):
    """Batched :func:`_schur`: lam (n, D, D), eta (n, D), index arrays keep and out;
    writes eta_m (n, |keep|) and lam_m (n, |keep|, |keep|). Returns #singular, or -1 if
    an index is out of range."""
    D = lam.shape[2]
    keep, ok_k = _wrap_indices(keep, D)
    out, ok_o = _wrap_indices(out, D)
    if not (ok_k and ok_o) or eta.shape[1] != D or lam.shape[1] != D:
        return -1
    no = out.shape[0]
    nk = keep.shape[0]
    A = np.empty((max(no, 1), max(no, 1)))
    Bm = np.empty((max(no, 1), nk + 1))
    piv = np.empty(max(no, 1), np.int64)
    acc = np.empty(nk + 1)
    dummy_l = np.zeros((1, 1))
    dummy_e = np.zeros(1)
    no_sub = nk < 0  # False, as a runtime bool: one compilation of _schur_sized for both kernels
    bad = 0
    for b in range(lam.shape[0]):
        bad += _schur_sized(
            lam[b], eta[b], keep, out, dummy_l, dummy_e, no_sub, A, Bm, piv, acc, eta_m[b], lam_m[b]
        )
    return bad


@_jit
def factor_messages_kernel(lam_j, eta_j, in_lam, in_eta, offs, eta_out, lam_out):
    """All outgoing messages of a k-slot factor in one pass (k >= 2).

    ``lam_j``/``eta_j`` (n, D, D)/(n, D): the joint including every slot's incoming
    message; ``in_lam[s]``/``in_eta[s]`` (n, d_s, d_s)/(n, d_s): slot s's incoming message;
    ``offs`` (k+1,): slot offsets. For slot s: subtract its incoming block from the joint,
    then Schur onto the slot. Writes ``eta_out[s]``, ``lam_out[s]``. Returns #singular."""
    k = offs.shape[0] - 1
    D = offs[k]
    dmax = 0
    for s in range(k):
        dmax = max(dmax, offs[s + 1] - offs[s])
    A = np.empty((D, D))
    Bm = np.empty((D, dmax + 1))
    piv = np.empty(D, np.int64)
    acc = np.empty(dmax + 1)
    keeps = np.empty((k, dmax), np.int64)
    outs = np.empty((k, D), np.int64)
    for s in range(k):
        o0 = offs[s]
        o1 = offs[s + 1]
        for i in range(o1 - o0):
            keeps[s, i] = o0 + i
        j = 0
        for i in range(D):
            if i < o0 or i >= o1:
                outs[s, j] = i
                j += 1
    sub = k > 0  # True, as a runtime bool (see marginal_kernel)
    bad = 0
    for b in range(lam_j.shape[0]):
        for s in range(k):
            ds = offs[s + 1] - offs[s]
            bad += _schur_sized(
                lam_j[b],
                eta_j[b],
                keeps[s, :ds],
                outs[s, : D - ds],
                in_lam[s][b],
                in_eta[s][b],
                sub,
                A,
                Bm,
                piv,
                acc,
                eta_out[s][b],
                lam_out[s][b],
            )
    return bad


@_jit_inline
def _solve_one(lam, eta, x, D, A, Bm, piv):
    for i in range(D):
        for j in range(D):
            A[i, j] = lam[i, j]
        Bm[i, 0] = eta[i]
    _regularise_diag(A, D)
    if _lu_factor(A, piv, D):
        for i in range(D):
            x[i] = np.nan
        return 1
    _lu_solve(A, piv, D, Bm, 1)
    for i in range(D):
        x[i] = Bm[i, 0]
    return 0


@_jit
def solve_kernel(lam, eta, x):
    """``x[b] = regularised(lam[b])^-1 eta[b]``; lam (n, D, D). Returns #singular."""
    D = lam.shape[1]
    A = np.empty((D, D))
    Bm = np.empty((D, 1))
    piv = np.empty(D, np.int64)
    bad = 0
    for b in range(lam.shape[0]):
        if D == 6:
            bad += _solve_one(lam[b], eta[b], x[b], 6, A, Bm, piv)
        elif D == 3:
            bad += _solve_one(lam[b], eta[b], x[b], 3, A, Bm, piv)
        else:
            bad += _solve_one(lam[b], eta[b], x[b], D, A, Bm, piv)
    return bad


# ------------------------------------------------------------------------------------
# Factor joint: w J^T L J + lam I, -w J^T L r, plus the incoming messages


@_jit_inline
def _joint_one(J, L, Lr, wb, lb, m, D, lam_j, eta_j, T, Q, g):
    _mtm(J, L, T, D, m, m)
    _mm(T, J, Q, D, m, D)
    _mtv(J, Lr, g, D, m)
    lz = lb * 0.0
    for i in range(D):
        for j in range(D):
            lam_j[i, j] = wb * Q[i, j] + (lb if i == j else lz)
        eta_j[i] = -wb * g[i]


@_jit
def factor_joint_kernel(J, L, Lr, w, lam, lam_j, eta_j):
    """``lam_j = w ((J^T L) J) + lam I`` and ``eta_j = -w (J^T Lr)``; J (n, m, D)."""
    m = J.shape[1]
    D = J.shape[2]
    T = np.empty((D, m))
    Q = np.empty((D, D))
    g = np.empty(D)
    for b in range(J.shape[0]):
        Jb, Lb, rb, lj, ej = J[b], L[b], Lr[b], lam_j[b], eta_j[b]
        if m == 6 and D == 12:
            _joint_one(Jb, Lb, rb, w[b], lam[b], 6, 12, lj, ej, T, Q, g)
        elif m == 6 and D == 18:
            _joint_one(Jb, Lb, rb, w[b], lam[b], 6, 18, lj, ej, T, Q, g)
        elif m == 3:
            _joint_one(Jb, Lb, rb, w[b], lam[b], 3, D, lj, ej, T, Q, g)
        else:
            _joint_one(Jb, Lb, rb, w[b], lam[b], m, D, lj, ej, T, Q, g)
    return 0


@_jit
def energy_regulariser_kernel(L, r, prev, lam, up, down, eps, lam_max, robust, phi, Lr, E, w):
    """Per factor: ``Lr = L r``, ``E = r^T L r``; the eq. 11 regulariser (``lam`` times
    ``up`` if E rose by more than ``eps`` since ``prev``, else divided by ``down``; kept
    when ``prev`` is nan; capped at ``lam_max``), updated in place; the DCS weight
    ``w = min(1, 2 phi / (phi + E))^2`` when ``robust``, else 1. nan propagates as in the
    numpy reference (``np.minimum``)."""
    n, m = r.shape
    for b in range(n):
        for i in range(m):
            acc = 0.0
            for j in range(m):
                acc += L[b, i, j] * r[b, j]
            Lr[b, i] = acc
        e = 0.0
        for i in range(m):
            e += r[b, i] * Lr[b, i]
        E[b] = e
        lb = lam[b]
        p = prev[b]
        if not math.isnan(p):
            lb = lb * up if (e - p) > eps else lb / down
        if lb > lam_max:
            lb = lam_max
        lam[b] = lb
        if robust:
            sc = 2.0 * phi / (phi + e)
            if sc > 1.0:
                sc = 1.0
            w[b] = sc * sc
        else:
            w[b] = 1.0


@_jit
def add_blocks_kernel(lam_j, eta_j, in_lam, in_eta, offs):
    """``lam_j[:, sl_s, sl_s] += in_lam[s]``, ``eta_j[:, sl_s] += in_eta[s]`` in place."""
    k = offs.shape[0] - 1
    for b in range(lam_j.shape[0]):
        for s in range(k):
            o = offs[s]
            ds = offs[s + 1] - o
            Ls = in_lam[s][b]
            es = in_eta[s][b]
            for i in range(ds):
                for j in range(ds):
                    lam_j[b, o + i, o + j] = lam_j[b, o + i, o + j] + Ls[i, j]
                eta_j[b, o + i] = eta_j[b, o + i] + es[i]
    return 0


# ------------------------------------------------------------------------------------
# SO(3), SE(3), SE(2) scalar routines (same branches as agent.lie)
#
# 3x3 temporaries live in one scratch array ``S`` (k, 3, 3) addressed by index (views
# per element would cost reference counting); products accumulate in registers, in the
# order ``((0 + a_i0 b_0j) + a_i1 b_1j) + a_i2 b_2j``.


@_jit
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


@_jit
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


@_jit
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


@_jit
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


@_jit
def _se3_log(M, a, S):
    """``a = se3.log(M)`` = [rho, theta] for M (4, 4); uses S[0..2]."""
    _so3_log(M, a, 3)
    _so3_jr_inv(S, 2, -a[3], -a[4], -a[5], 0, 1)  # Jl^-1(theta) = Jr^-1(-theta)
    t0 = M[0, 3]
    t1 = M[1, 3]
    t2 = M[2, 3]
    for i in range(3):
        a[i] = S[2, i, 0] * t0 + S[2, i, 1] * t1 + S[2, i, 2] * t2


@_jit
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


@_jit
def _se3_jr_inv(a, B, S):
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


@_jit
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


@_jit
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


@_jit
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


@_jit
def _inv_compose(P, X, M, n):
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


@_jit
def _se2_ab(th):
    """``se2._ab``: a = sin(t)/t, b = (1 - cos t)/t."""
    if abs(th) < SE2_SMALL:
        return 1.0 - th * th / 6.0, th / 2.0 - th**3.0 / 24.0
    sh = math.sin(0.5 * th)
    return math.sin(th) / th, 2.0 * (sh * sh) / th


@_jit
def _se2_log(M, a):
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


@_jit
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


@_jit
def _se2_jr_inv(xi, B, A, piv):
    """``se2.jr_inv = inv(jr)``: LU with partial pivoting against the identity (what
    ``np.linalg.inv`` does). Returns 1 if singular."""
    _se2_jr(xi, A)
    for i in range(3):
        for j in range(3):
            B[i, j] = 1.0 if i == j else 0.0
    if _lu_factor(A, piv, 3):
        return 1
    _lu_solve(A, piv, 3, B, 3)
    return 0


@_jit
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


# ------------------------------------------------------------------------------------
# Transport of Gaussians between tangent spaces


@_jit_inline
def _transport_core(eta, lam, a, B, D, eta_out, lam_out, r, T):
    """``r = eta - lam a``; ``eta_out = B^T r``; ``lam_out = (B^T lam) B``."""
    for i in range(D):
        s = 0.0
        for q in range(D):
            s += lam[i, q] * a[q]
        r[i] = eta[i] - s
    _mtv(B, r, eta_out, D, D)
    _mtm(B, lam, T, D, D, D)
    _mm(T, B, lam_out, D, D, D)


@_jit
def transport_se3_kernel(point, eta, lam, X, eta_out, lam_out):
    """SE(3): ``a = Log(point^-1 X)``, ``B = Jr^-1(a)``; point, X (n, 4, 4)."""
    S = np.empty((14, 3, 3))
    M = np.empty((4, 4))
    a = np.empty(6)
    B = np.empty((6, 6))
    r = np.empty(6)
    T = np.empty((6, 6))
    for b in range(point.shape[0]):
        _inv_compose(point[b], X[b], M, 4)
        _se3_log(M, a, S)
        _se3_jr_inv(a, B, S)
        _transport_core(eta[b], lam[b], a, B, 6, eta_out[b], lam_out[b], r, T)
    return 0


@_jit
def transport_se2_kernel(point, eta, lam, X, eta_out, lam_out):
    """SE(2): ``a = Log(point^-1 X)``, ``B = Jr^-1(a)``; point, X (n, 3, 3)."""
    M = np.empty((3, 3))
    a = np.empty(3)
    B = np.empty((3, 3))
    A = np.empty((3, 3))
    piv = np.empty(3, np.int64)
    r = np.empty(3)
    T = np.empty((3, 3))
    bad = 0
    for b in range(point.shape[0]):
        _inv_compose(point[b], X[b], M, 3)
        _se2_log(M, a)
        bad += _se2_jr_inv(a, B, A, piv)
        _transport_core(eta[b], lam[b], a, B, 3, eta_out[b], lam_out[b], r, T)
    return bad


@_jit
def transport_rn_kernel(point, eta, lam, X, eta_out):
    """Euclidean: ``eta_out = eta - lam (X - point)`` (information unchanged)."""
    D = eta.shape[1]
    a = np.empty(D)
    for b in range(point.shape[0]):
        for i in range(D):
            a[i] = X[b, i] - point[b, i]
        for i in range(D):
            s = 0.0
            for q in range(D):
                s += lam[b, i, q] * a[q]
            eta_out[b, i] = eta[b, i] - s
    return 0


@_jit
def transport_by_step_kernel(eta, lam, B, d, seg, eta_out, lam_out):
    """``r = eta - lam d``, ``eta_out = B^T r``, ``lam_out = B^T lam B`` with ``B[seg[b]]``
    and ``d[seg[b]]`` for element b (``seg`` empty: element b uses B[b], d[b])."""
    D = eta.shape[1]
    r = np.empty(D)
    T = np.empty((D, D))
    use_seg = seg.shape[0] > 0
    for b in range(eta.shape[0]):
        g = seg[b] if use_seg else b
        if D == 6:
            _transport_core(eta[b], lam[b], d[g], B[g], 6, eta_out[b], lam_out[b], r, T)
        elif D == 3:
            _transport_core(eta[b], lam[b], d[g], B[g], 3, eta_out[b], lam_out[b], r, T)
        else:
            _transport_core(eta[b], lam[b], d[g], B[g], D, eta_out[b], lam_out[b], r, T)
    return 0


@_jit
def transport_by_step_rn_kernel(eta, lam, d, seg, eta_out):
    """Euclidean ``eta_out = eta - lam d[seg]``."""
    D = eta.shape[1]
    use_seg = seg.shape[0] > 0
    for b in range(eta.shape[0]):
        g = seg[b] if use_seg else b
        for i in range(D):
            s = 0.0
            for q in range(D):
                s += lam[b, i, q] * d[g, q]
            eta_out[b, i] = eta[b, i] - s
    return 0


# ------------------------------------------------------------------------------------
# Lie-group helpers the engine calls next to the transports (offered to agent.lie and
# agent.gbp.spaces: same results as se3.jr_inv/plus/minus, se2.jr_inv/plus/minus)


@_jit
def se3_jr_inv_kernel(a, B):
    S = np.empty((14, 3, 3))
    for b in range(a.shape[0]):
        _se3_jr_inv(a[b], B[b], S)
    return 0


@_jit
def se2_jr_inv_kernel(a, B):
    A = np.empty((3, 3))
    piv = np.empty(3, np.int64)
    bad = 0
    for b in range(a.shape[0]):
        bad += _se2_jr_inv(a[b], B[b], A, piv)
    return bad


@_jit
def se3_minus_kernel(Y, X, a):
    """``a = Y (-) X = Log(X^-1 Y)``."""
    S = np.empty((3, 3, 3))
    M = np.empty((4, 4))
    for b in range(Y.shape[0]):
        _inv_compose(X[b], Y[b], M, 4)
        _se3_log(M, a[b], S)
    return 0


@_jit
def se2_minus_kernel(Y, X, a):
    M = np.empty((3, 3))
    for b in range(Y.shape[0]):
        _inv_compose(X[b], Y[b], M, 3)
        _se2_log(M, a[b])
    return 0


@_jit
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
        _mm(X[b], E, out[b], n, n, n)
    return 0


# ------------------------------------------------------------------------------------
# Counter-based uniforms (agent.gbp.keys.uniform): splitmix64 finaliser, wrapping uint64

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_G = np.uint64(0x9E3779B97F4A7C15)
_H0 = np.uint64(0x243F6A8885A308D3)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)


@_jit
def uniform_kernel(rows, scal, which, out):
    """``keys.uniform`` over n elements: part p is ``scal[p]`` if ``which[p] < 0``, else
    ``rows[which[p], b]`` (uint64 bit patterns of the int64 inputs)."""
    k = which.shape[0]
    for b in range(out.shape[0]):
        h = _H0
        for p in range(k):
            v = scal[p] if which[p] < 0 else rows[which[p], b]
            x = h ^ (v + _G)
            x = x ^ (x >> _S30)
            x = x * _M1
            x = x ^ (x >> _S27)
            x = x * _M2
            h = x ^ (x >> _S31)
        out[b] = np.float64(h >> _S11) * (1.0 / 9007199254740992.0)
    return 0


# ------------------------------------------------------------------------------------
# Python entry points of the Lie-group and hashing kernels (drop-ins for se3.jr_inv,
# se2.jr_inv, Space.local, Space.retract and keys.uniform on (n, ...) batches)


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


def _u64(x: np.ndarray) -> np.ndarray:
    """``x.astype(np.uint64)`` (wrapping, as keys.uniform); a free view for int64."""
    return x.view(np.uint64) if x.dtype == np.int64 else x.astype(np.uint64)


def uniform(*parts) -> np.ndarray:
    """``keys.uniform`` (bitwise): a uniform in [0, 1) that is a pure function of the
    integer parts (scalars or arrays, broadcast)."""
    arrs = [np.asarray(p) for p in parts]
    k = len(arrs)
    which = np.full(k, -1, np.int64)
    scal = np.zeros(k, np.uint64)
    vec = []
    for i, x in enumerate(arrs):
        if x.ndim == 0:
            scal[i] = x.astype(np.uint64)
        else:
            which[i] = len(vec)
            vec.append(x)
    if not vec:
        out = np.empty(1)
        uniform_kernel(np.zeros((0, 1), np.uint64), scal, which, out)
        return out.reshape(())
    shape = vec[0].shape if len(vec) == 1 else np.broadcast_shapes(*[x.shape for x in vec])
    n = 1
    for d in shape:
        n *= d
    if len(vec) == 1:
        rows = np.require(_u64(vec[0]).reshape(1, n), np.uint64, ("C", "W"))
    else:
        rows = np.empty((len(vec), n), np.uint64)
        for j, x in enumerate(vec):
            rows[j] = _u64(np.broadcast_to(x, shape)).reshape(-1)
    out = np.empty(n)
    uniform_kernel(rows, scal, which, out)
    return out.reshape(shape)


_EDGE_WHICH = np.array([-1, 0, -1, -1, -1], np.int64)


def uniform_edges(seed: int, ekeys: np.ndarray, direction: int, step: int, it: int) -> np.ndarray:
    """``uniform(seed, ekeys, direction, step, it)`` for a 1-D int64 key vector: the
    dropout draw of every edge, without the general entry point's broadcasting."""
    if not -(2**63) <= seed < 2**63:
        return uniform(seed, ekeys, direction, step, it)
    rows = np.ascontiguousarray(ekeys, dtype=np.int64).view(np.uint64).reshape(1, -1)
    scal = np.array([seed, 0, direction, step, it], dtype=np.int64).view(np.uint64)
    out = np.empty(rows.shape[1])
    uniform_kernel(rows, scal, _EDGE_WHICH, out)
    return out

"""Small dense linear algebra on batches: LU solves, Schur complements, factor joints.

Each kernel loops over a batch of small matrices (see docs/design/kernels.md for the
conventions: C-contiguous float64, batch first, element ``b`` computed from element ``b``
only, so results are bitwise independent of batch size and position). Solvers return the
number of exactly singular systems.
"""

from __future__ import annotations

import math

import numpy as np

from agent.kernels import jit, jit_inline

# Jitter of :func:`agent.gbp.gaussian.regularised` (numba freezes globals at compile time).
JITTER = 1e-9  # relative, per diagonal element
JITTER_ABS = 1e-12


@jit_inline
def lu_factor(A, piv, n):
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


@jit_inline
def lu_solve(A, piv, n, B, m):
    """Solve in place ``B[:n, :m] <- A^-1 B`` with the factors of :func:`lu_factor`.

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


@jit_inline
def _regularise_diag(A, n):
    """``A + diag(JITTER |diag A| + JITTER_ABS)`` in place (as ``gaussian.regularised``)."""
    for i in range(n):
        A[i, i] = A[i, i] + (JITTER * abs(A[i, i]) + JITTER_ABS)


@jit_inline
def mm(A, B, C, n, k, m):
    """``C[:n, :m] = A[:n, :k] @ B[:k, :m]``."""
    for i in range(n):
        for j in range(m):
            C[i, j] = 0.0
        for q in range(k):
            a = A[i, q]
            for j in range(m):
                C[i, j] += a * B[q, j]


@jit_inline
def mtm(A, B, C, n, k, m):
    """``C[:n, :m] = A[:k, :n]^T @ B[:k, :m]``."""
    for i in range(n):
        for j in range(m):
            C[i, j] = 0.0
        for q in range(k):
            a = A[q, i]
            for j in range(m):
                C[i, j] += a * B[q, j]


@jit_inline
def mtv(A, x, y, n, k):
    """``y[:n] = A[:k, :n]^T @ x[:k]``."""
    for i in range(n):
        y[i] = 0.0
    for q in range(k):
        xq = x[q]
        for i in range(n):
            y[i] += A[q, i] * xq


@jit_inline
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
    if lu_factor(A, piv, no):
        return 1
    lu_solve(A, piv, no, Bm, nk + 1)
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


@jit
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


@jit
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


@jit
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


@jit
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


@jit_inline
def _solve_one(lam, eta, x, D, A, Bm, piv):
    for i in range(D):
        for j in range(D):
            A[i, j] = lam[i, j]
        Bm[i, 0] = eta[i]
    _regularise_diag(A, D)
    if lu_factor(A, piv, D):
        for i in range(D):
            x[i] = np.nan
        return 1
    lu_solve(A, piv, D, Bm, 1)
    for i in range(D):
        x[i] = Bm[i, 0]
    return 0


@jit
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


@jit_inline
def _joint_one(J, L, Lr, wb, lb, m, D, lam_j, eta_j, T, Q, g):
    mtm(J, L, T, D, m, m)
    mm(T, J, Q, D, m, D)
    mtv(J, Lr, g, D, m)
    lz = lb * 0.0
    for i in range(D):
        for j in range(D):
            lam_j[i, j] = wb * Q[i, j] + (lb if i == j else lz)
        eta_j[i] = -wb * g[i]


@jit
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


@jit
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


@jit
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

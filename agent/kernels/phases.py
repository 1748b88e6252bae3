"""The two phases of a GBP iteration as one compiled call each (:mod:`agent.gbp.graph`).

:func:`factor_phase` runs the factor phase of one factor block: per factor, gather its
incoming variable-to-factor messages, linearise (:func:`agent.kernels.factors` or a
precomputed numpy linearisation), energy, adaptive regulariser (eq. 11) and DCS weight,
the joint, one Schur complement per slot (eq. 3), the factor-to-variable messages, and
their delivery on local edges (keyed dropout). :func:`variable_phase` runs the variable
phase of one variable space: per variable, transport its incoming factor-to-variable
messages to its point, sum them (eq. 1) in numpy's ``add.reduceat`` order, step
``X <- X (+) Lambda^-1 eta``, transport belief and messages to the new point, send belief
minus each message (eq. 2) and deliver on local edges.

Both reproduce the numpy engine (:mod:`agent.gbp.reference`) operation by operation:
bitwise with a precomputed linearisation (``tests/test_phases.py``). Each element
(factor, variable) writes only its own edges, so the ``*_parallel`` variants (numba
``prange`` over chunks) give bitwise the results of the serial ones for any thread count.

Edge-store columns arrive as tuples over the factor's slots, padded to :data:`KMAX`
entries (one compiled signature for every factor type); points flattened to rows.
"""

from __future__ import annotations

import numpy as np
from numba import prange

from agent.kernels import _njit, jit, jit_inline
from agent.kernels import factors as F
from agent.kernels.lie import (
    _se2_exp,
    _se3_exp,
    inv_compose,
    se2_jr_inv,
    se2_log,
    se3_jr_inv,
    se3_log,
)
from agent.kernels.linalg import _joint_one, _schur_sized, _solve_one, mm
from agent.kernels.rng import uniform5
from agent.kernels.transport import _transport_core

KMAX = 4  # slots of a factor the kernels take (more: the numpy engine)
CMAX = 6  # per-instance constants of a factor the kernels take
F2V, V2F = 0, 1
CHUNK = 64  # elements per parallel task

jit_parallel = _njit(parallel=True)


# ------------------------------------------------------------------ factor phase
@jit_inline
def _energy(L, r, m, prev, lb, up, down, eps, lam_max, robust, phi, Lr):
    """``energy_regulariser_kernel`` for one factor: returns (E, new lambda, DCS w)."""
    for i in range(m):
        acc = 0.0
        for j in range(m):
            acc += L[i, j] * r[j]
        Lr[i] = acc
    e = 0.0
    for i in range(m):
        e += r[i] * Lr[i]
    if not np.isnan(prev):
        lb = lb * up if (e - prev) > eps else lb / down
    if lb > lam_max:
        lb = lam_max
    w = 1.0
    if robust:
        sc = 2.0 * phi / (phi + e)
        if sc > 1.0:
            sc = 1.0
        w = sc * sc
    return e, lb, w


@jit
def _joint(J, L, Lr, w, lb, m, D, lam_j, eta_j, T, Q, g):
    """``factor_joint_kernel``'s dispatch on the engine's common sizes."""
    if m == 6 and D == 12:
        _joint_one(J, L, Lr, w, lb, 6, 12, lam_j, eta_j, T, Q, g)
    elif m == 6 and D == 18:
        _joint_one(J, L, Lr, w, lb, 6, 18, lam_j, eta_j, T, Q, g)
    elif m == 3:
        _joint_one(J, L, Lr, w, lb, 3, D, lam_j, eta_j, T, Q, g)
    else:
        _joint_one(J, L, Lr, w, lb, m, D, lam_j, eta_j, T, Q, g)


@jit_inline
def _linearise(code, ints, groups, dims, offs, k, m, b, erow, C, pts, rpre, Jpre, pre_row, r, J, W):
    """Residual and Jacobian of factor ``b`` (see :mod:`agent.kernels.factors`)."""
    if code == F.NUMPY:
        row = pre_row[b]
        for i in range(m):
            r[i] = rpre[row, i]
            for j in range(J.shape[1]):
                J[i, j] = Jpre[row, i, j]
        return 0
    if code == F.PRIOR:
        return F.lin_prior(groups[0], dims[0], pts[0][erow[0]], C[0][b], r, J, W)
    if code == F.BETWEEN:
        return F.lin_between(groups[0], dims[0], pts[0][erow[0]], pts[1][erow[1]], C[0][b], r, J, W)
    fixed = ints[1] != 0
    if code == F.SENSOR_CALIB:
        T_BS = C[0][b] if fixed else pts[2][erow[min(2, k - 1)]]
        return F.lin_sensor_calib(
            groups[0], dims[0], pts[0][erow[0]], pts[1][erow[1]], T_BS, fixed, r, J, W
        )
    if code == F.MARKER_CALIB:
        t_BM = C[0][b] if fixed else pts[2][erow[min(2, k - 1)]]
        return F.lin_marker_calib(
            groups[1], dims[0], pts[0][erow[0]], pts[1][erow[1]], t_BM, fixed, r, J, W
        )
    if code == F.OBSERVES:
        landmark = ints[2] != 0
        mpt = C[1][b] if landmark else pts[1][erow[min(1, k - 1)]]
        return F.lin_observes(
            groups[0], ints[3], ints[0], pts[0][erow[0]], mpt, C[0][b], landmark, r, J, W
        )
    # MARGINAL
    return F.lin_marginal(groups, dims, offs, k, pts, erow, C, b, m, r, J, W)


@jit
def _factor_range(
    lo, hi, code, ints, groups, dims, offs, keeps, outs, edges, C, L, lam, Eprev, E, active,
    par, robust, u5, pint, pts, etas, lams, oks, o_pt, o_eta, o_lam, o_ok,
    i_pt, i_eta, i_lam, i_ok, remote, ekey, rpre, Jpre, pre_row,
):  # fmt: skip
    k = edges.shape[1]
    m = L.shape[1]
    D = offs[k]
    dmax = 0
    for s in range(k):
        dmax = max(dmax, dims[s])
    up, down, eps, lam_max, phi = par[0], par[1], par[2], par[3], par[4]
    W = F.work(D)
    r = np.empty(m)
    J = np.empty((m, D))
    Lr = np.empty(m)
    lam_j = np.empty((D, D))
    eta_j = np.empty(D)
    T = np.empty((D, m))
    Q = np.empty((D, D))
    g = np.empty(D)
    A = np.empty((D, D))
    Bm = np.empty((D, dmax + 1))
    piv = np.empty(D, np.int64)
    acc = np.empty(dmax + 1)
    erow = np.empty(KMAX, np.int64)
    sub = k > 0  # True, as a runtime bool (one compilation of _schur_sized)
    bad = 0
    for b in range(lo, hi):
        ok = True
        for s in range(k):
            erow[s] = edges[b, s]
            if not oks[s][erow[s]]:
                ok = False
        active[b] = ok
        if not ok:
            continue
        bad += _linearise(
            code, ints, groups, dims, offs, k, m, b, erow, C, pts, rpre, Jpre, pre_row, r, J, W
        )
        e, lb, w = _energy(L[b], r, m, Eprev[b], lam[b], up, down, eps, lam_max, robust, phi, Lr)
        lam[b] = lb
        Eprev[b] = e
        E[b] = e
        _joint(J, L[b], Lr, w, lb, m, D, lam_j, eta_j, T, Q, g)
        if k == 1:
            e0 = erow[0]
            ol = o_lam[0][e0]
            oe = o_eta[0][e0]
            for i in range(D):
                oe[i] = eta_j[i]
                for j in range(D):
                    ol[i, j] = lam_j[i, j]
        else:
            for s in range(k):  # add_blocks_kernel
                o = offs[s]
                ds = dims[s]
                Ls = lams[s][erow[s]]
                es = etas[s][erow[s]]
                for i in range(ds):
                    for j in range(ds):
                        lam_j[o + i, o + j] = lam_j[o + i, o + j] + Ls[i, j]
                    eta_j[o + i] = eta_j[o + i] + es[i]
            for s in range(k):  # factor_messages_kernel
                ds = dims[s]
                es_ = erow[s]
                bad += _schur_sized(
                    lam_j,
                    eta_j,
                    keeps[s, :ds],
                    outs[s, : D - ds],
                    lams[s][es_],
                    etas[s][es_],
                    sub,
                    A,
                    Bm,
                    piv,
                    acc,
                    o_eta[s][es_],
                    o_lam[s][es_],
                )
        for s in range(k):
            es_ = erow[s]
            o_pt[s][es_, :] = pts[s][es_, :]
            o_ok[s][es_] = True
            if remote[s][es_]:
                continue
            if pint > 0.0 and uniform5(u5, ekey[s][es_]) < pint:
                continue
            i_pt[s][es_, :] = pts[s][es_, :]
            i_eta[s][es_, :] = o_eta[s][es_, :]
            i_lam[s][es_, :, :] = o_lam[s][es_, :, :]
            i_ok[s][es_] = True
    return bad


@jit
def factor_phase(
    code, ints, groups, dims, offs, keeps, outs, edges, C, L, lam, Eprev, E, active,
    par, robust, u5, pint, pts, etas, lams, oks, o_pt, o_eta, o_lam, o_ok,
    i_pt, i_eta, i_lam, i_ok, remote, ekey, rpre, Jpre, pre_row,
):  # fmt: skip
    """The factor phase of one block (``n = edges.shape[0]`` factors). Per-slot tuples:
    ``pts/etas/lams/oks`` the incoming v2f messages, ``o_*`` the f2v messages sent,
    ``i_*`` their delivered copy (local edges), ``remote``, ``ekey`` (uint64). Writes
    ``lam``, ``Eprev``, ``E`` and ``active`` per factor. Returns #singular systems."""
    zero = edges.shape[0] * 0  # a runtime int: one compilation of _factor_range for both
    return _factor_range(
        zero, edges.shape[0], code, ints, groups, dims, offs, keeps, outs, edges, C, L, lam,
        Eprev, E, active, par, robust, u5, pint, pts, etas, lams, oks, o_pt, o_eta, o_lam,
        o_ok, i_pt, i_eta, i_lam, i_ok, remote, ekey, rpre, Jpre, pre_row,
    )  # fmt: skip


@jit_parallel
def factor_phase_parallel(
    code, ints, groups, dims, offs, keeps, outs, edges, C, L, lam, Eprev, E, active,
    par, robust, u5, pint, pts, etas, lams, oks, o_pt, o_eta, o_lam, o_ok,
    i_pt, i_eta, i_lam, i_ok, remote, ekey, rpre, Jpre, pre_row,
):  # fmt: skip
    """:func:`factor_phase` over chunks of :data:`CHUNK` factors in parallel."""
    n = edges.shape[0]
    nc = (n + CHUNK - 1) // CHUNK
    bad = np.zeros(nc, np.int64)
    for c in prange(nc):
        bad[c] = _factor_range(
            c * CHUNK, min(n, (c + 1) * CHUNK), code, ints, groups, dims, offs, keeps, outs,
            edges, C, L, lam, Eprev, E, active, par, robust, u5, pint, pts, etas, lams, oks,
            o_pt, o_eta, o_lam, o_ok, i_pt, i_eta, i_lam, i_ok, remote, ekey, rpre, Jpre,
            pre_row,
        )  # fmt: skip
    return bad.sum()


# ------------------------------------------------------------------ variable phase
@jit_inline
def _pairwise(buf, i0, n, c):
    """numpy's ``pairwise_sum`` (what ``np.add.reduce`` uses along a strided axis) of
    ``buf[i0:i0+n, c]`` for n <= 128: sequential below 8, else eight accumulators."""
    if n < 8:
        res = -0.0
        for i in range(n):
            res += buf[i0 + i, c]
        return res
    r0 = buf[i0, c]
    r1 = buf[i0 + 1, c]
    r2 = buf[i0 + 2, c]
    r3 = buf[i0 + 3, c]
    r4 = buf[i0 + 4, c]
    r5 = buf[i0 + 5, c]
    r6 = buf[i0 + 6, c]
    r7 = buf[i0 + 7, c]
    i = 8
    stop = n - (n % 8)
    while i < stop:
        r0 += buf[i0 + i, c]
        r1 += buf[i0 + i + 1, c]
        r2 += buf[i0 + i + 2, c]
        r3 += buf[i0 + i + 3, c]
        r4 += buf[i0 + i + 4, c]
        r5 += buf[i0 + i + 5, c]
        r6 += buf[i0 + i + 6, c]
        r7 += buf[i0 + i + 7, c]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += buf[i0 + i, c]
        i += 1
    return res


@jit
def _pairwise_big(buf, i0, n, c):
    """numpy's ``pairwise_sum`` for any n: halves (a multiple of 8 first) above 128."""
    if n <= 128:
        return _pairwise(buf, i0, n, c)
    n2 = n // 2
    n2 -= n2 % 8
    return _pairwise_big(buf, i0, n2, c) + _pairwise_big(buf, i0 + n2, n - n2, c)


@jit
def segment_sum(buf, j0, j1, out):
    """``np.add.reduceat`` of rows ``j0:j1`` of ``buf`` (n, w): the first row plus the
    pairwise sum of the rest, per column."""
    for c in range(buf.shape[1]):
        if j1 - j0 == 1:
            out[c] = buf[j0, c]
        else:
            n = j1 - j0 - 1
            rest = _pairwise(buf, j0 + 1, n, c) if n <= 128 else _pairwise_big(buf, j0 + 1, n, c)
            out[c] = buf[j0, c] + rest


@jit
def _solve(lam, eta, x, A, Bm, piv):
    """``solve_kernel``'s dispatch on the engine's common sizes, for one system."""
    D = lam.shape[0]
    if D == 6:
        return _solve_one(lam, eta, x, 6, A, Bm, piv)
    if D == 3:
        return _solve_one(lam, eta, x, 3, A, Bm, piv)
    return _solve_one(lam, eta, x, D, A, Bm, piv)


@jit
def _transport_to(g, d, pt, eta, lam, X, eo, lo, M, a, B, S, A3, piv, rr, T):
    """``transport`` of one message from its point ``pt`` to ``X`` (flat points)."""
    if g == F.G_RN:
        for i in range(d):
            a[i] = X[i] - pt[i]
        for i in range(d):
            s = 0.0
            for q in range(d):
                s += lam[i, q] * a[q]
            eo[i] = eta[i] - s
            for j in range(d):
                lo[i, j] = lam[i, j]
        return 0
    bad = 0
    if g == F.G_SE3:
        inv_compose(pt.reshape((4, 4)), X.reshape((4, 4)), M, 4)
        se3_log(M, a, S)
        se3_jr_inv(a, B, S)
        _transport_core(eta, lam, a, B, 6, eo, lo, rr, T)
    else:
        inv_compose(pt.reshape((3, 3)), X.reshape((3, 3)), M, 3)
        se2_log(M, a)
        bad += se2_jr_inv(a, B, A3, piv)
        _transport_core(eta, lam, a, B, 3, eo, lo, rr, T)
    return bad


@jit
def _by_step(g, d, eta, lam, B, dv, eo, lo, rr, T):
    """``transport_by_step`` of one message (``B = Jr^-1(d)``; R^n: ``eta - lam d``)."""
    if g == F.G_RN:
        for i in range(d):
            s = 0.0
            for q in range(d):
                s += lam[i, q] * dv[q]
            eo[i] = eta[i] - s
            for j in range(d):
                lo[i, j] = lam[i, j]
    elif d == 6:
        _transport_core(eta, lam, dv, B, 6, eo, lo, rr, T)
    elif d == 3:
        _transport_core(eta, lam, dv, B, 3, eo, lo, rr, T)
    else:
        _transport_core(eta, lam, dv, B, d, eo, lo, rr, T)


@jit
def _variable_range(
    lo_, hi_, g, o, starts, vseg, point, b_eta, b_lam, f_pt, f_eta, f_lam, f_ok,
    vo_pt, vo_eta, vo_lam, vo_ok, vi_pt, vi_eta, vi_lam, vi_ok, remote, has_factor, ekey,
    u5, pint, teta, tlam,
):  # fmt: skip
    d = b_eta.shape[1]
    P = point.shape[1]
    n = 4 if g == F.G_SE3 else 3
    M = np.empty((4, 4))
    E = np.empty((4, 4))
    a = np.empty(d)
    B = np.empty((d, d))
    S = np.empty((14, 3, 3))
    A3 = np.empty((3, 3))
    piv = np.empty(d, np.int64)
    rr = np.empty(d)
    T = np.empty((d, d))
    be = np.empty(d)
    bl = np.empty((d, d))
    dv = np.empty(d)
    be2 = np.empty(d)
    bl2 = np.empty((d, d))
    me = np.empty(d)
    ml = np.empty((d, d))
    Xn = np.empty(P)
    As = np.empty((d, d))
    Bs = np.empty((d, 1))
    tl2 = tlam.reshape((tlam.shape[0], d * d))
    bl_flat = bl.reshape(d * d)
    bad = 0
    for gi in range(lo_, hi_):
        j0 = starts[gi]
        j1 = starts[gi + 1]
        v = vseg[gi]
        X = point[v]
        for j in range(j0, j1):
            e = o[j]
            if f_ok[e]:
                bad += _transport_to(
                    g, d, f_pt[e], f_eta[e], f_lam[e], X, teta[j], tlam[j], M, a, B, S, A3,
                    piv, rr, T,
                )  # fmt: skip
            else:
                for i in range(d):
                    teta[j, i] = 0.0
                    for q in range(d):
                        tlam[j, i, q] = 0.0
        segment_sum(teta, j0, j1, be)
        segment_sum(tl2, j0, j1, bl_flat)
        bad += _solve(bl, be, dv, As, Bs, piv)
        if g == F.G_RN:
            for i in range(d):
                Xn[i] = X[i] + dv[i]
        else:
            Xm = X.reshape((n, n))
            if g == F.G_SE3:
                _se3_exp(dv, E, S)
                se3_jr_inv(dv, B, S)
            else:
                _se2_exp(dv, E)
                bad += se2_jr_inv(dv, B, A3, piv)
            mm(Xm, E, Xn.reshape((n, n)), n, n, n)
        _by_step(g, d, be, bl, B, dv, be2, bl2, rr, T)
        for i in range(P):
            point[v, i] = Xn[i]
        for i in range(d):
            b_eta[v, i] = be2[i]
            for q in range(d):
                b_lam[v, i, q] = bl2[i, q]
        for j in range(j0, j1):
            e = o[j]
            _by_step(g, d, teta[j], tlam[j], B, dv, me, ml, rr, T)
            for i in range(P):
                vo_pt[e, i] = Xn[i]
            for i in range(d):
                vo_eta[e, i] = be2[i] - me[i]
                for q in range(d):
                    vo_lam[e, i, q] = bl2[i, q] - ml[i, q]
            vo_ok[e] = True
            if remote[e] or not has_factor[e]:
                continue
            if pint > 0.0 and uniform5(u5, ekey[e]) < pint:
                continue
            vi_pt[e, :] = vo_pt[e, :]
            vi_eta[e, :] = vo_eta[e, :]
            vi_lam[e, :, :] = vo_lam[e, :, :]
            vi_ok[e] = True
    return bad


@jit
def variable_phase(
    g, o, starts, vseg, point, b_eta, b_lam, f_pt, f_eta, f_lam, f_ok,
    vo_pt, vo_eta, vo_lam, vo_ok, vi_pt, vi_eta, vi_lam, vi_ok, remote, has_factor, ekey,
    u5, pint, teta, tlam,
):  # fmt: skip
    """The variable phase of one space: ``o`` the edges with a local variable sorted by
    (variable, key), ``starts`` (segments + 1,) where each variable's edges start (the
    last entry ``len(o)``), ``vseg`` the variables; ``f_*`` the delivered f2v messages,
    ``vo_*`` the v2f messages sent, ``vi_*`` their delivered copy; ``teta``/``tlam``
    scratch of ``len(o)`` rows. Returns #singular systems."""
    zero = vseg.shape[0] * 0  # a runtime int (see factor_phase)
    return _variable_range(
        zero, vseg.shape[0], g, o, starts, vseg, point, b_eta, b_lam, f_pt, f_eta, f_lam, f_ok,
        vo_pt, vo_eta, vo_lam, vo_ok, vi_pt, vi_eta, vi_lam, vi_ok, remote, has_factor, ekey,
        u5, pint, teta, tlam,
    )  # fmt: skip


@jit_parallel
def variable_phase_parallel(
    g, o, starts, vseg, point, b_eta, b_lam, f_pt, f_eta, f_lam, f_ok,
    vo_pt, vo_eta, vo_lam, vo_ok, vi_pt, vi_eta, vi_lam, vi_ok, remote, has_factor, ekey,
    u5, pint, teta, tlam,
):  # fmt: skip
    """:func:`variable_phase` over chunks of :data:`CHUNK` variables in parallel."""
    n = vseg.shape[0]
    nc = (n + CHUNK - 1) // CHUNK
    bad = np.zeros(nc, np.int64)
    for c in prange(nc):
        bad[c] = _variable_range(
            c * CHUNK, min(n, (c + 1) * CHUNK), g, o, starts, vseg, point, b_eta, b_lam,
            f_pt, f_eta, f_lam, f_ok, vo_pt, vo_eta, vo_lam, vo_ok, vi_pt, vi_eta, vi_lam,
            vi_ok, remote, has_factor, ekey, u5, pint, teta, tlam,
        )  # fmt: skip
    return bad.sum()

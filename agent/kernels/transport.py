"""Transport of Gaussians between tangent spaces (:func:`agent.gbp.gaussian.transport`).

With ``a = X (-) point`` and ``B = Jr(a)^-1``: ``eta' = B^T (eta - Lambda a)``,
``Lambda' = B^T Lambda B`` (Euclidean: ``B = I``).
"""

from __future__ import annotations

import numpy as np

from agent.kernels import jit, jit_inline
from agent.kernels.lie import inv_compose, se2_jr_inv, se2_log, se3_jr_inv, se3_log
from agent.kernels.linalg import mm, mtm, mtv


@jit_inline
def _transport_core(eta, lam, a, B, D, eta_out, lam_out, r, T):
    """``r = eta - lam a``; ``eta_out = B^T r``; ``lam_out = (B^T lam) B``."""
    for i in range(D):
        s = 0.0
        for q in range(D):
            s += lam[i, q] * a[q]
        r[i] = eta[i] - s
    mtv(B, r, eta_out, D, D)
    mtm(B, lam, T, D, D, D)
    mm(T, B, lam_out, D, D, D)


@jit
def transport_se3_kernel(point, eta, lam, X, eta_out, lam_out):
    """SE(3): ``a = Log(point^-1 X)``, ``B = Jr^-1(a)``; point, X (n, 4, 4)."""
    S = np.empty((14, 3, 3))
    M = np.empty((4, 4))
    a = np.empty(6)
    B = np.empty((6, 6))
    r = np.empty(6)
    T = np.empty((6, 6))
    for b in range(point.shape[0]):
        inv_compose(point[b], X[b], M, 4)
        se3_log(M, a, S)
        se3_jr_inv(a, B, S)
        _transport_core(eta[b], lam[b], a, B, 6, eta_out[b], lam_out[b], r, T)
    return 0


@jit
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
        inv_compose(point[b], X[b], M, 3)
        se2_log(M, a)
        bad += se2_jr_inv(a, B, A, piv)
        _transport_core(eta[b], lam[b], a, B, 3, eta_out[b], lam_out[b], r, T)
    return bad


@jit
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


@jit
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


@jit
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

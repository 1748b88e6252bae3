"""Gaussians in information form on tangent spaces: transport, solve, Schur complement.

A message is (point, eta, Lambda): a Gaussian over the tangent ``d`` at ``point``,
``p(d) ~ exp(-1/2 d^T Lambda d + eta^T d)``. It may be rank-deficient.
"""

from __future__ import annotations

import numpy as np

from agent.gbp.settings import GBPSettings
from agent.kernels import linalg as KL
from agent.kernels import transport as KT
from agent.kernels.linalg import JITTER, JITTER_ABS
from agent.lie import LieGroup

__all__ = [
    "JITTER",
    "JITTER_ABS",
    "USE_KERNELS",
    "factor_joint",
    "factor_joint_numpy",
    "factor_messages",
    "factor_messages_numpy",
    "marginal",
    "marginal_numpy",
    "regularised",
    "solve",
    "solve_numpy",
    "transport",
    "transport_by_step",
    "transport_by_step_numpy",
    "transport_numpy",
]

# The public functions run the numba kernels of agent.kernels; the ``*_numpy``
# functions are the reference they reproduce (to rounding). Every process of a run must
# use the same path, so this is a module constant, not an environment variable.
USE_KERNELS = True


Array = np.ndarray
Blocks = list[np.ndarray] | tuple[np.ndarray, ...]  # per-slot incoming messages
#: The compiled transport of each matrix group.
_TRANSPORT = {"SE3": KT.transport_se3_kernel, "SE2": KT.transport_se2_kernel}
_F64 = np.dtype(np.float64)
_I64 = np.dtype(np.int64)
_NO_SEG = np.zeros(0, np.int64)


def _ok(a, dtype: np.dtype) -> bool:
    if type(a) is not np.ndarray or a.dtype != dtype:
        return False
    f = a.flags
    return f.c_contiguous and f.writeable


def _c(a: np.ndarray) -> np.ndarray:
    """C-contiguous, writeable float64 (no copy if it is already): one numba signature per
    kernel (a read-only view, e.g. from ``np.broadcast_to``, would compile another)."""
    return a if _ok(a, _F64) else np.require(a, np.float64, ("C", "W"))


def _i(a) -> np.ndarray:
    return a if _ok(a, _I64) else np.require(a, np.int64, ("C", "W"))


def _singular(bad: int) -> None:
    if bad:
        raise np.linalg.LinAlgError("Singular matrix")


# ------------------------------------------------------------------ numpy reference
def transport_numpy(
    space: LieGroup, point: np.ndarray, eta: np.ndarray, lam: np.ndarray, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Move Gaussians from the tangent at ``point`` to the tangent at ``X``.

    With ``a = X (-) point`` and ``B = Jr(a)^-1`` (so ``d_point ~= a + B d_X``):
    ``Lambda' = B^T Lambda B`` and ``eta' = B^T (eta - Lambda a)``.
    """
    a = space.minus(X, point)
    r = eta - np.einsum("...ij,...j->...i", lam, a)
    if space.euclidean:
        return r, lam
    B = space.jr_inv(a)
    Bt = np.swapaxes(B, -1, -2)
    return np.einsum("...ij,...j->...i", Bt, r), Bt @ lam @ B


def transport_by_step_numpy(
    space: LieGroup, eta: np.ndarray, lam: np.ndarray, B: np.ndarray, d: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Transport from X to ``X (+) d`` given ``B = Jr(d)^-1`` (broadcast over messages)."""
    r = eta - np.einsum("...ij,...j->...i", lam, d)
    if space.euclidean:
        return r, lam
    Bt = np.swapaxes(B, -1, -2)
    return np.einsum("...ij,...j->...i", Bt, r), Bt @ lam @ B


def regularised(lam: np.ndarray) -> np.ndarray:
    """``Lambda + diag(JITTER * |diag(Lambda)| + JITTER_ABS)``: makes rank-deficient
    information solvable without changing well-conditioned blocks measurably."""
    d = np.abs(np.diagonal(lam, axis1=-2, axis2=-1))
    out = lam.copy()
    idx = np.arange(lam.shape[-1])
    out[..., idx, idx] += JITTER * d + JITTER_ABS
    return out


def solve_numpy(lam: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """Mean step ``Lambda^-1 eta`` with relative jitter (rank-deficient safe)."""
    return np.linalg.solve(regularised(lam), eta[..., None])[..., 0]


def marginal_numpy(
    lam: np.ndarray, eta: np.ndarray, keep: slice, out: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Schur complement of a stacked joint onto the block ``keep`` (``out`` = the rest).

    ``Lambda_k - Lambda_ko Lambda_oo^-1 Lambda_ok``, ``eta_k - Lambda_ko Lambda_oo^-1 eta_o``.
    """
    Lkk = lam[..., keep, keep]
    Lko = lam[..., keep, :][..., :, out]
    Loo = lam[..., out, :][..., :, out]
    rhs = np.concatenate([np.swapaxes(Lko, -1, -2), eta[..., out, None]], axis=-1)
    sol = np.linalg.solve(regularised(Loo), rhs)
    lam_m = Lkk - Lko @ sol[..., :-1]
    eta_m = eta[..., keep] - np.einsum("...ij,...j->...i", Lko, sol[..., -1])
    lam_m = 0.5 * (lam_m + np.swapaxes(lam_m, -1, -2))
    return eta_m, lam_m


def factor_joint_numpy(
    J: Array, L: Array, Lr: Array, w: Array, lam: Array, in_lam: Blocks = (), in_eta: Blocks = (),
    offs: Array | None = None,
) -> tuple[Array, Array]:  # fmt: skip
    """A factor's joint information at its linearisation point (as the engine forms it):
    ``w J^T L J + lam I`` and ``-w J^T L r`` (``Lr = L r``), J (n, m, D), plus each slot's
    incoming message ``in_lam[s]``/``in_eta[s]`` on its block ``offs[s]:offs[s+1]``."""
    Jt = np.swapaxes(J, -1, -2)
    D = J.shape[-1]
    lam_j = w[:, None, None] * (Jt @ L @ J) + lam[:, None, None] * np.eye(D)
    eta_j = -w[:, None] * np.einsum("nij,nj->ni", Jt, Lr)
    for k in range(len(in_lam)):
        sl = slice(int(offs[k]), int(offs[k + 1]))
        lam_j[:, sl, sl] += in_lam[k]
        eta_j[:, sl] += in_eta[k]
    return lam_j, eta_j


def factor_messages_numpy(
    lam_j: Array, eta_j: Array, in_lam: Blocks, in_eta: Blocks, offs: Array
) -> list[tuple[Array, Array]]:
    """All factor-to-variable messages ``(eta, lam)`` of a k-slot factor, slot order.

    ``lam_j``/``eta_j``: the joint, every slot's incoming message included. For slot s:
    subtract its incoming message from the joint, Schur onto its block (for a one-slot
    factor that leaves its own potential, as the engine sends)."""
    k = len(offs) - 1
    D = lam_j.shape[-1]
    if k == 1:
        return [(eta_j - in_eta[0], lam_j - in_lam[0])]
    res = []
    for s in range(k):
        o0, o1 = int(offs[s]), int(offs[s + 1])
        sl = slice(o0, o1)
        lk = lam_j.copy()
        ek = eta_j.copy()
        lk[:, sl, sl] -= in_lam[s]
        ek[:, sl] -= in_eta[s]
        res.append(marginal_numpy(lk, ek, sl, np.r_[0:o0, o1:D]))
    return res


# ------------------------------------------------------------------ kernels (default)
def _batch(*shapes: tuple[int, ...]) -> bool:
    """Whether the arrays are plain (n, ...) batches of one n (the engine's calls)."""
    n = shapes[0][0] if shapes[0] else -1
    return all(len(x) > 0 and x[0] == n for x in shapes)


def transport(
    space: LieGroup, point: np.ndarray, eta: np.ndarray, lam: np.ndarray, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Move Gaussians from the tangent at ``point`` to the tangent at ``X``.

    With ``a = X (-) point`` and ``B = Jr(a)^-1`` (so ``d_point ~= a + B d_X``):
    ``Lambda' = B^T Lambda B`` and ``eta' = B^T (eta - Lambda a)``. Batched over one or
    more leading axes (broadcast); see :func:`transport_numpy` for the reference."""
    if not USE_KERNELS:
        return transport_numpy(space, point, eta, lam, X)
    d = space.dim
    ps = space.point_shape
    nd = len(ps) + 1
    if (
        np.ndim(point) == nd
        and np.ndim(X) == nd
        and np.ndim(eta) == 2
        and np.ndim(lam) == 3
        and _batch(np.shape(point), np.shape(X), np.shape(eta), np.shape(lam))
    ):
        shape = None
        P, Xc, e, lc = _c(point), _c(X), _c(eta), _c(lam)
    else:
        shape = np.broadcast_shapes(
            np.shape(point)[: np.ndim(point) - len(ps)],
            np.shape(X)[: np.ndim(X) - len(ps)],
            np.shape(eta)[:-1],
            np.shape(lam)[:-2],
        )
        P = _c(np.broadcast_to(point, shape + ps)).reshape((-1,) + ps)
        Xc = _c(np.broadcast_to(X, shape + ps)).reshape((-1,) + ps)
        e = _c(np.broadcast_to(eta, shape + (d,))).reshape(-1, d)
        lc = _c(np.broadcast_to(lam, shape + (d, d))).reshape(-1, d, d)
    eta_o = np.empty(e.shape)
    if space.euclidean:
        KT.transport_rn_kernel(P, e, lc, Xc, eta_o)
        lam_o = lam  # information unchanged (the same object, as the reference)
        return (eta_o if shape is None else eta_o.reshape(shape + (d,))), lam_o
    lam_o = np.empty(lc.shape)
    _singular(_TRANSPORT[space.name](P, e, lc, Xc, eta_o, lam_o))
    if shape is None:
        return eta_o, lam_o
    return eta_o.reshape(shape + (d,)), lam_o.reshape(shape + (d, d))


def transport_by_step(
    space: LieGroup,
    eta: np.ndarray,
    lam: np.ndarray,
    B: np.ndarray,
    d: np.ndarray,
    seg: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Transport from X to ``X (+) d`` given ``B = Jr(d)^-1``; eta (n, D), lam (n, D, D).

    ``B``, ``d``: one per message, or, with ``seg`` (n,), one per group: message b uses
    ``B[seg[b]]``, ``d[seg[b]]`` (saves the gather ``B[seg]``). Reference:
    :func:`transport_by_step_numpy`."""
    if not USE_KERNELS or np.ndim(eta) != 2 or np.ndim(d) != 2:
        if seg is not None:
            B, d = B[seg], d[seg]
        return transport_by_step_numpy(space, eta, lam, B, d)
    n, D = np.shape(eta)
    e, dc = _c(eta), _c(d)
    sg = _NO_SEG if seg is None else _i(seg)
    if seg is None and dc.shape[0] != n:
        dc = _c(np.broadcast_to(dc, (n, D)))
    eta_o = np.empty(e.shape)
    if space.euclidean:
        KT.transport_by_step_rn_kernel(e, _c(lam), dc, sg, eta_o)
        return eta_o, lam
    Bc = _c(B)
    if seg is None and Bc.shape[0] != n:
        Bc = _c(np.broadcast_to(Bc, (n, D, D)))
    lc = _c(lam)
    lam_o = np.empty(lc.shape)
    KT.transport_by_step_kernel(e, lc, Bc, dc, sg, eta_o, lam_o)
    return eta_o, lam_o


def solve(lam: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """Mean step ``Lambda^-1 eta`` with relative jitter (rank-deficient safe).

    LU with partial pivoting of :func:`regularised` ``(Lambda)``, as :func:`solve_numpy`."""
    if not USE_KERNELS:
        return solve_numpy(lam, eta)
    if np.ndim(lam) == 3 and np.ndim(eta) == 2 and _batch(np.shape(lam), np.shape(eta)):
        lc, e = _c(lam), _c(eta)
        x = np.empty(e.shape)
        _singular(KL.solve_kernel(lc, e, x))
        return x
    D = np.shape(lam)[-1]
    shape = np.broadcast_shapes(np.shape(lam)[:-2], np.shape(eta)[:-1])
    lc = _c(np.broadcast_to(lam, shape + (D, D))).reshape(-1, D, D)
    e = _c(np.broadcast_to(eta, shape + (D,))).reshape(-1, D)
    x = np.empty(e.shape)
    _singular(KL.solve_kernel(lc, e, x))
    return x.reshape(shape + (D,))


def _indices(ix, D: int) -> np.ndarray:
    """Index array of a slice or integer indices (marginal_kernel wraps negative ones and
    rejects out-of-range ones)."""
    if isinstance(ix, slice):
        return np.arange(*ix.indices(D), dtype=np.int64)
    if type(ix) is np.ndarray and ix.ndim == 1 and ix.dtype == _I64:
        return _i(ix)
    return _i(np.arange(D)[ix].reshape(-1))


def marginal(
    lam: np.ndarray, eta: np.ndarray, keep: slice, out: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Schur complement of a stacked joint onto the block ``keep`` (``out`` = the rest).

    ``Lambda_k - Lambda_ko Lambda_oo^-1 Lambda_ok``, ``eta_k - Lambda_ko Lambda_oo^-1 eta_o``
    with ``Lambda_oo`` :func:`regularised`, symmetrised; as :func:`marginal_numpy`."""
    if not USE_KERNELS:
        return marginal_numpy(lam, eta, keep, out)
    D = np.shape(lam)[-1]
    k = _indices(keep, D)
    o = _indices(out, D)
    nk = len(k)
    if np.ndim(lam) == 3 and np.ndim(eta) == 2 and _batch(np.shape(lam), np.shape(eta)):
        shape = None
        lc, e = _c(lam), _c(eta)
    else:
        shape = np.broadcast_shapes(np.shape(lam)[:-2], np.shape(eta)[:-1])
        lc = _c(np.broadcast_to(lam, shape + (D, D))).reshape(-1, D, D)
        e = _c(np.broadcast_to(eta, shape + (D,))).reshape(-1, D)
    n = lc.shape[0]
    eta_m = np.empty((n, nk))
    lam_m = np.empty((n, nk, nk))
    bad = KL.marginal_kernel(lc, e, k, o, eta_m, lam_m)
    if bad < 0:
        raise IndexError(f"marginal: index out of range for a joint of dimension {D}")
    _singular(bad)
    if shape is None:
        return eta_m, lam_m
    return eta_m.reshape(shape + (nk,)), lam_m.reshape(shape + (nk, nk))


def energy_regulariser_numpy(
    L: Array, r: Array, prev: Array, lam: Array, s: GBPSettings, robust: bool
) -> tuple[Array, Array, Array, Array]:
    """Per factor: ``L r``, the energy ``E = r^T L r``, the new regulariser of eq. 11
    (``lam * lambda_up`` if E rose by more than ``lambda_eps`` since ``prev``, else
    ``lam / lambda_down``; unchanged where ``prev`` is nan; capped at ``lambda_max``) and the
    DCS weight ``s^2`` with ``s = min(1, 2 Phi / (Phi + E))`` (1 unless ``robust``).
    Returns ``(Lr, E, lam, w)``."""
    Lr = np.einsum("nij,nj->ni", L, r)
    E = np.einsum("ni,ni->n", r, Lr)
    rise = (E - prev) > s.lambda_eps
    lam = np.where(~np.isnan(prev), np.where(rise, lam * s.lambda_up, lam / s.lambda_down), lam)
    if s.lambda_max is not None:
        lam = np.minimum(lam, s.lambda_max)
    w = np.ones_like(E)
    if robust:
        w = np.minimum(1.0, 2.0 * s.dcs_phi / (s.dcs_phi + E)) ** 2
    return Lr, E, lam, w


def energy_regulariser(
    L: Array, r: Array, prev: Array, lam: Array, s: GBPSettings, robust: bool
) -> tuple[Array, Array, Array, Array]:
    """See :func:`energy_regulariser_numpy` (one kernel call instead of a dozen numpy ones)."""
    if not USE_KERNELS:
        return energy_regulariser_numpy(L, r, prev, lam, s, robust)
    rc = _c(r)
    n, m = rc.shape
    Lr, E, w = np.empty((n, m)), np.empty(n), np.empty(n)
    lam = np.array(lam, dtype=np.float64)  # updated in place: a fresh copy
    cap = np.inf if s.lambda_max is None else float(s.lambda_max)
    KL.energy_regulariser_kernel(
        _c(L),
        rc,
        _c(prev),
        lam,
        float(s.lambda_up),
        float(s.lambda_down),
        float(s.lambda_eps),
        cap,
        bool(robust),
        float(s.dcs_phi),
        Lr,
        E,
        w,
    )
    return Lr, E, lam, w


def factor_joint(
    J: Array, L: Array, Lr: Array, w: Array, lam: Array, in_lam: Blocks = (), in_eta: Blocks = (),
    offs: Array | None = None,
) -> tuple[Array, Array]:  # fmt: skip
    """``w J^T L J + lam I`` and ``-w J^T L r`` plus incoming messages (n, ...) batches;
    see :func:`factor_joint_numpy`."""
    if not USE_KERNELS:
        return factor_joint_numpy(J, L, Lr, w, lam, in_lam, in_eta, offs)
    Jc = _c(J)
    n, _, D = Jc.shape
    lam_j = np.empty((n, D, D))
    eta_j = np.empty((n, D))
    KL.factor_joint_kernel(
        Jc,
        _c(L),
        _c(Lr),
        _c(w if np.shape(w) == (n,) else np.broadcast_to(w, (n,))),
        _c(lam if np.shape(lam) == (n,) else np.broadcast_to(lam, (n,))),
        lam_j,
        eta_j,
    )
    if len(in_lam):
        KL.add_blocks_kernel(
            lam_j,
            eta_j,
            tuple(_c(a) for a in in_lam),
            tuple(_c(a) for a in in_eta),
            _i(offs),
        )
    return lam_j, eta_j


def factor_messages(
    lam_j: Array, eta_j: Array, in_lam: Blocks, in_eta: Blocks, offs: Array
) -> list[tuple[Array, Array]]:
    """All k outgoing messages of a k-slot factor in one pass; see
    :func:`factor_messages_numpy` (same semantics, including one-slot factors)."""
    k = len(offs) - 1
    if not USE_KERNELS or k == 1:  # one slot: its own potential, two subtractions
        return factor_messages_numpy(lam_j, eta_j, in_lam, in_eta, offs)
    lc = _c(lam_j)
    n = lc.shape[0]
    offs = _i(offs)
    dims = np.diff(offs)
    eta_o = tuple(np.empty((n, int(d))) for d in dims)
    lam_o = tuple(np.empty((n, int(d), int(d))) for d in dims)
    bad = KL.factor_messages_kernel(
        lc,
        _c(eta_j),
        tuple(_c(a) for a in in_lam),
        tuple(_c(a) for a in in_eta),
        offs,
        eta_o,
        lam_o,
    )
    _singular(bad)
    return list(zip(eta_o, lam_o, strict=True))

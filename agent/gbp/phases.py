"""The graph's tables handed to the compiled phases (:mod:`agent.kernels.phases`).

One call per factor block and one per variable space and iteration. The arguments of a
call (views of the tables' whole columns, the factor type's compiled layout) are built
once and reused until a table changes shape (``Table.version``); per iteration only the
dropout key (step, iteration) is new. A factor type without a compiled linearisation
(:meth:`agent.gbp.factor.FactorType.kernel_code` ``NUMPY``) is linearised by its numpy
``linearise`` and the rest of its phase still runs compiled; what the kernels do not take
at all (more than ``KMAX`` slots, a space without compiled transport) runs in
:mod:`agent.gbp.reference`.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np

from agent.gbp import reference
from agent.gbp.factor import FactorType
from agent.kernels import factors as KF
from agent.kernels import phases as KP
from agent.lie import LieGroup

if TYPE_CHECKING:
    from agent.gbp.graph import EdgeStore, FactorBlock, FactorGraph, IterStats

#: Elements (factors of a block, variables of a space) from which a call runs on every
#: numba thread (fewer: the serial kernel, with no thread start-up to pay).
PARALLEL_MIN = 512
if os.environ.get("NUMBA_THREADING_LAYER") is None:
    # numba's own pool: its idle threads sleep, where OpenMP's spin and, on a busy machine
    # (another process on the other core), made a run twice as slow as one thread
    numba.config.THREADING_LAYER = "workqueue"
_MSG = ("f2v_out", "f2v_in", "v2f_out", "v2f_in")
_NO_PRE = (np.zeros((0, 1)), np.zeros((0, 1, 1)), np.zeros(1, np.int64))
_NO_CONST = np.zeros((1, 1))


def group_code(space: LieGroup) -> int | None:
    """The kernels' code of a variable space's group, None if they do not have it."""
    if space.euclidean:
        return KF.G_RN
    return {"SE3": KF.G_SE3, "SE2": KF.G_SE2}.get(space.name)


@dataclass(frozen=True)
class Layout:
    """What the factor-phase kernel needs of a factor type, as arrays."""

    code: int
    ints: np.ndarray
    groups: np.ndarray
    dims: np.ndarray
    offs: np.ndarray
    keeps: np.ndarray
    outs: np.ndarray


@functools.cache
def layout(ft: FactorType, compiled: bool = True) -> Layout | None:
    """The compiled layout of ``ft`` (``compiled`` False: linearised in numpy); None if
    the kernels cannot take it."""
    k = len(ft.slots)
    if k > KP.KMAX or len(ft.consts) > KP.CMAX:
        return None
    groups = [group_code(sp) for sp in ft.slots]
    code, ints = ft.kernel_code()
    if not compiled or any(g is None for g in groups):
        code = KF.NUMPY
    dims = [sp.dim for sp in ft.slots]
    offs = np.cumsum([0, *dims]).astype(np.int64)
    D, dmax = int(offs[-1]), max(dims)
    keeps = np.zeros((k, dmax), np.int64)
    outs = np.zeros((k, D), np.int64)
    for s in range(k):
        keeps[s, : dims[s]] = np.arange(offs[s], offs[s + 1])
        rest = np.r_[0 : offs[s], offs[s + 1] : D]
        outs[s, : len(rest)] = rest
    pad = KP.KMAX - k
    return Layout(
        code=int(code),
        ints=np.array(list(ints) + [0] * (4 - len(ints)), np.int64),
        groups=np.array([-1 if g is None else g for g in groups] + [0] * pad, np.int64),
        dims=np.array(dims + [0] * pad, np.int64),
        offs=offs,
        keeps=keeps,
        outs=outs,
    )


def _flat(a: np.ndarray) -> np.ndarray:
    return a.reshape(a.shape[0], -1)


def store_views(es: EdgeStore) -> dict[str, np.ndarray]:
    """Whole-column views of an edge store the kernels take (points flattened to rows)."""
    t = es.t
    v = getattr(es, "_kviews", None)
    key = (id(t), t.version)
    if v is not None and v["version"] == key:
        return v
    v = {"version": key}
    for pre in _MSG:
        v[pre + "_pt"] = _flat(t.full(pre + "_pt"))
        for suffix in ("_eta", "_lam", "_ok"):
            v[pre + suffix] = t.full(pre + suffix)
    v["remote"] = t.full("remote")
    v["has_factor"] = t.full("has_factor")
    v["ekey"] = t.full("key").view(np.uint64)
    es._kviews = v
    return v


_U5: dict[tuple[int, int, int, int], np.ndarray] = {}


def _u5(seed: int, direction: int, step: int, it: int) -> np.ndarray:
    """The dropout key of an iteration (read only by the kernels): made once for every
    block and space of the iteration."""
    key = (seed, direction, step, it)
    u = _U5.get(key)
    if u is None:
        if len(_U5) >= 64:
            _U5.clear()
        u = _U5[key] = np.array([seed, 0, direction, step, it], np.int64).view(np.uint64)
    return u


def _parallel(n: int) -> bool:
    return n >= PARALLEL_MIN and numba.get_num_threads() > 1


def _key(s: object, *tables_and_versions: object) -> tuple:
    """An argument cache's key: the settings' and the tables' identities (a deep copy of a
    graph, whose cached views would point into the original's tables, rebuilds them) and
    the tables' versions. The settings object is held by the cache, so its id stays its."""
    return (id(s), *tables_and_versions)


def _singular(bad: int) -> None:
    if bad:
        raise np.linalg.LinAlgError("Singular matrix")


def factor_phase(graph: FactorGraph, blk: FactorBlock, step: int, it: int, st: IterStats) -> None:
    """The factor phase of one (non-constant, non-empty) block, as
    :func:`agent.gbp.reference.factor_phase`."""
    ft, t, s = blk.ftype, blk.t, graph.s
    lay = layout(ft, graph.compiled_linearise)
    if lay is None or not -(2**63) <= s.seed < 2**63:
        reference.factor_phase(graph, blk, step, it, st)
        return
    stores = [graph.edges[sp.name] for sp in ft.slots]
    views = [store_views(es) for es in stores]
    key = _key(s, id(t), t.version, *(v["version"] for v in views))
    args = getattr(blk, "_kargs", None)
    if args is None or blk._kargs_key != key:
        args = _factor_args(blk, lay, views, s)
        blk._kargs, blk._kargs_key, blk._kargs_settings = args, key, s
    pre = _NO_PRE
    if lay.code == KF.NUMPY:
        pre = _numpy_linearise(blk, stores)
        if pre is None:
            return
    args[16] = _u5(s.seed, reference.F2V, step, it)
    args[32:35] = pre
    kernel = KP.factor_phase_parallel if _parallel(t.n) else KP.factor_phase
    _singular(kernel(*args))
    act = blk.active[: t.n]
    n_act = int(np.count_nonzero(act))
    if n_act == 0:
        return
    st.n_active += n_act
    # the active factors' rows in order, as np.flatnonzero would index them
    st.energy += float(t["E"][act].sum())
    st.max_lambda = max(st.max_lambda, float(t["lam"][act].max()))


def _factor_args(blk: FactorBlock, lay: Layout, views: list[dict], s) -> list:  # noqa: ANN001
    t = blk.t
    if getattr(blk, "active", None) is None or len(blk.active) < len(t.full("lam")):
        blk.active = np.zeros(len(t.full("lam")), bool)
    pad = [views[0]] * (KP.KMAX - len(views))
    vv = views + pad

    def tup(name: str) -> tuple:
        return tuple(v[name] for v in vv)

    consts = [_flat(t.full("c_" + c)) for c in blk.ftype.consts]
    consts += [_NO_CONST] * (KP.CMAX - len(consts))
    cap = np.inf if s.lambda_max is None else float(s.lambda_max)
    par = np.array([s.lambda_up, s.lambda_down, s.lambda_eps, cap, s.dcs_phi], np.float64)
    return [
        lay.code,
        lay.ints,
        lay.groups,
        lay.dims,
        lay.offs,
        lay.keeps,
        lay.outs,
        t["edges"],
        tuple(consts),
        t.full("L"),
        t.full("lam"),
        t.full("E_prev"),
        t.full("E"),
        blk.active,
        par,
        bool(s.robust and blk.ftype.robust),
        None,  # 16: the dropout key of the iteration
        float(s.dropout_internal),
        tup("v2f_in_pt"),
        tup("v2f_in_eta"),
        tup("v2f_in_lam"),
        tup("v2f_in_ok"),
        tup("f2v_out_pt"),
        tup("f2v_out_eta"),
        tup("f2v_out_lam"),
        tup("f2v_out_ok"),
        tup("f2v_in_pt"),
        tup("f2v_in_eta"),
        tup("f2v_in_lam"),
        tup("f2v_in_ok"),
        tup("remote"),
        tup("ekey"),
        *_NO_PRE,  # 32-34: a numpy linearisation
    ]


def _numpy_linearise(blk: FactorBlock, stores: list[EdgeStore]):  # noqa: ANN202
    """(r, J, row) of the active factors by the type's numpy ``linearise``; None if no
    factor is active."""
    ft, t = blk.ftype, blk.t
    E_idx = t["edges"]
    ok = np.ones(t.n, bool)
    for k, es in enumerate(stores):
        ok &= es.t["v2f_in_ok"][E_idx[:, k]]
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        blk.active[: t.n] = False
        return None
    X = [es.t["v2f_in_pt"][E_idx[idx, k]] for k, es in enumerate(stores)]
    r, J = ft.linearise(X, {c: t["c_" + c][idx] for c in ft.consts})
    row = np.zeros(t.n, np.int64)
    row[idx] = np.arange(len(idx))
    return (
        np.ascontiguousarray(r, dtype=np.float64),
        np.ascontiguousarray(J, dtype=np.float64),
        row,
    )


def variable_phase(graph: FactorGraph, name: str, step: int, it: int) -> None:
    """The variable phase of space ``name``, as :func:`agent.gbp.reference.variable_phase`."""
    vs, es = graph.vars[name], graph.edges[name]
    g = group_code(vs.space)
    s = graph.s
    if g is None or not -(2**63) <= s.seed < 2**63:
        reference.variable_phase(graph, name, step, it)
        return
    o, starts, vseg = es.order()
    if len(o) == 0:
        return
    ev = store_views(es)
    key = _key(s, id(vs.t), vs.t.version, ev["version"], es.generation)
    args = getattr(es, "_vargs", None)
    if args is None or es._vargs_key != key:
        args = _variable_args(vs, es, ev, g, o, starts, vseg, s)
        es._vargs, es._vargs_key, es._vargs_settings = args, key, s
    args[22] = _u5(s.seed, reference.V2F, step, it)
    kernel = KP.variable_phase_parallel if _parallel(len(vseg)) else KP.variable_phase
    _singular(kernel(*args))


def _variable_args(vs, es, ev, g, o, starts, vseg, s) -> list:  # noqa: ANN001
    d = vs.space.dim
    n = len(o)
    if getattr(es, "_teta", None) is None or len(es._teta) < n:
        cap = max(n, 2 * len(getattr(es, "_teta", ())))
        es._teta = np.empty((cap, d))
        es._tlam = np.empty((cap, d, d))
    vt = vs.t
    return [
        g,
        np.ascontiguousarray(o, dtype=np.int64),
        np.r_[starts, n].astype(np.int64),
        np.ascontiguousarray(vseg, dtype=np.int64),
        _flat(vt.full("point")),
        vt.full("b_eta"),
        vt.full("b_lam"),
        ev["f2v_in_pt"],
        ev["f2v_in_eta"],
        ev["f2v_in_lam"],
        ev["f2v_in_ok"],
        ev["v2f_out_pt"],
        ev["v2f_out_eta"],
        ev["v2f_out_lam"],
        ev["v2f_out_ok"],
        ev["v2f_in_pt"],
        ev["v2f_in_eta"],
        ev["v2f_in_lam"],
        ev["v2f_in_ok"],
        ev["remote"],
        ev["has_factor"],
        ev["ekey"],
        None,  # 22: the dropout key of the iteration
        float(s.dropout_internal),
        es._teta,
        es._tlam,
    ]


def linearise(ft: FactorType, X: list[np.ndarray], c: dict[str, np.ndarray]):  # noqa: ANN201
    """``ft.linearise(X, c)`` by the compiled linearisation of ``ft`` (one call per
    instance: for the few factors a window's marginalisation linearises, so that it sees
    the residuals and Jacobians the engine's phases use); ``ft.linearise`` when ``ft`` has
    none."""
    lay = layout(ft, True)
    if lay is None or lay.code == KF.NUMPY:
        return ft.linearise(X, c)
    k, m, n = len(ft.slots), ft.res_dim, len(X[0])
    D = int(lay.offs[k])
    r, J = np.empty((n, m)), np.empty((n, m, D))
    W = KF.work(D)
    pts = [_flat(np.ascontiguousarray(x, dtype=np.float64)) for x in X]
    pts += [pts[0]] * (KP.KMAX - k)
    consts = [_flat(np.ascontiguousarray(c[name], dtype=np.float64)) for name in ft.consts]
    consts += [_NO_CONST] * (KP.CMAX - len(consts))
    g, d, ints = lay.groups, lay.dims, lay.ints
    erow = np.zeros(KP.KMAX, np.int64)
    bad = 0
    for i in range(n):
        x = [p[i] for p in pts]
        ri, Ji = r[i], J[i]
        if lay.code == KF.PRIOR:
            bad += KF.lin_prior(g[0], d[0], x[0], consts[0][i], ri, Ji, W)
        elif lay.code == KF.BETWEEN:
            bad += KF.lin_between(g[0], d[0], x[0], x[1], consts[0][i], ri, Ji, W)
        elif lay.code == KF.SENSOR_CALIB:
            fixed = bool(ints[1])
            T_BS = consts[0][i] if fixed else x[2]
            bad += KF.lin_sensor_calib(g[0], d[0], x[0], x[1], T_BS, fixed, ri, Ji, W)
        elif lay.code == KF.MARKER_CALIB:
            fixed = bool(ints[1])
            t_BM = consts[0][i] if fixed else x[2]
            bad += KF.lin_marker_calib(g[1], d[0], x[0], x[1], t_BM, fixed, ri, Ji, W)
        elif lay.code == KF.OBSERVES:
            landmark = bool(ints[2])
            mpt = consts[1][i] if landmark else x[1]
            bad += KF.lin_observes(
                g[0], ints[3], ints[0], x[0], mpt, consts[0][i], landmark, ri, Ji, W
            )
        else:  # MARGINAL
            erow[:k] = i
            bad += KF.lin_marginal(
                g, d, lay.offs, k, tuple(pts), erow, tuple(consts), i, m, ri, Ji, W
            )
    _singular(bad)
    return r, J

"""The two phases of an iteration in numpy: the reference the compiled phases reproduce.

:func:`factor_phase` and :func:`variable_phase` are the engine as it ran before
:mod:`agent.kernels.phases` (batched numpy and small kernels per step); the compiled phases
give bitwise their results when they linearise in numpy too (``tests/test_phases.py``).
The graph runs them for what the kernels do not take: a factor type of more than
``KMAX`` slots, a variable space on a group without compiled transport (SO(2), SO(3)).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from agent.gbp.gaussian import (
    energy_regulariser,
    factor_joint,
    factor_messages,
    solve,
    transport,
    transport_by_step,
)
from agent.kernels.rng import uniform_edges

if TYPE_CHECKING:
    from agent.gbp.graph import FactorBlock, FactorGraph, IterStats

F2V, V2F = 0, 1


def dropped(
    graph: FactorGraph, ekeys: np.ndarray, direction: int, step: int, it: int, p: float
) -> np.ndarray:
    """Which of these edges' messages dropout withholds (keyed draws, probability p)."""
    if p <= 0.0:
        return np.zeros(len(ekeys), bool)
    return uniform_edges(graph.s.seed, ekeys, direction, step, it) < p


def factor_phase(graph: FactorGraph, blk: FactorBlock, step: int, it: int, st: IterStats) -> None:
    """Linearise the active factors of ``blk`` and send their messages (counts are the
    caller's: ``st.n_factors``)."""
    ft, t, s = blk.ftype, blk.t, graph.s
    E_idx = t["edges"]
    stores = [graph.edges[sp.name] for sp in ft.slots]
    ok = np.ones(t.n, bool)
    for k, es in enumerate(stores):
        ok &= es.t["v2f_in_ok"][E_idx[:, k]]
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return
    st.n_active += len(idx)
    eidx = [E_idx[idx, k] for k in range(len(stores))]
    X = [es.t["v2f_in_pt"][e] for es, e in zip(stores, eidx, strict=True)]
    consts = {k: t["c_" + k][idx] for k in ft.consts}
    r, J = ft.linearise(X, consts)
    L = t["L"][idx]
    # energy, adaptive regulariser (eq. 11) and DCS weight (information scaled by s^2)
    Lr, E, lam, w = energy_regulariser(
        L, r, t["E_prev"][idx], t["lam"][idx], s, s.robust and ft.robust
    )
    t["lam"][idx] = lam
    t["E_prev"][idx] = E
    t["E"][idx] = E
    st.energy += float(E.sum())
    st.max_lambda = max(st.max_lambda, float(lam.max()))
    # joint w J^T L J + lam I, -w J^T L r plus the incoming messages; then, per slot,
    # joint minus its own incoming message, Schur onto the slot (one kernel each)
    offs = blk.offs
    if len(stores) == 1:  # a unary factor's message is its own potential
        lam_j, eta_j = factor_joint(J, L, Lr, w, lam)
        msgs = [(eta_j, lam_j)]
    else:
        in_lam = [es.t["v2f_in_lam"][e] for es, e in zip(stores, eidx, strict=True)]
        in_eta = [es.t["v2f_in_eta"][e] for es, e in zip(stores, eidx, strict=True)]
        lam_j, eta_j = factor_joint(J, L, Lr, w, lam, in_lam, in_eta, offs)
        msgs = factor_messages(lam_j, eta_j, in_lam, in_eta, offs)
    for k, es in enumerate(stores):
        e = eidx[k]
        eta_m, lam_m = msgs[k]
        et = es.t
        et["f2v_out_pt"][e] = X[k]
        et["f2v_out_eta"][e] = eta_m
        et["f2v_out_lam"][e] = lam_m
        et["f2v_out_ok"][e] = True
        # local edges deliver at once, unless dropped (a factor's own edges all have
        # their factor here; the dropout draws are keyed, so drawing only for the local
        # ones decides exactly as drawing for all)
        loc = np.flatnonzero(~et["remote"][e])
        if len(loc) == 0:
            continue
        d = e[loc]
        kept = ~dropped(graph, et["key"][d], F2V, step, it, s.dropout_internal)
        loc, d = loc[kept], d[kept]
        et["f2v_in_pt"][d] = X[k][loc]
        et["f2v_in_eta"][d] = eta_m[loc]
        et["f2v_in_lam"][d] = lam_m[loc]
        et["f2v_in_ok"][d] = True


def variable_phase(graph: FactorGraph, name: str, step: int, it: int) -> None:
    """Sum, step and send the variables of space ``name``."""
    vs, es = graph.vars[name], graph.edges[name]
    sp = vs.space
    o, starts, vseg = es.order()
    if len(o) == 0:
        return
    et = es.t
    var_e = et["var"][o]
    Xe = vs.t["point"][var_e]
    ok = et["f2v_in_ok"][o]
    eta, lam = transport(sp, et["f2v_in_pt"][o], et["f2v_in_eta"][o], et["f2v_in_lam"][o], Xe)
    eta = np.where(ok[:, None], eta, 0.0)
    lam = np.where(ok[:, None, None], lam, 0.0)
    b_eta = np.add.reduceat(eta, starts, axis=0)
    b_lam = np.add.reduceat(lam, starts, axis=0)
    d = solve(b_lam, b_eta)
    X = vs.t["point"][vseg]
    Xn = sp.plus(X, d)
    B = d if sp.euclidean else sp.jr_inv(d)  # (B unused for Euclidean spaces)
    b_eta, b_lam = transport_by_step(sp, b_eta, b_lam, B, d)
    seg_of_edge = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(o)]))
    m_eta, m_lam = transport_by_step(sp, eta, lam, B, d, seg=seg_of_edge)
    vs.t["point"][vseg] = Xn
    vs.t["b_eta"][vseg] = b_eta
    vs.t["b_lam"][vseg] = b_lam
    out_eta = b_eta[seg_of_edge] - m_eta
    out_lam = b_lam[seg_of_edge] - m_lam
    Xo = Xn[seg_of_edge]
    et["v2f_out_pt"][o] = Xo
    et["v2f_out_eta"][o] = out_eta
    et["v2f_out_lam"][o] = out_lam
    et["v2f_out_ok"][o] = True
    loc = np.flatnonzero(~et["remote"][o] & et["has_factor"][o])
    dd = o[loc]
    kept = ~dropped(graph, et["key"][dd], V2F, step, it, graph.s.dropout_internal)
    loc, dd = loc[kept], dd[kept]
    et["v2f_in_pt"][dd] = Xo[loc]
    et["v2f_in_eta"][dd] = out_eta[loc]
    et["v2f_in_lam"][dd] = out_lam[loc]
    et["v2f_in_ok"][dd] = True

"""A sliding window's joint prior (``window_prior="joint"``, the default).

:func:`local_marginal` eliminates a robot's leaving timestep (``T_WB[k]``, ``T_WS[k]``,
``t_WM[k]``) from the robot's own factors linearised at the current estimates, the peers'
side entering through the messages they last delivered, and returns the Schur complement
onto the robot's blanket (``T_WB[k+1]``, ``T_BS``, ``t_BM``; Bishop, PRML eq. 2.69):

    ``Lambda = H_bb - H_bl H_ll^-1 H_lb``,  ``eta = -(g_b - H_bl H_ll^-1 g_l)``

which :func:`add_marginal_prior` adds as one :class:`~agent.factors.marginal_prior.MarginalPrior`.
Why it keeps what the per-variable messages lose: ``docs/design/window.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.factors.marginal_prior import marginal_prior
from agent.gbp import keys
from agent.gbp.gaussian import transport
from agent.lie import LieGroup


@dataclass
class LocalMarginal:
    """A Gaussian on ``keys`` (slot order) in the tangents at ``points``."""

    spaces: tuple[LieGroup, ...]
    keys: list[int]
    points: list[np.ndarray]
    eta: np.ndarray
    lam: np.ndarray

    def square_root(self) -> tuple[np.ndarray, np.ndarray]:
        """``(R, mu)`` with ``R^T R = Lambda`` and ``mu = Lambda^+ eta`` (eigenvalues
        below ``1e-12`` of the largest are treated as zero: directions nothing observed)."""
        lam = 0.5 * (self.lam + self.lam.T)
        s, V = np.linalg.eigh(lam)
        keep = s > 1e-12 * max(float(s.max()), 1e-300)
        s = np.where(keep, s, 0.0)
        R = np.sqrt(s)[:, None] * V.T
        inv = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
        mu = V @ (inv * (V.T @ self.eta))
        return R, mu

    def slot_messages(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The marginal of this Gaussian on each slot alone, ``(eta, lam)``: the message
        the prior sends before any variable has answered it."""
        offs = np.cumsum([0] + [s.dim for s in self.spaces])
        out = []
        for k in range(len(self.spaces)):
            a = np.arange(offs[k], offs[k + 1])
            o = np.r_[0 : offs[k], offs[k + 1] : offs[-1]]
            lam_aa, lam_ao, lam_oo = (
                self.lam[np.ix_(a, a)],
                self.lam[np.ix_(a, o)],
                self.lam[np.ix_(o, o)],
            )
            if len(o):
                K = lam_ao @ np.linalg.pinv(lam_oo)
                out.append((self.eta[a] - K @ self.eta[o], lam_aa - K @ lam_ao.T))
            else:
                out.append((self.eta[a].copy(), lam_aa.copy()))
        return out


def local_marginal(graph, owner: int, leaving: list[int]) -> LocalMarginal | None:  # noqa: ANN001
    """Robot ``owner``'s prior on its blanket after eliminating ``leaving`` (see the
    module docstring); None if nothing of the robot's stays connected to them."""
    leave = np.array(sorted({int(k) for k in leaving}), dtype=np.int64)
    layout: dict[int, tuple[LieGroup, np.ndarray]] = {}  # key -> (space, current point)
    # (order, a, b, M) with b = None for a gradient term: summed in key order at the end, so
    # that the sums do not depend on where the factors sit in the graph (one robot's graph
    # or the shared in-process one hold them in different orders)
    terms: list[tuple[tuple[int, int, int], int, int | None, np.ndarray]] = []

    def var(space: LieGroup, key: int) -> None:
        if key not in layout:
            layout[key] = (space, graph.point(space, key))

    def unary(space: LieGroup, key: int, es_t, j: int) -> None:  # noqa: ANN001
        """The message on edge ``j`` into variable ``key``, at its current point."""
        if not es_t["f2v_in_ok"][j]:
            return
        var(space, key)
        X = layout[key][1]
        eta, lam = transport(
            space,
            es_t["f2v_in_pt"][j : j + 1],
            es_t["f2v_in_eta"][j : j + 1],
            es_t["f2v_in_lam"][j : j + 1],
            X[None],
        )
        ek = int(es_t["key"][j])
        terms.append(((ek, 0, 0), key, key, lam[0]))
        terms.append(((ek, 0, 1), key, None, -eta[0]))

    s = graph.s
    for blk in graph.blocks.values():
        t, ft = blk.t, blk.ftype
        if t.n == 0:
            continue
        E = t["edges"]
        stores = [graph.edges[sp.name].t for sp in ft.slots]
        vk = [st["var_key"][E[:, k]] for k, st in enumerate(stores)]
        touched = np.logical_or.reduce([np.isin(v, leave) for v in vk])
        if not touched.any():
            continue
        idx = np.flatnonzero(touched)
        mine = [
            (keys.var_owner(v[idx]) == owner) & (st["var"][E[idx, k]] >= 0)
            for k, (v, st) in enumerate(zip(vk, stores, strict=True))
        ]
        local = (keys.factor_owner(t["key"][idx]) == owner) & np.logical_and.reduce(mine)
        if ft.constant:
            local[:] = False
        # factors entering through their messages, on this robot's variables
        for k, sp in enumerate(ft.slots):
            for i in np.flatnonzero(~local & mine[k]):
                unary(sp, int(vk[k][idx[i]]), stores[k], int(E[idx[i], k]))
        li = idx[local]
        if len(li) == 0:
            continue
        for k, sp in enumerate(ft.slots):
            for key in vk[k][li].tolist():
                var(sp, int(key))
        X = [np.stack([layout[int(key)][1] for key in vk[k][li]]) for k in range(len(ft.slots))]
        r, J = graph.linearise(ft, X, {c: t["c_" + c][li] for c in ft.consts})
        L = t["L"][li]
        Lr = np.einsum("nij,nj->ni", L, r)
        w = np.ones(len(li))
        if s.robust and ft.robust:
            En = np.einsum("ni,ni->n", r, Lr)
            w = np.minimum(1.0, 2.0 * s.dcs_phi / (s.dcs_phi + En)) ** 2
        offs = blk.offs
        fkeys = t["key"][li].tolist()
        for a in range(len(ft.slots)):
            Ja = J[:, :, offs[a] : offs[a + 1]]
            ga = w[:, None] * np.einsum("nji,nj->ni", Ja, Lr)
            for n, key in enumerate(vk[a][li].tolist()):
                terms.append(((fkeys[n], a, 99), int(key), None, ga[n]))
            for c in range(len(ft.slots)):
                Jc = J[:, :, offs[c] : offs[c + 1]]
                Hac = w[:, None, None] * (np.swapaxes(Ja, 1, 2) @ L @ Jc)
                for n in range(len(li)):
                    terms.append(((fkeys[n], a, c), int(vk[a][li[n]]), int(vk[c][li[n]]), Hac[n]))
    # edges into this robot's leaving variables whose factor is not in this graph
    for name, es in graph.edges.items():
        et = es.t
        if et.n == 0:
            continue
        j = np.flatnonzero(np.isin(et["var_key"], leave) & ~et["has_factor"] & (et["var"] >= 0))
        for jj in j.tolist():
            key = int(et["var_key"][jj])
            if keys.var_owner(key) == owner:
                unary(graph.vars[name].space, key, et, jj)
    leaving_set = set(leave.tolist())
    blanket = sorted(k for k in layout if k not in leaving_set)
    gone = sorted(k for k in layout if k in leaving_set)
    if not blanket:
        return None
    order = gone + blanket
    dims = [layout[k][0].dim for k in order]
    off = dict(zip(order, np.cumsum([0] + dims[:-1]).tolist(), strict=True))
    D = int(sum(dims))
    H = np.zeros((D, D))
    g = np.zeros(D)
    for _, a, b, M in sorted(terms, key=lambda x: x[0]):
        if b is None:
            g[off[a] : off[a] + len(M)] += M
        else:
            H[off[a] : off[a] + M.shape[0], off[b] : off[b] + M.shape[1]] += M
    nl = int(sum(layout[k][0].dim for k in gone))
    Hll, Hlb, Hbb = H[:nl, :nl], H[:nl, nl:], H[nl:, nl:]
    gl, gb = g[:nl], g[nl:]
    if nl:
        Hll_inv = np.linalg.pinv(0.5 * (Hll + Hll.T))
        lam = Hbb - Hlb.T @ Hll_inv @ Hlb
        eta = -(gb - Hlb.T @ Hll_inv @ gl)
    else:
        lam, eta = Hbb, -gb
    return LocalMarginal(
        spaces=tuple(layout[k][0] for k in blanket),
        keys=blanket,
        points=[layout[k][1] for k in blanket],
        eta=eta,
        lam=0.5 * (lam + lam.T),
    )


def add_marginal_prior(graph, fkey: int, m: LocalMarginal) -> None:  # noqa: ANN001
    """Add ``m`` to ``graph`` as a :class:`MarginalPrior` with key ``fkey``. Its first
    message to each variable is its marginal there (so no belief loses what the removed
    factors told it, even for one iteration), and it hears nothing until they answer."""
    R, mu = m.square_root()
    ft = marginal_prior(m.spaces)
    consts = {f"Z{i}": p for i, p in enumerate(m.points)}
    graph.add_factor(ft, fkey, m.keys, np.eye(ft.res_dim), R=R, mu=mu, **consts)
    for slot, (sp, pt, (eta, lam)) in enumerate(
        zip(m.spaces, m.points, m.slot_messages(), strict=True)
    ):
        es = graph.edges[sp.name]
        et, j = es.t, es.index[keys.edge_key(fkey, slot)]
        for pre in ("f2v_out", "f2v_in"):
            et[pre + "_pt"][j] = pt
            et[pre + "_eta"][j] = eta
            et[pre + "_lam"][j] = lam
            et[pre + "_ok"][j] = True
        et["v2f_in_pt"][j] = pt
        et["v2f_in_eta"][j] = 0.0
        et["v2f_in_lam"][j] = 0.0

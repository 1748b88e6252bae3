"""A sliding window's per-variable constant messages (``window_prior="messages"``).

:func:`marginalise` removes a timestep's variables and keeps, on each variable that stays,
the messages the removed factors last sent it, as one constant prior per variable. Why
that is the Bethe approximation loopy GBP already makes, and what it drops:
``docs/design/window.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.gbp import keys
from agent.gbp.factor import FactorType
from agent.gbp.gaussian import transport
from agent.gbp.graph import FactorGraph
from agent.lie import GROUPS, LieGroup


class ConstantMessage(FactorType):
    """A unary factor whose factor-to-variable message is a fixed Gaussian
    ``(point, eta, Lambda)`` (the prior left by :func:`marginalise`).

    The engine never linearises it: its message is written once (or merged into) and, like
    any stored message, transported from its point to the variable's current estimate every
    time it is used."""

    constant = True

    def __init__(self, space: LieGroup) -> None:
        super().__init__(f"window_prior_{space.name}", keys.F_WINDOW_PRIOR, (space,), space.dim)

    def linearise(self, X, c):  # pragma: no cover - the engine never calls it
        raise NotImplementedError("a constant-message factor has no measurement model")


WINDOW_PRIOR: dict[str, ConstantMessage] = {n: ConstantMessage(sp) for n, sp in GROUPS.items()}
"""The constant-message factor type of each variable space."""


def window_prior_key(var_key: int) -> int:
    """Key of the (single) constant-message factor on variable ``var_key``: kind
    ``F_WINDOW_PRIOR``, the variable's owner and time, the variable's kind as ``aux``."""
    v = int(var_key) >> 19
    return keys.factor_key(keys.F_WINDOW_PRIOR, (v >> 20) & 0xFFFF, v & 0xFFFFF, v >> 36)


@dataclass
class MarginaliseStats:
    """What one slide removed (variables, factors, edges), and how many priors it made
    or merged into."""

    vars_removed: int = 0
    factors_removed: int = 0
    edges_removed: int = 0
    priors_new: int = 0
    priors_merged: int = 0


def marginalise(graph: FactorGraph, var_keys, keep_messages: bool = True) -> MarginaliseStats:  # noqa: ANN001
    """Remove the variables ``var_keys`` (those of them in ``graph``), keeping what they
    told the rest of the graph as constant priors (``keep_messages=False``: keep nothing,
    the caller has summarised them, see :mod:`agent.window.joint`).

    For every factor with a slot on a leaving variable, each slot on a staying variable of
    this graph turns the message that variable holds from the factor (its ``f2v_in``, stale
    ones included) into a constant message; then the factor, its edges, the leaving
    variables and every edge into them are removed and the tables compacted. A variable has
    at most one constant-message factor (:func:`window_prior_key`): new priors and its
    existing one are transported to its current estimate and summed there in edge-key
    order. A slot on a remote variable creates nothing here: its owner keeps the last
    message it received on that edge.
    """

    leaving = np.array(sorted({int(k) for k in var_keys}), dtype=np.int64)
    ms = MarginaliseStats()
    if len(leaving) == 0:
        return ms
    dead_edges = {name: np.zeros(es.t.n, bool) for name, es in graph.edges.items()}
    # (space, staying var row) -> [(edge key, point, eta, lam)]
    contrib: dict[tuple[str, int], list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]] = {}
    keep_factors: dict[str, np.ndarray] = {}
    for bname, blk in graph.blocks.items():
        t = blk.t
        if t.n == 0:
            continue
        ft = blk.ftype
        E = t["edges"]
        vk = [graph.edges[sp.name].t["var_key"][E[:, k]] for k, sp in enumerate(ft.slots)]
        out = [np.isin(v, leaving) for v in vk]
        touched = np.logical_or.reduce(out)
        if not touched.any():
            continue
        idx = np.flatnonzero(touched)
        for k, sp in enumerate(ft.slots):
            et = graph.edges[sp.name].t
            e = E[idx, k]
            dead_edges[sp.name][e] = True
            stay = e[~out[k][idx] & (et["var"][e] >= 0) & et["f2v_in_ok"][e]]
            for j in stay.tolist() if keep_messages else ():
                contrib.setdefault((sp.name, int(et["var"][j])), []).append(
                    (
                        int(et["key"][j]),
                        et["f2v_in_pt"][j].copy(),
                        et["f2v_in_eta"][j].copy(),
                        et["f2v_in_lam"][j].copy(),
                    )
                )
        keep_factors[bname] = ~touched
    # merged priors, computed at each staying variable's current point
    merged: list[tuple[LieGroup, int, np.ndarray, np.ndarray, np.ndarray, bool]] = []
    for (name, v), items in sorted(contrib.items()):
        vs, es = graph.vars[name], graph.edges[name]
        vkey = int(vs.t["key"][v])
        wek = keys.edge_key(window_prior_key(vkey), 0)
        j = es.index.get(wek)
        exists = j is not None and not dead_edges[name][j]
        if exists and es.t["f2v_in_ok"][j]:
            items = items + [
                (wek, es.t["f2v_in_pt"][j], es.t["f2v_in_eta"][j], es.t["f2v_in_lam"][j])
            ]
        items.sort(key=lambda x: x[0])
        X = vs.t["point"][v]
        pts = np.stack([x[1] for x in items])
        eta, lam = transport(
            vs.space,
            pts,
            np.stack([x[2] for x in items]),
            np.stack([x[3] for x in items]),
            np.broadcast_to(X, pts.shape),
        )
        # sequential sum in edge-key order (the same in every graph that holds v)
        e_sum, l_sum = eta[0].copy(), lam[0].copy()
        for i in range(1, len(items)):
            e_sum += eta[i]
            l_sum += lam[i]
        merged.append((vs.space, vkey, X.copy(), e_sum, 0.5 * (l_sum + l_sum.T), exists))
    for name, es in graph.edges.items():
        if es.t.n:
            dead_edges[name] |= np.isin(es.t["var_key"], leaving)
    # compaction: factors, then edges (remap factor edge indices), then variables
    for bname, keep in keep_factors.items():
        ms.factors_removed += int((~keep).sum())
        graph.blocks[bname].t.keep(keep)
    eremap: dict[str, np.ndarray] = {}
    for name, es in graph.edges.items():
        ms.edges_removed += int(dead_edges[name].sum())
        eremap[name] = es.t.keep(~dead_edges[name])
        es.index = {int(k): i for i, k in enumerate(es.t["key"].tolist())}
        es.invalidate()
    for blk in graph.blocks.values():
        E = blk.t["edges"]
        for k, sp in enumerate(blk.ftype.slots):
            E[:, k] = eremap[sp.name][E[:, k]]
        if (E < 0).any():  # pragma: no cover - a kept factor lost an edge
            raise RuntimeError(f"marginalise: a {blk.ftype.name} factor lost an edge")
    for name, vs in graph.vars.items():
        if vs.t.n == 0:
            continue
        gone = np.isin(vs.t["key"], leaving)
        if not gone.any():
            continue
        ms.vars_removed += int(gone.sum())
        vremap = vs.t.keep(~gone)
        vs.index = {int(k): i for i, k in enumerate(vs.t["key"].tolist())}
        var = graph.edges[name].t["var"]
        new = np.where(var >= 0, vremap[np.maximum(var, 0)], -1)
        if ((var >= 0) & (new < 0)).any():  # pragma: no cover - an edge outlived its var
            raise RuntimeError("marginalise: an edge into a removed variable survived")
        var[:] = new
        graph.edges[name].invalidate()
    for space, vkey, X, eta, lam, exists in merged:
        es = graph.edges[space.name]
        fkey = window_prior_key(vkey)
        if exists:
            ms.priors_merged += 1
        else:
            graph.add_factor(WINDOW_PRIOR[space.name], fkey, [vkey], np.zeros((space.dim,) * 2))
            ms.priors_new += 1
        j = es.index[keys.edge_key(fkey, 0)]
        for pre in ("f2v_out", "f2v_in"):
            es.t[pre + "_pt"][j] = X
            es.t[pre + "_eta"][j] = eta
            es.t[pre + "_lam"][j] = lam
            es.t[pre + "_ok"][j] = True
    return ms

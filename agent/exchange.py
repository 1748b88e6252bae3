"""A robot's remote GBP messages as stacked blocks, grouped by peer (no network here).

:func:`outgoing` collects, after an iteration, every remote message this robot's graph
sends (after GBP's external dropout), grouped by the peer robot on the edge's other side,
one :class:`Block` per variable space. :func:`incoming` stores received blocks into the
graph. The transport decides which groups actually leave (the channel model) and puts them
on the wire. Everything is stacked arrays: no Python work per message. :class:`SenderCheck`
says whether a received batch names only edges its sender holds a side of in this graph
(the inbox's check at release, docs/design/security.md).

The agent's send path is :func:`outgoing_stacked` (the same messages, every peer's rows
stacked by space, gathered in one compiled call per space) and :func:`encode_outgoing`
(one batch per neighbour, in one call of :func:`protocol.gbpwire.encode_batches`): the
bytes ``encode_gbp_batch(me, peer, step, it, outgoing(...).get(peer, []))`` for each peer
of :func:`neighbours`, without a Python object per block.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

import numba
import numpy as np

from agent.gbp import keys
from agent.gbp.graph import F2V, V2F, FactorGraph
from agent.gbp.table import Table
from agent.lie import GROUPS
from protocol import gbpwire

DIRECTION_NAMES = {0: "f2v", 1: "v2f"}
DIRECTION_CODES = {"f2v": 0, "v2f": 1}
_POINT_SPACES = {g.point_shape: name for name, g in GROUPS.items()}


class Rows(Protocol):
    """Anything with the stacked fields of a block (a :class:`Block`, a received
    ``protocol.GbpBlock`` or ``protocol.gbpwire.Rows``)."""

    edge: np.ndarray
    direction: np.ndarray
    point: np.ndarray
    eta: np.ndarray
    lam: np.ndarray


@dataclass(frozen=True)
class Block:
    """Messages of one variable space: row ``i`` is on edge ``edge[i]`` in direction
    ``direction[i]`` (0 f2v, 1 v2f), ``(eta[i], lam[i])`` at ``point[i]``."""

    space: str
    edge: np.ndarray
    direction: np.ndarray
    point: np.ndarray
    eta: np.ndarray
    lam: np.ndarray

    @property
    def n(self) -> int:
        return int(self.edge.shape[0])


def space_of_point(point_shape: tuple[int, ...]) -> str | None:
    """The variable space of a message from its point's shape (one row's); None if none."""
    return _POINT_SPACES.get(tuple(point_shape))


def neighbours(graph: FactorGraph, me: int) -> set[int]:
    """Robots this robot shares at least one remote edge with."""
    out: set[int] = set()
    for es in graph.edges.values():
        t = es.t
        rem = t["remote"]
        if not rem.any():
            continue
        fo = keys.factor_owner(t["key"][rem])
        vo = keys.var_owner(t["var_key"][rem])
        out.update(np.unique(np.where(fo == me, vo, fo)).tolist())
    out.discard(me)
    return out


def outgoing(graph: FactorGraph, me: int, step: int, it: int) -> dict[int, list[Block]]:
    """Remote messages this graph sends after iteration ``it``: per receiving robot, one
    block per variable space (factor-to-variable rows first, each direction in edge-table
    order). Each column is gathered once for all peers and handed out in slices."""
    parts: dict[int, dict[str, list[Block]]] = {}
    for name, direction, e in graph.remote_out(step, it):
        if len(e) == 0:
            continue
        t = graph.edges[name].t
        peers = (
            keys.var_owner(t["var_key"][e]) if direction == F2V else keys.factor_owner(t["key"][e])
        )
        order = np.argsort(peers, kind="stable")
        e, peers = e[order], peers[order]
        cut = np.flatnonzero(peers[1:] != peers[:-1]) + 1
        starts, ends = np.r_[0, cut], np.r_[cut, len(e)]
        pre = "f2v_out" if direction == F2V else "v2f_out"
        edge = np.ascontiguousarray(t["key"][e], dtype=np.int64)
        codes = np.full(len(e), direction, dtype=np.int64)
        pt, eta, lam = t[pre + "_pt"][e], t[pre + "_eta"][e], t[pre + "_lam"][e]
        for peer, i, j in zip(peers[starts].tolist(), starts.tolist(), ends.tolist(), strict=True):
            if peer == me:
                continue
            parts.setdefault(peer, {}).setdefault(name, []).append(
                Block(name, edge[i:j], codes[i:j], pt[i:j], eta[i:j], lam[i:j])
            )
    return {peer: [_concat(bs) for bs in by_space.values()] for peer, by_space in parts.items()}


def _concat(blocks: list[Block]) -> Block:
    if len(blocks) == 1:
        return blocks[0]
    cols = ("edge", "direction", "point", "eta", "lam")
    return Block(blocks[0].space, *(np.concatenate([getattr(b, c) for b in blocks]) for c in cols))


def incoming(graph: FactorGraph, blocks: Iterable[Rows]) -> int:
    """Store received blocks; returns how many messages matched an edge side of this graph.

    The blocks of one variable space are stacked and stored in one call. Where several
    carry the same (edge, direction), e.g. two iterations of one sender released together,
    the last one in ``blocks`` order is the one stored, as if they were stored in turn."""
    by_space: dict[str, list[Rows]] = {}
    for b in blocks:
        space = space_of_point(b.point.shape[1:])
        if space is not None and space in graph.edges:
            by_space.setdefault(space, []).append(b)
    n = 0
    for space, bs in by_space.items():
        if len(bs) == 1:
            b = bs[0]
            n += receive(graph, space, b.direction, b.edge, b.point, b.eta, b.lam)
            continue
        edge = np.concatenate([b.edge for b in bs])
        direction = np.concatenate([b.direction for b in bs])
        rows = _last_of_each(edge, direction)
        cols = [np.concatenate([getattr(b, c) for b in bs]) for c in ("point", "eta", "lam")]
        if rows is not None:
            edge, direction = edge[rows], direction[rows]
            cols = [c[rows] for c in cols]
        n += receive(graph, space, direction, edge, *cols)
    return n


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _store(
    skeys, order, key, remote, var, has_factor, direction, ekeys, point, eta, lam, cols, pw, d
):
    """:func:`receive`'s rows, stored in turn (value arrays flat, ``pw``/``d`` floats a
    row; directions 0 f2v, 1 v2f); returns how many."""
    f_pt, f_eta, f_lam, f_ok, v_pt, v_eta, v_lam, v_ok = cols
    m = skeys.shape[0]
    n = ekeys.shape[0]
    dd = d * d
    stored = 0
    for i in range(n):
        k = ekeys[i]
        a = np.searchsorted(skeys, k)
        if a >= m or skeys[a] != k:
            continue
        j = order[a]
        if j >= key.shape[0] or key[j] != k or not remote[j]:
            continue
        if direction[i] == 0 and var[j] >= 0:
            pt, eta_in, lam_in, ok = f_pt, f_eta, f_lam, f_ok
        elif direction[i] == 1 and has_factor[j]:
            pt, eta_in, lam_in, ok = v_pt, v_eta, v_lam, v_ok
        else:
            continue
        pt[j * pw : (j + 1) * pw] = point[i * pw : (i + 1) * pw]
        eta_in[j * d : (j + 1) * d] = eta[i * d : (i + 1) * d]
        lam_in[j * dd : (j + 1) * dd] = lam[i * dd : (i + 1) * dd]
        ok[j] = True
        stored += 1
    return stored


class _Views:
    """One edge table's columns (flat views) and what is derived from its keys, valid
    while the table's ``version`` is unchanged (only then do its rows change or its
    columns move; keys, owners and the remote flag are written when a row is added), as
    :mod:`agent.gbp.phases` caches its views."""

    def __init__(self, t: Table, me: int) -> None:
        self.version, self.me = t.version, me
        key = self.key = t["key"]
        self.remote, self.var, self.has_factor = t["remote"], t["var"], t["has_factor"]
        self.fo, self.vo = keys.factor_owner(key), keys.var_owner(t["var_key"])
        self.order = np.argsort(key, kind="stable")
        self.sorted_keys = key[self.order]
        rem = self.remote
        fo, vo = self.fo[rem], self.vo[rem]
        nbrs = np.unique(np.where(fo == me, vo, fo))  # as neighbours()
        self.neighbours = np.ascontiguousarray(nbrs[nbrs != me], np.int64)
        self.rem = np.flatnonzero(rem).astype(np.int64)
        self.rem_keys = key[self.rem]
        self.ok = (t["f2v_out_ok"], t["v2f_out_ok"])
        self.out = tuple(
            t[p + c].reshape(-1) for p in ("f2v_out", "v2f_out") for c in ("_pt", "_eta", "_lam")
        )
        self.into = tuple(
            t[p + c].reshape(-1)
            for p in ("f2v_in", "v2f_in")
            for c in ("_pt", "_eta", "_lam", "_ok")
        )


_VIEWS: weakref.WeakKeyDictionary[Table, _Views] = weakref.WeakKeyDictionary()


def _views(t: Table, me: int = -1) -> _Views:
    v = _VIEWS.get(t)
    if v is None or v.version != t.version or (me >= 0 and v.me != me):
        v = _VIEWS[t] = _Views(t, me)
    return v


def receive(
    graph: FactorGraph,
    space: str,
    direction: np.ndarray,
    ekeys: np.ndarray,
    point: np.ndarray,
    eta: np.ndarray,
    lam: np.ndarray,
) -> int:
    """What ``graph.receive_many`` does with these rows (the same table writes and count),
    in one compiled call: row ``i`` (``direction[i]`` on edge ``ekeys[i]``) is stored into
    the edge's ``*_in`` message if the graph has that remote edge and its receiving side;
    rows in turn, so of repeated (edge, direction) the last wins. The edge keys are found
    by the table's own key column, sorted once per table version."""
    es = graph.edges.get(space)
    n = len(ekeys)
    if es is None or n == 0:
        return 0
    t, sp = es.t, es.space
    d = sp.dim
    if (
        ekeys.shape != (n,)
        or direction.shape != (n,)
        or point.shape != (n, *sp.point_shape)
        or eta.shape != (n, d)
        or lam.shape != (n, d, d)
    ):  # not rows of this space: the graph's own path decides
        return graph.receive_many(space, direction, ekeys, point, eta, lam)
    v = _views(t)
    return _store(
        v.sorted_keys,
        v.order,
        v.key,
        v.remote,
        v.var,
        v.has_factor,
        np.ascontiguousarray(direction, np.int64),
        np.ascontiguousarray(ekeys, np.int64),
        np.ascontiguousarray(point, np.float64).reshape(-1),
        np.ascontiguousarray(eta, np.float64).reshape(-1),
        np.ascontiguousarray(lam, np.float64).reshape(-1),
        v.into,
        math.prod(sp.point_shape),
        d,
    )


class _Owners:
    """Every edge of a graph, sorted by key: its variable's owner and the point signature
    of its space (``p`` for (p,) points, ``-k`` for (k, k)), as of ``token``."""

    def __init__(self, graph: FactorGraph, token: tuple) -> None:
        self.token = token
        ks, vo, sig = [], [], []
        for es in graph.edges.values():
            t = es.t
            if t.n == 0:
                continue
            shape = es.space.point_shape
            ks.append(t["key"])
            vo.append(keys.var_owner(t["var_key"]))
            sig.append(np.full(t.n, shape[0] if len(shape) == 1 else -shape[0], np.int64))
        k = np.concatenate(ks) if ks else _NONE
        o = np.argsort(k, kind="stable")
        self.keys = np.ascontiguousarray(k[o], np.int64)
        self.var_owner = np.ascontiguousarray(np.concatenate(vo)[o] if vo else _NONE, np.int64)
        self.signature = np.ascontiguousarray(np.concatenate(sig)[o] if sig else _NONE)


_OWNERS: weakref.WeakKeyDictionary[FactorGraph, _Owners] = weakref.WeakKeyDictionary()


def _owners(graph: FactorGraph) -> _Owners:
    token = tuple([es.t.version for es in graph.edges.values()])  # stores are never replaced
    o = _OWNERS.get(graph)
    if o is None or o.token != token:
        o = _OWNERS[graph] = _Owners(graph, token)
    return o


class SenderCheck:
    """Whether a peer's batch to robot ``me`` names only edges that peer (the batch's
    sender) holds the sending side of, in ``graph`` as it is now
    (:func:`protocol.gbpwire.check_owners`): a factor-to-variable message from one of the
    sender's factors into one of ``me``'s variables, a variable-to-factor one from the
    sender's variable into one of ``me``'s factors. An edge this graph does not have must
    still carry the sender's factor (f2v) or ``me``'s (v2f) in its key; storing ignores its
    message. ``epoch`` stays the same object while the graph's edges do
    (:class:`agent.transport.Inbox` keeps its verdicts)."""

    def __init__(self, graph: FactorGraph, me: int) -> None:
        self.me = me
        self._o = _owners(graph)
        self.epoch: object = self._o

    def __call__(self, data: bytes) -> gbpwire.Rejection | None:
        """The verdict on one batch (its sender: the header's, which its key named)."""
        return self.many([data])[0]

    def many(self, data: list[bytes]) -> list[gbpwire.Rejection | None]:
        """The verdicts on several batches, in one call."""
        o = self._o
        return gbpwire.check_owners(data, self.me, o.keys, o.var_owner, o.signature)


def _last_of_each(edge: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
    """Rows (in order) that keep only the last occurrence of every (edge, direction) pair,
    or None when the pairs are already distinct."""
    o = np.lexsort((np.arange(len(edge)), direction, edge))  # the position breaks ties
    e, d = edge[o], direction[o]
    last = np.r_[(e[1:] != e[:-1]) | (d[1:] != d[:-1]), True]
    return None if last.all() else np.sort(o[last])


# ----------------------------------------------------------------------------- send path


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _collect(me, rem, drop, fo, vo, key, has_factor, var, ok, out, pw, d):
    """One space's part of :func:`outgoing_stacked`: the rows ``graph.remote_out`` sends
    (of the remote edges ``rem``, where the side is local, its message is ready and
    dropout, ``drop[direction]``, spares it), as (peer, edge, direction, point, eta,
    Lambda), sorted by peer (stable: factor-to-variable rows first, each in edge order),
    without rows to ``me``. ``fo``/``vo``: factor/variable owner of every edge; ``ok``,
    ``out``: the f2v then v2f ``*_out_ok`` and flat ``*_out`` value columns."""
    f_pt, f_eta, f_lam, v_pt, v_eta, v_lam = out
    m = rem.shape[0]
    src = np.empty(2 * m, np.int64)  # the edge row of each sent message
    peer = np.empty(2 * m, np.int64)
    n = 0
    for i in range(m):  # factor to variable: the factor is here
        j = rem[i]
        if has_factor[j] and ok[0][j] and not drop[0][i] and vo[j] != me:
            src[n], peer[n] = j, vo[j]
            n += 1
    nf = n
    for i in range(m):  # variable to factor: the variable is here
        j = rem[i]
        if var[j] >= 0 and ok[1][j] and not drop[1][i] and fo[j] != me:
            src[n], peer[n] = j, fo[j]
            n += 1
    order = np.argsort(peer[:n], kind="mergesort")
    o_peer = np.empty(n, np.int64)
    o_edge = np.empty(n, np.int64)
    o_dir = np.empty(n, np.int64)
    o_pt = np.empty(n * pw)
    o_eta = np.empty(n * d)
    o_lam = np.empty(n * d * d)
    dd = d * d
    for r in range(n):
        i = order[r]
        j = src[i]
        if i < nf:
            code, pt, eta, lam = 0, f_pt, f_eta, f_lam
        else:
            code, pt, eta, lam = 1, v_pt, v_eta, v_lam
        o_peer[r], o_edge[r], o_dir[r] = peer[i], key[j], code
        o_pt[r * pw : (r + 1) * pw] = pt[j * pw : (j + 1) * pw]
        o_eta[r * d : (r + 1) * d] = eta[j * d : (j + 1) * d]
        o_lam[r * dd : (r + 1) * dd] = lam[j * dd : (j + 1) * dd]
    return o_peer, o_edge, o_dir, o_pt, o_eta, o_lam


@dataclass(frozen=True)
class Outgoing:
    """Remote messages of one iteration stacked by variable space for
    :func:`protocol.gbpwire.encode_batches` (``spaces``, ``peer``, ``edge``, ``direction``
    and the flat ``point``, ``eta``, ``lam``: its arguments), and ``peers``, the sorted
    :func:`neighbours` (each gets a batch, possibly empty)."""

    peers: np.ndarray
    spaces: np.ndarray
    peer: np.ndarray
    edge: np.ndarray
    direction: np.ndarray
    point: np.ndarray
    eta: np.ndarray
    lam: np.ndarray


_NONE = np.zeros(0, np.int64)


def outgoing_stacked(graph: FactorGraph, me: int, step: int, it: int) -> Outgoing:
    """The messages of :func:`outgoing` and the peers of :func:`neighbours`, stacked: per
    space (graph order) its rows sorted by peer, each peer's factor-to-variable rows
    first, each direction in edge-table order. The rows are those of
    ``graph.remote_out``, selected in compiled code with the graph's own dropout draws
    (``graph._dropped``) of the remote edges (a test holds the two paths equal)."""
    p = graph.s.dropout_external
    nbrs, parts, meta = [], [], []
    rows = n_pt = n_eta = n_lam = 0
    for es in graph.edges.values():
        t = es.t
        if t.n == 0:
            continue
        c = _views(t, me)
        if len(c.neighbours):
            nbrs.append(c.neighbours)
        if len(c.rem) == 0:
            continue
        drop = (
            graph._dropped(c.rem_keys, F2V, step, it, p),
            graph._dropped(c.rem_keys, V2F, step, it, p),
        )
        sp = es.space
        shape, d = sp.point_shape, sp.dim
        pw = math.prod(shape)
        got = _collect(me, c.rem, drop, c.fo, c.vo, c.key, c.has_factor, c.var, c.ok, c.out, pw, d)
        m = len(got[0])
        if m == 0:
            continue
        p1, p2 = (shape[0], 0) if len(shape) == 1 else shape
        meta.append((rows, rows + m, 1 + len(shape), p1, p2, d, n_pt, n_eta, n_lam))
        parts.append(got)
        rows, n_pt, n_eta, n_lam = rows + m, n_pt + m * pw, n_eta + m * d, n_lam + m * d * d
    if len(nbrs) == 1:
        peers = nbrs[0]
    else:
        peers = np.unique(np.concatenate(nbrs)) if nbrs else _NONE
    spaces = np.array(meta, np.int64).reshape(-1, 9)
    if len(parts) == 1:
        cols = parts[0]
    elif parts:
        cols = tuple(np.concatenate(c) for c in zip(*parts, strict=True))
    else:
        cols = (_NONE, _NONE, _NONE, np.zeros(0), np.zeros(0), np.zeros(0))
    return Outgoing(peers, spaces, *cols)


def encode_outgoing(out: Outgoing, me: int, step: int, it: int) -> gbpwire.Encoded:
    """The batch to each of ``out.peers`` (in that order), in one buffer."""
    return gbpwire.encode_batches(
        me,
        step,
        it,
        out.peers,
        out.spaces,
        out.peer,
        out.edge,
        out.direction,
        out.point,
        out.eta,
        out.lam,
    )


def warm() -> None:
    """Compile (or load from the cache) the send and receive path's kernels."""
    e = np.arange(2, dtype=np.int64)
    x = np.zeros(2 * 9)
    ok = np.zeros(2, bool)
    _collect(0, e, (ok, ok), e, e[::-1].copy(), e, ok, e, (ok, ok), (x,) * 6, 3, 3)
    _store(e, e, e, ok, e, ok, e, e, x[:6], x[:6], x, (x, x, x, ok, x, x, x, ok), 3, 3)
    gbpwire.warm()

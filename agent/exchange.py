"""A robot's remote GBP messages as stacked blocks, grouped by peer (no network here).

:func:`outgoing` collects, after an iteration, every remote message this robot's graph
sends (after GBP's external dropout), grouped by the peer robot on the edge's other side,
one :class:`Block` per variable space. :func:`incoming` stores received blocks into the
graph. The transport decides which groups actually leave (the channel model) and puts them
on the wire. Everything is stacked arrays: no Python work per message.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agent.gbp import keys
from agent.gbp.graph import F2V, FactorGraph
from agent.lie import GROUPS

DIRECTION_NAMES = {0: "f2v", 1: "v2f"}
DIRECTION_CODES = {"f2v": 0, "v2f": 1}
_POINT_SPACES = {g.point_shape: name for name, g in GROUPS.items()}


class Rows(Protocol):
    """Anything with the stacked fields of a block (a :class:`Block` or a received
    ``protocol.GbpBlock``)."""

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
            n += graph.receive_many(space, b.direction, b.edge, b.point, b.eta, b.lam)
            continue
        edge = np.concatenate([b.edge for b in bs])
        direction = np.concatenate([b.direction for b in bs])
        rows = _last_of_each(edge, direction)
        cols = [np.concatenate([getattr(b, c) for b in bs]) for c in ("point", "eta", "lam")]
        if rows is not None:
            edge, direction = edge[rows], direction[rows]
            cols = [c[rows] for c in cols]
        n += graph.receive_many(space, direction, edge, *cols)
    return n


def _last_of_each(edge: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
    """Rows (in order) that keep only the last occurrence of every (edge, direction) pair,
    or None when the pairs are already distinct."""
    o = np.lexsort((np.arange(len(edge)), direction, edge))  # the position breaks ties
    e, d = edge[o], direction[o]
    last = np.r_[(e[1:] != e[:-1]) | (d[1:] != d[:-1]), True]
    return None if last.all() else np.sort(o[last])

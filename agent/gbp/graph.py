"""The GBP engine: variables, factors and the messages on their edges, batched per type.

One :class:`FactorGraph` holds any part of the global graph: one robot's local graph (in
an agent process) or every robot's (in process). An edge whose factor and variable belong
to different robots is *remote*: what each side reads of it is what was last *delivered*,
and delivery happens between iterations, through the channel. Every other edge delivers
at once. So a robot's arithmetic is the same whether its peers live in this graph or in
other processes.

An iteration (synchronous schedule) is

1. factor phase: each active factor linearises at the points of its incoming
   variable-to-factor messages (eq. 5), applies DCS (``s = min(1, 2 Phi / (Phi + E))``)
   and the adaptive regulariser (eq. 11), adds its incoming messages and takes the Schur
   complement onto each slot (eq. 3): the factor-to-variable message;
2. variable phase: each variable transports its incoming factor-to-variable messages to
   its current point, sums them in key order (eq. 1), steps ``X <- X (+) Lambda^-1 eta``,
   transports belief and messages to the new point and sends belief minus each factor's
   own message (eq. 2);
3. (caller) remote messages are delivered, subject to dropout and the channel.

Dropout: each message is, with probability ``p``, not delivered; the receiver keeps the
last one, which is transported to its current point when used. Decisions are a pure
function of (seed, edge key, direction, step, iteration) (:func:`agent.gbp.keys.uniform`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.gbp import keys, phases, reference
from agent.gbp.factor import FactorType
from agent.gbp.settings import GBPSettings
from agent.gbp.table import Table
from agent.lie import LieGroup

F2V, V2F = 0, 1


def _msg_columns(space: LieGroup, prefix: str) -> dict:
    d = space.dim
    return {
        f"{prefix}_pt": (space.point_shape, np.float64, 0.0),
        f"{prefix}_eta": ((d,), np.float64, 0.0),
        f"{prefix}_lam": ((d, d), np.float64, 0.0),
        f"{prefix}_ok": ((), bool, False),
    }


class VarStore:
    """Variables of one space: key, current point, last belief (at that point)."""

    def __init__(self, space: LieGroup) -> None:
        self.space = space
        d = space.dim
        self.t = Table(
            {
                "key": ((), np.int64, -1),
                "point": (space.point_shape, np.float64, 0.0),
                "b_eta": ((d,), np.float64, 0.0),
                "b_lam": ((d, d), np.float64, 0.0),
            }
        )
        self.index: dict[int, int] = {}


class EdgeStore:
    """Edges into variables of one space, with both directions' messages.

    ``*_out``: what the local side last computed; ``*_in``: what the other side reads.
    """

    def __init__(self, space: LieGroup) -> None:
        self.space = space
        cols = {
            "key": ((), np.int64, -1),
            "var_key": ((), np.int64, -1),
            "var": ((), np.int64, -1),  # local variable index, -1 if the variable is remote
            "has_factor": ((), bool, False),  # the factor side is in this graph
            "remote": ((), bool, False),  # factor and variable owned by different robots
        }
        for p in ("f2v_out", "f2v_in", "v2f_out", "v2f_in"):
            cols |= _msg_columns(space, p)
        self.t = Table(cols)
        self.index: dict[int, int] = {}
        self._order: np.ndarray | None = None
        self.generation = 0  # counts changes of order()

    def invalidate(self) -> None:
        self._order = None
        self.generation += 1

    def order(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Edges with a local variable sorted by (variable, edge key); segment starts and
        the variables of the segments. Cached until the structure changes."""
        if self._order is None:
            var = self.t["var"]
            sel = np.flatnonzero(var >= 0)
            o = sel[np.lexsort((self.t["key"][sel], var[sel]))]
            v = var[o]
            starts = np.flatnonzero(np.r_[True, v[1:] != v[:-1]]) if len(v) else np.zeros(0, int)
            self._order = o
            self._segs = (starts, v[starts] if len(v) else np.zeros(0, int))
        return self._order, self._segs[0], self._segs[1]


class FactorBlock:
    """All instances of one factor type in this graph."""

    def __init__(self, ftype: FactorType) -> None:
        self.ftype = ftype
        k, m = len(ftype.slots), ftype.res_dim
        cols = {
            "key": ((), np.int64, -1),
            "edges": ((k,), np.int64, -1),
            "L": ((m, m), np.float64, 0.0),
            "lam": ((), np.float64, 0.0),
            "E_prev": ((), np.float64, np.nan),
            "E": ((), np.float64, np.nan),
        }
        for name, shape in ftype.consts.items():
            cols["c_" + name] = (shape, np.float64, 0.0)
        self.t = Table(cols)
        #: where each slot's variable starts in the factor's stacked tangent vector
        self.offs = np.cumsum([0] + [sp.dim for sp in ftype.slots])


@dataclass
class IterStats:
    """One iteration of one graph: the summed energy of its active factors, the largest
    regulariser, how many factors it holds and how many were linearised."""

    energy: float = 0.0
    max_lambda: float = 0.0
    n_factors: int = 0
    n_active: int = 0


class FactorGraph:
    #: Run the numpy reference phases (:mod:`agent.gbp.reference`) instead of the
    #: compiled ones (tests compare the two).
    reference: bool = False
    #: Linearise in compiled code where a factor type has it (:mod:`agent.kernels.factors`;
    #: False: its numpy ``linearise``, with the rest of the phase compiled, bitwise the
    #: reference). The two round differently in the last bits (docs/design/kernels.md).
    compiled_linearise: bool = True

    def __init__(self, settings: GBPSettings) -> None:
        self.s = settings
        self.vars: dict[str, VarStore] = {}
        self.edges: dict[str, EdgeStore] = {}
        self.blocks: dict[str, FactorBlock] = {}

    # ------------------------------------------------------------------ building
    def _stores(self, space: LieGroup) -> tuple[VarStore, EdgeStore]:
        if space.name not in self.vars:
            self.vars[space.name] = VarStore(space)
            self.edges[space.name] = EdgeStore(space)
        return self.vars[space.name], self.edges[space.name]

    def add_variable(self, space: LieGroup, key: int, point: np.ndarray) -> int:
        vs, _ = self._stores(space)
        if key in vs.index:
            raise ValueError(f"variable {key} exists")
        i = int(vs.t.append(key=key, point=point)[0])
        vs.index[key] = i
        return i

    def has_variable(self, space: LieGroup, key: int) -> bool:
        return space.name in self.vars and key in self.vars[space.name].index

    def point(self, space: LieGroup, key: int) -> np.ndarray:
        vs = self.vars[space.name]
        return vs.t["point"][vs.index[key]].copy()

    def _edge(self, space: LieGroup, ekey: int, var_key: int) -> int:
        vs, es = self._stores(space)
        j = es.index.get(ekey)
        if j is None:
            fowner = keys.factor_owner(ekey)
            ident = space.identity(1)[0]
            j = int(
                es.t.append(
                    key=ekey,
                    var_key=var_key,
                    remote=bool(fowner != keys.var_owner(var_key)),
                    f2v_out_pt=ident,
                    f2v_in_pt=ident,
                    v2f_out_pt=ident,
                    v2f_in_pt=ident,
                )[0]
            )
            es.index[ekey] = j
        v = vs.index.get(var_key, -1)
        if v >= 0 and es.t["var"][j] < 0:
            es.t["var"][j] = v
            if not es.t["remote"][j]:
                # a new edge's first variable-to-factor message is the current belief
                es.t["v2f_in_pt"][j] = vs.t["point"][v]
                es.t["v2f_in_eta"][j] = vs.t["b_eta"][v]
                es.t["v2f_in_lam"][j] = vs.t["b_lam"][v]
                es.t["v2f_in_ok"][j] = True
        es.invalidate()
        return j

    def add_factor(
        self,
        ftype: FactorType,
        fkey: int,
        var_keys: list[int],
        L: np.ndarray,
        **consts: np.ndarray,
    ) -> None:
        """Add one factor; slot ``i`` connects to the variable ``var_keys[i]``, which may
        be remote (owned by another robot, not in this graph)."""
        if ftype.name not in self.blocks:
            self.blocks[ftype.name] = FactorBlock(ftype)
        blk = self.blocks[ftype.name]
        e = []
        for slot, (space, vk) in enumerate(zip(ftype.slots, var_keys, strict=True)):
            j = self._edge(space, keys.edge_key(fkey, slot), vk)
            self.edges[space.name].t["has_factor"][j] = True
            e.append(j)
        blk.t.append(
            key=fkey,
            edges=np.array(e),
            L=L,
            lam=self.s.lambda_init,
            **{"c_" + k: v for k, v in consts.items()},
        )

    def add_remote_factor_edge(self, space: LieGroup, ekey: int, var_key: int) -> None:
        """Register, on the variable's side, an edge whose factor lives on another robot."""
        self._edge(space, ekey, var_key)

    # ------------------------------------------------------------------ iterating
    def iterate(self, step: int, iteration: int) -> IterStats:
        st = IterStats()
        for blk in self.blocks.values():
            self._factor_phase(blk, step, iteration, st)
        for name in self.vars:
            self._variable_phase(name, step, iteration)
        return st

    def _dropped(
        self, ekeys: np.ndarray, direction: int, step: int, it: int, p: float
    ) -> np.ndarray:
        return reference.dropped(self, ekeys, direction, step, it, p)

    def linearise(
        self, ft: FactorType, X: list[np.ndarray], c: dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Residuals and Jacobians of instances of ``ft`` as this graph's phases compute
        them (compiled or numpy: :attr:`compiled_linearise`), for code outside the phases
        that must agree with them to the last bit (the window's marginalisation)."""
        if self.compiled_linearise and not self.reference:
            return phases.linearise(ft, X, c)
        return ft.linearise(X, c)

    def _factor_phase(self, blk: FactorBlock, step: int, it: int, st: IterStats) -> None:
        if blk.t.n == 0:
            return
        st.n_factors += blk.t.n
        if blk.ftype.constant:
            return  # its message is fixed and already delivered
        if self.reference:
            reference.factor_phase(self, blk, step, it, st)
        else:
            phases.factor_phase(self, blk, step, it, st)

    def _variable_phase(self, name: str, step: int, it: int) -> None:
        if self.reference:
            reference.variable_phase(self, name, step, it)
        else:
            phases.variable_phase(self, name, step, it)

    # ------------------------------------------------------------------ sliding window
    def size(self) -> dict[str, int]:
        """Rows in the tables: variables, factors (constant ones included) and edges."""
        return {
            "vars": sum(v.t.n for v in self.vars.values()),
            "factors": sum(b.t.n for b in self.blocks.values()),
            "edges": sum(e.t.n for e in self.edges.values()),
        }

    # ------------------------------------------------------------------ remote messages
    def remote_out(self, step: int, it: int) -> list[tuple[str, int, np.ndarray]]:
        """Remote messages this graph's side sends after iteration ``it``, after GBP's
        external dropout: (space name, direction, edge indices)."""
        out = []
        p = self.s.dropout_external
        for name, es in self.edges.items():
            t = es.t
            if t.n == 0:
                continue
            rem = t["remote"]
            f = np.flatnonzero(rem & t["has_factor"] & t["f2v_out_ok"])
            f = f[~self._dropped(t["key"][f], F2V, step, it, p)]
            v = np.flatnonzero(rem & (t["var"] >= 0) & t["v2f_out_ok"])
            v = v[~self._dropped(t["key"][v], V2F, step, it, p)]
            out.append((name, F2V, f))
            out.append((name, V2F, v))
        return out

    def deliver_local(self, step: int, it: int, link_ok) -> int:
        """In-process delivery of remote edges whose both sides are in this graph.

        ``link_ok(sender, receiver, step, it)`` (vectorised) is the channel. Returns the
        number of messages delivered."""
        n = 0
        for name, direction, e in self.remote_out(step, it):
            t = self.edges[name].t
            e = e[(t["var"][e] >= 0) & t["has_factor"][e]]
            fo = keys.factor_owner(t["key"][e])
            vo = keys.var_owner(t["var_key"][e])
            snd, rcv = (fo, vo) if direction == F2V else (vo, fo)
            e = e[link_ok(snd, rcv, step, it)]
            src, dst = ("f2v_out", "f2v_in") if direction == F2V else ("v2f_out", "v2f_in")
            for suffix in ("_pt", "_eta", "_lam", "_ok"):
                t[dst + suffix][e] = t[src + suffix][e]
            n += len(e)
        return n

    def receive(self, space: str, direction: int, ekey: int, point, eta, lam) -> bool:
        """Store one delivered remote message; False if this graph has no such edge side."""
        return (
            self.receive_many(
                space,
                np.array([direction]),
                np.array([ekey], dtype=np.int64),
                np.asarray(point)[None],
                np.asarray(eta)[None],
                np.asarray(lam)[None],
            )
            == 1
        )

    def receive_many(
        self,
        space: str,
        direction: np.ndarray,
        ekeys: np.ndarray,
        point: np.ndarray,
        eta: np.ndarray,
        lam: np.ndarray,
    ) -> int:
        """Store delivered remote messages (row ``i``: ``direction[i]`` on edge ``ekeys[i]``
        of ``space``; the (edge, direction) pairs are distinct, as in one GBP batch). Rows
        without a matching remote edge side in this graph are ignored. Returns how many were
        stored."""
        es = self.edges.get(space)
        if es is None or len(ekeys) == 0:
            return 0
        get = es.index.get
        j = np.fromiter((get(k, -1) for k in ekeys.tolist()), np.int64, len(ekeys))
        t = es.t
        jj = np.maximum(j, 0)
        hit = (j >= 0) & t["remote"][jj]
        n = 0
        for pre, sel in (
            ("f2v_in", hit & (direction == F2V) & (t["var"][jj] >= 0)),
            ("v2f_in", hit & (direction == V2F) & t["has_factor"][jj]),
        ):
            if not sel.any():
                continue
            rows = j[sel]
            t[pre + "_pt"][rows] = point[sel]
            t[pre + "_eta"][rows] = eta[sel]
            t[pre + "_lam"][rows] = lam[sel]
            t[pre + "_ok"][rows] = True
            n += int(sel.sum())
        return n

"""The receiver's checks of a peer's batch (docs/design/security.md) and its bounded queues.

- ``check_values`` against numpy (eigvalsh, the rotation's R^T R, det): every Lambda
  bounded and PSD to ``PSD_RTOL``, every group element a rigid motion to ``ROT_TOL``;
- ``check_owners`` / ``SenderCheck`` against the rule written out in Python on real
  graphs: a sender may send only from its side of an edge it shares with the receiver;
- the inbox: replays refused, exact repeats counted as duplicates (the first kept), a
  batch failing the sender check dropped at release without touching what was stored,
  bounded room; the receive queue: the oldest GBP batch dropped first, never a control;
  the size limit before any copy;
- live, with real Zenoh: wrong batches with valid framing (not PSD, a bad rotation, edges
  of another robot pair, a replay) are refused, counted and logged by reason, and the
  lockstep estimates are exactly the clean run's.
"""

from __future__ import annotations

import json
import queue
import re
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol as P
from agent import credentials as C
from agent.exchange import SenderCheck, encode_outgoing, incoming, outgoing_stacked
from agent.gbp import keys as K
from agent.gbp.settings import GBPSettings
from agent.lie import SE3
from agent.node import Agent, AgentConfig
from agent.robot import Robot
from agent.session import Security, zenoh_config
from agent.transport import Inbox, ReceiveQueue, gbp_sender
from coordinator.runs.config import RunConfig
from coordinator.runs.inproc import run_gbp
from coordinator.runtime.launcher import run_emulator
from coordinator.world.channel import ChannelConfig
from coordinator.world.simulated import World, WorldConfig
from protocol import gbpwire as W
from protocol.codec import encode_gbp_batch
from tests import attacker as A
from tests.attacker import Blk

HYP = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------- values


def rotation(rng: np.random.Generator, m: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(m, m)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


#: How a Lambda is made: least eigenvalue relative to tau = PSD_RTOL max(1, ||lam||_F).
LAM_KINDS = ["psd", "rank1", "zero", "within_tol", "indefinite", "negative", "huge", "big_ok"]
#: How a group element is made.
POINT_KINDS = ["exact", "rounded", "skewed", "reflected", "last_row", "last_row_tiny"]


def make_lam(rng: np.random.Generator, d: int, kind: str) -> np.ndarray:
    """A symmetric d x d Lambda of the given kind, its eigenvalues placed well away from the
    PSD threshold (or well inside the tolerance) so that the verdict is not a rounding."""
    V = rotation(rng, d)
    scale = 10.0 ** rng.uniform(-2, 6)
    s = scale * rng.uniform(0.1, 1.0, d)
    if kind == "rank1":
        s[1:] = 0.0
    elif kind == "zero":
        s[:] = 0.0
    elif kind in ("within_tol", "indefinite"):
        tau = W.PSD_RTOL * max(1.0, float(np.linalg.norm(s)))
        s[0] = -0.1 * tau if kind == "within_tol" else -1e3 * tau
    elif kind == "negative":
        s = -s
    elif kind == "huge":
        s[:] = W.LAM_MAX * 10.0
    elif kind == "big_ok":
        s[:] = W.LAM_MAX * 0.01
    lam = (V * s) @ V.T
    return 0.5 * (lam + lam.T)


def make_point(rng: np.random.Generator, k: int, kind: str) -> np.ndarray:
    T = np.eye(k)
    T[: k - 1, : k - 1] = rotation(rng, k - 1)
    T[: k - 1, k - 1] = rng.normal(size=k - 1) * 10
    if kind == "rounded":
        T[: k - 1, : k - 1] += 1e-13 * rng.normal(size=(k - 1, k - 1))
    elif kind == "skewed":
        T[0, 0] += 10.0 ** rng.uniform(-7, -1)
    elif kind == "reflected":
        T[: k - 1, 0] = -T[: k - 1, 0]
    elif kind == "last_row":
        T[k - 1, int(rng.integers(0, k))] += 10.0 ** rng.uniform(-6, 0)
    elif kind == "last_row_tiny":
        T[k - 1, 0] = 1e-12
    return T


def reference_values(blocks: list[Blk]) -> tuple[str, int, int] | None:
    """The first (check, block, row) broken, by numpy, in the kernel's order: per block
    every group element, then every Lambda."""
    for b, blk in enumerate(blocks):
        for i, T in enumerate(blk.point if blk.point.ndim == 3 else ()):
            m = T.shape[0] - 1
            R = T[:m, :m]
            if np.abs(R.T @ R - np.eye(m)).max() > W.ROT_TOL:
                return "rotation", b, i
            if np.abs(T[m] - np.eye(m + 1)[m]).max() > W.ROT_TOL:
                return "last_row", b, i
            if np.linalg.det(R) <= 0:
                return "reflection", b, i
        for i, lam in enumerate(blk.lam):
            if np.abs(lam).max() > W.LAM_MAX:
                return "lam_bound", b, i
            tau = W.PSD_RTOL * max(1.0, float(np.linalg.norm(lam)))
            if np.linalg.eigvalsh(lam)[0] < -tau:
                return "not_psd", b, i
    return None


@st.composite
def value_batches(draw):  # noqa: ANN001, ANN201
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    blocks, edge = [], 0
    for _ in range(draw(st.integers(1, 3))):
        shape = draw(st.sampled_from([(2,), (3,), (6,), (3, 3), (4, 4)]))
        n = draw(st.integers(1, 4))
        d = shape[0] if len(shape) == 1 else shape[0] * (shape[0] - 1) // 2
        lam_kinds = draw(st.lists(st.sampled_from(LAM_KINDS), min_size=n, max_size=n))
        lam = np.stack([make_lam(rng, d, kd) for kd in lam_kinds])
        if len(shape) == 1:
            point = rng.normal(size=(n, *shape)) * 100
        else:
            kinds = draw(st.lists(st.sampled_from(POINT_KINDS), min_size=n, max_size=n))
            point = np.stack([make_point(rng, shape[0], kd) for kd in kinds])
        e = np.arange(edge, edge + n, dtype=np.int64)
        edge += n
        blocks.append(Blk(e, np.zeros(n, np.int64), point, rng.normal(size=(n, d)), lam))
    return blocks


@HYP
@given(value_batches())
def test_check_values_equals_numpy(blocks: list[Blk]) -> None:
    data = encode_gbp_batch(1, 2, 3, 4, blocks)
    head, got = W.scan_checked(data)
    assert head == W.scan(data) and head is not None
    assert W.check_values(data) == got
    want = reference_values(blocks)
    if want is None:
        assert got is None
        return
    assert got is not None, want
    check, b, i = want
    field = "lam" if check in ("lam_bound", "not_psd") else "point"
    assert got.check == check and got.reason.startswith(f"blocks[{b}].{field}[{i}]: "), (got, want)


def test_rejection_reasons_name_the_field_and_the_value() -> None:
    rng = np.random.default_rng(0)
    lam = np.stack([make_lam(rng, 3, "psd"), make_lam(rng, 3, "psd")])
    lam[1] = -lam[1]
    blk = Blk(np.arange(2), np.zeros(2, np.int64), np.zeros((2, 3)), np.zeros((2, 3)), lam)
    why = W.check_values(encode_gbp_batch(1, 2, 3, 4, [blk]))
    least = np.linalg.eigvalsh(lam[1])[0]
    assert why.check == "not_psd"
    assert why.reason == (
        f"blocks[0].lam[1]: min eigenvalue {least:.3g} < -1e-09 * max(1, ||lam||_F = "
        f"{np.linalg.norm(lam[1]):.3g}) (not PSD)"
    )
    big = Blk(blk.edge, blk.direction, blk.point, blk.eta, np.tile(np.eye(3) * 1e101, (2, 1, 1)))
    why = W.check_values(encode_gbp_batch(1, 2, 3, 4, [big]))
    assert why == W.Rejection(
        "lam_bound", "blocks[0].lam[0]: max |entry| 1e+101 is over the bound 1e+100"
    )
    T = SE3.exp(rng.normal(size=(2, 6)))
    T[1, 0, 0] += 2e-6
    se3 = Blk(blk.edge, blk.direction, T, np.zeros((2, 6)), np.tile(np.eye(6), (2, 1, 1)))
    why = W.check_values(encode_gbp_batch(1, 2, 3, 4, [se3]))
    assert why.check == "rotation"
    assert re.fullmatch(
        r"blocks\[0\]\.point\[1\]: rotation not orthonormal: max \|R\^T R - I\| = \S+ > 1e-09",
        why.reason,
    )
    T[1, 0, 0] -= 2e-6
    T[0, :3, 1] *= -1.0
    why = W.check_values(encode_gbp_batch(1, 2, 3, 4, [se3]))
    assert why.check == "reflection" and why.reason.startswith("blocks[0].point[0]: det R = -1 ")


def test_clean_messages_pass_the_value_checks() -> None:
    """Every batch of a short run with a window (SE(3) robots, R^3 markers) passes."""
    world, robots = swarm(n=5, steps=4, window=2)
    n = 0
    for t in range(1, 5):
        sensing = world.advance()
        for r in robots:
            r.sense(sensing[r.id])
        for k in range(5):
            for r in robots:
                r.iterate(t, k)
                enc = encode_outgoing(outgoing_stacked(r.graph, r.id, t, k), r.id, t, k)
                for i in range(len(enc.receivers)):
                    assert W.check_values(enc.batch(i)) is None
                    n += enc.messages[i]
    assert n > 0


# ----------------------------------------------------------------------------- owners


def swarm(n: int = 5, steps: int = 3, window: int | None = None, seed: int = 4):
    world = World(WorldConfig(robots=n, steps=steps, seed=seed))
    s = GBPSettings(seed=seed, iters_per_step=5)
    return world, [Robot(i, world.priors[i], s, window=window) for i in range(n)]


def run_swarm(robots: list[Robot], world: World, steps: int, iters: int = 3) -> dict:
    """Run with immediate delivery; returns the last iteration's batches by (sender,
    receiver)."""
    last: dict[tuple[int, int], bytes] = {}
    for t in range(1, steps + 1):
        sensing = world.advance()
        for r in robots:
            r.sense(sensing[r.id])
        for k in range(iters):
            wire: dict[int, list[bytes]] = {}
            for r in robots:
                r.iterate(t, k)
                enc = encode_outgoing(outgoing_stacked(r.graph, r.id, t, k), r.id, t, k)
                for i, peer in enumerate(enc.receivers):
                    wire.setdefault(peer, []).append(enc.batch(i))
                    last[(r.id, peer)] = enc.batch(i)
            for peer, batches in wire.items():
                incoming(robots[peer].graph, W.gather(batches))
    return last


def reference_owner(graph, me: int, sender: int, edge: int, direction: int, shape: tuple) -> bool:
    """The rule in Python: may ``sender`` send ``direction`` on ``edge`` to ``me``?"""
    fo = int(K.factor_owner(edge))
    if fo != (sender if direction == 0 else me):
        return False
    for es in graph.edges.values():
        t = es.t
        hit = np.flatnonzero(t["key"] == edge)
        if len(hit):
            if tuple(es.space.point_shape) != tuple(shape):
                return False
            vo = int(K.var_owner(t["var_key"][hit[0]]))
            return vo == (me if direction == 0 else sender)
    return True  # not an edge of this graph: its message is ignored


@pytest.fixture(scope="module")
def grown() -> tuple[list[Robot], dict]:
    world, robots = swarm(n=6, steps=3)
    return robots, run_swarm(robots, world, 3)


def test_real_batches_pass_the_sender_check_and_readdressed_ones_do_not(grown) -> None:
    robots, last = grown
    checked = refused = 0
    for (s, r), data in last.items():
        check = SenderCheck(robots[r].graph, r)
        assert check(data) is None
        checked += 1
        msg = P.decode(data)
        if not msg.blocks:
            continue
        for q in range(len(robots)):
            if q in (s, r):
                continue
            forged = encode_gbp_batch(q, r, msg.step, msg.iteration, msg.blocks)
            why = check(forged)
            assert why is not None and why.check == "edge", (s, r, q)
            assert re.match(r"blocks\[\d+\]\.edge\[\d+\] = -?\d+ \((f2v|v2f)\): its ", why.reason)
            refused += 1
    assert checked > 10 and refused > 10
    # one call on many batches (real ones and forged ones) gives each one's verdict
    for r in range(len(robots)):
        check = SenderCheck(robots[r].graph, r)
        mixed = [d for (s, rr), d in sorted(last.items()) if rr == r]
        mixed += [encode_gbp_batch(r - 1 if r else 1, r, 1, 0, P.decode(d).blocks) for d in mixed]
        assert check.many(mixed) == [check(d) for d in mixed]
        assert any(check.many(mixed)) and not all(check.many(mixed))


@HYP
@given(st.data())
def test_check_owners_equals_the_rule(grown, data) -> None:
    """Rows drawn from the receiver's own edges (either direction, any claimed sender),
    other robots' edges and random keys: the compiled check agrees with the rule."""
    robots, last = grown
    r = data.draw(st.integers(0, len(robots) - 1))
    g = robots[r].graph
    sender = data.draw(st.integers(0, len(robots)).filter(lambda s: s != r))
    pool = np.concatenate([es.t["key"] for es in g.edges.values() if es.t.n])
    other = np.concatenate(
        [es.t["key"] for q in robots if q.id != r for es in q.graph.edges.values() if es.t.n]
    )
    n = data.draw(st.integers(1, 6))
    rows = []
    for _ in range(n):
        src = data.draw(st.sampled_from(["own", "other", "random"]))
        if src == "own":
            e = int(data.draw(st.sampled_from(pool.tolist())))
        elif src == "other":
            e = int(data.draw(st.sampled_from(other.tolist())))
        else:
            owner = data.draw(st.sampled_from([r, sender, len(robots) + 1]))
            e = K.edge_key(K.factor_key(K.F_OBSERVATION, owner, 3, 1), data.draw(st.integers(0, 1)))
        rows.append((e, data.draw(st.integers(0, 1))))
    rows = list(dict.fromkeys(rows))
    shape = data.draw(st.sampled_from([(3,), (4, 4)]))
    m = len(rows)
    d = 3 if shape == (3,) else 6
    point = np.zeros((m, 3)) if shape == (3,) else np.tile(np.eye(4), (m, 1, 1))
    blk = Blk(
        np.array([e for e, _ in rows], np.int64),
        np.array([x for _, x in rows], np.int64),
        point,
        np.zeros((m, d)),
        np.tile(np.eye(d), (m, 1, 1)),
    )
    batch = encode_gbp_batch(sender, r, 1, 0, [blk])
    want = all(reference_owner(g, r, sender, e, x, shape) for e, x in rows)
    got = SenderCheck(g, r)(batch)
    assert (got is None) == want, (got, rows)


# ----------------------------------------------------------------------------- inbox


def batch(sender: int, receiver: int, step: int, it: int, seed: int = 0, n: int = 2) -> bytes:
    rng = np.random.default_rng(seed)
    lam = np.stack([make_lam(rng, 3, "psd") for _ in range(n)])
    edge = np.array([K.edge_key(K.factor_key(K.F_OBSERVATION, sender, 1, j), 1) for j in range(n)])
    blk = Blk(edge, np.zeros(n, np.int64), rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), lam)
    return encode_gbp_batch(sender, receiver, step, it, [blk])


class Told(list):
    def __call__(self, what, sender, step, it, why) -> None:  # noqa: ANN001
        self.append((what, sender, step, it, why.check))


def key(receiver: int, sender: int) -> str:
    return P.gbp_key("t", receiver, sender)


def inbox(check=None) -> tuple[Inbox, Told]:  # noqa: ANN001
    told = Told()
    box = Inbox(check=check, report=told)
    for s in range(1, 6):  # every sender's key known: the fast path
        box.add(P.decode(batch(s, 0, 0, 0)), None, key(0, s))
    box.release((0, 0))
    return box, told


def test_replays_are_refused_and_repeats_are_duplicates() -> None:
    box, told = inbox()
    a, b = batch(1, 0, 1, 0, seed=1), batch(1, 0, 1, 1, seed=2)
    assert box.take(key(0, 1), a) == (1, 2)
    assert box.take(key(0, 1), a) == (1, 0)  # the same again, waiting: a duplicate
    assert box.take(key(0, 1), b) == (1, 2)
    assert len(box.release((1, 0))) == 1
    assert box.take(key(0, 1), a) == (1, 0)  # (1, 0) again, taken already: a duplicate
    assert len(box.release((1, 1))) == 1
    assert box.take(key(0, 1), a) == (1, 0)  # older than (1, 1): a replay
    assert box.take(key(0, 1), batch(1, 0, 0, 5, seed=3)) == (1, 0)  # a replay, new bytes
    assert told == [
        ("duplicate", 1, 1, 0, "duplicate"),
        ("duplicate", 1, 1, 0, "duplicate"),
        ("rejected", 1, 1, 0, "replay"),
        ("rejected", 1, 0, 5, "replay"),
    ]
    assert box.release((9, 9)) == []


def test_a_refused_value_keeps_the_batch_before_it() -> None:
    box, told = inbox()
    good = batch(2, 0, 1, 0, seed=1)
    msg = P.decode(good)
    lam = np.array(msg.blocks[0].lam)
    lam[1] = -lam[1]
    b0 = msg.blocks[0]
    bad = encode_gbp_batch(2, 0, 1, 0, [Blk(b0.edge, b0.direction, b0.point, b0.eta, lam)])
    assert box.take(key(0, 2), good) == (2, 2)
    assert box.take(key(0, 2), bad) == (2, 0)
    assert told == [("rejected", 2, 1, 0, "not_psd")]
    (rows,) = box.release((1, 0))
    np.testing.assert_array_equal(rows.lam, msg.blocks[0].lam)


class Refuse:
    """A sender check that refuses the batches whose bytes are in ``bad``."""

    def __init__(self, bad: set[bytes]) -> None:
        self.bad, self.calls, self.epoch = bad, 0, object()

    def many(self, data: list[bytes]) -> list:
        self.calls += len(data)
        return [W.Rejection("edge", "forged") if d in self.bad else None for d in data]


def test_a_forged_first_batch_neither_counts_as_sent_nor_hides_the_real_one() -> None:
    forged, real = batch(3, 0, 1, 0, seed=1), batch(3, 0, 1, 0, seed=2)
    check = Refuse({forged})
    box, told = inbox(lambda: check)
    check.calls = 0
    box.take(key(0, 3), forged)
    assert box.arrived(1, 0) == {3}
    assert box.senders(1, 0) == set()  # refused where the graph has the step
    assert box.arrived(1, 0) == set()
    box.take(key(0, 3), real)
    assert box.senders(1, 0) == {3} and box.senders(1, 0) == {3}
    assert check.calls == 2  # once a batch: the verdict is kept while the epoch is
    (rows,) = box.release((1, 0))
    assert check.calls == 2
    np.testing.assert_array_equal(rows.lam, P.decode(real).blocks[0].lam)
    assert told == [("rejected", 3, 1, 0, "edge")]


def test_a_batch_refused_at_release_leaves_the_graph_as_it_was(grown) -> None:
    """Release drops the forged batch whole: the receiver's tables keep what they held."""
    robots, last = grown
    (s, r), data = next(((s, r), d) for (s, r), d in last.items() if P.decode(d).blocks)
    q = next(q for (q, rr) in last if rr == r and q != s and P.decode(last[(q, r)]).blocks)
    g = robots[r].graph
    cols = ("f2v_in_lam", "v2f_in_lam", "f2v_in_ok", "v2f_in_ok")
    before = {n: {c: es.t[c].copy() for c in cols} for n, es in g.edges.items()}
    msg = P.decode(last[(q, r)])
    forged = encode_gbp_batch(s, r, msg.step + 1, 0, msg.blocks)  # q's edges, from s
    told = Told()
    box = Inbox(check=lambda: SenderCheck(g, r), report=told)
    box.add(P.decode(forged), forged, key(r, s))
    assert incoming(g, box.release((msg.step + 1, 0))) == 0
    assert told == [("rejected", s, msg.step + 1, 0, "edge")]
    for n, es in g.edges.items():
        for c, v in before[n].items():
            np.testing.assert_array_equal(es.t[c], v)


def test_the_checks_can_be_turned_off_to_measure_them(monkeypatch) -> None:
    monkeypatch.setattr(Inbox, "CHECKS", False)
    good = batch(2, 0, 1, 0, seed=1)
    msg = P.decode(good)
    b0 = msg.blocks[0]
    bad = encode_gbp_batch(2, 0, 1, 0, [Blk(b0.edge, b0.direction, b0.point, b0.eta, -b0.lam)])
    check = Refuse({bad})
    box, told = inbox(lambda: check)
    assert box.take(key(0, 2), bad) == (2, 2)
    assert box.senders(1, 0) == {2} and len(box.release((1, 0))) == 1
    assert check.calls == 0 and told == []


def test_inbox_room_is_bounded_oldest_first(monkeypatch) -> None:
    box, told = inbox()
    monkeypatch.setattr(Inbox, "MAX_BATCHES", 3)
    for it in range(4):
        box.take(key(0, 1), batch(1, 0, 1, it, seed=it))
    assert told == [("dropped", 1, 1, 0, "inbox_full")]
    assert box.senders(1, 0) == set() and box.senders(1, 3) == {1}
    monkeypatch.setattr(Inbox, "MAX_BATCHES", 100)
    for j in range(Inbox.MAX_CANDIDATES + 1):  # different batches of one iteration
        box.take(key(0, 2), batch(2, 0, 2, 0, seed=10 + j))
    assert told[1:] == [("dropped", 2, 2, 0, "candidates")]
    monkeypatch.setattr(Inbox, "MAX_BYTES", 3 * len(batch(1, 0, 1, 0)))
    box.take(key(0, 3), batch(3, 0, 2, 1))  # by bytes: (1, 1) goes, then (1, 2), ...
    assert told[2:] == [("dropped", 1, 1, i, "inbox_full") for i in (1, 2, 3)] + [
        ("dropped", 2, 2, 0, "inbox_full")
    ] * (Inbox.MAX_CANDIDATES - 2)


# ----------------------------------------------------------------------------- queue


def test_gbp_sender_of_keys() -> None:
    assert gbp_sender(P.gbp_key("gbp", 3, 7)) == 7
    assert gbp_sender("swarm/r/robot/3/gbp/x") == -1
    assert gbp_sender(P.ctl_key("gbp", "iterate")) is None
    assert gbp_sender(P.sense_key("r", 3)) is None


def test_receive_queue_drops_the_oldest_batch_never_a_control() -> None:
    told: list = []
    q = ReceiveQueue(max_batches=3, max_bytes=100, report=lambda e, f: told.append((e, f)))
    gbp = [(P.gbp_key("r", 0, s), bytes([s]) * 10) for s in (1, 2, 1, 3, 2)]
    ctl = [(P.ctl_key("r", "iterate"), b"c%d" % i) for i in range(3)]
    order = [gbp[0], ctl[0], gbp[1], gbp[2], ctl[1], gbp[3], gbp[4], ctl[2]]
    for k, d in order:
        q.put(k, d)
    got = []
    while True:
        try:
            got.append(q.get(timeout=0.01))
        except queue.Empty:
            break
    assert got == [ctl[0], gbp[2], ctl[1], gbp[3], gbp[4], ctl[2]]  # the two oldest gone
    assert q.drops()[0] == {1: 1, 2: 1}
    assert told == [("queue_drop", {"counts": {"1": 1}})]  # then rate-limited
    big = ReceiveQueue(max_batches=100, max_bytes=25)
    for s in (1, 2, 3):
        big.put(P.gbp_key("r", 0, s), b"x" * 10)
    assert len(big) == 2 and big.drops()[0] == {1: 1}  # by bytes


def test_receive_queue_under_a_flood_stays_bounded() -> None:
    q = ReceiveQueue(max_batches=50, max_bytes=10**6)
    stop = threading.Event()

    def flood() -> None:
        i = 0
        while not stop.is_set():
            q.put(P.gbp_key("r", 0, 1 + i % 5), b"y" * 100)
            if i % 100 == 0:
                q.put(P.ctl_key("r", "iterate"), b"ctl")
            i += 1

    th = threading.Thread(target=flood)
    th.start()
    ctl = 0
    deadline = time.monotonic() + 0.5
    while time.monotonic() < deadline:
        try:
            k, _ = q.get(timeout=0.01)
            ctl += "ctl" in k
            time.sleep(1e-4)  # a slow main thread
        except queue.Empty:
            pass
    stop.set()
    th.join()
    assert len(q) <= 50 + 10**4 and q._n <= 50  # noqa: SLF001
    assert sum(q.drops()[0].values()) > 0 and ctl > 0


class FakePayload:
    def __init__(self, n: int) -> None:
        self.n = n

    def __len__(self) -> int:
        return self.n

    def to_bytes(self) -> bytes:
        raise AssertionError("copied a payload over the limit")


class FakeSample:
    def __init__(self, key: str, n: int) -> None:
        self.key_expr, self.payload = key, FakePayload(n)


def test_the_size_limit_comes_before_any_copy() -> None:
    agent = Agent(AgentConfig(), None)
    agent._enqueue(FakeSample(P.gbp_key("r", 0, 4), P.MAX_MESSAGE_BYTES + 1))  # noqa: SLF001
    agent._enqueue(FakeSample(P.ctl_key("r", "stop"), P.MAX_MESSAGE_BYTES + 1))  # noqa: SLF001
    assert len(agent.q) == 0 and agent.q.drops()[1] == {4: 1, -1: 1}


# ----------------------------------------------------------------------------- live


def config(n: int = 5, steps: int = 4, iters: int = 6, seed: int = 3) -> RunConfig:
    return RunConfig(
        world=WorldConfig(robots=n, steps=steps, seed=seed),
        gbp=GBPSettings(seed=seed, iters_per_step=iters),
        channel=ChannelConfig(seed=seed),
    )


def step_done(out: Path, step: int) -> bool:
    log = out / "coordinator.jsonl"
    return log.exists() and f'"step_done", "fields": {{"step": {step},' in log.read_text()


def wait_step_done(out: Path, step: int, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not step_done(out, step) and time.monotonic() < deadline:
        time.sleep(0.02)


def in_background(open_attacker, script, errors: list):  # noqa: ANN001, ANN201
    """An ``on_started`` callback: a thread that opens ``open_attacker(procs)`` and runs
    ``script(attacker)``; what goes wrong is appended to ``errors``."""

    def on_started(procs) -> None:  # noqa: ANN001
        def go() -> None:
            try:
                att = open_attacker(procs)
            except Exception as e:  # noqa: BLE001
                errors.append(e)
                return
            try:
                script(att)
                time.sleep(0.3)
            except Exception as e:  # noqa: BLE001
                errors.append(e)
            finally:
                att.close()

        threading.Thread(target=go, daemon=True).start()

    return on_started


def attack(out: Path, run: str, errors: list, forged: Counter):  # noqa: ANN201
    """An ``on_started`` callback: an attacker thread that, in step 1, republishes a real
    batch as it is (a retransmission), made non-PSD and with a bad rotation (same key,
    same iteration), and puts a robot's batch to a receiver under another sender's key,
    dated (2, 0); once step 2 is done, replays the batches of (1, 0)."""

    def script(att: A.Attacker) -> None:
        full = att.wait_for(lambda c: c.at == (1, 1) and c.msg.n_messages > 0)
        att.put("copy", full.key, full.data)  # a retransmission: not an attack
        forged["copy"] += 1
        for what, f in (("not_psd", A.not_psd), ("rotation", A.bad_rotation)):
            att.put(what, full.key, f(full))
            forged[what] += 1
        # q's batch to r, as if s had sent it: edges of another robot pair
        q_to_r = att.wait_for(lambda c: c.at == (1, 2) and c.msg.n_messages > 0)
        r, q = q_to_r.msg.receiver, q_to_r.msg.sender
        s = next(x for x in range(5) if x not in (r, q))
        att.put("edge", P.gbp_key(run, r, s), A.readdressed(q_to_r, s, 2, 0))
        forged["edge"] += 1
        old = [c for c in att.captured if c.at == (1, 0)]
        wait_step_done(out, 2)
        for c in old:
            att.put("replay", c.key, c.data)
            forged["replay"] += 1

    return in_background(lambda procs: A.Attacker(A.router_endpoint(procs), run), script, errors)


def attack_as_robot(out: Path, run: str, q: int, errors: list, forged: Counter):  # noqa: ANN201
    """An ``on_started`` callback: an attacker holding robot ``q``'s credentials (the run is
    authenticated, so it hears only ``q``'s inbox and puts only ``q``'s batches). It takes a
    real batch p -> q of step 1 and sends, as q: that batch to p, made non-PSD and with a bad
    rotation; to a third robot r, dated (2, 0) (edges q does not hold a side of there); and,
    once step 2 is done, to p dated (1, 0) (a replay)."""

    def open_attacker(procs) -> A.Attacker:  # noqa: ANN001
        endpoint = A.router_endpoint(procs)
        me = C.load(C.RunCredentials(out / "credentials").robot(q))
        conf = zenoh_config("client", (endpoint,), (), security=Security(credentials=me))
        return A.Attacker(endpoint, run, config=conf, listen=P.gbp_inbox(run, q))

    def script(att: A.Attacker) -> None:
        full = att.wait_for(lambda c: c.at == (1, 1) and c.msg.n_messages > 0)
        p = full.msg.sender
        r = next(x for x in range(5) if x not in (p, q))
        for what, f in (("not_psd", A.not_psd), ("rotation", A.bad_rotation)):
            att.put(what, P.gbp_key(run, p, q), f(full, sender=q, receiver=p))
            forged[what] += 1
        att.put("edge", P.gbp_key(run, r, q), A.readdressed(full, q, 2, 0, receiver=r))
        forged["edge"] += 1
        wait_step_done(out, 2)
        att.put("replay", P.gbp_key(run, p, q), A.readdressed(full, q, 1, 0, receiver=p))
        forged["replay"] += 1

    return in_background(open_attacker, script, errors)


def emulate(cfg: RunConfig, out: Path, **kw) -> object:  # noqa: ANN003
    """``run_emulator`` without authentication or access control, so that the attacker
    reaches every key: a stronger attacker than a robot whose credentials confine it to its
    own keys (:func:`attack_as_robot`), which can send these batches on its own keys only."""
    return run_emulator(cfg, out, secure=False, **kw)


def agent_logs(out: Path) -> list[list[dict]]:
    return [
        [json.loads(x) for x in p.read_text().splitlines()]
        for p in sorted((out / "logs").glob("agent-*.jsonl"))
    ]


def test_wrong_batches_with_valid_framing_are_refused_live(tmp_path: Path) -> None:
    """Not PSD, a non-orthonormal rotation, another pair's edges, a replay: each refused
    by the receiver, logged with sender, check and reason, counted in its bye; the
    estimates are bit for bit the clean run's."""
    cfg = config()
    ref = run_gbp(cfg)
    run, errors, forged = "beliefs", [], Counter()
    res = emulate(cfg, tmp_path, run=run, on_started=attack(tmp_path, run, errors, forged))
    assert not errors, errors
    assert set(forged) == {"copy", "not_psd", "rotation", "edge", "replay"}
    for a, b in zip(ref.estimates, res.estimates, strict=True):
        np.testing.assert_array_equal(a, b)  # exactly the clean run
    rejected: Counter = Counter()
    counted: Counter = Counter()
    duplicates = 0
    for recs in agent_logs(tmp_path):
        for rec in recs:
            f = rec["fields"]
            if rec["event"] == "batch_rejected":
                assert rec["level"] == "warning"
                assert {"robot", "sender", "step", "iteration", "check", "reason"} <= set(f)
                assert f["reason"]
                rejected[f["check"]] += 1
        bye = recs[-1]
        assert bye["event"] == "bye"
        counted.update(bye["fields"]["rejected"])
        per_sender = sum(c["rejected"] for c in bye["fields"]["traffic"].values())
        assert per_sender == sum(bye["fields"]["rejected"].values())
        duplicates += sum(c["duplicates"] for c in bye["fields"]["traffic"].values())
    assert rejected == counted
    assert rejected["not_psd"] == forged["not_psd"]
    assert rejected["rotation"] == forged["rotation"]
    assert rejected["edge"] == forged["edge"]
    assert rejected["replay"] == forged["replay"]
    assert duplicates == forged["copy"]  # the exact repeat: counted, not refused
    assert set(rejected) == {"not_psd", "rotation", "edge", "replay"}
    assert res.extra["refused"]["rejected"] == dict(sorted(rejected.items()))  # results.json
    assert res.extra["refused"]["duplicates"] == duplicates


def test_wrong_batches_from_a_robots_own_credentials_are_refused_live(tmp_path: Path) -> None:
    """The same attacks in an authenticated run, by a process holding robot 2's credentials
    (the router lets it put only robot 2's batches): each refused by its receiver under its
    check, and the estimates are bit for bit the clean run's."""
    cfg = config()
    ref = run_gbp(cfg)
    run, errors, forged = "beliefs-auth", [], Counter()
    on_started = attack_as_robot(tmp_path, run, 2, errors, forged)
    res = run_emulator(cfg, tmp_path, run=run, on_started=on_started)
    assert not errors, errors
    assert res.extra["security"]["access_control"] is True
    assert forged == Counter(not_psd=1, rotation=1, edge=1, replay=1)
    for a, b in zip(ref.estimates, res.estimates, strict=True):
        np.testing.assert_array_equal(a, b)  # exactly the clean run
    rejected: Counter = Counter()
    for recs in agent_logs(tmp_path):
        for rec in recs:
            if rec["event"] == "batch_rejected":
                assert rec["fields"]["sender"] == 2, rec
                rejected[rec["fields"]["check"]] += 1
    assert rejected == forged
    assert res.extra["refused"]["rejected"] == dict(sorted(rejected.items()))

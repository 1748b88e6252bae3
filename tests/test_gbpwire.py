"""The GBP batch fast path (protocol.gbpwire, the agent's send and receive path) against
the reference: ``protocol.decode`` / ``encode_gbp_batch`` and the graph's own
``remote_out`` / ``receive_many``.

- encoding is byte-equal to ``encode_gbp_batch``;
- whatever ``scan`` accepts, ``decode`` accepts with the same content (and ``gather``
  stacks exactly it); whatever ``decode`` rejects, ``scan`` refuses, so the pydantic path
  runs and names the field; fuzzed bytes never crash either;
- the agent's send path gives, per neighbour, the bytes of the reference path, and its
  store the graph's table writes.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol as P
from agent.exchange import (
    encode_outgoing,
    incoming,
    neighbours,
    outgoing,
    outgoing_stacked,
    receive,
)
from agent.gbp.settings import GBPSettings
from agent.robot import Robot
from agent.transport import Inbox
from coordinator.world.simulated import World, WorldConfig
from protocol import gbpwire as W
from protocol.codec import encode_gbp_batch, pack_array, unpack_array
from protocol.messages import LAM_SYM_RTOL
from tests.attacker import Blk

HYP = settings(
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
COLS = ("edge", "direction", "point", "eta", "lam")
#: Point shapes (one row's): Euclidean (p,) and square group elements (k, k).
SHAPES = [(1,), (2,), (3,), (6,), (3, 3), (4, 4), (2, 2), (5, 5)]
SPECIAL = np.array([-0.0, 5e-324, 1.7976931348623157e308, -2.2250738585072014e-308, 1 / 3])
#: Header ints at msgpack's encoding boundaries.
EDGE_INTS = [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63 - 1]


def tangent_dim(shape: tuple[int, ...]) -> int:
    return shape[0] if len(shape) == 1 else shape[0] * (shape[0] - 1) // 2


def make_block(
    rng: np.random.Generator, n: int, shape: tuple[int, ...], pairs: list[tuple[int, int]]
) -> Blk:
    """``n`` messages of point shape ``shape`` on the (edge, direction) ``pairs``; values
    random with some special ones, Lambdas symmetric (some only within the tolerance)."""
    d = tangent_dim(shape)
    A = rng.normal(size=(n, d, d)) * 10.0 ** rng.integers(-3, 4)
    lam = A + np.swapaxes(A, 1, 2)
    if rng.random() < 0.3:  # asymmetric within LAM_SYM_RTOL: valid, not bit-symmetric
        scale = np.abs(lam).max(axis=(1, 2), keepdims=True)
        lam = lam + 0.25 * LAM_SYM_RTOL * scale * rng.random(size=lam.shape)
    point = rng.normal(size=(n, *shape))
    eta = rng.normal(size=(n, d))
    for arr in (point, eta):
        if rng.random() < 0.3:
            arr.flat[rng.integers(0, arr.size)] = rng.choice(SPECIAL)
    edge = np.array([p[0] for p in pairs], np.int64)
    direction = np.array([p[1] for p in pairs], np.int64)
    return Blk(edge, direction, point, eta, lam)


@st.composite
def batch_args(draw: Any, max_blocks: int = 4, max_rows: int = 5, edges: int | None = None):
    """(sender, receiver, step, iteration, blocks) of a valid batch."""
    ints = st.one_of(st.sampled_from(EDGE_INTS), st.integers(0, 2**63 - 1))
    sender, receiver = draw(ints), draw(ints)
    if sender == receiver:
        receiver = sender - 1 if sender else 1
    step, it = draw(ints), draw(ints)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    n_blocks = draw(st.integers(0, max_blocks))
    key_pool = (
        rng.integers(0, edges, size=4 * max_rows * max(n_blocks, 1))
        if edges
        else rng.integers(-(2**63), 2**63 - 1, size=4 * max_rows * max(n_blocks, 1))
    )
    pairs = list(dict.fromkeys((int(k), int(rng.integers(0, 2))) for k in key_pool))
    blocks, used = [], 0
    for _ in range(n_blocks):
        n = draw(st.integers(1, max_rows))
        if used + n > len(pairs):
            break
        shape = draw(st.sampled_from(SHAPES))
        blocks.append(make_block(rng, n, shape, pairs[used : used + n]))
        used += n
    return sender, receiver, step, it, blocks


def expected_rows(blocks: list[Any]) -> list[tuple[tuple[int, ...], dict[str, np.ndarray]]]:
    """The reference of ``gather``: per point shape (first appearance order), the rows in
    order, of each (edge, direction) only the last."""
    by_shape: dict[tuple[int, ...], dict[tuple[int, int], tuple[int, list]]] = {}
    pos = 0
    for b in blocks:
        shape = tuple(b.point.shape[1:])
        rows = by_shape.setdefault(shape, {})
        for i in range(len(b.edge)):
            pair = (int(b.edge[i]), int(b.direction[i]))
            rows.pop(pair, None)
            rows[pair] = (pos, [getattr(b, c)[i] for c in COLS])
            pos += 1
    out = []
    for shape, rows in by_shape.items():
        kept = sorted(rows.values(), key=lambda x: x[0])
        out.append((shape, {c: np.array([r[1][k] for r in kept]) for k, c in enumerate(COLS)}))
    return out


def assert_rows_equal(got: list[W.Rows], blocks: list[Any]) -> None:
    want = expected_rows(blocks)
    assert len(got) == len(want)
    for rows, (shape, cols) in zip(got, want, strict=True):
        assert rows.point.shape[1:] == shape
        for c in COLS:
            a, b = getattr(rows, c), cols[c].astype(getattr(rows, c).dtype)
            assert a.shape == b.shape and a.dtype == b.dtype, c
            assert a.tobytes() == b.tobytes(), c  # bit-exact (nan, -0.0)


# ----------------------------------------------------------------------------- encoding


def stacked(
    rng: np.random.Generator, receivers: list[int], blocks_for: dict[tuple[int, int], Blk]
) -> tuple[np.ndarray, ...]:
    """``encode_batches``' arguments for blocks ``blocks_for[(receiver, space)]`` (spaces
    by index): per space its rows sorted by receiver."""
    spaces = sorted({s for _, s in blocks_for})
    meta, peer, cols = [], [], {c: [] for c in COLS}
    rows = n_pt = n_eta = n_lam = 0
    for s in spaces:
        mine = sorted((r, b) for (r, sp), b in blocks_for.items() if sp == s)
        shape = mine[0][1].point.shape[1:]
        d = tangent_dim(shape)
        m = sum(b.n for _, b in mine)
        pw = math.prod(shape)
        p1, p2 = (shape[0], 0) if len(shape) == 1 else shape
        meta.append((rows, rows + m, 1 + len(shape), p1, p2, d, n_pt, n_eta, n_lam))
        for r, b in mine:
            peer += [r] * b.n
            for c in COLS:
                cols[c].append(getattr(b, c).reshape(-1))
        rows, n_pt, n_eta, n_lam = rows + m, n_pt + m * pw, n_eta + m * d, n_lam + m * d * d
    flat = {c: np.concatenate(v) if v else np.zeros(0) for c, v in cols.items()}
    return (
        np.array(receivers, np.int64),
        np.array(meta, np.int64).reshape(-1, 9),
        np.array(peer, np.int64),
        *(np.ascontiguousarray(flat[c], np.int64) for c in ("edge", "direction")),
        *(np.ascontiguousarray(flat[c], np.float64) for c in ("point", "eta", "lam")),
    )


@HYP
@given(st.data())
def test_encode_batches_is_byte_equal_to_encode_gbp_batch(data: st.DataObject) -> None:
    sender, _, step, it, _ = data.draw(batch_args(max_blocks=0))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    # any order, repeats allowed
    receivers = data.draw(st.lists(st.sampled_from(EDGE_INTS[:-1] + [2**40, 7, 9]), max_size=6))
    n_spaces = data.draw(st.integers(0, 3))
    shapes = data.draw(
        st.lists(st.sampled_from(SHAPES), min_size=n_spaces, max_size=n_spaces, unique=True)
    )
    blocks_for = {}
    pairs = [(int(k), int(rng.integers(0, 2))) for k in rng.integers(0, 2**62, 400)]
    for r in sorted(set(receivers)):
        for s, shape in enumerate(shapes):
            if rng.random() < 0.6:
                n = int(rng.choice([1, 2, 5, 20, 130]))  # 130: two-byte varints, ext 16
                blocks_for[(r, s)] = make_block(rng, n, shape, pairs[:n])
    if data.draw(st.booleans()) and receivers and shapes:  # rows for a non-receiver
        blocks_for[(max(receivers) + 1, 0)] = make_block(rng, 2, shapes[0], pairs[:2])
    enc = W.encode_batches(sender, step, it, *stacked(rng, receivers, blocks_for))
    assert enc.receivers == receivers
    for i, r in enumerate(receivers):
        mine = [blocks_for[(r, s)] for s in range(len(shapes)) if (r, s) in blocks_for]
        assert enc.batch(i) == encode_gbp_batch(sender, r, step, it, mine)
        assert enc.messages[i] == sum(b.n for b in mine)
        assert enc.floats[i] == sum(b.point.size + b.eta.size + b.lam.size for b in mine)


def test_encode_batches_many_blocks_and_a_big_one() -> None:
    """More than 15 blocks (msgpack array 16) and a Lambda stack over 64 KiB (ext 32)."""
    rng = np.random.default_rng(3)
    pairs = [(i, 0) for i in range(400)]
    blocks_for = {(5, s): make_block(rng, 2, (s + 1,), pairs[2 * s : 2 * s + 2]) for s in range(17)}
    blocks_for[(5, 17)] = make_block(rng, 300, (4, 4), pairs[100:400])
    enc = W.encode_batches(1, 2, 3, *stacked(rng, [5], blocks_for))
    ref = encode_gbp_batch(1, 5, 2, 3, [blocks_for[(5, s)] for s in range(18)])
    assert enc.batch(0) == ref and W.scan(ref) is not None


def test_encode_batches_refuses_bad_tables() -> None:
    rng = np.random.default_rng(0)
    args = list(stacked(rng, [2], {(2, 0): make_block(rng, 2, (3,), [(1, 0), (2, 0)])}))
    bad = copy.deepcopy(args)
    bad[1] = bad[1].copy()
    bad[1][0, 1] = 5  # more rows than there are
    with pytest.raises(ValueError, match="inside"):
        W.encode_batches(1, 0, 0, *bad)
    bad = copy.deepcopy(args)
    bad[5] = bad[5].astype(np.float32)
    with pytest.raises(ValueError, match="contiguous"):
        W.encode_batches(1, 0, 0, *bad)
    with pytest.raises(ValueError, match="negative"):
        W.encode_batches(-1, 0, 0, *args)


# ----------------------------------------------------------------------------- scan, gather


@HYP
@given(batch_args(max_blocks=5, max_rows=6))
def test_scan_and_gather_agree_with_decode(args: tuple) -> None:
    sender, receiver, step, it, blocks = args
    data = encode_gbp_batch(sender, receiver, step, it, blocks)
    msg = P.decode(data)
    h = W.scan(data)
    assert h == (sender, receiver, step, it, msg.n_messages)
    assert_rows_equal(W.gather([data]), msg.blocks)


@HYP
@given(st.lists(batch_args(max_blocks=3, max_rows=4, edges=6), min_size=1, max_size=5))
def test_gather_keeps_the_last_of_each_edge_and_direction(many: list[tuple]) -> None:
    """Batches released together (several iterations, several senders) share edges: per
    point shape only the last row of each (edge, direction) is kept, as ``incoming``
    stores them in turn."""
    datas = [encode_gbp_batch(*a) for a in many]
    assert all(W.scan(d) is not None for d in datas)
    blocks = [b for d in datas for b in P.decode(d).blocks]
    assert_rows_equal(W.gather(datas), blocks)


def test_gather_of_many_iterations_of_one_edge() -> None:
    rng = np.random.default_rng(5)
    datas = [
        encode_gbp_batch(1, 2, 3, it, [make_block(rng, 2, (3,), [(7, 0), (7, 1)])])
        for it in range(300)
    ]
    datas.append(encode_gbp_batch(1, 2, 4, 0, [make_block(rng, 1, (4, 4), [(7, 0)])]))
    blocks = [b for d in datas for b in P.decode(d).blocks]
    got = W.gather(datas)
    assert [r.n for r in got] == [2, 1]
    assert_rows_equal(got, blocks)


def test_gather_of_nothing_and_of_empty_batches() -> None:
    assert W.gather([]) == []
    assert W.gather([encode_gbp_batch(1, 2, 3, 4, [])] * 3) == []


def valid_batch(seed: int = 0, n_blocks: int = 2) -> bytes:
    rng = np.random.default_rng(seed)
    pairs = [(int(k), int(k) % 2) for k in rng.integers(0, 2**62, 12)]
    blocks = [make_block(rng, 3, SHAPES[i + 2], pairs[3 * i : 3 * i + 3]) for i in range(n_blocks)]
    return encode_gbp_batch(3, 4, 5, 6, blocks)


def check_fast_path(data: Any) -> None:
    """The contract: scan never raises; if it accepts, decode accepts the same content;
    gather never crashes (a ValueError for bytes not in the layout)."""
    h = W.scan(data)
    try:
        msg = P.decode(data)
    except P.ProtocolError:
        msg = None
    if h is not None:
        assert isinstance(msg, P.GbpBatch), "scan accepted what decode rejects"
        assert h == (msg.sender, msg.receiver, msg.step, msg.iteration, msg.n_messages)
        assert_rows_equal(W.gather([bytes(data)]), msg.blocks)
    try:
        W.gather([bytes(data)])
    except ValueError:
        pass


@HYP
@given(st.integers(0, 5), st.data())
def test_mutated_bytes_are_refused_or_decoded_alike(seed: int, draw: st.DataObject) -> None:
    """Flipped, overwritten, inserted and truncated bytes."""
    data = bytearray(valid_batch(seed, 1 + seed % 3))
    for _ in range(draw.draw(st.integers(1, 3))):
        kind = draw.draw(st.sampled_from(["flip", "set", "insert", "truncate", "delete"]))
        i = draw.draw(st.integers(0, len(data) - 1))
        if kind == "flip":
            data[i] ^= draw.draw(st.integers(1, 255))
        elif kind == "set":
            data[i] = draw.draw(st.integers(0, 255))
        elif kind == "insert":
            data[i:i] = draw.draw(st.binary(min_size=1, max_size=9))
        elif kind == "truncate":
            del data[i:]
        else:
            del data[i : i + draw.draw(st.integers(1, 9))]
        if not data:
            data = bytearray(b"\x90")
    check_fast_path(bytes(data))


@HYP
@given(st.binary(max_size=400))
def test_random_bytes_never_crash(data: bytes) -> None:
    check_fast_path(data)
    check_fast_path(b"\x97\xa3gbp\x05" + data)


def _raw(data: bytes) -> list:
    return msgpack.unpackb(data, ext_hook=msgpack.ExtType, raw=False)


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _tamper(what: str, rng: np.random.Generator) -> bytes:
    """A valid batch with one rule broken (or, for the ``ok_*`` cases, bent but kept)."""
    wire = _raw(valid_batch(int(rng.integers(0, 1000))))
    blk = wire[6][0]
    arrays = [unpack_array(x.data).copy() for x in blk]
    edge, direction, point, eta, lam = arrays
    n, d = eta.shape
    if what == "nan":
        arr = (point, eta, lam)[int(rng.integers(0, 3))]
        arr.flat[int(rng.integers(0, arr.size))] = rng.choice([np.nan, np.inf, -np.inf])
    elif what == "asymmetric":
        lam[1, 0, d - 1] += 1e-6 * np.abs(lam[1]).max() + 1e-300
    elif what == "ok_asymmetric":  # within LAM_SYM_RTOL: valid
        lam[1, 0, d - 1] += 0.5 * LAM_SYM_RTOL * np.abs(lam[1]).max()
    elif what == "direction":
        direction[int(rng.integers(0, n))] = rng.choice([2, -1, 2**62])
    elif what == "duplicate":
        edge[1], direction[1] = edge[0], direction[0]
    elif what == "duplicate_across_blocks":
        other = [unpack_array(x.data) for x in wire[6][1]]
        edge[0], direction[0] = other[0][0], other[1][0]
    elif what == "lam_shape":
        lam = lam[:, :, :-1].copy()
    elif what == "eta_shape":
        eta = eta[:-1].copy()
    elif what == "point_shape":
        point = point.reshape(n, -1)[:, :-1].copy()
    elif what == "edge_dtype":
        edge = edge.astype(np.float64)
    elif what == "float_dtype":
        eta = eta.view(np.int64)
    elif what == "empty":
        edge, direction, point, eta, lam = (
            edge[:0],
            direction[:0],
            point[:0],
            eta[:0],
            lam[:0],
        )
    elif what == "sender_is_receiver":
        wire[2] = wire[3]
    elif what == "negative_step":
        wire[4] = -1
    elif what == "big_iteration":
        wire[5] = 2**63
    elif what == "bool_sender":
        wire[2] = True
    elif what == "version":
        wire[1] = P.PROTOCOL_VERSION + 1
    elif what == "ext_code":
        blk[2] = msgpack.ExtType(2, blk[2].data)
    elif what == "extra_field":
        blk.append(1)
    elif what == "missing_blocks":
        del wire[6]
    elif what == "ok_str8_kind":  # valid, not our layout: decode decides
        return b"\x97\xd9\x03gbp" + _pack(wire)[5:]
    elif what == "ok_wide_ints":  # valid: uint 64 encodings of small ints
        head = b"\x97\xa3gbp" + b"".join(b"\xcf" + int(x).to_bytes(8, "big") for x in wire[1:6])
        return head + _pack(wire[6])
    else:
        raise AssertionError(what)
    if what not in ("sender_is_receiver", "negative_step", "big_iteration", "bool_sender"):
        if what not in ("version", "ext_code", "extra_field", "missing_blocks"):
            wire[6][0] = [pack_array(a) for a in (edge, direction, point, eta, lam)]
    return _pack(wire)


BROKEN = [
    "nan",
    "asymmetric",
    "direction",
    "duplicate",
    "duplicate_across_blocks",
    "lam_shape",
    "eta_shape",
    "point_shape",
    "edge_dtype",
    "float_dtype",
    "empty",
    "sender_is_receiver",
    "negative_step",
    "big_iteration",
    "bool_sender",
    "version",
    "ext_code",
    "extra_field",
    "missing_blocks",
]


@pytest.mark.parametrize("what", BROKEN)
def test_broken_rules_go_to_the_pydantic_path(what: str) -> None:
    """Each broken rule: the scan is not sure, and decode names the field."""
    for seed in range(5):
        data = _tamper(what, np.random.default_rng(seed))
        assert W.scan(data) is None
        with pytest.raises(P.ProtocolError, match=r"^(gbp|payload)"):
            P.decode(data)
        check_fast_path(data)


@pytest.mark.parametrize("what", ["ok_asymmetric", "ok_str8_kind", "ok_wide_ints"])
def test_bent_but_valid_batches_decode_alike(what: str) -> None:
    for seed in range(5):
        data = _tamper(what, np.random.default_rng(seed))
        assert isinstance(P.decode(data), P.GbpBatch)
        check_fast_path(data)
    assert W.scan(_tamper("ok_asymmetric", np.random.default_rng(0))) is not None
    assert W.scan(_tamper("ok_str8_kind", np.random.default_rng(0))) is None


def test_symmetry_tolerance_is_the_schemas() -> None:
    """Asymmetries around ``LAM_SYM_RTOL`` times the largest entry, at several scales:
    the scan accepts exactly what decode accepts."""
    rng = np.random.default_rng(11)
    seen = set()
    for scale in (1e-300, 1e-3, 1.0, 3.7e5, 1e300):
        for f in np.linspace(0.98, 1.02, 41):
            lam = np.tile(np.eye(3), (2, 1, 1)) * scale
            lam[1, 0, 2] = 0.3 * scale
            lam[1, 2, 0] = 0.3 * scale + f * LAM_SYM_RTOL * scale
            blk = make_block(rng, 2, (3,), [(1, 0), (2, 1)])
            blk.lam = lam
            data = encode_gbp_batch(1, 2, 3, 4, [blk])
            try:
                ok = isinstance(P.decode(data), P.GbpBatch)
            except P.ProtocolError:
                ok = False
            assert (W.scan(data) is not None) == ok
            seen.add(ok)
    assert seen == {True, False}


@HYP
@given(st.integers(0, 10**6), st.sampled_from(BROKEN + ["ok_asymmetric"]), st.data())
def test_tampered_and_fuzzed_batches(seed: int, what: str, draw: st.DataObject) -> None:
    data = bytearray(_tamper(what, np.random.default_rng(seed)))
    if draw.draw(st.booleans()):
        i = draw.draw(st.integers(0, len(data) - 1))
        data[i] ^= draw.draw(st.integers(1, 255))
    check_fast_path(bytes(data))


# ----------------------------------------------------------------------------- inbox


def key(receiver: int, sender: int) -> str:
    return P.gbp_key("t", receiver, sender)


def believable(blk: Blk, rng: np.random.Generator) -> Blk:
    """``blk`` with values a receiver accepts (``protocol.gbpwire.check_values``): Lambdas
    positive semi-definite, square points rigid motions."""
    n, d = blk.eta.shape
    A = rng.normal(size=(n, d, d))
    point = blk.point.copy()
    if point.ndim == 3:
        k = point.shape[1]
        q, _ = np.linalg.qr(rng.normal(size=(n, k - 1, k - 1)))
        q[:, :, 0] *= np.sign(np.linalg.det(q))[:, None]  # det +1
        point[:] = np.eye(k)
        point[:, : k - 1, : k - 1] = q
        point[:, : k - 1, k - 1] = rng.normal(size=(n, k - 1))
    return Blk(blk.edge, blk.direction, point, blk.eta, A @ np.swapaxes(A, 1, 2))


def test_inbox_fast_path_only_after_a_full_check() -> None:
    rng = np.random.default_rng(1)
    pairs = [(i, i % 2) for i in range(20)]

    def block(n: int, shape: tuple[int, ...], p: list) -> Blk:
        return believable(make_block(rng, n, shape, p), rng)

    a = encode_gbp_batch(3, 4, 1, 0, [block(3, (3,), pairs[:3])])
    b = encode_gbp_batch(3, 4, 1, 1, [block(2, (3,), pairs[1:3])])
    from_5 = encode_gbp_batch(5, 4, 1, 1, [block(1, (4, 4), pairs[:1])])
    box = Inbox()
    assert box.take(key(4, 3), a) is None  # a new key: the caller runs the full check
    box.add(P.decode(a), a, key(4, 3))
    assert box.take(key(4, 3), b) == (3, 2)
    assert box.take(key(4, 3), from_5) is None  # another sender on this key
    assert box.take(key(4, 3), bytearray(b)) is None  # only immutable bytes are kept
    assert box.take(key(4, 3), b[:-1]) is None
    assert box.senders(1, 1) == {3}
    box.add(P.decode(from_5))  # no key: stored, the key not learnt
    assert box.take(key(4, 5), from_5) is None
    got = box.release((1, 1))
    assert_rows_equal(got, [*P.decode(a).blocks, *P.decode(b).blocks, *P.decode(from_5).blocks])
    assert box.release((9, 9)) == [] and box.senders(1, 1) == set()


def test_inbox_takes_the_first_batch_of_a_sender_and_stores_odd_layouts() -> None:
    """Of two different batches of one sender and iteration the first is taken (the other
    is reported at release); a valid batch in another layout is stored re-encoded."""
    rng = np.random.default_rng(2)
    pairs = [(i, 0) for i in range(10)]
    first = encode_gbp_batch(3, 4, 1, 0, [believable(make_block(rng, 3, (3,), pairs[:3]), rng)])
    again = encode_gbp_batch(3, 4, 1, 0, [believable(make_block(rng, 2, (3,), pairs[:2]), rng)])
    src = encode_gbp_batch(7, 4, 0, 5, [believable(make_block(rng, 2, (4, 4), pairs[:2]), rng)])
    odd = b"\x97\xd9\x03gbp" + _pack(_raw(src))[5:]  # str8 kind: valid, not our layout
    assert W.scan(odd) is None
    told: list = []
    box = Inbox(report=lambda *a: told.append(a))
    box.add(P.decode(first), first, key(4, 3))
    box.add(P.decode(odd), odd)
    assert box.take(key(4, 3), again) == (3, 2)  # stored: it waits behind the first
    assert box.take(key(4, 3), again) == (3, 0)  # the same bytes again: a duplicate
    assert_rows_equal(box.release((2**62, 0)), [*P.decode(src).blocks, *P.decode(first).blocks])
    assert [(w, s, t, i, why.check) for w, s, t, i, why in told] == [
        ("duplicate", 3, 1, 0, "duplicate"),
        ("rejected", 3, 1, 0, "conflict"),
    ]


# ----------------------------------------------------------------------------- agent paths


def swarm(n: int = 6, steps: int = 3, dropout: float = 0.3, window: int | None = None) -> list:
    world = World(WorldConfig(robots=n, steps=steps, seed=4))
    s = GBPSettings(seed=4, dropout_external=dropout)
    robots = [Robot(i, world.priors[i], s, window=window) for i in range(n)]
    return world, robots


@pytest.mark.parametrize(("dropout", "window"), [(0.0, None), (0.3, None), (1.0, None), (0.3, 3)])
def test_send_path_bytes_equal_the_reference(dropout: float, window: int | None) -> None:
    """``outgoing_stacked`` + ``encode_outgoing`` against ``outgoing`` (the graph's
    ``remote_out``), ``neighbours`` and ``encode_gbp_batch``, every iteration of a run
    whose graphs grow (and, with a window, shrink); the reference's batches take the
    reference receive path (decode, ``receive_many``) and the fast ones the agent's."""
    steps = 6
    world, robots = swarm(steps=steps, dropout=dropout, window=window)
    _, twins = swarm(steps=steps, dropout=dropout, window=window)
    world_twin = World(WorldConfig(robots=len(robots), steps=steps, seed=4))
    boxes = [Inbox() for _ in robots]
    sent = 0
    for t in range(1, steps + 1):
        sensing, sensing_twin = world.advance(), world_twin.advance()
        for r, tw in zip(robots, twins, strict=True):
            r.sense(sensing[r.id])
            tw.sense(sensing_twin[tw.id])
        for k in range(3):
            ref_wire, fast_wire = [], []
            for r, tw in zip(robots, twins, strict=True):
                r.iterate(t, k)
                tw.iterate(t, k)
                enc = encode_outgoing(outgoing_stacked(r.graph, r.id, t, k), r.id, t, k)
                out = outgoing(tw.graph, tw.id, t, k)
                peers = sorted(neighbours(tw.graph, tw.id))
                assert enc.receivers == peers
                for i, peer in enumerate(peers):
                    blocks = out.get(peer, [])
                    ref = encode_gbp_batch(tw.id, peer, t, k, blocks)
                    assert enc.batch(i) == ref
                    assert enc.messages[i] == sum(b.n for b in blocks)
                    sent += enc.messages[i]
                    ref_wire.append((peer, ref))
                    fast_wire.append((peer, key(peer, r.id), enc.batch(i)))
            for peer, k_, data in fast_wire:
                if boxes[peer].take(k_, data) is None:
                    boxes[peer].add(P.decode(data), data, k_)
            ref_blocks: dict[int, list] = {}
            for peer, data in ref_wire:
                ref_blocks.setdefault(peer, []).extend(P.decode(data).blocks)
            for r, tw in zip(robots, twins, strict=True):
                n_fast = incoming(r.graph, boxes[r.id].release((t, k)))
                n_ref = reference_incoming(tw.graph, ref_blocks.get(tw.id, []))
                assert n_fast == n_ref
                assert_same_tables(r.graph, tw.graph)
    assert sent > 0 or dropout == 1.0


def reference_incoming(graph, blocks: list) -> int:
    """``incoming`` as it was: one ``receive_many`` per block (the blocks of one
    iteration's batches have distinct (edge, direction) pairs)."""
    from agent.exchange import space_of_point

    n = 0
    for b in blocks:
        space = space_of_point(b.point.shape[1:])
        if space in graph.edges:
            n += graph.receive_many(space, b.direction, b.edge, b.point, b.eta, b.lam)
    return n


def assert_same_tables(a, b) -> None:
    assert a.edges.keys() == b.edges.keys()
    for name in a.edges:
        ta, tb = a.edges[name].t, b.edges[name].t
        for c in ta._spec:  # noqa: SLF001
            assert np.array_equal(ta[c], tb[c], equal_nan=True), f"{name}/{c}"


@HYP
@given(st.integers(0, 2**32 - 1))
def test_receive_does_what_receive_many_does(seed: int) -> None:
    """Rows on remote edges (either side), on local edges, on unknown keys, in both and
    in bad directions, repeated: the same writes and count as the graph's own path."""
    rng = np.random.default_rng(seed)
    g1, g2 = (RECEIVERS[0].graph, RECEIVERS[1].graph)
    for space, es in g1.edges.items():
        t = es.t
        if t.n == 0:
            continue
        m = int(rng.integers(1, 12))
        pool = np.r_[t["key"], rng.integers(0, 2**62, 4)]
        ekeys = rng.choice(pool, m)
        direction = rng.choice([0, 1, 1, 0, 2], m).astype(np.int64)
        shape, d = es.space.point_shape, es.space.dim
        point = rng.normal(size=(m, *shape))
        eta, lam = rng.normal(size=(m, d)), rng.normal(size=(m, d, d))
        n1 = receive(g1, space, direction, ekeys, point, eta, lam)
        n2 = g2.receive_many(space, direction, ekeys, point, eta, lam)
        assert n1 == n2
    assert_same_tables(g1, g2)


def _receivers() -> list:
    world, robots = swarm(n=5, steps=3)
    _, twins = swarm(n=5, steps=3)
    w2 = World(WorldConfig(robots=5, steps=3, seed=4))
    for _ in range(3):
        a, b = world.advance(), w2.advance()
        for r, tw in zip(robots, twins, strict=True):
            r.sense(a[r.id])
            tw.sense(b[tw.id])
    return [robots[2], twins[2]]


RECEIVERS = _receivers()


def test_receive_ignores_unknown_spaces_and_hands_odd_rows_to_the_graph() -> None:
    g1, g2 = (RECEIVERS[0].graph, RECEIVERS[1].graph)
    z = np.ones((1, 3))
    assert receive(g1, "nope", np.zeros(1, np.int64), np.zeros(1, np.int64), z, z, z) == 0
    t = g1.edges["R3"].t
    j = np.flatnonzero(t["remote"] & t["has_factor"])[:1]
    args = ("R3", np.ones(1, np.int64), t["key"][j], z, z, 2.0 * z)  # a (1, 3) Lambda
    assert receive(g1, *args) == g2.receive_many(*args) == 1  # numpy broadcasts it
    assert_same_tables(g1, g2)

"""GBP batches on the wire without pydantic objects: the receive and send path of a robot.

The bytes are exactly those of :func:`protocol.codec.encode_gbp_batch` (msgpack; arrays as
ext type ``EXT_NDARRAY``, see :mod:`protocol.codec`); the wire format and the protocol
version do not change. Three numba kernels, compiled once and cached (``python -m
agent.warmup``):

- :func:`scan`: checks one received batch against every rule of
  :class:`~protocol.messages.GbpBatch` and :class:`~protocol.messages.GbpBlock` (layout,
  types, int64 ranges, shapes, finiteness, symmetry to ``LAM_SYM_RTOL``, direction codes,
  duplicates, sender != receiver) and returns its header, building no object. It never
  rejects and never raises: ``None`` means "not sure", and the caller runs
  :func:`protocol.decode`, which accepts or names the offending field (tests check that
  whatever :func:`scan` accepts, ``decode`` accepts with the same content);
- :func:`gather`: the rows of batches :func:`scan` accepted, stacked into one
  :class:`Rows` per point shape, of repeated (edge, direction) pairs only the last;
- :func:`encode_batches`: every batch a robot sends in one iteration, in one call;
- :func:`scan_checked` (:func:`scan` and :func:`check_values` in one pass) and
  :func:`check_owners`: the receiver's checks of a batch :func:`scan` accepts
  (docs/design/security.md): its Lambdas bounded (:data:`LAM_MAX`) and positive
  semi-definite (:data:`PSD_RTOL`), its group elements rigid motions (:data:`ROT_TOL`), its
  edges ones its sender holds a side of; a refusal names the field and the value.

Not imported by ``protocol/__init__`` (it loads numba). Assumes a little-endian host (the
wire's byte order); elsewhere :func:`scan` is never sure.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from protocol.codec import EXT_NDARRAY, MAX_MESSAGE_BYTES, decode
from protocol.messages import LAM_SYM_RTOL
from protocol.version import PROTOCOL_VERSION

__all__ = [
    "LAM_MAX",
    "PSD_RTOL",
    "ROT_TOL",
    "Encoded",
    "Header",
    "Rejection",
    "Rows",
    "check_owners",
    "check_values",
    "scan_checked",
    "encode_batches",
    "gather",
    "scan",
    "warm",
]

_jit = numba.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False)
_LITTLE = sys.byteorder == "little"
#: The codec's ext type, written into the kernels here (numba freezes globals when it
#: compiles, and its cache checks only this file): a change in the codec must change it.
_EXT = 1
if EXT_NDARRAY != _EXT:
    raise ImportError(f"protocol.gbpwire: EXT_NDARRAY is {EXT_NDARRAY}, the kernels use {_EXT}")


# ----------------------------------------------------------------------------- reading


@_jit
def _uint(buf, pos, end):
    """A msgpack unsigned int at ``pos`` (positive fixint or uint 8/16/32/64, at most
    int64's maximum): (value, next position), or (-1, -1)."""
    if pos >= end:
        return np.int64(-1), np.int64(-1)
    b = buf[pos]
    if b < 0x80:
        return np.int64(b), pos + 1
    if b < 0xCC or b > 0xCF:
        return np.int64(-1), np.int64(-1)
    size = 1 << (b - 0xCC)
    if pos + 1 + size > end or (size == 8 and buf[pos + 1] >= 0x80):
        return np.int64(-1), np.int64(-1)
    v = np.int64(0)
    for i in range(size):
        v = (v << 8) | np.int64(buf[pos + 1 + i])
    return v, pos + 1 + size


@_jit
def _array_len(buf, pos, end):
    """A msgpack array header at ``pos``: (length, next position), or (-1, -1)."""
    if pos >= end:
        return np.int64(-1), np.int64(-1)
    b = buf[pos]
    if 0x90 <= b <= 0x9F:
        return np.int64(b & 0x0F), pos + 1
    if b == 0xDC and pos + 3 <= end:
        return (np.int64(buf[pos + 1]) << 8) | np.int64(buf[pos + 2]), pos + 3
    if b == 0xDD and pos + 5 <= end:
        v = np.int64(0)
        for i in range(4):
            v = (v << 8) | np.int64(buf[pos + 1 + i])
        return v, pos + 5
    return np.int64(-1), np.int64(-1)


@_jit
def _header(buf, pos, end, version):
    """The head ``["gbp", v, sender, receiver, step, iteration, [`` of a batch at ``pos``:
    (ok, sender, receiver, step, iteration, number of blocks, position of the first)."""
    bad = (False, np.int64(0), np.int64(0), np.int64(0), np.int64(0), np.int64(0), np.int64(0))
    if end - pos < 6 or buf[pos] != 0x97 or buf[pos + 1] != 0xA3:
        return bad
    if buf[pos + 2] != 0x67 or buf[pos + 3] != 0x62 or buf[pos + 4] != 0x70:  # "gbp"
        return bad
    v, pos = _uint(buf, pos + 5, end)
    if v != version:
        return bad
    snd, pos = _uint(buf, pos, end)
    rcv, pos = _uint(buf, pos, end)
    stp, pos = _uint(buf, pos, end)
    itr, pos = _uint(buf, pos, end)
    if snd < 0 or rcv < 0 or stp < 0 or itr < 0:
        return bad
    nb, pos = _array_len(buf, pos, end)
    if nb < 0:
        return bad
    return True, snd, rcv, stp, itr, nb, pos


@_jit
def _ndarray(buf, pos, end, dims):
    """An ``EXT_NDARRAY`` value at ``pos`` with no zero dimension (no valid block has
    one): fills ``dims`` and returns (dtype code, ndim, data start, element count, next
    position); ndim -1 if it is not one."""
    bad = (np.int64(-1), np.int64(-1), np.int64(-1), np.int64(-1), np.int64(-1))
    if pos >= end:
        return bad
    b = buf[pos]
    if 0xD4 <= b <= 0xD8:
        size, head = np.int64(1) << (b - 0xD4), pos + 1
    elif b == 0xC7 and pos + 2 <= end:
        size, head = np.int64(buf[pos + 1]), pos + 2
    elif b == 0xC8 and pos + 3 <= end:
        size, head = (np.int64(buf[pos + 1]) << 8) | np.int64(buf[pos + 2]), pos + 3
    elif b == 0xC9 and pos + 5 <= end:
        size = np.int64(0)
        for i in range(4):
            size = (size << 8) | np.int64(buf[pos + 1 + i])
        head = pos + 5
    else:
        return bad
    if head >= end or buf[head] != _EXT:
        return bad
    start, stop = head + 1, head + 1 + size
    if size < 1 or stop > end:
        return bad
    code, ndim = np.int64(buf[start] >> 4), np.int64(buf[start] & 0x0F)
    p = start + 1
    for i in range(ndim):
        v, shift = np.int64(0), 0
        while True:
            if p >= stop or shift > 56:
                return bad
            byte = buf[p]
            p += 1
            v |= np.int64(byte & 0x7F) << shift
            shift += 7
            if byte < 0x80:
                break
        dims[i] = v
    room = (stop - p) // 8
    count = np.int64(1)
    for i in range(ndim):
        if dims[i] < 1 or dims[i] > room or count * dims[i] > room:
            return bad
        count *= dims[i]
    if count * 8 != stop - p:
        return bad
    return code, ndim, p, count, stop


@_jit
def _block(buf, pos, end, dims, starts):
    """The layout of one block ``[edge, direction, point, eta, lam]`` at ``pos`` (values
    not looked at): (rows n, tangent dim d, point row width, point signature, next
    position), with ``starts`` set to the data starts of the five arrays. The signature
    is ``p`` for (n, p) points, ``-k`` for (n, k, k) ones. n is -1 if the layout is not a
    valid block's."""
    bad = (np.int64(-1), np.int64(0), np.int64(0), np.int64(0), np.int64(-1))
    if pos >= end or buf[pos] != 0x95:
        return bad
    pos += 1
    n = d = pw = sig = np.int64(0)
    for a in range(5):
        code, ndim, start, count, pos = _ndarray(buf, pos, end, dims)
        if ndim < 0:
            return bad
        starts[a] = start
        if a < 2:  # edge, direction: int64 (n,)
            if code != 1 or ndim != 1 or (a == 1 and dims[0] != n):
                return bad
            n = dims[0]
        elif code != 0 or dims[0] != n:
            return bad
        elif a == 2:  # point: (n, p) or (n, k, k)
            if ndim == 2:
                pw = sig = d = dims[1]
            elif ndim == 3 and dims[1] == dims[2]:
                k = dims[1]
                pw, sig, d = k * k, -k, k * (k - 1) // 2
            else:
                return bad
        elif a == 3:  # eta: (n, d)
            if ndim != 2 or dims[1] != d or d < 1:
                return bad
        elif ndim != 3 or dims[1] != d or dims[2] != d:  # lam: (n, d, d)
            return bad
    return n, d, pw, sig, pos


@_jit
def _copy(dst, at, src, start, nbytes):
    """``dst[at:at + nbytes] = src[start:start + nbytes]`` (uint8 arrays)."""
    a, s = np.uint64(at), np.uint64(start)
    for i in range(np.uint64(nbytes)):
        dst[a + i] = src[s + i]


@_jit
def _finite(f, n):
    for i in range(n):  # noqa: SIM110 - a compiled loop, not a generator
        if not np.isfinite(f[i]):
            return False
    return True


@_jit
def _symmetric(lam, n, d, rtol):
    """The schema's rule: each matrix's max |lam - lam^T| at most ``rtol`` times its
    largest |entry| (entries finite)."""
    for r in range(n):
        o = r * d * d
        asym = 0.0
        scale = 0.0
        for i in range(d):
            for j in range(d):
                x = lam[o + i * d + j]
                a = abs(x - lam[o + j * d + i])
                if a > asym:
                    asym = a
                if abs(x) > scale:
                    scale = abs(x)
        if not asym <= rtol * scale:
            return False
    return True


@_jit
def _distinct_pairs(edge, dirn):
    """Whether the (edge, direction) pairs (directions 0 or 1) are distinct."""
    m = edge.shape[0]
    if m < 2:
        return True
    o = np.argsort(edge, kind="mergesort")
    i = 0
    while i < m:
        j = i
        seen0 = seen1 = False
        while j < m and edge[o[j]] == edge[o[i]]:
            if dirn[o[j]] == 0:
                if seen0:
                    return False
                seen0 = True
            else:
                if seen1:
                    return False
                seen1 = True
            j += 1
        i = j
    return True


# ----------------------------------------------------------------------------- beliefs


@_jit
def _psd(lam, o, d, tau, work):
    """Whether ``lam[o:o + d*d]`` (row-major; its lower triangle is read) plus ``tau`` I has
    a Cholesky factor, i.e. its least eigenvalue is above ``-tau``; ``work`` holds d*d."""
    for i in range(d):
        for j in range(i + 1):
            s = lam[o + i * d + j]
            if i == j:
                s += tau
            for k in range(j):
                s -= work[i * d + k] * work[j * d + k]
            if i == j:
                if not s > 0.0:
                    return False
                work[i * d + i] = np.sqrt(s)
            else:
                work[i * d + j] = s / work[j * d + j]
    return True


@_jit
def _rotation_error(pt, o, k, work):
    """Of the k x k matrix ``pt[o:o + k*k]`` (an SE(k-1) element ``[[R, t], [0, 1]]``):
    (max |R^T R - I|, max deviation of the last row from ``[0 ... 0 1]``, det R)."""
    m = k - 1
    orth = 0.0
    for i in range(m):
        for j in range(m):
            s = 0.0
            for r in range(m):
                s += pt[o + r * k + i] * pt[o + r * k + j]
            if i == j:
                s -= 1.0
            if abs(s) > orth:
                orth = abs(s)
    last = abs(pt[o + m * k + m] - 1.0)
    for j in range(m):
        if abs(pt[o + m * k + j]) > last:
            last = abs(pt[o + m * k + j])
    for i in range(m):  # det R by elimination with partial pivoting
        for j in range(m):
            work[i * m + j] = pt[o + i * k + j]
    det = 1.0
    for c in range(m):
        p = c
        for r in range(c + 1, m):
            if abs(work[r * m + c]) > abs(work[p * m + c]):
                p = r
        if work[p * m + c] == 0.0:
            return orth, last, 0.0
        if p != c:
            det = -det
            for j in range(m):
                work[c * m + j], work[p * m + j] = work[p * m + j], work[c * m + j]
        det *= work[c * m + c]
        for r in range(c + 1, m):
            f = work[r * m + c] / work[c * m + c]
            for j in range(c, m):
                work[r * m + j] -= f * work[c * m + j]
    return orth, last, det


@_jit
def _rotations(pt, n, k, rot_tol, work):
    """The first of ``n`` k x k points (flat in ``pt``) that is not a rigid motion: (code,
    row, value), code 3: max |R^T R - I| over ``rot_tol`` (value: it); 4: the last row off
    ``[0 ... 0 1]`` by more than ``rot_tol`` (value: by how much); 5: det R <= 0 (value:
    det R); 0: none."""
    for i in range(n):
        orth, last, det = _rotation_error(pt, i * k * k, k, work)
        if not orth <= rot_tol:
            return np.int64(3), np.int64(i), orth
        if not last <= rot_tol:
            return np.int64(4), np.int64(i), last
        if not det > 0.0:
            return np.int64(5), np.int64(i), det
    return np.int64(0), np.int64(0), 0.0


@_jit
def _lams(lam, n, d, psd_rtol, lam_max, work):
    """The first of ``n`` d x d Lambdas (flat in ``lam``) that is not a belief's: (code,
    row, value), code 1: an |entry| over ``lam_max`` (value: the largest); 2: Lambda + tau I
    not positive definite, tau = ``psd_rtol`` max(1, ||Lambda||_F) (value: tau); 0: none."""
    dd = d * d
    for i in range(n):
        o = i * dd
        big = 0.0
        fro = 0.0
        for j in range(dd):
            x = abs(lam[o + j])
            fro += x * x
            if x > big:
                big = x
        if not big <= lam_max:
            return np.int64(1), np.int64(i), big
        tau = psd_rtol * max(1.0, np.sqrt(fro))
        if not _psd(lam, o, d, tau, work):
            return np.int64(2), np.int64(i), tau
    return np.int64(0), np.int64(0), 0.0


@_jit
def _scan(buf, version, rtol, limits):
    """(ok, sender, receiver, step, iteration, messages, (code, block, row, value)): ok if
    ``buf`` is a valid GBP batch in the codec's layout. With ``limits`` = (psd_rtol,
    lam_max, rot_tol) (else empty: no value check) the last field is the first message
    whose values are not a belief's (:func:`_rotations`, :func:`_lams`; code 0: none)."""
    end = buf.shape[0]
    ok, snd, rcv, stp, itr, nb, pos = _header(buf, 0, end, version)
    z = np.int64(0)
    check = (z, z, z, 0.0)
    bad = (False, z, z, z, z, z, check)
    if not ok or snd == rcv:
        return bad
    values = limits.shape[0] == 3
    dims = np.empty(15, np.int64)
    at = np.empty(5, np.int64)
    # a row takes at least 40 bytes (edge, direction, one float each of point, eta, lam)
    edge = np.empty(end // 40 + 1, np.int64)
    dirn = np.empty(end // 40 + 1, np.int64)
    scratch = np.empty(end // 8 + 1)  # aligned copy of one array's values
    work = np.empty(end // 8 + 1 if values else 1)
    sb = scratch.view(np.uint8)
    eb, db = edge.view(np.uint8), dirn.view(np.uint8)
    rows = np.int64(0)
    for b in range(nb):
        n, d, pw, sig, pos = _block(buf, pos, end, dims, at)
        if n < 0:
            return bad
        _copy(eb, 8 * rows, buf, at[0], 8 * n)
        _copy(db, 8 * rows, buf, at[1], 8 * n)
        for i in range(rows, rows + n):
            if dirn[i] != 0 and dirn[i] != 1:
                return bad
        _copy(sb, 0, buf, at[2], 8 * n * pw)
        if not _finite(scratch, n * pw):
            return bad
        if values and check[0] == 0 and sig < 0:
            code, i, v = _rotations(scratch, n, -sig, limits[2], work)
            check = (code, np.int64(b), i, v)
        _copy(sb, 0, buf, at[3], 8 * n * d)
        if not _finite(scratch, n * d):
            return bad
        _copy(sb, 0, buf, at[4], 8 * n * d * d)
        if not _finite(scratch, n * d * d) or not _symmetric(scratch, n, d, rtol):
            return bad
        if values and check[0] == 0:
            code, i, v = _lams(scratch, n, d, limits[0], limits[1], work)
            check = (code, np.int64(b), i, v)
        rows += n
    if pos != end or not _distinct_pairs(edge[:rows], dirn[:rows]):
        return bad
    return True, snd, rcv, stp, itr, rows, check


class Header(NamedTuple):
    """What :func:`scan` reads of a valid batch."""

    sender: int
    receiver: int
    step: int
    iteration: int
    messages: int


def _buffer(data: bytes | bytearray | memoryview) -> np.ndarray | None:
    if not _LITTLE or len(data) > MAX_MESSAGE_BYTES:
        return None
    try:
        return np.frombuffer(data, np.uint8)
    except (TypeError, ValueError, BufferError):
        return None


def scan(data: bytes | bytearray | memoryview) -> Header | None:
    """The header of ``data`` if it is a valid GBP batch (every rule of
    :class:`~protocol.messages.GbpBatch`) in the layout :func:`protocol.encode` writes;
    None where not sure (then :func:`protocol.decode` decides). Never raises."""
    buf = _buffer(data)
    if buf is None:
        return None
    ok, snd, rcv, stp, itr, rows, _ = _scan(buf, PROTOCOL_VERSION, LAM_SYM_RTOL, _NO_LIMITS)
    return Header(snd, rcv, stp, itr, rows) if ok else None


def scan_checked(data: bytes | bytearray | memoryview) -> tuple[Header | None, Rejection | None]:
    """:func:`scan` and :func:`check_values` in one pass: (header, None) for a valid batch
    whose values a receiver may use, (header, why) for a valid one it may not, (None,
    None) where :func:`scan` is not sure."""
    buf = _buffer(data)
    if buf is None:
        return None, None
    ok, snd, rcv, stp, itr, rows, (code, b, i, v) = _scan(
        buf, PROTOCOL_VERSION, LAM_SYM_RTOL, _LIMITS
    )
    if not ok:
        return None, None
    why = None if code == 0 else _value_rejection(data, int(code), int(b), int(i), float(v))
    return Header(snd, rcv, stp, itr, rows), why


# ----------------------------------------------------------------------------- checking


@_jit
def _owners(buf, pos, version, me, skeys, svo, ssig, edge, dirn, dims, at):
    """The first message of the batch at ``pos`` (one :func:`_scan` accepted) to ``me`` on
    an edge its sender (the header's) does not hold the sending side of: (code, block, row,
    edge, direction, owner, sender, position of the next batch); code 0: none. The factor
    owner is the key's (bits 39-54); a factor-to-variable message (direction 0) must be on
    a factor of the sender's (code 1, owner: the factor's), a variable-to-factor one on a
    factor of ``me``'s (code 2). An edge in the sorted keys ``skeys`` of the receiver's
    graph must be in the space of the block (``ssig``: the point signature, code 3, owner:
    the edge's signature) and have its variable (owner ``svo``) at the receiving end:
    ``me``'s for direction 0 (code 4), the sender's for direction 1 (code 5); owner: the
    variable's. Code -1 (next position -1): not a batch. ``edge``, ``dirn``, ``dims`` and
    ``at``: scratch."""
    end = buf.shape[0]
    z = np.int64(0)
    ok, snd, _, _, _, nb, pos = _header(buf, pos, end, version)
    if not ok:
        return np.int64(-1), z, z, z, z, z, z, np.int64(-1)
    eb, db = edge.view(np.uint8), dirn.view(np.uint8)
    m = skeys.shape[0]
    res = (z, z, z, z, z, z)
    for b in range(nb):
        n, _, _, sig, pos = _block(buf, pos, end, dims, at)
        if n < 0:
            return np.int64(-1), np.int64(b), z, z, z, z, snd, np.int64(-1)
        if res[0] != 0:
            continue  # the first is found: only the layout, to the batch's end
        _copy(eb, 0, buf, at[0], 8 * n)
        _copy(db, 0, buf, at[1], 8 * n)
        for i in range(n):
            e, dr = edge[i], dirn[i]
            fo = (e >> 39) & 0xFFFF
            code, who = z, z
            if dr == 0 and fo != snd:
                code, who = np.int64(1), fo
            elif dr != 0 and fo != me:
                code, who = np.int64(2), fo
            else:
                a = np.searchsorted(skeys, e)
                if a < m and skeys[a] == e:  # else not an edge of this graph: storing ignores it
                    if ssig[a] != sig:
                        code, who = np.int64(3), ssig[a]
                    elif dr == 0 and svo[a] != me:
                        code, who = np.int64(4), svo[a]
                    elif dr != 0 and svo[a] != snd:
                        code, who = np.int64(5), svo[a]
            if code != 0:
                res = (code, np.int64(b), np.int64(i), e, dr, who)
                break
    return res[0], res[1], res[2], res[3], res[4], res[5], snd, pos


@_jit
def _owners_all(buf, version, me, skeys, svo, ssig, out):
    """:func:`_owners` of each of the batches laid end to end in ``buf`` into the rows of
    ``out`` (one a batch; a row past a layout it cannot read gets code -1); returns how
    many fail."""
    end = buf.shape[0]
    edge = np.empty(end // 40 + 1, np.int64)
    dirn = np.empty(end // 40 + 1, np.int64)
    dims = np.empty(15, np.int64)
    at = np.empty(5, np.int64)
    pos = np.int64(0)
    bad = 0
    for j in range(out.shape[0]):
        if pos < 0 or pos >= end:
            out[j, 0] = -1
            bad += 1
            continue
        got = _owners(buf, pos, version, me, skeys, svo, ssig, edge, dirn, dims, at)
        for c in range(7):
            out[j, c] = got[c]
        if got[0] != 0:
            bad += 1
        pos = got[7]
    return bad


#: Largest |entry| of a received Lambda. Measured on clean runs (``python -m
#: bench.belief_stats``, docs/design/security.md): at most 8.1e3 with the default
#: settings (the regulariser capped at ``lambda_max`` 10), but 7.4e7, 1.9e9 and 3.0e10
#: after 10, 20 and 40 steps with the paper's uncapped regulariser, which grows without
#: bound. 1e100 leaves that hundreds of steps of room while a product of two or three
#: entries (Schur complements, the adjoint transport) stays far from float64's overflow at
#: 1.8e308: the bound guards the arithmetic, not the plausibility of a belief.
LAM_MAX = 1e100
#: A received Lambda must have its least eigenvalue at least ``-PSD_RTOL * max(1,
#: ||Lambda||_F)`` (positive semi-definite up to rounding). Every message of every clean
#: run measured is PSD to rounding: the least such ratio seen is -5.8e-16 (range-only
#: sensing; most messages' least eigenvalue is >= 0), so 1e-9 leaves a margin of 1e6
#: while an indefinite Lambda (a belief with negative certainty) is refused.
PSD_RTOL = 1e-9
#: A received group element ``[[R, t], [0, 1]]`` must have ``max |R^T R - I| <= ROT_TOL``,
#: its last row ``[0 ... 0 1]`` within ``ROT_TOL`` and ``det R > 0``. The engine's own
#: SE(3) elements (every variable and edge point of the measured runs) are orthonormal to
#: 1.4e-14 with exact last rows; 1e-9 leaves a margin of 7e4. (The variables that cross
#: robots today are markers in R^n, so no clean batch carries a group element at all.)
ROT_TOL = 1e-9

_DIRECTIONS = ("f2v", "v2f")


class Rejection(NamedTuple):
    """Why a batch is refused: ``check`` names the rule (one word, for counting),
    ``reason`` the field and the value."""

    check: str
    reason: str


_NOT_A_BATCH = Rejection("layout", "not a GBP batch scan() accepts")
_NO_LIMITS = np.zeros(0)


def check_values(data: bytes | bytearray | memoryview) -> Rejection | None:
    """None if every message of the batch ``data`` (one :func:`scan` accepts) is a belief
    the receiver may use: every Lambda's entries at most :data:`LAM_MAX` in magnitude and
    its least eigenvalue at least ``-PSD_RTOL * max(1, ||Lambda||_F)``; every group-element
    point ``[[R, t], [0, 1]]`` with ``max |R^T R - I| <= ROT_TOL``, its last row ``[0 ... 0
    1]`` within ``ROT_TOL`` and ``det R > 0``. Else the first rule broken (per block its
    points first, then its Lambdas), naming the field (``blocks[b].point[i]``,
    ``blocks[b].lam[i]``) and the value; ``layout`` if :func:`scan` does not accept it."""
    head, why = scan_checked(data)
    return _NOT_A_BATCH if head is None else why


_LIMITS = np.array([PSD_RTOL, LAM_MAX, ROT_TOL])  # the kernels' argument


def _value_rejection(data, code: int, b: int, i: int, v: float) -> Rejection:  # noqa: ANN001
    """The reason of a value check's failure (:func:`_rotations`, :func:`_lams`), with the
    eigenvalues computed again by numpy."""
    if code == 1:
        return Rejection(
            "lam_bound",
            f"blocks[{b}].lam[{i}]: max |entry| {v:.3g} is over the bound {LAM_MAX:.0e}",
        )
    if code == 2:
        lam = decode(bytes(data)).blocks[b].lam[i]
        ev = np.linalg.eigvalsh(lam)
        fro = float(np.linalg.norm(lam))
        return Rejection(
            "not_psd",
            f"blocks[{b}].lam[{i}]: min eigenvalue {ev[0]:.3g} < -{PSD_RTOL:g} * max(1, "
            f"||lam||_F = {fro:.3g}) (not PSD)",
        )
    what = {
        3: f"rotation not orthonormal: max |R^T R - I| = {v:.3g} > {ROT_TOL:g}",
        4: f"last row is not [0 ... 0 1]: off by {v:.3g} > {ROT_TOL:g}",
        5: f"det R = {v:.3g} <= 0: a reflection, not a rotation",
    }[code]
    return Rejection(
        {3: "rotation", 4: "last_row", 5: "reflection"}[code], f"blocks[{b}].point[{i}]: {what}"
    )


def check_owners(
    data: list[bytes],
    me: int,
    keys: np.ndarray,
    var_owner: np.ndarray,
    signature: np.ndarray,
) -> list[Rejection | None]:
    """For each batch of ``data`` (each one :func:`scan` accepted) to ``me``, in one call:
    None if its sender (the header's) holds the sending side of every edge it names: a
    factor-to-variable message on a factor of the sender's (the owner in the edge key,
    :mod:`agent.gbp.keys`), a variable-to-factor one on a factor of ``me``'s; and where the
    edge is in the receiver's graph (``keys`` sorted, with the ``var_owner`` and the point
    ``signature`` of each edge: ``p`` for (p,) points, ``-k`` for (k, k)), in the block's
    space, into a variable of ``me``'s (f2v) or the sender's (v2f). Else the first edge
    that is not, named with its owners."""
    n = len(data)
    if n == 0:
        return []
    if not _LITTLE:
        return [_NOT_A_BATCH] * n
    buf = np.frombuffer(data[0] if n == 1 else b"".join(data), np.uint8)
    out = np.empty((n, 7), np.int64)
    if not _owners_all(buf, PROTOCOL_VERSION, me, keys, var_owner, signature, out):
        return [None] * n
    return [None if row[0] == 0 else _owner_rejection(me, *row) for row in out.tolist()]


def _owner_rejection(
    me: int, code: int, b: int, i: int, e: int, d: int, who: int, sender: int
) -> Rejection:
    """The reason of an :func:`_owners` failure."""
    if code < 0:
        return _NOT_A_BATCH
    where = f"blocks[{b}].edge[{i}] = {e} ({_DIRECTIONS[d]})"
    what = {
        1: f"its factor is robot {who}'s, not the sender's ({sender})",
        2: f"its factor is robot {who}'s, not the receiver's ({me})",
        3: f"the receiver has that edge in the space of points {point_shape(who)}",
        4: f"its variable is robot {who}'s, not the receiver's ({me})",
        5: f"its variable is robot {who}'s, not the sender's ({sender})",
    }[code]
    return Rejection("edge", f"{where}: {what}")


# ----------------------------------------------------------------------------- stacking


@_jit
def _gather(buf, version):
    """The rows of the batches laid end to end in ``buf`` (each one :func:`_scan`
    accepted; their layout is checked again, their values not). Returns (ok, edge,
    direction, values, groups): rows grouped by point signature (groups in order of first
    appearance, rows in order), of each (signature, edge, direction) only the last row;
    group ``g`` is ``groups[g] = (signature, first row, rows, point, eta, lam value
    offsets)``, with its points, etas and Lambdas contiguous in ``values``."""
    end = buf.shape[0]
    dims = np.empty(15, np.int64)
    at = np.empty(5, np.int64)
    fail = (False, np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0),
            np.empty((0, 6), np.int64))  # fmt: skip
    # pass 1: count blocks and rows
    n_blocks = n_rows = np.int64(0)
    pos = np.int64(0)
    while pos < end:
        ok, _, _, _, _, nb, pos = _header(buf, pos, end, version)
        if not ok:
            return fail
        for _ in range(nb):
            n, _, _, _, pos = _block(buf, pos, end, dims, at)
            if n < 0:
                return fail
            n_blocks += 1
            n_rows += n
    # pass 2: blocks (signature, rows, d, point width, data starts), rows' keys
    blk = np.empty((n_blocks, 8), np.int64)
    sigs = np.empty(n_blocks, np.int64)  # distinct signatures, first appearance order
    n_groups = 0
    edge = np.empty(n_rows, np.int64)
    dirn = np.empty(n_rows, np.int64)
    grp = np.empty(n_rows, np.int64)
    eb, db = edge.view(np.uint8), dirn.view(np.uint8)
    pos = np.int64(0)
    b = r = 0
    while pos < end:
        _, _, _, _, _, nb, pos = _header(buf, pos, end, version)
        for _ in range(nb):
            n, d, pw, sig, pos = _block(buf, pos, end, dims, at)
            g = 0
            while g < n_groups and sigs[g] != sig:
                g += 1
            if g == n_groups:
                sigs[g] = sig
                n_groups += 1
            blk[b, 0], blk[b, 1], blk[b, 2], blk[b, 3], blk[b, 4] = g, n, d, pw, r
            blk[b, 5], blk[b, 6], blk[b, 7] = at[2], at[3], at[4]
            _copy(eb, 8 * r, buf, at[0], 8 * n)
            _copy(db, 8 * r, buf, at[1], 8 * n)
            for i in range(r, r + n):
                grp[i] = g
            b += 1
            r += n
    # keep the last row of each (group, edge, direction)
    keep = np.ones(n_rows, np.bool_)
    if n_rows > 1:
        o = np.argsort(edge, kind="mergesort")  # stable: a run of one edge is in row order
        i = 0
        while i < n_rows:
            j = i
            while j < n_rows and edge[o[j]] == edge[o[i]]:
                j += 1
            if j - i > 1:
                run = o[i:j]
                pair = grp[run] * 2 + dirn[run]
                so = run[np.argsort(pair, kind="mergesort")]  # by pair, then row
                for x in range(j - i - 1):
                    if grp[so[x]] == grp[so[x + 1]] and dirn[so[x]] == dirn[so[x + 1]]:
                        keep[so[x]] = False
            i = j
    # group sizes and offsets
    groups = np.zeros((n_groups, 6), np.int64)
    width = np.zeros((n_groups, 3), np.int64)
    for bb in range(n_blocks):
        g = blk[bb, 0]
        width[g, 0], width[g, 1], width[g, 2] = blk[bb, 3], blk[bb, 2], blk[bb, 2] * blk[bb, 2]
    for i in range(n_rows):
        if keep[i]:
            groups[grp[i], 2] += 1
    row = val = np.int64(0)
    for g in range(n_groups):
        m = groups[g, 2]
        groups[g, 0], groups[g, 1] = sigs[g], row
        groups[g, 3] = val
        groups[g, 4] = val + m * width[g, 0]
        groups[g, 5] = groups[g, 4] + m * width[g, 1]
        row += m
        val = groups[g, 5] + m * width[g, 2]
    # pass 3: copy the kept rows
    out_edge = np.empty(row, np.int64)
    out_dirn = np.empty(row, np.int64)
    vals = np.empty(val)
    vb = vals.view(np.uint8)
    cur = groups[:, 1].copy()
    for bb in range(n_blocks):
        g, n, r0 = blk[bb, 0], blk[bb, 1], blk[bb, 4]
        w0, w1, w2 = width[g, 0], width[g, 1], width[g, 2]
        for i in range(n):
            if not keep[r0 + i]:
                continue
            k = cur[g] - groups[g, 1]  # row within the group
            out_edge[cur[g]] = edge[r0 + i]
            out_dirn[cur[g]] = dirn[r0 + i]
            _copy(vb, 8 * (groups[g, 3] + k * w0), buf, blk[bb, 5] + 8 * i * w0, 8 * w0)
            _copy(vb, 8 * (groups[g, 4] + k * w1), buf, blk[bb, 6] + 8 * i * w1, 8 * w1)
            _copy(vb, 8 * (groups[g, 5] + k * w2), buf, blk[bb, 7] + 8 * i * w2, 8 * w2)
            cur[g] += 1
    return True, out_edge, out_dirn, vals, groups


class Rows(NamedTuple):
    """Messages of one point shape, stacked (the fields of a
    :class:`~protocol.messages.GbpBlock`): row ``i`` is ``direction[i]`` on edge
    ``edge[i]``, ``(eta[i], lam[i])`` at ``point[i]``."""

    edge: np.ndarray
    direction: np.ndarray
    point: np.ndarray
    eta: np.ndarray
    lam: np.ndarray

    @property
    def n(self) -> int:
        return int(self.edge.shape[0])


def point_shape(sig: int) -> tuple[int, ...]:
    """A row's point shape from its signature (``p``: (p,); ``-k``: (k, k))."""
    return (sig,) if sig > 0 else (-sig, -sig)


def gather(batches: list[bytes]) -> list[Rows]:
    """The rows of ``batches`` (each accepted by :func:`scan`), in order, one :class:`Rows`
    per point shape (in order of first appearance); of the rows with one (edge, direction)
    in one point shape only the last is kept. Raises ``ValueError`` for bytes that are not
    such batches (without reading out of bounds)."""
    if not batches:
        return []
    data = batches[0] if len(batches) == 1 else b"".join(batches)
    ok, edge, dirn, vals, groups = _gather(np.frombuffer(data, np.uint8), PROTOCOL_VERSION)
    if not ok:
        raise ValueError("gather: not a sequence of GBP batches scan() accepted")
    out = []
    for sig, r0, n, p0, e0, l0 in groups.tolist():
        shape = point_shape(sig)
        d = (l0 - e0) // n
        point = vals[p0:e0].reshape((n, *shape))
        out.append(
            Rows(
                edge[r0 : r0 + n],
                dirn[r0 : r0 + n],
                point,
                vals[e0:l0].reshape(n, d),
                vals[l0 : l0 + n * d * d].reshape(n, d, d),
            )
        )
    return out


# ----------------------------------------------------------------------------- writing


@_jit
def _put_uint(out, pos, x):
    """msgpack's shortest encoding of a non-negative int (as ``msgpack.packb``)."""
    if x < 0x80:
        out[pos] = x
        return pos + 1
    if x <= 0xFF:
        size, out[pos] = 1, 0xCC
    elif x <= 0xFFFF:
        size, out[pos] = 2, 0xCD
    elif x <= 0xFFFFFFFF:
        size, out[pos] = 4, 0xCE
    else:
        size, out[pos] = 8, 0xCF
    for i in range(size):
        out[pos + size - i] = (x >> (8 * i)) & 0xFF
    return pos + 1 + size


@_jit
def _put_array_len(out, pos, n):
    if n <= 15:
        out[pos] = 0x90 | n
        return pos + 1
    if n <= 0xFFFF:
        out[pos] = 0xDC
        out[pos + 1] = (n >> 8) & 0xFF
        out[pos + 2] = n & 0xFF
        return pos + 3
    out[pos] = 0xDD
    for i in range(4):
        out[pos + 4 - i] = (n >> (8 * i)) & 0xFF
    return pos + 5


@_jit
def _varint_len(x):
    k = 1
    while x >= 0x80:
        x >>= 7
        k += 1
    return k


@_jit
def _put_ndarray(out, pos, code, dims, ndim, src, start, nbytes):
    """An ``EXT_NDARRAY`` ext of shape ``dims[:ndim]`` whose data is ``src[start:start +
    nbytes]``, with msgpack's ext header (fixext for 1, 2, 4, 8, 16 bytes, else ext
    8/16/32)."""
    size = 1 + nbytes
    for i in range(ndim):
        size += _varint_len(dims[i])
    if size == 1 or size == 2 or size == 4 or size == 8 or size == 16:
        fix = 0
        while (1 << fix) != size:
            fix += 1
        out[pos] = 0xD4 + fix
        pos += 1
    elif size <= 0xFF:
        out[pos] = 0xC7
        out[pos + 1] = size
        pos += 2
    elif size <= 0xFFFF:
        out[pos] = 0xC8
        out[pos + 1] = (size >> 8) & 0xFF
        out[pos + 2] = size & 0xFF
        pos += 3
    else:
        out[pos] = 0xC9
        for i in range(4):
            out[pos + 4 - i] = (size >> (8 * i)) & 0xFF
        pos += 5
    out[pos] = _EXT
    out[pos + 1] = (code << 4) | ndim
    pos += 2
    for i in range(ndim):
        x = dims[i]
        while x >= 0x80:
            out[pos] = (x & 0x7F) | 0x80
            x >>= 7
            pos += 1
        out[pos] = x
        pos += 1
    _copy(out, pos, src, start, nbytes)
    return pos + nbytes


@_jit
def _segment(peer, lo, hi, x):
    """[a, b): the rows of ``peer[lo:hi]`` (sorted) equal to ``x``."""
    a, b = lo, hi
    while a < b:
        m = (a + b) // 2
        if peer[m] < x:
            a = m + 1
        else:
            b = m
    c = a
    b = hi
    while c < b:
        m = (c + b) // 2
        if peer[m] <= x:
            c = m + 1
        else:
            b = m
    return a, c


@_jit
def _encode(version, sender, step, it, recv, meta, peer, edge, dirn, pt, eta, lam):
    """See :func:`encode_batches`; returns (bytes, batch offsets, messages, floats)."""
    P = recv.shape[0]
    S = meta.shape[0]
    eb, db = edge.view(np.uint8), dirn.view(np.uint8)
    pb, tb, lb = pt.view(np.uint8), eta.view(np.uint8), lam.view(np.uint8)
    # room: at most 55 bytes of head, 136 of a block's heads (a varint takes <= 10 bytes)
    total = 64 * P
    for p in range(P):
        for s in range(S):
            a, b = _segment(peer, meta[s, 0], meta[s, 1], recv[p])
            p1, p2, d = meta[s, 3], meta[s, 4], meta[s, 5]
            pw = p1 * p2 if meta[s, 2] == 3 else p1
            total += 192 + (b - a) * 8 * (2 + pw + d + d * d)
    out = np.empty(total, np.uint8)
    offs = np.zeros(P + 1, np.int64)
    msgs = np.zeros(P, np.int64)
    floats = np.zeros(P, np.int64)
    seg = np.empty((S, 2), np.int64)
    dims = np.empty(3, np.int64)
    pos = np.int64(0)
    for p in range(P):
        nblk = 0
        for s in range(S):
            seg[s, 0], seg[s, 1] = _segment(peer, meta[s, 0], meta[s, 1], recv[p])
            if seg[s, 1] > seg[s, 0]:
                nblk += 1
        out[pos] = 0x97
        out[pos + 1] = 0xA3
        out[pos + 2] = 0x67
        out[pos + 3] = 0x62
        out[pos + 4] = 0x70
        pos = _put_uint(out, pos + 5, version)
        pos = _put_uint(out, pos, sender)
        pos = _put_uint(out, pos, recv[p])
        pos = _put_uint(out, pos, step)
        pos = _put_uint(out, pos, it)
        pos = _put_array_len(out, pos, nblk)
        for s in range(S):
            a, n = seg[s, 0], seg[s, 1] - seg[s, 0]
            if n == 0:
                continue
            pnd, p1, p2, d = meta[s, 2], meta[s, 3], meta[s, 4], meta[s, 5]
            pw = p1 * p2 if pnd == 3 else p1
            k = a - meta[s, 0]  # first row within the space
            out[pos] = 0x95
            pos += 1
            dims[0] = n
            pos = _put_ndarray(out, pos, 1, dims, 1, eb, 8 * a, 8 * n)
            pos = _put_ndarray(out, pos, 1, dims, 1, db, 8 * a, 8 * n)
            dims[1], dims[2] = p1, p2
            pos = _put_ndarray(out, pos, 0, dims, pnd, pb, 8 * (meta[s, 6] + k * pw), 8 * n * pw)
            dims[1] = d
            pos = _put_ndarray(out, pos, 0, dims, 2, tb, 8 * (meta[s, 7] + k * d), 8 * n * d)
            dims[2] = d
            pos = _put_ndarray(
                out, pos, 0, dims, 3, lb, 8 * (meta[s, 8] + k * d * d), 8 * n * d * d
            )
            msgs[p] += n
            floats[p] += n * (pw + d + d * d)
        offs[p + 1] = pos
    return out[:pos], offs, msgs, floats


@dataclass(frozen=True)
class Encoded:
    """Batches in one buffer: the one to ``receivers[i]`` is :meth:`batch` ``(i)``, with
    ``messages[i]`` GBP messages and ``floats[i]`` float64 values of Gaussians (point,
    eta, Lambda)."""

    data: np.ndarray
    receivers: list[int]
    offsets: list[int]
    messages: list[int]
    floats: list[int]

    def batch(self, i: int) -> bytes:
        """The bytes of batch ``i`` (a copy: what Zenoh takes)."""
        return self.data[self.offsets[i] : self.offsets[i + 1]].tobytes()


_I8 = np.dtype(np.int64)
_F8 = np.dtype(np.float64)


def encode_batches(
    sender: int,
    step: int,
    iteration: int,
    receivers: np.ndarray,
    spaces: np.ndarray,
    peer: np.ndarray,
    edge: np.ndarray,
    direction: np.ndarray,
    point: np.ndarray,
    eta: np.ndarray,
    lam: np.ndarray,
) -> Encoded:
    """One batch to each of ``receivers`` (int64, in that order), in one call; each batch's
    bytes equal :func:`protocol.encode_gbp_batch` of the same blocks.

    Rows are stacked by variable space: space ``s`` is row ``spaces[s]`` = (first row,
    end row, point ndim (2 or 3), point dims 1 and 2 (dim 2 ignored for ndim 2), tangent
    dim d, and the offsets in ``point``, ``eta``, ``lam`` (flat float64, read as 1-D) of
    the space's first row's values). Within a space the rows are sorted by ``peer``
    (their receiver). The batch to ``r`` holds one block per space that has rows for
    ``r``, in space order, with those rows in order. ``sender``, ``step``, ``iteration``
    and ``receivers`` are non-negative int64s; ``peer``, ``edge``, ``direction`` int64
    and every array C-contiguous (else ``ValueError``)."""
    arrays = (receivers, spaces, peer, edge, direction, point, eta, lam)
    for i, a in enumerate(arrays):
        if a.dtype != (_F8 if i >= 5 else _I8) or not a.flags.c_contiguous:
            raise ValueError(f"encode_batches: argument {i} is not a C-contiguous array")
    if spaces.ndim != 2 or spaces.shape[1] != 9 or min(sender, step, iteration) < 0:
        raise ValueError("encode_batches: bad spaces table or negative header field")
    if len(receivers) and receivers.min() < 0:
        raise ValueError("encode_batches: negative receiver")
    m = len(peer)
    if len(edge) != m or len(direction) != m:
        raise ValueError("encode_batches: peer, edge and direction differ in length")
    for r0, r1, pnd, p1, p2, d, o_pt, o_eta, o_lam in spaces.tolist():  # memory safety
        n = r1 - r0
        pw = p1 * p2 if pnd == 3 else p1
        if not (
            0 <= r0 <= r1 <= m
            and pnd in (2, 3)
            and min(p1, p2, d, o_pt, o_eta, o_lam) >= 0
            and o_pt + n * pw <= point.size
            and o_eta + n * d <= eta.size
            and o_lam + n * d * d <= lam.size
        ):
            raise ValueError("encode_batches: a space's rows are not inside the arrays")
    data, offs, msgs, floats = _encode(
        PROTOCOL_VERSION,
        sender,
        step,
        iteration,
        receivers,
        spaces,
        peer,
        edge,
        direction,
        point.reshape(-1),
        eta.reshape(-1),
        lam.reshape(-1),
    )
    return Encoded(data, receivers.tolist(), offs.tolist(), msgs.tolist(), floats.tolist())


def warm() -> None:
    """Compile (or load from the cache) the kernels: a batch encoded, scanned, gathered."""
    e = np.array([3, 9], np.int64)
    enc = encode_batches(
        1,
        2,
        0,
        np.array([0, 4], np.int64),
        np.array([[0, 2, 2, 3, 0, 3, 0, 0, 0]], np.int64),
        np.array([0, 0], np.int64),
        e,
        np.array([0, 1], np.int64),
        np.ones((2, 3)),
        np.ones((2, 3)),
        np.tile(np.eye(3), (2, 1, 1)),
    )
    h = scan(enc.batch(0))
    assert h is not None and h.messages == 2, h
    assert len(gather([enc.batch(0), enc.batch(1)])) == 1
    assert check_values(enc.batch(0)) is None
    assert check_owners([enc.batch(0)], 0, e, e, np.full(2, 3, np.int64))[0] is not None

"""Fast acceptance of well-formed GBP batches, the message every robot receives most.

:func:`gbp_batch` checks a decoded wire list against every rule of
:class:`~protocol.messages.GbpBatch` and :class:`~protocol.messages.GbpBlock` (types, int64
ranges, shapes, dtypes, finiteness, symmetry, direction codes, duplicates) with a handful
of numpy calls per block, and builds the message without pydantic's per-field machinery.
It never rejects: anything it is not sure of returns ``None``, and the codec then runs the
full schema, which produces the error message naming the field. A test checks that both
paths agree on valid and on mutated messages.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from protocol.messages import INT64_MAX, GbpBatch, GbpBlock, _asymmetric_row
from protocol.version import PROTOCOL_VERSION

_F8 = np.dtype("<f8")
_I8 = np.dtype("<i8")


_setattr = object.__setattr__


def _bare(cls: type, fields: dict[str, Any]) -> Any:
    """What ``cls.model_construct(**fields)`` builds for these models (every field given,
    no extras, no private attributes), without its per-call bookkeeping."""
    m = object.__new__(cls)
    _setattr(m, "__dict__", fields)
    _setattr(m, "__pydantic_fields_set__", set(fields))
    _setattr(m, "__pydantic_extra__", None)
    _setattr(m, "__pydantic_private__", None)
    return m


def _nonneg(x: Any) -> bool:
    return type(x) is int and 0 <= x <= INT64_MAX


def _block(fields: Any) -> GbpBlock | None:
    if type(fields) is not list or len(fields) != 5:
        return None
    edge, direction, point, eta, lam = fields
    for a in fields:
        if type(a) is not np.ndarray:
            return None
    if edge.dtype != _I8 or direction.dtype != _I8 or edge.ndim != 1:
        return None
    if point.dtype != _F8 or eta.dtype != _F8 or lam.dtype != _F8 or eta.ndim != 2:
        return None
    n, d = eta.shape
    if n == 0 or d == 0 or edge.shape != (n,) or direction.shape != (n,):
        return None
    if lam.shape != (n, d, d):
        return None
    p = point.shape
    if len(p) == 2:
        if p != (n, d):
            return None
    elif len(p) == 3:
        if p[0] != n or p[1] != p[2] or p[1] * (p[1] - 1) // 2 != d:
            return None
    else:
        return None
    if (direction >> 1).any():  # a code other than 0 or 1 (negative ones included)
        return None
    # a nan or inf anywhere makes the sum non-finite; so can an overflow of finite
    # entries, hence the element-wise check before giving up
    with np.errstate(over="ignore", invalid="ignore"):
        total = float(point.sum()) + float(eta.sum()) + float(lam.sum())
    if not math.isfinite(total) and not (
        np.isfinite(point).all() and np.isfinite(eta).all() and np.isfinite(lam).all()
    ):
        return None
    if not (lam == lam.transpose(0, 2, 1)).all() and _asymmetric_row(lam) is not None:
        return None
    return _bare(
        GbpBlock, {"edge": edge, "direction": direction, "point": point, "eta": eta, "lam": lam}
    )


def gbp_batch(obj: list[Any]) -> GbpBatch | None:
    """The :class:`GbpBatch` of wire list ``obj`` if it is valid, else ``None``."""
    if len(obj) != 7 or type(obj[0]) is not str or obj[0] != "gbp":
        return None  # (a non-str head, e.g. an array, would compare element-wise)
    if type(obj[1]) is not int or obj[1] != PROTOCOL_VERSION:
        return None
    _, v, sender, receiver, step, iteration, raw_blocks = obj
    if not all(_nonneg(x) for x in (sender, receiver, step, iteration)) or sender == receiver:
        return None
    if type(raw_blocks) is not list:
        return None
    blocks = []
    seen: set[tuple[int, int]] = set()
    for fields in raw_blocks:
        b = _block(fields)
        if b is None:
            return None
        for pair in zip(b.edge.tolist(), b.direction.tolist(), strict=True):
            if pair in seen:
                return None
            seen.add(pair)
        blocks.append(b)
    for b in blocks:  # read-only, as the schema's arrays are
        for a in (b.edge, b.direction, b.point, b.eta, b.lam):
            a.flags.writeable = False
    return _bare(
        GbpBatch,
        {
            "v": v,
            "kind": "gbp",
            "sender": sender,
            "receiver": receiver,
            "step": step,
            "iteration": iteration,
            "blocks": blocks,
        },
    )

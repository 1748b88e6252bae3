"""msgpack codec of the swarm protocol.

Wire format: a message is the msgpack array of its field values in
:func:`~protocol.messages.wire_fields` order, ``[kind, v, field, ...]``; a sub-model
(``Odometry``, ``Observation``, ``GbpBlock``, ``IterationStats``) is the array of its field
values; ``None``, bools, ints, floats (always float64), strs, lists and str-keyed maps are
msgpack's own. A numpy array is msgpack ext type :data:`EXT_NDARRAY` holding

    one byte  (dtype code << 4) | ndim     dtype code 0: '<f8', 1: '<i8'; ndim <= 15
    ndim unsigned LEB128 varints           the shape
    the raw little-endian C-order data     exactly prod(shape) * 8 bytes

:func:`decode` accepts any bytes and either returns a validated message or raises
:class:`~protocol.errors.ProtocolError` whose reason names the field and the offending value;
it never raises anything else. :func:`encode` raises ``ProtocolError`` only for a value that
is not one of our messages.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable
from typing import Any

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from protocol.arrays import describe
from protocol.errors import ProtocolError
from protocol.fast import gbp_batch
from protocol.messages import MESSAGE_TYPES, Message, MessageBase, wire_fields
from protocol.version import PROTOCOL_VERSION

__all__ = [
    "EXT_NDARRAY",
    "MAX_MESSAGE_BYTES",
    "decode",
    "encode",
    "encode_gbp_batch",
    "pack_array",
    "unpack_array",
]

EXT_NDARRAY = 1
#: Largest payload :func:`decode` looks at.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
_DTYPES: tuple[np.dtype, ...] = (np.dtype("<f8"), np.dtype("<i8"))
_MAX_NDIM = 15
_WIRE = {"wire": True}


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


@functools.lru_cache(maxsize=4096)
def _header(code: int, shape: tuple[int, ...]) -> bytes:
    return bytes([code << 4 | len(shape)]) + b"".join(_varint(n) for n in shape)


def pack_array(arr: np.ndarray) -> msgpack.ExtType:
    """The ext value of a float64 or int64 array (any byte order, any strides)."""
    dtype = arr.dtype
    kind, size = dtype.kind, dtype.itemsize
    if size != 8 or kind not in "fi":
        raise ProtocolError(f"array: only float64 and int64 arrays go on the wire, got {arr.dtype}")
    if arr.ndim > _MAX_NDIM:
        raise ProtocolError(f"array: at most {_MAX_NDIM} dimensions, got {arr.ndim}")
    code = 0 if kind == "f" else 1
    native = _DTYPES[code]
    if dtype == native and arr.flags.c_contiguous:
        data = arr.tobytes()
    else:
        data = np.ascontiguousarray(arr, dtype=native).tobytes()
    return msgpack.ExtType(EXT_NDARRAY, _header(code, arr.shape) + data)


def _read_shape(payload: bytes, ndim: int) -> tuple[tuple[int, ...], int]:
    shape: list[int] = []
    pos = 1
    for _ in range(ndim):
        n = shift = 0
        while True:
            if pos >= len(payload) or shift > 56:
                raise ProtocolError("array: truncated or oversized shape in ext payload")
            byte = payload[pos]
            pos += 1
            n |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                break
        shape.append(n)
    return tuple(shape), pos


def unpack_array(payload: bytes) -> np.ndarray:
    """Inverse of :func:`pack_array`: a read-only array viewing ``payload``."""
    if not payload:
        raise ProtocolError("array: empty ext payload")
    code, ndim = payload[0] >> 4, payload[0] & 0x0F
    if code >= len(_DTYPES):
        raise ProtocolError(f"array: unknown dtype code {code} (0: float64, 1: int64)")
    head = payload[1 : 1 + ndim]
    if len(head) == ndim and max(head, default=0) < 0x80:  # every dimension < 128
        shape, pos = tuple(head), 1 + ndim
    else:
        shape, pos = _read_shape(payload, ndim)
    count = math.prod(shape)
    if count * 8 != len(payload) - pos:
        raise ProtocolError(
            f"array: shape {shape} needs {count * 8} data bytes, got {len(payload) - pos}"
        )
    return np.frombuffer(payload, dtype=_DTYPES[code], count=count, offset=pos).reshape(shape)


def _ext_hook(code: int, payload: bytes) -> Any:
    if code != EXT_NDARRAY:
        raise ProtocolError(f"payload: unknown msgpack ext type {code}")
    return unpack_array(payload)


_PLAIN = (int, float, str, bool, type(None))


def _to_wire(value: Any) -> Any:
    t = type(value)
    if t is np.ndarray:
        return pack_array(value)
    if t in _PLAIN:
        return value
    if isinstance(value, BaseModel):
        d = value.__dict__
        return [_to_wire(d[name]) for name in wire_fields(t)]
    if isinstance(value, np.ndarray):
        return pack_array(value)
    if isinstance(value, list | tuple):
        return [_to_wire(x) for x in value]
    if isinstance(value, dict):
        return {k: _to_wire(x) for k, x in value.items()}
    return value


def encode(msg: BaseModel) -> bytes:
    """Encode a message (an instance of one of :data:`~protocol.messages.MESSAGE_TYPES`)."""
    if not isinstance(msg, MessageBase) or MESSAGE_TYPES.get(msg.kind) is not type(msg):
        raise ProtocolError(f"encode: not a protocol message: {describe(msg)}")
    try:
        return msgpack.packb(_to_wire(msg), use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ProtocolError(f"{msg.kind}: cannot encode ({exc})") from None


def encode_gbp_batch(
    sender: int, receiver: int, step: int, iteration: int, blocks: Iterable[Any]
) -> bytes:
    """The bytes :func:`encode` gives for ``GbpBatch(sender, receiver, step, iteration,
    blocks)``, without building the model: for the sender's own arrays, which it does not
    re-validate (``blocks``: anything with ``edge``, ``direction``, ``point``, ``eta`` and
    ``lam`` arrays, as :class:`~protocol.messages.GbpBlock`)."""
    wire = [
        [
            pack_array(b.edge),
            pack_array(b.direction),
            pack_array(b.point),
            pack_array(b.eta),
            pack_array(b.lam),
        ]
        for b in blocks
    ]
    return msgpack.packb(
        ["gbp", PROTOCOL_VERSION, sender, receiver, step, iteration, wire], use_bin_type=True
    )


def _format(kind: str, err: ValidationError) -> str:
    errors = err.errors(include_url=False)
    first = errors[0]
    loc = ".".join(str(p) for p in first["loc"])
    where = f"{kind}.{loc}" if loc else kind
    msg = first["msg"].removeprefix("Value error, ")
    text = f"{where}: {msg}"
    # our own checks (value_error) and array errors describe the offending value already
    if first["type"] != "value_error" and not first["type"].startswith("array_"):
        text += f"; got {describe(first.get('input'))}"
    if len(errors) > 1:
        text += f" (and {len(errors) - 1} more errors)"
    return text


def decode(data: bytes | bytearray | memoryview, *, max_bytes: int = MAX_MESSAGE_BYTES) -> Message:
    """Decode and validate one message; raise :class:`ProtocolError` for anything else."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(f"payload: expected bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise ProtocolError(f"payload: {len(data)} bytes is over the limit of {max_bytes}")
    try:
        obj = msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises many types for malformed input
        raise ProtocolError(f"payload: not valid msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, list) or len(obj) < 2:
        raise ProtocolError(f"payload: expected an array [kind, v, ...], got {describe(obj)}")
    kind, version = obj[0], obj[1]
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ProtocolError(f"kind: unknown message kind {describe(kind)}")
    if type(version) is not int or version != PROTOCOL_VERSION:
        raise ProtocolError(
            f"{kind}.v: unsupported protocol version {describe(version)} "
            f"(this build speaks {PROTOCOL_VERSION})"
        )
    if kind == "gbp":
        fast = gbp_batch(obj)
        if fast is not None:
            return fast
    try:
        return cls.model_validate(obj, context=_WIRE)
    except ValidationError as exc:
        raise ProtocolError(_format(kind, exc)) from None
    except Exception as exc:  # a validator bug must not take a receiver down
        raise ProtocolError(f"{kind}: invalid message ({type(exc).__name__}: {exc})") from None

"""Counter-based uniforms (:func:`agent.gbp.keys.uniform`): a splitmix64 finaliser over the
integer parts, wrapping uint64 arithmetic. Every dropout and channel decision is one."""

from __future__ import annotations

import numpy as np

from agent.kernels import jit, jit_inline

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_G = np.uint64(0x9E3779B97F4A7C15)
_H0 = np.uint64(0x243F6A8885A308D3)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)


@jit
def uniform_kernel(rows, scal, which, out):
    """``keys.uniform`` over n elements: part p is ``scal[p]`` if ``which[p] < 0``, else
    ``rows[which[p], b]`` (uint64 bit patterns of the int64 inputs)."""
    k = which.shape[0]
    for b in range(out.shape[0]):
        h = _H0
        for p in range(k):
            v = scal[p] if which[p] < 0 else rows[which[p], b]
            x = h ^ (v + _G)
            x = x ^ (x >> _S30)
            x = x * _M1
            x = x ^ (x >> _S27)
            x = x * _M2
            h = x ^ (x >> _S31)
        out[b] = np.float64(h >> _S11) * (1.0 / 9007199254740992.0)
    return 0


def _u64(x: np.ndarray) -> np.ndarray:
    """``x.astype(np.uint64)`` (wrapping, as keys.uniform); a free view for int64."""
    return x.view(np.uint64) if x.dtype == np.int64 else x.astype(np.uint64)


def uniform(*parts) -> np.ndarray:
    """``keys.uniform`` (bitwise): a uniform in [0, 1) that is a pure function of the
    integer parts (scalars or arrays, broadcast)."""
    arrs = [np.asarray(p) for p in parts]
    k = len(arrs)
    which = np.full(k, -1, np.int64)
    scal = np.zeros(k, np.uint64)
    vec = []
    for i, x in enumerate(arrs):
        if x.ndim == 0:
            scal[i] = x.astype(np.uint64)
        else:
            which[i] = len(vec)
            vec.append(x)
    if not vec:
        out = np.empty(1)
        uniform_kernel(np.zeros((0, 1), np.uint64), scal, which, out)
        return out.reshape(())
    shape = vec[0].shape if len(vec) == 1 else np.broadcast_shapes(*[x.shape for x in vec])
    n = 1
    for d in shape:
        n *= d
    if len(vec) == 1:
        rows = np.require(_u64(vec[0]).reshape(1, n), np.uint64, ("C", "W"))
    else:
        rows = np.empty((len(vec), n), np.uint64)
        for j, x in enumerate(vec):
            rows[j] = _u64(np.broadcast_to(x, shape)).reshape(-1)
    out = np.empty(n)
    uniform_kernel(rows, scal, which, out)
    return out.reshape(shape)


_EDGE_WHICH = np.array([-1, 0, -1, -1, -1], np.int64)


def uniform_edges(seed: int, ekeys: np.ndarray, direction: int, step: int, it: int) -> np.ndarray:
    """``uniform(seed, ekeys, direction, step, it)`` for a 1-D int64 key vector: the
    dropout draw of every edge, without the general entry point's broadcasting."""
    if not -(2**63) <= seed < 2**63:
        return uniform(seed, ekeys, direction, step, it)
    rows = np.ascontiguousarray(ekeys, dtype=np.int64).view(np.uint64).reshape(1, -1)
    scal = np.array([seed, 0, direction, step, it], dtype=np.int64).view(np.uint64)
    out = np.empty(rows.shape[1])
    uniform_kernel(rows, scal, _EDGE_WHICH, out)
    return out


@jit_inline
def uniform5(u, key):
    """``keys.uniform(u[0], key, u[2], u[3], u[4])`` (uint64 bit patterns; ``u[1]`` is
    ignored): the draw :func:`uniform_edges` makes for one edge, inside a kernel."""
    h = _H0
    for p in range(5):
        v = key if p == 1 else u[p]
        x = h ^ (v + _G)
        x = x ^ (x >> _S30)
        x = x * _M1
        x = x ^ (x >> _S27)
        x = x * _M2
        h = x ^ (x >> _S31)
    return np.float64(h >> _S11) * (1.0 / 9007199254740992.0)

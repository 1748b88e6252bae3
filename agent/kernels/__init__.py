"""The compiled kernels (numba) under the estimator, split by concern.

- :mod:`agent.kernels.linalg`: LU solves, products, Schur complements, factor joints,
  energy and regulariser;
- :mod:`agent.kernels.lie`: SO(3), SE(3), SE(2) maps in scalar code;
- :mod:`agent.kernels.transport`: Gaussians moved between tangent spaces;
- :mod:`agent.kernels.rng`: keyed uniform numbers.

This package imports nothing else of ours; :mod:`agent.lie` and :mod:`agent.gbp` call it.
Every kernel is compiled once with ``cache=True`` (``python -m agent.warmup`` at install).
The cache lives in a folder named after a hash of this package's sources, because numba
checks only the freshness of the file that defines a kernel, not of the files whose
functions it inlined: an edit to ``linalg.py`` must not leave a stale ``transport.py``
kernel. The folder is under ``NUMBA_CACHE_DIR`` when set (the container image), else in
this package's ``__pycache__``. Conventions and why results are bitwise independent of
batch size: ``docs/design/kernels.md``.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import numba
import numba.core.config

_HERE = Path(__file__).resolve().parent


def _source_hash() -> str:
    h = hashlib.sha256()
    for f in sorted(_HERE.glob("*.py")):
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16]


def _writable(d: Path) -> bool:
    try:
        d.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=d).close()
        return True
    except OSError:
        return False


def _cache_dir() -> str:
    name = f"gbp-kernels-{_source_hash()}"
    base = os.environ.get("NUMBA_CACHE_DIR")
    candidates = [Path(base)] if base else []
    candidates += [_HERE / "__pycache__", Path.home() / ".cache" / "gbp-swarm"]
    for c in candidates:
        if _writable(c / name):
            return str(c / name)
    return str(Path(tempfile.gettempdir()) / name)


CACHE_DIR = _cache_dir()
_OPTIONS = {"cache": True, "fastmath": False, "error_model": "numpy", "nogil": True}


def _njit(**extra: object):  # noqa: ANN202 - a decorator
    def decorate(fn):  # noqa: ANN001, ANN202
        # numba reads the cache folder when a function is decorated
        previous = numba.core.config.CACHE_DIR
        numba.core.config.CACHE_DIR = CACHE_DIR
        try:
            return numba.njit(**_OPTIONS, **extra)(fn)
        finally:
            numba.core.config.CACHE_DIR = previous

    return decorate


jit = _njit()
#: Inlined into the caller's IR: a literal size at the call site becomes a constant, so LLVM
#: fully unrolls the small loops (bitwise the same arithmetic, about 1.5-2x faster).
jit_inline = _njit(inline="always")

"""A growable table of numpy columns (amortised doubling), for incremental graphs."""

from __future__ import annotations

from typing import Any

import numpy as np


class Table:
    """Named numpy columns with a common row count ``n``; ``t[name]`` is the live view.

    ``version`` changes whenever rows are added or removed or the columns move (views
    taken before are then stale: ``full(name)`` is the whole allocated column)."""

    def __init__(self, columns: dict[str, tuple[tuple[int, ...], Any, Any]]) -> None:
        """``columns``: name -> (row shape, dtype, fill value for new rows)."""
        self._spec = columns
        self._cap = 16
        self.n = 0
        self.version = 0
        self._data = {
            k: np.full((self._cap,) + shape, fill, dtype=dt)
            for k, (shape, dt, fill) in columns.items()
        }

    def _reserve(self, need: int) -> None:
        if need <= self._cap:
            return
        cap = max(need, 2 * self._cap)
        for k, (shape, dt, fill) in self._spec.items():
            new = np.full((cap,) + shape, fill, dtype=dt)
            new[: self.n] = self._data[k][: self.n]
            self._data[k] = new
        self._cap = cap
        self.version += 1

    def append(self, count: int = 1, **values: Any) -> np.ndarray:
        """Append ``count`` rows (unnamed columns get their fill value); returns their indices."""
        self._reserve(self.n + count)
        idx = np.arange(self.n, self.n + count)
        for k, v in values.items():
            self._data[k][self.n : self.n + count] = v
        self.n += count
        self.version += 1
        return idx

    def __getitem__(self, name: str) -> np.ndarray:
        return self._data[name][: self.n]

    def full(self, name: str) -> np.ndarray:
        """The whole allocated column (``capacity`` rows), valid until ``version`` changes."""
        return self._data[name]

    def __contains__(self, name: str) -> bool:
        return name in self._data

    def keep(self, mask: np.ndarray) -> np.ndarray:
        """Keep the rows where ``mask`` (n,) is True, in their order; returns the old-to-new
        row map (n,), -1 for removed rows. Capacity is kept (no reallocation)."""
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (self.n,):
            raise ValueError(f"mask shape {mask.shape}, expected ({self.n},)")
        kept = np.flatnonzero(mask)
        m = len(kept)
        for k, (_shape, _dt, fill) in self._spec.items():
            col = self._data[k]
            col[:m] = col[kept]
            col[m : self.n] = fill
        remap = np.full(self.n, -1, dtype=np.int64)
        remap[kept] = np.arange(m)
        self.n = m
        self.version += 1
        return remap

"""Gauss-Newton normal equations from batched factor linearisations, shared by the batch
solvers (:mod:`coordinator.baselines.batch_map`, :mod:`coordinator.baselines.gauss_seidel`).

For ``n`` instances of one factor type with residuals ``r`` (n, m), Jacobians ``J``
(n, m, sum of slot dims) and weighted information ``W`` (n, m, m), each instance adds
``J_a^T W r`` to ``g`` at slot ``a``'s place and ``J_a^T W J_c`` to ``H`` at block
``(a, c)``; a slot whose place is ``-1`` (a variable held fixed) adds nothing.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp


class NormalEquations:
    """``H`` (collected as COO triplets) and ``g`` over ``dim`` unknowns."""

    def __init__(self, dim: int) -> None:
        self.dim = dim
        self.g = np.zeros(dim)
        self._rows: list[np.ndarray] = []
        self._cols: list[np.ndarray] = []
        self._vals: list[np.ndarray] = []

    def add(
        self,
        r: np.ndarray,
        J: np.ndarray,
        W: np.ndarray,
        offsets: Sequence[np.ndarray],
        dims: Sequence[int],
    ) -> None:
        """One factor type's instances; ``offsets[a]`` (n,) is where slot ``a``'s variable
        starts in the unknowns (``-1``: held fixed), ``dims[a]`` its tangent dimension."""
        WJ = W @ J
        Wr = np.einsum("nij,nj->ni", W, r)
        col0 = np.cumsum([0, *dims])
        for a, da in enumerate(dims):
            Ja = J[:, :, col0[a] : col0[a + 1]]
            sel = np.flatnonzero(offsets[a] >= 0)
            if len(sel) == 0:
                continue
            ga = np.einsum("nij,ni->nj", Ja[sel], Wr[sel])
            np.add.at(self.g, offsets[a][sel][:, None] + np.arange(da), ga)
            for c, dc in enumerate(dims):
                both = np.flatnonzero((offsets[a] >= 0) & (offsets[c] >= 0))
                if len(both) == 0:
                    continue
                blk = np.swapaxes(Ja[both], -1, -2) @ WJ[both][:, :, col0[c] : col0[c + 1]]
                ra = offsets[a][both][:, None, None] + np.arange(da)[None, :, None]
                cc = offsets[c][both][:, None, None] + np.arange(dc)[None, None, :]
                self._rows.append(np.broadcast_to(ra, blk.shape).ravel())
                self._cols.append(np.broadcast_to(cc, blk.shape).ravel())
                self._vals.append(blk.ravel())

    def H(self) -> sp.csc_matrix:
        if not self._vals:
            return sp.csc_matrix((self.dim, self.dim))
        return sp.coo_matrix(
            (np.concatenate(self._vals), (np.concatenate(self._rows), np.concatenate(self._cols))),
            shape=(self.dim, self.dim),
        ).tocsc()

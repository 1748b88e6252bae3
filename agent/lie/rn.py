"""R^n as a Lie group under addition: ``plus`` adds, ``minus`` subtracts, every Jacobian is
the identity. Points (..., n) are also what SE(n) acts on."""

from __future__ import annotations

import numpy as np

from agent.lie.base import Jacobians, LieGroup, eye


class Rn(LieGroup):
    euclidean = True

    def __init__(self, n: int) -> None:
        self.name = f"R{n}"
        self.dim = n
        self.point_shape = (n,)

    def _identity(self) -> np.ndarray:
        return np.zeros(self.dim)

    def _eye(self, x: np.ndarray) -> np.ndarray:
        """Read-only identities broadcast over the batch of ``x`` (..., n)."""
        return np.broadcast_to(np.eye(self.dim), np.shape(x)[:-1] + (self.dim, self.dim))

    def exp(self, xi: np.ndarray) -> np.ndarray:
        return np.asarray(xi, dtype=np.float64)

    def log(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(X, dtype=np.float64)

    def inverse(self, X: np.ndarray) -> np.ndarray:
        return -X

    def plus(self, X: np.ndarray, d: np.ndarray) -> np.ndarray:
        return X + d

    def minus(self, Y: np.ndarray, X: np.ndarray) -> np.ndarray:
        return Y - X

    def adjoint(self, X: np.ndarray) -> np.ndarray:
        return self._eye(X)

    def jr(self, xi: np.ndarray) -> np.ndarray:
        return self._eye(xi)

    def jr_inv(self, xi: np.ndarray) -> np.ndarray:
        return self._eye(xi)

    def jl_inv(self, xi: np.ndarray) -> np.ndarray:
        return self._eye(xi)

    def compose(self, X: np.ndarray, Y: np.ndarray) -> Jacobians:
        Z = X + Y
        return Z, eye(self.dim, Z.shape[:-1]), eye(self.dim, Z.shape[:-1])

    def between(self, X: np.ndarray, Y: np.ndarray) -> Jacobians:
        D = Y - X
        return D, -eye(self.dim, D.shape[:-1]), eye(self.dim, D.shape[:-1])


R2 = Rn(2)
R3 = Rn(3)

"""One interface for every group the estimator uses (model: jaxlie's ``_base.py``, manif).

A :class:`LieGroup` is a stateless object whose methods act on batched numpy arrays
(leading axes are batch axes, float64): elements of shape :attr:`point_shape`, tangent
vectors of shape ``(dim,)``. Conventions (Sola et al., "A micro Lie theory",
arXiv:1812.01537): right plus ``X (+) d = X Exp(d)``, right minus ``Y (-) X = Log(X^-1 Y)``,
tangent order [translation, rotation], Jacobians with respect to right perturbations and
returned as outputs:

- ``compose(X, Y) = X Y``: ``J_X = Ad(Y^-1)``, ``J_Y = I``;
- ``between(X, Y) = X^-1 Y``: ``J_X = -Ad(Y^-1 X)``, ``J_Y = I``;
- ``act(X, p) = X p``: ``J_X = [R, -R [p]x]`` (SE(3)), ``J_p = R``;
- ``act_inv(X, p) = X^-1 p``: ``J_X = [-I, [q]x]`` (SE(3), ``q`` the result), ``J_p = R^T``;
- ``jr(xi)``: ``Exp(xi + d) ~= Exp(xi) Exp(Jr(xi) d)``; ``jl(xi) = jr(-xi)``.

Where a compiled kernel exists (:mod:`agent.kernels.lie`) a method runs it on plain
``(n, ...)`` stacks and the numpy code otherwise; the two agree to rounding
(``tests/test_kernels.py``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from agent.kernels import lie as K

Jacobians = tuple[np.ndarray, np.ndarray, np.ndarray]


def batched(*arrays: np.ndarray) -> bool:
    """Whether the compiled kernels can take the call: non-empty ``(n, ...)`` float64 stacks
    of one ``n``."""
    return (
        all(
            isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim >= 2 and len(a) > 0
            for a in arrays
        )
        and len({len(a) for a in arrays}) == 1
    )


def homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``[[R, t], [0, 1]]`` from rotations (..., d, d) and translations (..., d)."""
    d = R.shape[-1]
    T = np.zeros(R.shape[:-2] + (d + 1, d + 1))
    T[..., :d, :d] = R
    T[..., :d, d] = t
    T[..., d, d] = 1.0
    return T


def eye(d: int, batch: tuple[int, ...]) -> np.ndarray:
    """A writable stack of identities, ``batch + (d, d)``."""
    return np.broadcast_to(np.eye(d), batch + (d, d)).copy()


class LieGroup(ABC):
    """A Lie group acting on batched arrays; see the module docstring for conventions."""

    #: Name of the group (also the name of a GBP variable space: ``"SE3"``, ``"R3"``, ...).
    name: str
    #: Tangent dimension.
    dim: int
    #: Shape of one element.
    point_shape: tuple[int, ...]
    #: Whether the group is a vector space under addition (R^n).
    euclidean: bool = False
    #: The group R^n whose points :meth:`act` moves (SE(3): R^3), if any.
    acts_on: LieGroup | None = None
    #: Whether :mod:`agent.kernels.lie` has this group's plus, minus and Jr^-1.
    compiled: bool = False

    def __repr__(self) -> str:
        return self.name

    def identity(self, shape: int | tuple[int, ...] = ()) -> np.ndarray:
        """The identity, broadcast to ``shape`` (an int ``n`` means ``(n,)``)."""
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        return np.broadcast_to(self._identity(), shape + self.point_shape).copy()

    def _identity(self) -> np.ndarray:
        return np.eye(self.point_shape[0])

    @abstractmethod
    def exp(self, xi: np.ndarray) -> np.ndarray:
        """Exp: tangent ``(..., dim)`` to element."""

    @abstractmethod
    def log(self, X: np.ndarray) -> np.ndarray:
        """Log: element to tangent ``(..., dim)``."""

    @abstractmethod
    def inverse(self, X: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def adjoint(self, X: np.ndarray) -> np.ndarray:
        """``Ad(X)``, ``(..., dim, dim)``: ``X Exp(d) = Exp(Ad(X) d) X``."""

    @abstractmethod
    def jr(self, xi: np.ndarray) -> np.ndarray:
        """Right Jacobian ``(..., dim, dim)``."""

    def jr_inv(self, xi: np.ndarray) -> np.ndarray:
        """Inverse right Jacobian."""
        xi = np.asarray(xi, dtype=np.float64)
        if self.compiled and batched(xi) and xi.ndim == 2:
            return K.jr_inv(self.dim, xi)
        return self._jr_inv(xi)

    def _jr_inv(self, xi: np.ndarray) -> np.ndarray:
        return np.linalg.inv(self.jr(xi))

    def jl(self, xi: np.ndarray) -> np.ndarray:
        """Left Jacobian, ``Jl(xi) = Jr(-xi)``."""
        return self.jr(-np.asarray(xi, dtype=np.float64))

    def jl_inv(self, xi: np.ndarray) -> np.ndarray:
        """Inverse left Jacobian, ``Jl^-1(xi) = Jr^-1(-xi)``."""
        return self.jr_inv(-np.asarray(xi, dtype=np.float64))

    def plus(self, X: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Right plus ``X Exp(d)``."""
        if self.compiled and batched(X, d) and X.ndim == 3 and d.ndim == 2:
            return K.plus(X, d)
        return X @ self.exp(d)

    def minus(self, Y: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Right minus ``Log(X^-1 Y)``: the tangent at X that reaches Y."""
        if self.compiled and batched(Y, X) and Y.ndim == 3 and X.ndim == 3:
            return K.minus(self.dim, Y, X)
        return self.log(self.inverse(X) @ Y)

    def minus_j(self, Y: np.ndarray, X: np.ndarray) -> Jacobians:
        """``tau = Y (-) X`` with ``J_Y = Jr^-1(tau)``, ``J_X = -Jl^-1(tau)``."""
        tau = self.minus(Y, X)
        return tau, self.jr_inv(tau), -self.jl_inv(tau)

    def compose(self, X: np.ndarray, Y: np.ndarray) -> Jacobians:
        """``Z = X Y`` with ``J_X = Ad(Y^-1)``, ``J_Y = I``."""
        Z = X @ Y
        return Z, self.adjoint(self.inverse(Y)), eye(self.dim, Z.shape[: -len(self.point_shape)])

    def inverse_j(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``X^-1`` with ``J = -Ad(X)``."""
        return self.inverse(X), -self.adjoint(X)

    def between(self, X: np.ndarray, Y: np.ndarray) -> Jacobians:
        """``D = X^-1 Y`` with ``J_X = -Ad(D^-1)``, ``J_Y = I``."""
        D = self.inverse(X) @ Y
        return D, -self.adjoint(self.inverse(D)), eye(self.dim, D.shape[: -len(self.point_shape)])

    def act(self, X: np.ndarray, p: np.ndarray) -> Jacobians:
        """``y = X p`` (a point of :attr:`acts_on`) with ``J_X`` and ``J_p``."""
        raise NotImplementedError(f"{self.name} does not act on points")

    def act_inv(self, X: np.ndarray, p: np.ndarray) -> Jacobians:
        """``q = X^-1 p`` with ``J_X`` and ``J_p``."""
        raise NotImplementedError(f"{self.name} does not act on points")

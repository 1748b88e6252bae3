"""SO(2): rotation matrices (..., 2, 2), tangent (..., 1) holding the angle.

``Jr = Jl = 1``; right minus is ``wrap(b - a)`` on angles. :func:`wrap` maps to (-pi, pi].
"""

from __future__ import annotations

import numpy as np

from agent.lie.base import Jacobians, LieGroup, eye


def wrap(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    a = np.asarray(a, dtype=np.float64)
    w = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    # np.mod can round up to exactly 2*pi for tiny negative arguments (a just above pi).
    return np.where(w <= -np.pi, np.pi, w)[()]


def rotation(theta: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 2, 2) of angles (...,)."""
    theta = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def angle(R: np.ndarray) -> np.ndarray:
    """Angles (...,) in (-pi, pi] of rotation matrices (..., 2, 2)."""
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


class _SO2(LieGroup):
    name = "SO2"
    dim = 1
    point_shape = (2, 2)
    wrap = staticmethod(wrap)
    rotation = staticmethod(rotation)
    angle = staticmethod(angle)

    def exp(self, xi: np.ndarray) -> np.ndarray:
        return rotation(np.asarray(xi, dtype=np.float64)[..., 0])

    def log(self, R: np.ndarray) -> np.ndarray:
        return angle(R)[..., None]

    def minus(self, Y: np.ndarray, X: np.ndarray) -> np.ndarray:
        return wrap(angle(Y) - angle(X))[..., None]

    def inverse(self, R: np.ndarray) -> np.ndarray:
        return np.swapaxes(R, -1, -2)

    def adjoint(self, R: np.ndarray) -> np.ndarray:
        return np.ones(np.shape(R)[:-2] + (1, 1))

    def jr(self, xi: np.ndarray) -> np.ndarray:
        return np.ones(np.shape(xi)[:-1] + (1, 1))

    def jr_inv(self, xi: np.ndarray) -> np.ndarray:
        return self.jr(xi)

    def act(self, R: np.ndarray, p: np.ndarray) -> Jacobians:
        """``y = R p``: ``J_R = R [1]x p``, ``J_p = R``."""
        y = np.einsum("...ij,...j->...i", R, p)
        return y, np.stack([-y[..., 1], y[..., 0]], -1)[..., None], np.asarray(R, np.float64)

    def act_inv(self, R: np.ndarray, p: np.ndarray) -> Jacobians:
        """``q = R^T p``: ``J_R = (q_y, -q_x)``, ``J_p = R^T``."""
        Rt = np.swapaxes(R, -1, -2)
        q = np.einsum("...ij,...j->...i", Rt, p)
        return q, np.stack([q[..., 1], -q[..., 0]], -1)[..., None], Rt

    def between(self, X: np.ndarray, Y: np.ndarray) -> Jacobians:
        D = self.inverse(X) @ Y
        return D, -np.ones(D.shape[:-2] + (1, 1)), eye(1, D.shape[:-2])


SO2 = _SO2()

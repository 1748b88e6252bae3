"""SE(3): homogeneous matrices (..., 4, 4), tangent (..., 6) as [rho (translation), theta
(rotation)]. ``Exp(rho, theta) = [Exp(theta), Jl(theta) rho]``; closed-form left Jacobian
with Barfoot's ``Q(rho, theta)`` block.
"""

from __future__ import annotations

import numpy as np

from agent.lie.base import Jacobians, LieGroup, homogeneous
from agent.lie.rn import R3
from agent.lie.so3 import SO3, hat

_SMALL = 1e-2


_make = homogeneous


def _q_left(rho: np.ndarray, th: np.ndarray) -> np.ndarray:
    """Barfoot's Q(rho, theta): the off-diagonal block of the SE(3) left Jacobian."""
    t = np.linalg.norm(th, axis=-1)
    t2 = t * t
    small = t < _SMALL
    ts = np.where(small, 1.0, t)
    s, c = np.sin(ts), np.cos(ts)
    c1 = np.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - s) / ts**3)
    c2 = np.where(small, 1.0 / 24.0 - t2 / 720.0, (ts * ts + 2.0 * c - 2.0) / (2.0 * ts**4))
    c3 = np.where(small, 1.0 / 120.0 - t2 / 2520.0, (2.0 * ts - 3.0 * s + ts * c) / (2.0 * ts**5))
    P = hat(rho)
    W = hat(th)
    WP = W @ P
    PW = P @ W
    WPW = WP @ W
    WW = W @ W
    e = (..., None, None)
    return (
        0.5 * P
        + c1[e] * (WP + PW + WPW)
        + c2[e] * (WW @ P + P @ WW - 3.0 * WPW)
        + c3[e] * (WPW @ W + W @ WPW)
    )


class _SE3(LieGroup):
    name = "SE3"
    dim = 6
    point_shape = (4, 4)
    acts_on = R3
    compiled = True
    SMALL = _SMALL

    @staticmethod
    def from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
        return _make(np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64))

    @staticmethod
    def rot(T: np.ndarray) -> np.ndarray:
        return T[..., :3, :3]

    @staticmethod
    def trans(T: np.ndarray) -> np.ndarray:
        return T[..., :3, 3]

    def exp(self, xi: np.ndarray) -> np.ndarray:
        """``t = Jl(theta) rho``."""
        xi = np.asarray(xi, dtype=np.float64)
        rho, th = xi[..., :3], xi[..., 3:]
        R = SO3.exp(th)
        t = np.einsum("...ij,...j->...i", SO3.jl(th), rho)
        return _make(R, t)

    def log(self, T: np.ndarray) -> np.ndarray:
        """``rho = Jl(theta)^-1 t``."""
        T = np.asarray(T, dtype=np.float64)
        th = SO3.log(T[..., :3, :3])
        rho = np.einsum("...ij,...j->...i", SO3.jr_inv(-th), T[..., :3, 3])
        return np.concatenate([rho, th], axis=-1)

    def inverse(self, T: np.ndarray) -> np.ndarray:
        Rt = np.swapaxes(T[..., :3, :3], -1, -2)
        return _make(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))

    def adjoint(self, T: np.ndarray) -> np.ndarray:
        """``Ad(T) = [[R, [t]x R], [0, R]]`` for the [rho, theta] order."""
        R = T[..., :3, :3]
        A = np.zeros(T.shape[:-2] + (6, 6))
        A[..., :3, :3] = R
        A[..., 3:, 3:] = R
        A[..., :3, 3:] = hat(T[..., :3, 3]) @ R
        return A

    def jl(self, xi: np.ndarray) -> np.ndarray:
        xi = np.asarray(xi, dtype=np.float64)
        rho, th = xi[..., :3], xi[..., 3:]
        J = np.zeros(xi.shape[:-1] + (6, 6))
        Jl3 = SO3.jl(th)
        J[..., :3, :3] = Jl3
        J[..., 3:, 3:] = Jl3
        J[..., :3, 3:] = _q_left(rho, th)
        return J

    def jr(self, xi: np.ndarray) -> np.ndarray:
        return self.jl(-np.asarray(xi, dtype=np.float64))

    def _jr_inv(self, xi: np.ndarray) -> np.ndarray:
        """Closed form ``[[A, -A Q A], [0, A]]``, ``A = Jr_SO3(theta)^-1``,
        ``Q = Q(-rho, -theta)``."""
        rho, th = xi[..., :3], xi[..., 3:]
        A = SO3.jr_inv(th)
        Q = _q_left(-rho, -th)
        J = np.zeros(xi.shape[:-1] + (6, 6))
        J[..., :3, :3] = A
        J[..., 3:, 3:] = A
        J[..., :3, 3:] = -A @ Q @ A
        return J

    def act(self, X: np.ndarray, p: np.ndarray) -> Jacobians:
        """``y = R p + t``: ``J_X = [R, -R [p]x]`` (3x6), ``J_p = R``."""
        R = X[..., :3, :3]
        p = np.asarray(p, dtype=np.float64)
        y = np.einsum("...ij,...j->...i", R, p) + X[..., :3, 3]
        JX = np.concatenate([R, -R @ hat(p)], axis=-1)
        return y, JX, R.copy()

    def act_inv(self, X: np.ndarray, p: np.ndarray) -> Jacobians:
        """``q = R^T (p - t)``: ``J_X = [-I, [q]x]``, ``J_p = R^T``."""
        Rt = np.swapaxes(X[..., :3, :3], -1, -2)
        q = np.einsum("...ij,...j->...i", Rt, p - X[..., :3, 3])
        n = q.shape[:-1]
        JX = np.concatenate([-np.broadcast_to(np.eye(3), n + (3, 3)), hat(q)], -1)
        return q, JX, Rt

    def random(
        self, rng: np.random.Generator, shape: tuple[int, ...] = (), t_scale: float = 1.0
    ) -> np.ndarray:
        """Uniformly random rotation (via unit quaternions) and N(0, t_scale^2) translation."""
        q = rng.normal(size=shape + (4,))
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
        R = np.stack(
            [
                np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
            ],
            -2,
        )
        return _make(R, rng.normal(size=shape + (3,)) * t_scale)


SE3 = _SE3()

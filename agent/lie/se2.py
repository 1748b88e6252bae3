"""SE(2): homogeneous matrices (..., 3, 3), tangent (..., 3) as [rho_x, rho_y, theta]. Same
conventions as SE(3) (Sola et al., arXiv:1812.01537, Appendix C)."""

from __future__ import annotations

import numpy as np

from agent.lie.base import Jacobians, LieGroup, homogeneous
from agent.lie.rn import R2
from agent.lie.so2 import angle, rotation

_SMALL = 1e-5
_MID = 1e-2  # below it (t - sin t)/t^2 uses its series (its closed form loses ~1e-16/t)


_make = homogeneous


def _ab(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """a = sin(t)/t, b = (1 - cos t)/t, with series near zero."""
    small = np.abs(theta) < _SMALL
    ts = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta * theta / 6.0, np.sin(ts) / ts)
    # 1 - cos t is evaluated as 2 sin^2(t/2), which does not cancel for small t.
    b = np.where(small, theta / 2.0 - theta**3 / 24.0, 2.0 * np.sin(0.5 * ts) ** 2 / ts)
    return a, b


def _v(theta: np.ndarray) -> np.ndarray:
    a, b = _ab(theta)
    return np.stack([np.stack([a, -b], -1), np.stack([b, a], -1)], -2)


class _SE2(LieGroup):
    name = "SE2"
    dim = 3
    point_shape = (3, 3)
    acts_on = R2
    compiled = True
    SMALL = _SMALL
    MID = _MID

    @staticmethod
    def from_xytheta(x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> np.ndarray:
        return _make(rotation(theta), np.stack([np.asarray(x, float), np.asarray(y, float)], -1))

    @staticmethod
    def to_xytheta(T: np.ndarray) -> np.ndarray:
        return np.stack([T[..., 0, 2], T[..., 1, 2], angle(T[..., :2, :2])], -1)

    def exp(self, xi: np.ndarray) -> np.ndarray:
        xi = np.asarray(xi, dtype=np.float64)
        th = xi[..., 2]
        t = np.einsum("...ij,...j->...i", _v(th), xi[..., :2])
        return _make(rotation(th), t)

    def log(self, T: np.ndarray) -> np.ndarray:
        T = np.asarray(T, dtype=np.float64)
        th = angle(T[..., :2, :2])
        a, b = _ab(th)
        det = a * a + b * b
        Vinv = np.stack([np.stack([a, b], -1), np.stack([-b, a], -1)], -2) / det[..., None, None]
        rho = np.einsum("...ij,...j->...i", Vinv, T[..., :2, 2])
        return np.concatenate([rho, th[..., None]], -1)

    def inverse(self, T: np.ndarray) -> np.ndarray:
        Rt = np.swapaxes(T[..., :2, :2], -1, -2)
        return _make(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :2, 2]))

    def adjoint(self, T: np.ndarray) -> np.ndarray:
        """``Ad(T) = [[R, [t_y, -t_x]^T], [0, 1]]``."""
        A = np.zeros(T.shape[:-2] + (3, 3))
        A[..., :2, :2] = T[..., :2, :2]
        A[..., 0, 2] = T[..., 1, 2]
        A[..., 1, 2] = -T[..., 0, 2]
        A[..., 2, 2] = 1.0
        return A

    def jr(self, xi: np.ndarray) -> np.ndarray:
        xi = np.asarray(xi, dtype=np.float64)
        r1, r2, th = xi[..., 0], xi[..., 1], xi[..., 2]
        small = np.abs(th) < _SMALL
        ts = np.where(small, 1.0, th)
        a, b = _ab(th)
        # j13 = r1 (t - sin t)/t^2 - r2 (1 - cos t)/t^2, j23 = r1 (1 - cos t)/t^2 + r2 (t -
        # sin t)/t^2, without catastrophic cancellation: 1 - cos t = 2 sin^2(t/2)
        t2 = th * th
        mid = np.abs(th) < _MID
        tm = np.where(mid, 1.0, th)
        tms = np.where(
            mid, th * (1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0), (tm - np.sin(tm)) / tm**2
        )
        omc = np.where(small, 0.5 - t2 / 24.0, 2.0 * np.sin(0.5 * ts) ** 2 / (ts * ts))
        J = np.zeros(xi.shape[:-1] + (3, 3))
        J[..., 0, 0] = a
        J[..., 0, 1] = b
        J[..., 1, 0] = -b
        J[..., 1, 1] = a
        J[..., 0, 2] = r1 * tms - r2 * omc
        J[..., 1, 2] = r1 * omc + r2 * tms
        J[..., 2, 2] = 1.0
        return J

    def jl_inv(self, xi: np.ndarray) -> np.ndarray:
        return np.linalg.inv(self.jl(xi))

    def act(self, X: np.ndarray, p: np.ndarray) -> Jacobians:
        """``y = R p + t``: ``J_X = [R, R [1]x p]`` (2x3), ``J_p = R``."""
        R = X[..., :2, :2]
        p = np.asarray(p, dtype=np.float64)
        y = np.einsum("...ij,...j->...i", R, p) + X[..., :2, 2]
        perp = np.stack([-p[..., 1], p[..., 0]], -1)
        JX = np.concatenate([R, np.einsum("...ij,...j->...i", R, perp)[..., None]], -1)
        return y, JX, R.copy()

    def act_inv(self, X: np.ndarray, p: np.ndarray) -> Jacobians:
        """``q = R^T (p - t)``: ``J_X = [-I, (q_y, -q_x)]``, ``J_p = R^T``."""
        Rt = np.swapaxes(X[..., :2, :2], -1, -2)
        q = np.einsum("...ij,...j->...i", Rt, p - X[..., :2, 2])
        n = q.shape[:-1]
        perp = np.stack([q[..., 1], -q[..., 0]], -1)[..., None]
        return q, np.concatenate([-np.broadcast_to(np.eye(2), n + (2, 2)), perp], -1), Rt


SE2 = _SE2()

"""SO(3): rotation matrices (..., 3, 3), rotation vectors (..., 3).

``exp``: Rodrigues, ``R = I + a [w]x + b [w]x^2``; ``log`` with its angle in [0, pi]. Small
angles use Taylor branches so that every function is smooth through zero; ``log`` has a
dedicated branch near pi, where ``sin(theta)`` vanishes.
"""

from __future__ import annotations

import numpy as np

from agent.lie.base import Jacobians, LieGroup

_SMALL = 1e-5  # below this angle, series expansions are exact to float64
_JRINV_SMALL = 1e-3  # below this angle, Jr^-1 uses its series
_LOG_NEAR_PI = -0.99  # below this cos(angle), Log uses the symmetric part


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``[w]x`` of (..., 3) vectors, shape (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    z = np.zeros(w.shape[:-1])
    return np.stack(
        [
            np.stack([z, -w[..., 2], w[..., 1]], -1),
            np.stack([w[..., 2], z, -w[..., 0]], -1),
            np.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`."""
    return np.stack([m[..., 2, 1], m[..., 0, 2], m[..., 1, 0]], -1)


def _coeffs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return a = sin(t)/t, b = (1-cos t)/t^2, c = (t - sin t)/t^3 with series near 0."""
    t2 = theta * theta
    small = theta < _SMALL
    ts = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(ts) / ts)
    # 1 - cos t is evaluated as 2 sin^2(t/2), which does not cancel for small t.
    b = np.where(small, 0.5 - t2 / 24.0, 2.0 * np.sin(0.5 * ts) ** 2 / (ts * ts))
    c = np.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - np.sin(ts)) / (ts * ts * ts))
    return a, b, c


class _SO3(LieGroup):
    name = "SO3"
    dim = 3
    point_shape = (3, 3)
    SMALL = _SMALL
    hat = staticmethod(hat)
    vee = staticmethod(vee)

    def exp(self, w: np.ndarray) -> np.ndarray:
        """``R = I + a [w]x + b [w]x^2``."""
        w = np.asarray(w, dtype=np.float64)
        theta = np.linalg.norm(w, axis=-1)
        a, b, _ = _coeffs(theta)
        W = hat(w)
        WW = W @ W
        return np.eye(3) + a[..., None, None] * W + b[..., None, None] * WW

    def log(self, R: np.ndarray) -> np.ndarray:
        """Three branches: series near 0, the antisymmetric part in the bulk, and the
        symmetric part near pi (where the antisymmetric part loses all precision)."""
        R = np.asarray(R, dtype=np.float64)
        tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
        cos_t = np.clip((tr - 1.0) * 0.5, -1.0, 1.0)
        v = vee(R - np.swapaxes(R, -1, -2)) * 0.5  # = sin(t) * axis
        sin_t = np.linalg.norm(v, axis=-1)
        theta = np.arctan2(sin_t, cos_t)
        small = theta < _SMALL
        near_pi = cos_t < _LOG_NEAR_PI
        safe_sin = np.where(small | near_pi, 1.0, sin_t)
        scale = np.where(small, 1.0 + theta * theta / 6.0, theta / safe_sin)
        w = v * scale[..., None]
        if np.any(near_pi):
            # R + R^T = 2 cos(t) I + 2 (1 - cos t) n n^T: take the largest column for n.
            S = (R + np.swapaxes(R, -1, -2)) * 0.5 - cos_t[..., None, None] * np.eye(3)
            diag = np.stack([S[..., 0, 0], S[..., 1, 1], S[..., 2, 2]], -1)
            k = np.argmax(diag, axis=-1)
            col = np.take_along_axis(S, k[..., None, None].repeat(3, -1), axis=-1)[..., 0]
            n = col / np.linalg.norm(col, axis=-1, keepdims=True)
            # Fix the sign of n with the (small but reliable) antisymmetric part.
            sgn = np.where(np.sum(n * v, axis=-1) < 0.0, -1.0, 1.0)
            w_pi = n * (sgn * theta)[..., None]
            w = np.where(near_pi[..., None], w_pi, w)
        return w

    def jr(self, w: np.ndarray) -> np.ndarray:
        """``Jr(w) = I - b [w]x + c [w]x^2``."""
        w = np.asarray(w, dtype=np.float64)
        theta = np.linalg.norm(w, axis=-1)
        _, b, c = _coeffs(theta)
        W = hat(w)
        return np.eye(3) - b[..., None, None] * W + c[..., None, None] * (W @ W)

    def jr_inv(self, w: np.ndarray) -> np.ndarray:
        """``Jr^-1(w) = I + 1/2 [w]x + d [w]x^2``,
        ``d = 1/t^2 - (1 + cos t) / (2 t sin t)`` (series ``1/12 + t^2/720`` near 0)."""
        w = np.asarray(w, dtype=np.float64)
        theta = np.linalg.norm(w, axis=-1)
        small = theta < _JRINV_SMALL
        ts = np.where(small, 1.0, theta)
        d = np.where(
            small,
            1.0 / 12.0 + theta * theta / 720.0,
            1.0 / (ts * ts) - 1.0 / (2.0 * ts * np.tan(0.5 * ts)),  # (1+cos)/sin = cot(t/2)
        )
        W = hat(w)
        return np.eye(3) + 0.5 * W + d[..., None, None] * (W @ W)

    def inverse(self, R: np.ndarray) -> np.ndarray:
        return np.swapaxes(R, -1, -2)

    def adjoint(self, R: np.ndarray) -> np.ndarray:
        """The adjoint of SO(3) is the rotation matrix itself."""
        return np.asarray(R, dtype=np.float64)

    def angle(self, R: np.ndarray) -> np.ndarray:
        """Rotation angle in [0, pi] (robust near 0 and pi)."""
        return np.linalg.norm(self.log(R), axis=-1)

    def act(self, R: np.ndarray, p: np.ndarray) -> Jacobians:
        """``y = R p``: ``J_R = -R [p]x``, ``J_p = R``."""
        y = np.einsum("...ij,...j->...i", R, p)
        return y, -R @ hat(p), np.asarray(R, dtype=np.float64)

    def act_inv(self, R: np.ndarray, p: np.ndarray) -> Jacobians:
        """``q = R^T p``: ``J_R = [q]x``, ``J_p = R^T``."""
        Rt = np.swapaxes(R, -1, -2)
        q = np.einsum("...ij,...j->...i", Rt, p)
        return q, hat(q), Rt


SO3 = _SO3()

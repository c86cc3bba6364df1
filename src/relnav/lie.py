"""SO(3) maths: pure functions on arrays with optional leading batch axes.

Conventions (see docs/conventions.md): ``hat(w) @ v == cross(w, v)``; ``exp_so3(w)`` is the rotation by
angle ``|w|`` about ``w/|w|`` (Rodrigues, paper eq. rodrigues_formula); ``log_so3`` is its inverse on
angles in ``[0, pi]``.  Every function accepts arrays of shape ``(..., 3)`` or ``(..., 3, 3)``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

E3: Array = np.array([0.0, 0.0, 1.0])

# Below this angle the Taylor series replace sin(t)/t and (1-cos t)/t^2: their truncation error
# (t^4/120 and t^4/720) is below 1e-17 there, while the closed forms lose digits to cancellation.
_SMALL = 1e-4


def mv(M: Array, v: Array) -> Array:
    """Batched matrix-vector product ``M @ v`` over leading axes."""
    return (M @ v[..., None])[..., 0]


def transpose(M: Array) -> Array:
    """Transpose of the last two axes."""
    return np.swapaxes(M, -1, -2)


def sym(P: Array) -> Array:
    """Symmetric part ``(P + P^T)/2`` (applied after every covariance operation)."""
    return 0.5 * (P + transpose(P))


def cross(a: Array, b: Array) -> Array:
    """``a x b`` over the last axis (same arithmetic as ``np.cross``, which is several times slower on small
    arrays because of its axis handling)."""
    if a.ndim == 1 and b.ndim == 1:  # one pair: plain floats are ~10x faster than array operations
        a0, a1, a2 = a.tolist()
        b0, b1, b2 = b.tolist()
        return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def hat(w: ArrayLike) -> Array:
    """Skew-symmetric matrix ``w^x`` with ``hat(w) @ v = w x v``; shape (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape + (3,))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def vee(W: ArrayLike) -> Array:
    """Inverse of :func:`hat` (takes the skew part of a general matrix); (..., 3, 3) -> (..., 3)."""
    W = np.asarray(W, dtype=float)
    return 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], axis=-1
    )


def _rodrigues_coeffs(theta: Array) -> tuple[Array, Array]:
    """``sin(t)/t`` and ``(1-cos t)/t^2``, accurate for all t >= 0."""
    small = theta < _SMALL
    t = np.where(small, 1.0, theta)
    t2 = theta * theta
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / (t * t))
    return a, b


def _exp_one(w0: float, w1: float, w2: float) -> Array:
    """:func:`exp_so3` of one vector with plain floats (the streaming observers' hot path), ``I + a W + b W W``
    written out term by term (the same arithmetic as the compiled kernel in relnav.observers.algebra_nb)."""
    theta = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    t2 = theta * theta
    if theta < _SMALL:
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / (theta * theta)
    return np.array(
        [
            [1.0 + b * (-w2 * w2 - w1 * w1), a * -w2 + b * (w1 * w0), a * w1 + b * (w2 * w0)],
            [a * w2 + b * (w0 * w1), 1.0 + b * (-w2 * w2 - w0 * w0), a * -w0 + b * (w2 * w1)],
            [a * -w1 + b * (w0 * w2), a * w0 + b * (w1 * w2), 1.0 + b * (-w1 * w1 - w0 * w0)],
        ]
    )


def exp_so3(w: ArrayLike) -> Array:
    """Rotation matrix ``exp(w^x)`` by Rodrigues' formula (paper eq. rodrigues_formula)."""
    w = np.asarray(w, dtype=float)
    if w.shape == (3,):
        return _exp_one(*w.tolist())
    theta = np.linalg.norm(w, axis=-1)
    a, b = _rodrigues_coeffs(theta)
    W = hat(w)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def log_so3(R: ArrayLike) -> Array:
    """Rotation vector ``w`` with ``exp_so3(w) == R`` and ``|w| <= pi``.

    The angle comes from ``atan2(|vee(R)|, (tr R - 1)/2)`` (well conditioned everywhere).  Near the
    identity the series of ``t/sin t`` is used; near pi, where the skew part ``sin(t) u`` vanishes, the
    axis is read from the symmetric part ``(R + R^T)/2 - cos(t) I = (1 - cos t) u u^T`` instead and only
    its sign from the skew part.
    """
    R = np.asarray(R, dtype=float)
    batch = R.shape[:-2]
    Rf = R.reshape(-1, 3, 3)
    s = vee(Rf)  # sin(t) u
    sin_t = np.linalg.norm(s, axis=-1)
    cos_t = np.clip(0.5 * (np.trace(Rf, axis1=-2, axis2=-1) - 1.0), -1.0, 1.0)
    theta = np.arctan2(sin_t, cos_t)
    small = theta < _SMALL
    scale = np.where(small, 1.0 + theta * theta / 6.0, theta / np.where(small | (sin_t == 0.0), 1.0, sin_t))
    w = scale[:, None] * s
    near_pi = cos_t < -0.99  # t > ~172 deg
    if np.any(near_pi):
        Rn = Rf[near_pi]
        c = cos_t[near_pi]
        uu = (0.5 * (Rn + np.swapaxes(Rn, -1, -2)) - c[:, None, None] * np.eye(3)) / (1.0 - c)[:, None, None]
        j = np.argmax(np.diagonal(uu, axis1=-2, axis2=-1), axis=-1)
        n = np.arange(len(j))
        u = uu[n, :, j] / np.sqrt(uu[n, j, j])[:, None]
        sign = np.where(np.sum(u * s[near_pi], axis=-1) < 0.0, -1.0, 1.0)
        w[near_pi] = (sign * theta[near_pi])[:, None] * u
    return w.reshape(batch + (3,))


def proj(u: ArrayLike) -> Array:
    """Projector ``pi_u = I - u u^T`` onto the plane orthogonal to the unit vector ``u``."""
    u = np.asarray(u, dtype=float)
    return np.eye(3) - u[..., :, None] * u[..., None, :]


def orthonormalize(R: ArrayLike) -> Array:
    """Closest rotation matrix (Frobenius norm) to ``R``, by the polar decomposition via SVD."""
    R = np.asarray(R, dtype=float)
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    Vt = np.array(Vt, copy=True)
    Vt[..., 2, :] *= d[..., None]
    return U @ Vt


def rotation_between(a: ArrayLike, b: ArrayLike) -> Array:
    """The smallest rotation ``Q`` with ``Q a = b`` for unit vectors ``a, b`` (any axis when antipodal)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c = np.cross(a, b)
    s = np.linalg.norm(c, axis=-1)
    cos = np.sum(a * b, axis=-1)
    ang = np.arctan2(s, cos)
    safe = np.where(s < 1e-12, 1.0, s)
    axis = c / safe[..., None]
    # antipodal: any axis orthogonal to a
    anti = (s < 1e-12) & (cos < 0)
    if np.any(anti):
        alt = np.cross(a, np.where(np.abs(a[..., :1]) < 0.9, [1.0, 0, 0], [0, 1.0, 0]))
        alt = alt / np.linalg.norm(alt, axis=-1, keepdims=True)
        axis = np.where(anti[..., None], alt, axis)
    return exp_so3(axis * ang[..., None])


def angle(R: ArrayLike) -> Array:
    """Rotation angle in [0, pi] of ``R`` (robust near 0 and pi)."""
    return np.linalg.norm(log_so3(R), axis=-1)


def rot_x(a: ArrayLike) -> Array:
    """Elementary rotation about x by the angles ``a`` (any shape) -> (..., 3, 3)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(a: ArrayLike) -> Array:
    """Elementary rotation about y by the angles ``a`` (any shape) -> (..., 3, 3)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(a: ArrayLike) -> Array:
    """Elementary rotation about z by the angles ``a`` (any shape) -> (..., 3, 3)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)

"""Compiled Levenberg-Marquardt refinement of a planar pad's pose (numba; private to :mod:`.measure`).

It minimises what :func:`cv2.solvePnPRefineLM` minimises with ``K = I`` and no distortion: the squared
distances of the normalised image points from the projections of the pad points,
``sum_i |pi(R X_i + t) - xy_i|^2``, ``pi(x, y, z) = (x / z, y / z)``. It perturbs the pose as ``measure``'s
covariance does, ``R <- exp(delta^) R``, ``t <- t + delta_t`` (rotation in C), and scales the damping by the
diagonal of ``J^T J`` (Marquardt). OpenCV's version spends ~60 us per call in fixed costs; this one takes 18 us
on the same frames (48 points). Where the minimum near the start is unique it ends at least as low as OpenCV's,
which stops early on some far frames (up to 9 % higher cost); tests/test_vision_pose_refine.py.
"""

from __future__ import annotations

import math

import numpy as np
from .._jit import njit

Array = np.ndarray

#: a step that lowers the cost by less than this fraction ends the refinement: near the planar ambiguity the cost is
#: so flat that Gauss-Newton creeps (98 iterations to 1e-14 on a far 24-corner frame, the pose moving 2e-5 m after
#: the 20th, far inside its covariance)
COST_TOLERANCE = 1e-10


@njit(cache=True, error_model="numpy")
def _exp_so3(w: Array) -> Array:
    """Rodrigues' formula, with its series below 1e-8 rad."""
    th = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if th < 1e-8:
        a, b = 1.0 - th * th / 6.0, 0.5 - th * th / 24.0
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    return np.eye(3) + a * W + b * (W @ W)


@njit(cache=True, error_model="numpy")
def _cost(X: Array, xy: Array, R: Array, t: Array) -> float:
    """Sum of squared residuals in normalised coordinates; inf when a point is not in front of the camera."""
    s = 0.0
    for i in range(X.shape[0]):
        x = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2] + t[0]
        y = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2] + t[1]
        z = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2] + t[2]
        if not z > 1e-12:
            return np.inf
        du, dv = x / z - xy[i, 0], y / z - xy[i, 1]
        s += du * du + dv * dv
    return s


@njit(cache=True, error_model="numpy", inline="always")
def _point_jacobian(X: Array, i: int, R: Array, t: Array, J: Array) -> tuple[float, float, float]:
    """Writes the (2, 6) Jacobian of ``pi(R X_i + t)`` for ``(delta, delta_t)`` into ``J``; returns the projection
    ``(u, v)`` and ``z`` (``z <= 0``: not in front, ``J`` then undefined)."""
    # RX = R X_i, X_C = RX + t
    r0 = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2]
    r1 = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2]
    r2 = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2]
    z = r2 + t[2]
    if not z > 1e-12:
        return 0.0, 0.0, z
    iz = 1.0 / z
    u, v = (r0 + t[0]) * iz, (r1 + t[1]) * iz
    # d pi / d X_C = [[1, 0, -u], [0, 1, -v]] / z; d X_C / d delta = -hat(RX), whose rows are
    # (0, r2, -r1), (-r2, 0, r0), (r1, -r0, 0); d X_C / d delta_t = I
    J[0, 0] = iz * (-u * r1)
    J[0, 1] = iz * (r2 + u * r0)
    J[0, 2] = iz * (-r1)
    J[1, 0] = iz * (-r2 - v * r1)
    J[1, 1] = iz * (v * r0)
    J[1, 2] = iz * r0
    J[0, 3], J[0, 4], J[0, 5] = iz, 0.0, -u * iz
    J[1, 3], J[1, 4], J[1, 5] = 0.0, iz, -v * iz
    return u, v, z


@njit(cache=True, error_model="numpy", inline="always")
def _accumulate(J: Array, A: Array) -> None:
    """``A += J^T J`` (upper triangle)."""
    for a in range(6):
        for b in range(a, 6):
            A[a, b] += J[0, a] * J[0, b] + J[1, a] * J[1, b]


@njit(cache=True, error_model="numpy", inline="always")
def _symmetrise(A: Array) -> None:
    for a in range(6):
        for b in range(a):
            A[a, b] = A[b, a]


@njit(cache=True, error_model="numpy")
def _normal_equations(X: Array, xy: Array, R: Array, t: Array, A: Array, g: Array) -> None:
    """``A = J^T J`` and ``g = J^T r`` of the residuals at ``(R, t)``, for ``(delta, delta_t)`` (every point in
    front: the callers keep to poses of finite cost)."""
    A[:, :] = 0.0
    g[:] = 0.0
    J = np.empty((2, 6))
    for i in range(X.shape[0]):
        u, v, _ = _point_jacobian(X, i, R, t, J)
        e0, e1 = u - xy[i, 0], v - xy[i, 1]
        for a in range(6):
            g[a] += J[0, a] * e0 + J[1, a] * e1
        _accumulate(J, A)
    _symmetrise(A)


@njit(cache=True, error_model="numpy")
def refine_pose(X: Array, xy: Array, R0: Array, t0: Array, max_iter: int, tol: float) -> tuple[Array, Array, int]:
    """``(R, t, iterations)``: the pose minimising the normalised reprojection error, from ``(R0, t0)``.

    Stops when a step changes the pose by less than ``tol`` (relative, rad and m) or the cost by less than
    ``COST_TOLERANCE`` relative, after ``max_iter`` iterations, or when no damping up to 1e10 lowers the cost
    (the start is then returned if nothing better was found). A start with a point behind the camera is returned
    unchanged. A singular system raises ``np.linalg.LinAlgError`` (the caller keeps its start)."""
    R, t = R0.copy(), t0.copy()
    cost = _cost(X, xy, R, t)
    if not np.isfinite(cost):
        return R, t, 0
    A = np.empty((6, 6))
    g = np.empty(6)
    M = np.empty((6, 6))
    lam = 1e-3
    it = 0
    while it < max_iter:
        it += 1
        _normal_equations(X, xy, R, t, A, g)
        improved = False
        while lam <= 1e10:
            M[:, :] = A
            for a in range(6):
                M[a, a] += lam * max(A[a, a], 1e-300)
            d = np.linalg.solve(M, -g)
            R1 = _exp_so3(d[:3]) @ R
            t1 = t + d[3:]
            c1 = _cost(X, xy, R1, t1)
            if c1 < cost:
                step = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
                tstep = math.sqrt(d[3] * d[3] + d[4] * d[4] + d[5] * d[5])
                tn = math.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
                small = step < tol and tstep < tol * (tn + tol)
                dc = cost - c1
                R, t, cost = R1, t1, c1
                lam = max(lam * 0.1, 1e-12)
                improved = True
                if small or dc <= COST_TOLERANCE * cost:
                    return R, t, it
                break
            lam *= 10.0
        if not improved:
            return R, t, it
    return R, t, it


@njit(cache=True, error_model="numpy")
def pixel_information(X: Array, R: Array, t: Array, fx: float, skew: float, fy: float) -> Array:
    """``J^T J`` (6x6) of the *pixel* residuals of an undistorted pinhole ``[[fx, skew, .], [0, fy, .]]`` at
    ``(R, t)``, for the perturbation ``(delta, delta_t)`` above (NaN when a point is not in front)."""
    A = np.zeros((6, 6))
    Jn = np.empty((2, 6))
    J = np.empty((2, 6))
    for i in range(X.shape[0]):
        _, _, z = _point_jacobian(X, i, R, t, Jn)
        if not z > 1e-12:
            A[:, :] = np.nan
            return A
        for a in range(6):
            J[0, a] = fx * Jn[0, a] + skew * Jn[1, a]
            J[1, a] = fy * Jn[1, a]
        _accumulate(J, A)
    _symmetrise(A)
    return A

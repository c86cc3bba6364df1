"""Small fixed-size algebra for the compiled observer kernel (numba), allocation free.

Every helper writes into a preallocated output that never aliases an input.  The helpers of the propagation are
inlined at numba level (``inline="always"``): calls that pass arrays cost reference counting, and inlining halves
the run time of the kernel (at twice the compile time, cached on disk).  The arithmetic follows the numpy
reference (:mod:`relnav.lie`, :mod:`.core`) term by term, so both agree to rounding (tests/test_kernel.py).
"""

from __future__ import annotations

import math

import numpy as np
from .._jit import njit

Array = np.ndarray


@njit(cache=True, error_model="numpy", inline="always")
def exp_so3(w0: float, w1: float, w2: float, small: float, out: Array) -> None:
    """``exp(w^x)`` as relnav.lie.exp_so3: ``I + a W + b W W`` with the same series below ``small``."""
    theta = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    t2 = theta * theta
    if theta < small:
        a = 1.0 - t2 / 6.0
        b = 0.5 - t2 / 24.0
    else:
        a = math.sin(theta) / theta
        b = (1.0 - math.cos(theta)) / (theta * theta)
    # W = hat(w), rows (0, -w2, w1), (w2, 0, -w0), (-w1, w0, 0); WW = W @ W
    ww00 = -w2 * w2 - w1 * w1
    ww01 = w1 * w0
    ww02 = w2 * w0
    ww10 = w0 * w1
    ww11 = -w2 * w2 - w0 * w0
    ww12 = w2 * w1
    ww20 = w0 * w2
    ww21 = w1 * w2
    ww22 = -w1 * w1 - w0 * w0
    out[0, 0] = 1.0 + b * ww00
    out[0, 1] = a * -w2 + b * ww01
    out[0, 2] = a * w1 + b * ww02
    out[1, 0] = a * w2 + b * ww10
    out[1, 1] = 1.0 + b * ww11
    out[1, 2] = a * -w0 + b * ww12
    out[2, 0] = a * -w1 + b * ww20
    out[2, 1] = a * w0 + b * ww21
    out[2, 2] = 1.0 + b * ww22


@njit(cache=True, error_model="numpy", inline="always")
def mm3(A: Array, B: Array, out: Array) -> None:
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(cache=True, error_model="numpy", inline="always")
def mtm3(A: Array, B: Array, out: Array) -> None:
    """``A^T B``."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[0, i] * B[0, j] + A[1, i] * B[1, j] + A[2, i] * B[2, j]


@njit(cache=True, error_model="numpy", inline="always")
def mv3(A: Array, x: Array, out: Array) -> None:
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2]


@njit(cache=True, error_model="numpy", inline="always")
def mtv3(A: Array, x: Array, out: Array) -> None:
    """``A^T x``."""
    for i in range(3):
        out[i] = A[0, i] * x[0] + A[1, i] * x[1] + A[2, i] * x[2]


@njit(cache=True, error_model="numpy", inline="always")
def copy3x3(src: Array, dst: Array) -> None:
    for i in range(3):
        for j in range(3):
            dst[i, j] = src[i, j]


@njit(cache=True, error_model="numpy")
def solve(A: Array, m: int, X: Array, p: int) -> None:
    """Solve ``A Z = X`` in place (``X`` (m, p) becomes ``Z``; ``A`` (m, m) is overwritten by its LU factors),
    Gaussian elimination with partial pivoting (the algorithm of LAPACK's gesv)."""
    for j in range(m):
        piv = j
        amax = abs(A[j, j])
        for i in range(j + 1, m):
            if abs(A[i, j]) > amax:
                amax = abs(A[i, j])
                piv = i
        if piv != j:
            for c in range(m):
                tmp = A[j, c]
                A[j, c] = A[piv, c]
                A[piv, c] = tmp
            for c in range(p):
                tmp = X[j, c]
                X[j, c] = X[piv, c]
                X[piv, c] = tmp
        inv = 1.0 / A[j, j]
        for i in range(j + 1, m):
            A[i, j] *= inv
            f = A[i, j]
            for c in range(j + 1, m):
                A[i, c] -= f * A[j, c]
            for c in range(p):
                X[i, c] -= f * X[j, c]
    for c in range(p):
        for j in range(m - 1, -1, -1):
            s = X[j, c]
            for k in range(j + 1, m):
                s -= A[j, k] * X[k, c]
            X[j, c] = s / A[j, j]


@njit(cache=True, error_model="numpy", inline="always")
def magnus_exp(h: float, p: Array, q: Array, small: float, out: Array) -> None:
    """``exp_so3(magnus_rotvec(h, p, q))``: ``h (p + q)/2 + h^2/12 (p x q)``."""
    hh = 0.5 * h
    c = h * h / 12.0
    x0 = p[1] * q[2] - p[2] * q[1]
    x1 = p[2] * q[0] - p[0] * q[2]
    x2 = p[0] * q[1] - p[1] * q[0]
    exp_so3(hh * (p[0] + q[0]) + c * x0, hh * (p[1] + q[1]) + c * x1, hh * (p[2] + q[2]) + c * x2, small, out)


@njit(cache=True, error_model="numpy", inline="always")
def preintegrate(
    h: float,
    w0: Array,
    w1: Array,
    a0: Array,
    a1: Array,
    small: float,
    wm: Array,
    am: Array,
    tmp: Array,
    tmp2: Array,
    Gm: Array,
    G: Array,
    dV: Array,
    dX: Array,
) -> None:
    """core.preintegrate: ``G_mid, G, dV, dX`` (Simpson's rule)."""
    for i in range(3):
        wm[i] = 0.5 * (w0[i] + w1[i])
        am[i] = 0.5 * (a0[i] + a1[i])
    magnus_exp(0.5 * h, w0, wm, small, Gm)
    magnus_exp(h, w0, w1, small, G)
    mv3(Gm, am, tmp)  # Ga_mid
    mv3(G, a1, tmp2)
    c1 = h / 6.0
    c2 = h * h / 6.0
    for i in range(3):
        dV[i] = c1 * (a0[i] + 4.0 * tmp[i] + tmp2[i])
        dX[i] = c2 * (a0[i] + 2.0 * tmp[i])


@njit(cache=True, error_model="numpy")
def abat(A: Array, P: Array, n: int, T: Array, out: Array) -> None:
    """``out = A P A^T`` for dense n x n ``A`` (``T`` is n x n scratch)."""
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += A[i, k] * P[k, j]
            T[i, j] = s
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += T[i, k] * A[j, k]
            out[i, j] = s


@njit(cache=True, error_model="numpy", inline="always")
def phi_p_phit(Phi: Array, P: Array, n: int, T: Array, out: Array) -> None:
    """``out = Phi P Phi^T`` for the transition matrix of :func:`core.propagate`: rows 0-2 of ``Phi`` are full,
    rows 3-5 zero in columns 0-2, rows 7.. identity rows, row 6 an identity row plus entries to its right (the
    coupled observer's theta row, with the relative yaw-rate bias' column; zeros otherwise).  The skipped terms are exact zeros and the others are
    summed in the order of the dense product, so the result is that of :func:`_abat`, bit for bit (unrolled
    fixed-length sums: twice as fast)."""
    for i in range(3):
        for j in range(n):
            s = (
                Phi[i, 0] * P[0, j]
                + Phi[i, 1] * P[1, j]
                + Phi[i, 2] * P[2, j]
                + Phi[i, 3] * P[3, j]
                + Phi[i, 4] * P[4, j]
                + Phi[i, 5] * P[5, j]
            )
            for k in range(6, n):
                s += Phi[i, k] * P[k, j]
            T[i, j] = s
    for i in range(3, 6):
        for j in range(n):
            s = Phi[i, 3] * P[3, j] + Phi[i, 4] * P[4, j] + Phi[i, 5] * P[5, j]
            for k in range(6, n):
                s += Phi[i, k] * P[k, j]
            T[i, j] = s
    for i in range(6, n):
        for j in range(n):
            T[i, j] = P[i, j]
    if n > 7:  # row 6 (the coupled observer's theta) may have entries to its right: the b_psi column
        for j in range(n):
            s = T[6, j]
            for k in range(7, n):
                s += Phi[6, k] * P[k, j]
            T[6, j] = s
    for i in range(n):
        for j in range(3):
            s = (
                T[i, 0] * Phi[j, 0]
                + T[i, 1] * Phi[j, 1]
                + T[i, 2] * Phi[j, 2]
                + T[i, 3] * Phi[j, 3]
                + T[i, 4] * Phi[j, 4]
                + T[i, 5] * Phi[j, 5]
            )
            for k in range(6, n):
                s += T[i, k] * Phi[j, k]
            out[i, j] = s
        for j in range(3, 6):
            s = T[i, 3] * Phi[j, 3] + T[i, 4] * Phi[j, 4] + T[i, 5] * Phi[j, 5]
            for k in range(6, n):
                s += T[i, k] * Phi[j, k]
            out[i, j] = s
        for j in range(6, n):
            out[i, j] = T[i, j]
        if n > 7:
            s = out[i, 6]
            for k in range(7, n):
                s += T[i, k] * Phi[6, k]
            out[i, 6] = s


@njit(cache=True, error_model="numpy")
def dt_since(t: float, t_last: float, t0: float, max_dt: float) -> float:
    ref = t0 if math.isnan(t_last) else t_last
    d = t - ref
    if d < 0.0:
        d = 0.0
    if d > max_dt:
        d = max_dt
    return d


@njit(cache=True, error_model="numpy")
def tilt_nis(R: Array, e0: float, e1: float, e2: float, var: float) -> float:
    """``atan2(|(R e) x e3|, (R e)_3)^2 / var`` (the normal's gate statistic)."""
    r0 = R[0, 0] * e0 + R[0, 1] * e1 + R[0, 2] * e2
    r1 = R[1, 0] * e0 + R[1, 1] * e1 + R[1, 2] * e2
    r2 = R[2, 0] * e0 + R[2, 1] * e1 + R[2, 2] * e2
    a = math.atan2(math.sqrt(r1 * r1 + r0 * r0), r2)
    return a * a / var

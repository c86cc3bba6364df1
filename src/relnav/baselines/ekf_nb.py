"""The compiled EKF baseline: a whole offline run in one numba loop, the twin of :mod:`relnav.baselines.ekf`.

:func:`run_timeline` is the loop of :func:`relnav.baselines.ekf.drive` with the step functions of
:mod:`.ekf` (``propagate`` with ``discrete_noise``, ``fuse_vision`` with the bearing/normal models, the Joseph
update, the iterated variant and the reset by the left Jacobian) written out on fixed-size arrays, so nothing is
allocated per step.  Same discretisation, same branches (the small-angle series of ``exp_so3`` and of the left
Jacobian, the trust region of the bearing, the reset threshold, the initialisation from the first normal/bearing),
same order of the terms where it matters; ``tests/test_ekf_nb.py`` checks it against the numpy reference to 1e-12
(relative) on seeded scenarios with dropouts, outliers and biases.

=====================================  ==========================================
compiled (this module)                 numpy reference (:mod:`.ekf`)
=====================================  ==========================================
:func:`_propagate`                     :func:`.ekf.propagate` (+ ``discrete_noise``)
:func:`_fuse`                          :func:`.ekf.fuse_vision` (initialisation, iterations, ``_apply``)
:func:`run_timeline`                   the loop of :func:`.ekf.drive`
=====================================  ==========================================

It uses the observers' compile machinery (:mod:`relnav._jit`: the checked disk cache); :func:`ensure_compiled`
compiles (or loads) it once in the calling process, before worker processes start.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from .._jit import COMPILE_NOTE, is_cached, njit, stderr_note
from ..errors import InputError
from ..observers.algebra_nb import exp_so3, mm3, mtm3, mtv3, preintegrate, solve

Array = np.ndarray

#: ``lie._SMALL``: the small-angle switch of ``exp_so3`` (kept equal, checked in tests/test_ekf_nb.py)
SMALL = 1e-4
#: the left Jacobian's series switch (``ekf.left_jacobian``)
JL_SMALL = 1e-4

# slots of the parameter vector (:func:`pack_params`)
P_QB, P_QT, P_QA, P_RB, P_RN, P_INIT_RANGE, P_PBC, P_MAXRES, P_RESET, P_ITER, P_LEVER = (
    0,
    1,
    2,
    3,
    4,
    5,
    6,
    9,
    10,
    11,
    12,
)
N_PARAMS = 13


def pack_params(params: Any) -> Array:
    """The :class:`relnav.baselines.ekf.EKFParams` figures the loop reads, as one float vector."""
    qB, qT = params.q_gyro
    out = np.zeros(N_PARAMS)
    out[P_QB], out[P_QT], out[P_QA] = qB, qT, params.q_accel
    out[P_RB], out[P_RN] = params.r_bearing, params.r_normal
    out[P_INIT_RANGE] = params.init_range
    out[P_PBC : P_PBC + 3] = params.p_BC
    out[P_MAXRES], out[P_RESET] = params.max_bearing_residual, params.reset_max_std
    out[P_ITER] = params.iterations
    out[P_LEVER] = 1.0 if params.gyro_lever else 0.0
    return out


# ------------------------------------------------------------------------------------------ propagation


@njit(cache=True, error_model="numpy")
def _discrete_noise(prm, h, R, xi, v, B, Qc, AQ, A2Q, T1, T2, T3, Q):
    """``ekf.discrete_noise``: ``Q_d`` of the frozen (nilpotent) error dynamics, into ``Q`` (scratch 9x9s)."""
    qB, qT, qa = prm[P_QB], prm[P_QT], prm[P_QA]
    for i in range(9):
        for j in range(9):
            Qc[i, j] = 0.0
    for i in range(3):
        Qc[6 + i, 6 + i] = qa
    if prm[P_LEVER] != 0.0:
        for i in range(3):
            Qc[i, i] = qT
        # L = [-R; -hat(xi); -hat(v)] (9x3), Qc += qB L L^T
        L = np.empty((9, 3))
        for i in range(3):
            for j in range(3):
                L[i, j] = -R[i, j]
        L[3, 0], L[3, 1], L[3, 2] = 0.0, xi[2], -xi[1]
        L[4, 0], L[4, 1], L[4, 2] = -xi[2], 0.0, xi[0]
        L[5, 0], L[5, 1], L[5, 2] = xi[1], -xi[0], 0.0
        L[6, 0], L[6, 1], L[6, 2] = 0.0, v[2], -v[1]
        L[7, 0], L[7, 1], L[7, 2] = -v[2], 0.0, v[0]
        L[8, 0], L[8, 1], L[8, 2] = v[1], -v[0], 0.0
        for i in range(9):
            for j in range(9):
                Qc[i, j] = Qc[i, j] + qB * (L[i, 0] * L[j, 0] + L[i, 1] * L[j, 1] + L[i, 2] * L[j, 2])
    else:
        for i in range(3):
            Qc[i, i] = qB + qT
    # AQ: rows 3:6 = Qc[6:9], rows 6:9 = B Qc[0:3]; A2Q: rows 3:6 = B Qc[0:3]
    for i in range(9):
        for j in range(9):
            AQ[i, j] = 0.0
            A2Q[i, j] = 0.0
    for i in range(3):
        for j in range(9):
            AQ[3 + i, j] = Qc[6 + i, j]
            s = B[i, 0] * Qc[0, j] + B[i, 1] * Qc[1, j] + B[i, 2] * Qc[2, j]
            AQ[6 + i, j] = s
            A2Q[3 + i, j] = s
    _right(AQ, B, T1)  # AQA
    _right(A2Q, B, T2)  # A2QA
    _right2(A2Q, B, T3)  # A2QA2
    c1, c2, c3, c4, c5, c6 = h, h**2 / 2, h**3 / 3, h**3 / 6, h**4 / 8, h**5 / 20
    for i in range(9):
        for j in range(9):
            Q[i, j] = (
                c1 * Qc[i, j]
                + c2 * (AQ[i, j] + AQ[j, i])
                + c3 * T1[i, j]
                + c4 * (A2Q[i, j] + A2Q[j, i])
                + c5 * (T2[i, j] + T2[j, i])
                + c6 * T3[i, j]
            )
    _sym(Q)


@njit(cache=True, error_model="numpy", inline="always")
def _right(M, B, out):
    """``M A^T``: columns 3:6 = M[:, 6:9], columns 6:9 = M[:, 0:3] B^T."""
    for i in range(9):
        for j in range(3):
            out[i, j] = 0.0
            out[i, 3 + j] = M[i, 6 + j]
            out[i, 6 + j] = M[i, 0] * B[j, 0] + M[i, 1] * B[j, 1] + M[i, 2] * B[j, 2]


@njit(cache=True, error_model="numpy", inline="always")
def _right2(M, B, out):
    """``M A2^T``: columns 3:6 = M[:, 0:3] B^T."""
    for i in range(9):
        for j in range(3):
            out[i, j] = 0.0
            out[i, 3 + j] = M[i, 0] * B[j, 0] + M[i, 1] * B[j, 1] + M[i, 2] * B[j, 2]
            out[i, 6 + j] = 0.0


@njit(cache=True, error_model="numpy", inline="always")
def _sym(P):
    n = P.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = s
            P[j, i] = s


@njit(cache=True, error_model="numpy", inline="always")
def _neg_rt_hat(R, a, out):
    """``-R^T a^x``."""
    # (R^T hat(a))[i, j] = sum_k R[k, i] hat(a)[k, j]
    for i in range(3):
        r0, r1, r2 = R[0, i], R[1, i], R[2, i]
        out[i, 0] = -(r1 * a[2] - r2 * a[1])
        out[i, 1] = -(-r0 * a[2] + r2 * a[0])
        out[i, 2] = -(r0 * a[1] - r1 * a[0])


@njit(cache=True, error_model="numpy")
def _propagate(prm, h, u0, u1, R, xi, v, P, wk):
    """``ekf.propagate`` over a step of length ``h`` from the IMU samples ``u0``/``u1`` (4x3 each), in place."""
    (wm, am, tv1, tv2, GBm, GB, dVB, dXB, GTm, GT, dVT, dXT, Cx, Cv, Bm, M1, N9a, N9b, N9c, N9d, N9e, N9f, N9g, Qd) = wk
    preintegrate(h, u0[0], u1[0], u0[1], u1[1], SMALL, wm, am, tv1, tv2, GBm, GB, dVB, dXB)
    preintegrate(h, u0[2], u1[2], u0[3], u1[3], SMALL, wm, am, tv1, tv2, GTm, GT, dVT, dXT)
    # covariance first (it uses the state at the step start)
    _neg_rt_hat(R, dXT, Cx)
    _neg_rt_hat(R, dVT, Cv)
    for i in range(3):
        tv1[i] = dVT[i] / h
    _neg_rt_hat(R, tv1, Bm)
    _discrete_noise(prm, h, R, xi, v, Bm, N9a, N9b, N9c, N9d, N9e, N9f, Qd)
    M = N9a  # Phi_s P = P + NP  (Qc scratch no longer needed)
    for j in range(9):
        for i in range(3):
            M[i, j] = P[i, j]
            M[3 + i, j] = P[3 + i, j] + (Cx[i, 0] * P[0, j] + Cx[i, 1] * P[1, j] + Cx[i, 2] * P[2, j] + h * P[6 + i, j])
            M[6 + i, j] = P[6 + i, j] + (Cv[i, 0] * P[0, j] + Cv[i, 1] * P[1, j] + Cv[i, 2] * P[2, j])
    Ps = N9b  # M + M N^T + Qd
    for i in range(9):
        for j in range(3):
            Ps[i, j] = M[i, j] + Qd[i, j]
            Ps[i, 3 + j] = (
                M[i, 3 + j]
                + (M[i, 0] * Cx[j, 0] + M[i, 1] * Cx[j, 1] + M[i, 2] * Cx[j, 2] + h * M[i, 6 + j])
                + Qd[i, 3 + j]
            )
            Ps[i, 6 + j] = M[i, 6 + j] + (M[i, 0] * Cv[j, 0] + M[i, 1] * Cv[j, 1] + M[i, 2] * Cv[j, 2]) + Qd[i, 6 + j]
    # P <- sym(Tm Ps Tm^T), Tm = diag(GT^T, GB^T, GB^T): block (a, b) is T_a Ps_ab T_b^T
    T1 = N9c
    for i in range(9):
        a = GT if i < 3 else GB
        ii = i % 3
        o = i - ii
        for j in range(9):
            T1[i, j] = a[0, ii] * Ps[o, j] + a[1, ii] * Ps[o + 1, j] + a[2, ii] * Ps[o + 2, j]
    for i in range(9):
        for j in range(9):
            b = GT if j < 3 else GB
            jj = j % 3
            o = j - jj
            P[i, j] = T1[i, o] * b[0, jj] + T1[i, o + 1] * b[1, jj] + T1[i, o + 2] * b[2, jj]
    _sym(P)
    # mean: core.propagate's formulas
    mtv3(R, dVT, tv1)
    mtv3(R, dXT, tv2)
    for i in range(3):
        wm[i] = v[i] + dVB[i] - tv1[i]  # V
        am[i] = xi[i] + h * v[i] + dXB[i] - tv2[i]  # X
    mtm3(GT, R, M1)
    mm3(M1, GB, R)
    mtv3(GB, am, xi)
    mtv3(GB, wm, v)


# ---------------------------------------------------------------------------------------------- updates


@njit(cache=True, error_model="numpy", inline="always")
def _tangent(u, E):
    """``ekf.tangent_basis``: columns ``e1 = u x a / |u x a|``, ``e2 = u x e1`` (E is 3x2)."""
    if abs(u[0]) < 0.9:
        a0, a1, a2 = 1.0, 0.0, 0.0
    else:
        a0, a1, a2 = 0.0, 1.0, 0.0
    e0 = u[1] * a2 - u[2] * a1
    e1 = u[2] * a0 - u[0] * a2
    e2 = u[0] * a1 - u[1] * a0
    n = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    e0, e1, e2 = e0 / n, e1 / n, e2 / n
    E[0, 0], E[1, 0], E[2, 0] = e0, e1, e2
    E[0, 1] = u[1] * e2 - u[2] * e1
    E[1, 1] = u[2] * e0 - u[0] * e2
    E[2, 1] = u[0] * e1 - u[1] * e0


@njit(cache=True, error_model="numpy", inline="always")
def _geodesic(u, y, E, z, off):
    """``ekf.geodesic_residual`` into ``z[off:off+2]``."""
    c = u[0] * y[0] + u[1] * y[1] + u[2] * y[2]
    d0, d1, d2 = y[0] - c * u[0], y[1] - c * u[1], y[2] - c * u[2]
    s = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    th = math.atan2(s, c)
    if s > 1e-15:
        f = th / s
        g0, g1, g2 = d0 * f, d1 * f, d2 * f
    else:
        g0, g1, g2 = 0.0, 0.0, 0.0
    for k in range(2):
        z[off + k] = E[0, k] * g0 + E[1, k] * g1 + E[2, k] * g2


@njit(cache=True, error_model="numpy")
def _model(prm, R, xi, has_n, eta, has_b, y, z, H, rn, u, E):
    """Stacked residual ``z``, Jacobian ``H`` (m x 9) and noise variances ``rn`` of ``ekf.fuse_vision``'s
    ``model``: the normal's rows first, then the bearing's.  Returns ``m``."""
    m = 0
    for i in range(4):
        for j in range(9):
            H[i, j] = 0.0
    if has_n:
        for i in range(3):
            u[i] = R[2, i]  # R^T e3
        _tangent(u, E)
        _geodesic(u, eta, E, z, 0)
        # H[:, 0:3] = E^T R^T hat(e3); (R^T hat(e3))[:, 0] = R^T[:, 1], [:, 1] = -R^T[:, 0], [:, 2] = 0
        for k in range(2):
            H[k, 0] = E[0, k] * R[1, 0] + E[1, k] * R[1, 1] + E[2, k] * R[1, 2]
            H[k, 1] = E[0, k] * -R[0, 0] + E[1, k] * -R[0, 1] + E[2, k] * -R[0, 2]
            H[k, 2] = 0.0
        rn[0] = prm[P_RN]
        rn[1] = prm[P_RN]
        m = 2
    if has_b:
        c0 = xi[0] + prm[P_PBC]
        c1 = xi[1] + prm[P_PBC + 1]
        c2 = xi[2] + prm[P_PBC + 2]
        r = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        u[0], u[1], u[2] = c0 / r, c1 / r, c2 / r
        _tangent(u, E)
        _geodesic(u, y, E, z, m)
        mr = prm[P_MAXRES]
        if mr > 0:
            nz = math.sqrt(z[m] * z[m] + z[m + 1] * z[m + 1])
            f = min(1.0, mr / max(nz, 1e-300))
            z[m] *= f
            z[m + 1] *= f
        for k in range(2):
            for j in range(3):
                H[m + k, 3 + j] = E[j, k] / r
        rn[m] = prm[P_RB]
        rn[m + 1] = prm[P_RB]
        m += 2
    return m


@njit(cache=True, error_model="numpy")
def _gain(P, H, rn, m, K, PHt, S, X):
    """``K = (solve(H P H^T + Rn, (P H^T)^T))^T`` (m <= 4), LU with partial pivoting as numpy's solve."""
    for i in range(9):
        for k in range(m):
            s = 0.0
            for j in range(9):
                s += P[i, j] * H[k, j]
            PHt[i, k] = s
    for a in range(m):
        for b in range(m):
            s = 0.0
            for j in range(9):
                s += H[a, j] * PHt[j, b]
            S[a, b] = s + (rn[a] if a == b else 0.0)
    for a in range(m):
        for i in range(9):
            X[a, i] = PHt[i, a]
    solve(S, m, X, 9)
    for i in range(9):
        for a in range(m):
            K[i, a] = X[a, i]


@njit(cache=True, error_model="numpy")
def _left_jacobian(phi, out):
    """``ekf.left_jacobian``."""
    t = math.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    if t < JL_SMALL:
        a = 0.5 - t**2 / 24.0
        b = 1.0 / 6.0 - t**2 / 120.0
    else:
        a = (1.0 - math.cos(t)) / t**2
        b = (t - math.sin(t)) / t**3
    W = np.zeros((3, 3))
    W[0, 1], W[0, 2], W[1, 0], W[1, 2], W[2, 0], W[2, 1] = -phi[2], phi[1], phi[2], -phi[0], -phi[1], phi[0]
    for i in range(3):
        for j in range(3):
            ww = W[i, 0] * W[0, j] + W[i, 1] * W[1, j] + W[i, 2] * W[2, j]
            out[i, j] = (1.0 if i == j else 0.0) + a * W[i, j] + b * ww


@njit(cache=True, error_model="numpy")
def _apply(prm, R, xi, v, P, dx, K, H, rn, m, uk):
    """``ekf._apply``: Joseph form, reset of the attitude error into ``R`` (left Jacobian), mean update."""
    IKH, T1, P1, G, Rd, R1 = uk
    for i in range(9):
        for j in range(9):
            s = 0.0
            for a in range(m):
                s += K[i, a] * H[a, j]
            IKH[i, j] = (1.0 if i == j else 0.0) - s
    for i in range(9):  # T1 = IKH P
        for j in range(9):
            s = 0.0
            for k in range(9):
                s += IKH[i, k] * P[k, j]
            T1[i, j] = s
    for i in range(9):  # P1 = T1 IKH^T + K Rn K^T
        for j in range(9):
            s = 0.0
            for k in range(9):
                s += T1[i, k] * IKH[j, k]
            q = 0.0
            for a in range(m):
                q += K[i, a] * rn[a] * K[j, a]
            P1[i, j] = s + q
    reset = False
    rs = prm[P_RESET]
    if rs > 0:
        sd = math.sqrt(max(P[0, 0], max(P[1, 1], P[2, 2])))
        reset = sd <= rs
    if reset:
        _left_jacobian(dx[0:3], G)
        for i in range(9):  # T1 = G P1 (G = diag(J_l, I6))
            for j in range(9):
                if i < 3:
                    T1[i, j] = G[i, 0] * P1[0, j] + G[i, 1] * P1[1, j] + G[i, 2] * P1[2, j]
                else:
                    T1[i, j] = P1[i, j]
        for i in range(9):  # P = T1 G^T
            for j in range(9):
                if j < 3:
                    P[i, j] = T1[i, 0] * G[j, 0] + T1[i, 1] * G[j, 1] + T1[i, 2] * G[j, 2]
                else:
                    P[i, j] = T1[i, j]
    else:
        for i in range(9):
            for j in range(9):
                P[i, j] = P1[i, j]
    _sym(P)
    exp_so3(dx[0], dx[1], dx[2], SMALL, Rd)
    mm3(Rd, R, R1)
    for i in range(3):
        for j in range(3):
            R[i, j] = R1[i, j]
        xi[i] += dx[3 + i]
        v[i] += dx[6 + i]


@njit(cache=True, error_model="numpy")
def _rotation_between(a, b, out):
    """``lie.rotation_between``: the smallest rotation taking ``a`` onto ``b`` (any axis when antipodal)."""
    c0 = a[1] * b[2] - a[2] * b[1]
    c1 = a[2] * b[0] - a[0] * b[2]
    c2 = a[0] * b[1] - a[1] * b[0]
    s = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    cs = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    ang = math.atan2(s, cs)
    safe = 1.0 if s < 1e-12 else s
    x0, x1, x2 = c0 / safe, c1 / safe, c2 / safe
    if s < 1e-12 and cs < 0:
        if abs(a[0]) < 0.9:
            q0, q1, q2 = 1.0, 0.0, 0.0
        else:
            q0, q1, q2 = 0.0, 1.0, 0.0
        x0 = a[1] * q2 - a[2] * q1
        x1 = a[2] * q0 - a[0] * q2
        x2 = a[0] * q1 - a[1] * q0
        n = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        x0, x1, x2 = x0 / n, x1 / n, x2 / n
    exp_so3(x0 * ang, x1 * ang, x2 * ang, SMALL, out)


@njit(cache=True, error_model="numpy")
def _fuse(prm, R, xi, v, P, has_n, eta, has_b, y, fk):
    """``ekf.fuse_vision`` of one sample (both parts in one joint update; the iterated EKF when asked)."""
    z, H, rn, u, E, K, PHt, S, X, d, zz, Rx, xix, vx, uk = fk
    m = _model(prm, R, xi, has_n, eta, has_b, y, z, H, rn, u, E)
    n_it = int(prm[P_ITER])
    if n_it <= 1:
        _gain(P, H, rn, m, K, PHt, S, X)
        for i in range(9):
            s = 0.0
            for a in range(m):
                s += K[i, a] * z[a]
            d[i] = s
        _apply(prm, R, xi, v, P, d, K, H, rn, m, uk)
        return
    for i in range(9):
        d[i] = 0.0
    for _ in range(n_it):
        exp_so3(d[0], d[1], d[2], SMALL, uk[4])
        mm3(uk[4], R, Rx)
        for i in range(3):
            xix[i] = xi[i] + d[3 + i]
            vx[i] = v[i] + d[6 + i]
        m = _model(prm, Rx, xix, has_n, eta, has_b, y, z, H, rn, u, E)
        _gain(P, H, rn, m, K, PHt, S, X)
        for a in range(m):  # z + H d
            s = 0.0
            for j in range(9):
                s += H[a, j] * d[j]
            zz[a] = z[a] + s
        for i in range(9):
            s = 0.0
            for a in range(m):
                s += K[i, a] * zz[a]
            d[i] = s
    _apply(prm, R, xi, v, P, d, K, H, rn, m, uk)


@njit(cache=True, error_model="numpy")
def _bound_update(prm, R, xi, v, P, has_n, eta, has_b, y, fk):
    """The information update of the bound at the linearisation point ``(R, xi, v)``: the Joseph form with the
    optimal gain, ``(P^-1 + H^T Rn^-1 H)^-1`` (Tichavsky's ``D22``), the mean left where it is (zero residual)."""
    z, H, rn, u, E, K, PHt, S, X, d, zz, Rx, xix, vx, uk = fk
    m = _model(prm, R, xi, has_n, eta, has_b, y, z, H, rn, u, E)
    _gain(P, H, rn, m, K, PHt, S, X)
    for i in range(9):
        d[i] = 0.0
    _apply(prm, R, xi, v, P, d, K, H, rn, m, uk)


# ------------------------------------------------------------------------------------------------ loop


@njit(cache=True, error_model="numpy")
def run_timeline(
    t_all,
    imu,
    vis,
    ok_b,
    bearing,
    ok_n,
    normal,
    prm,
    R0,
    xi0,
    v0,
    P0,
    R_init0,
    xi_init0,
    record,
    out_R,
    out_xi,
    out_v,
    out_P,
    out_C,
    record_cov,
    fin_R,
    fin_xi,
    fin_v,
    fin_P,
    fin_flags,
    truth_R,
    truth_xi,
    truth_v,
    truth_idx,
):
    """The loop of :func:`relnav.baselines.ekf.drive` for every batch member (outer loop over members).

    ``truth_idx`` (K,) non-empty switches to the **bound** mode of :func:`posterior_crlb`: before each step that
    starts at a time with ``truth_idx[k] >= 0`` the state is set to ``truth_*[truth_idx[k]]`` (the linearisation
    point is the truth), and the vision update changes the covariance only (zero residual).

    ``imu`` (K, 4, nI, 3) on the merged time line, ``bearing``/``normal`` (M, nV, 3) with the row masks
    ``ok_b``/``ok_n`` (shared by the members); ``nI``/``nV`` are 1 (shared) or the number of members ``nb``.
    ``R0`` (nb, 3, 3) ... ``P0`` (nb, 9, 9); ``record`` (K,) the output row of each time (-1: none).  Results go
    into ``out_*`` (rows, nb, ...) and the final state into ``fin_*`` (``fin_flags`` (nb, 2): R_init, xi_init)."""
    K = t_all.shape[0]
    nb = R0.shape[0]
    nI = imu.shape[2]
    nV = bearing.shape[1]
    e3 = np.array([0.0, 0.0, 1.0])
    # scratch of the propagation and of the update (allocated once)
    wk = (
        np.empty(3),
        np.empty(3),
        np.empty(3),
        np.empty(3),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty(3),
        np.empty(3),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty(3),
        np.empty(3),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((9, 9)),
        np.empty((9, 9)),
        np.empty((9, 9)),
        np.empty((9, 9)),
        np.empty((9, 9)),
        np.empty((9, 9)),
        np.empty((9, 9)),
        np.empty((9, 9)),
    )
    uk = (np.empty((9, 9)), np.empty((9, 9)), np.empty((9, 9)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)))
    fk = (
        np.empty(4),
        np.empty((4, 9)),
        np.empty(4),
        np.empty(3),
        np.empty((3, 2)),
        np.empty((9, 4)),
        np.empty((9, 4)),
        np.empty((4, 4)),
        np.empty((4, 9)),
        np.empty(9),
        np.empty(4),
        np.empty((3, 3)),
        np.empty(3),
        np.empty(3),
        uk,
    )
    R = np.empty((3, 3))
    xi = np.empty(3)
    v = np.empty(3)
    P = np.empty((9, 9))
    u0 = np.empty((4, 3))
    u1 = np.empty((4, 3))
    y = np.empty(3)
    eta = np.empty(3)
    pbc = prm[P_PBC : P_PBC + 3]
    bound = truth_idx.shape[0] > 0
    for mbr in range(nb):
        mi = mbr if nI > 1 else 0
        mv_ = mbr if nV > 1 else 0
        R[:, :] = R0[mbr]
        xi[:] = xi0[mbr]
        v[:] = v0[mbr]
        P[:, :] = P0[mbr]
        R_init = R_init0
        xi_init = xi_init0
        for c in range(4):
            for i in range(3):
                u0[c, i] = imu[0, c, mi, i]
        for k in range(K):
            for c in range(4):
                for i in range(3):
                    u1[c, i] = imu[k, c, mi, i]
            if k > 0:
                h = t_all[k] - t_all[k - 1]
                if bound and truth_idx[k - 1] >= 0:
                    q = truth_idx[k - 1]
                    R[:, :] = truth_R[q]
                    xi[:] = truth_xi[q]
                    v[:] = truth_v[q]
                if h != 0.0:
                    _propagate(prm, h, u0, u1, R, xi, v, P, wk)
            if bound and truth_idx[k] >= 0:
                q = truth_idx[k]
                R[:, :] = truth_R[q]
                xi[:] = truth_xi[q]
                v[:] = truth_v[q]
            j = vis[k]
            if j >= 0:
                hb = ok_b.shape[0] > 0 and ok_b[j]
                hn = ok_n.shape[0] > 0 and ok_n[j]
                if hb or hn:
                    if hn:
                        for i in range(3):
                            eta[i] = normal[j, mv_, i]
                        if not R_init:
                            _rotation_between(eta, e3, R)
                            R_init = True
                    if hb:
                        for i in range(3):
                            y[i] = bearing[j, mv_, i]
                        if not xi_init:
                            for i in range(3):
                                xi[i] = prm[P_INIT_RANGE] * y[i] - pbc[i]
                            xi_init = True
                    if bound:
                        _bound_update(prm, R, xi, v, P, hn, eta, hb, y, fk)
                    else:
                        _fuse(prm, R, xi, v, P, hn, eta, hb, y, fk)
            for c in range(4):
                for i in range(3):
                    u0[c, i] = u1[c, i]
            r = record[k]
            if r >= 0:
                out_R[r, mbr] = R
                out_xi[r, mbr] = xi
                out_v[r, mbr] = v
                for i in range(9):
                    out_P[r, mbr, i] = P[i, i]
                if record_cov:
                    out_C[r, mbr] = P
        fin_R[mbr] = R
        fin_xi[mbr] = xi
        fin_v[mbr] = v
        fin_P[mbr] = P
        fin_flags[mbr, 0] = R_init
        fin_flags[mbr, 1] = xi_init


# -------------------------------------------------------------------------------------------- wrapper


def _members(x: Array, K: int, batch: tuple[int, ...], tail: tuple[int, ...], name: str) -> Array:
    """``x`` (K, tail) or (K, *batch, tail) as (K, n, tail) with n = 1 (shared) or prod(batch), float64."""
    x = np.asarray(x, dtype=float)
    nd = len(tail)
    if x.ndim == 1 + nd:
        return np.ascontiguousarray(x.reshape((K, 1) + tail))
    lead = x.shape[1 : x.ndim - nd]
    if lead == batch:
        return np.ascontiguousarray(x.reshape((K, int(np.prod(batch))) + tail))
    full = np.broadcast_to(x, (K,) + batch + tail)
    return np.ascontiguousarray(full.reshape((K, int(np.prod(batch))) + tail))


def run(
    params: Any,
    t_all: Array,
    imu_all: Array,
    vis: Array,
    is_imu: Array,
    bearing: Array | None,
    ok_b: Array | None,
    normal: Array | None,
    ok_n: Array | None,
    R0: Array,
    xi0: Array,
    v0: Array,
    P0: Array,
    R_init: bool,
    xi_init: bool,
    batch_shape: tuple[int, ...],
    record_every: int,
    record_cov: bool,
    truth: tuple[Array, Array, Array, Array] | None = None,
) -> tuple[Array, Array, Array, Array, Array | None, tuple[Array, Array, Array, Array, Array]]:
    """Drive :func:`run_timeline` on a merged time line (:func:`relnav.baselines.ekf.timeline`); returns the
    recorded ``(R, xi, v, P_diag, P or None)`` with the batch shape and the final ``(R, xi, v, P, flags)``.
    ``truth``: ``(R (n, 3, 3), xi (n, 3), v (n, 3), index (K,))`` for the bound mode (see :func:`run_timeline`)."""
    K = len(t_all)
    nb = int(np.prod(batch_shape)) if batch_shape else 1
    imu = np.asarray(imu_all, dtype=float)  # (K, 4, *batch?, 3)
    imu = np.moveaxis(imu, 1, -2)  # (K, *batch?, 4, 3)
    imu = _members(imu, K, batch_shape, (4, 3), "imu")  # (K, n, 4, 3)
    imu = np.ascontiguousarray(np.moveaxis(imu, 2, 1))  # (K, 4, n, 3)
    M = 0 if bearing is None and normal is None else len(bearing if bearing is not None else normal)
    b = _members(bearing, M, batch_shape, (3,), "bearing") if bearing is not None else np.zeros((0, 1, 3))
    n = _members(normal, M, batch_shape, (3,), "normal") if normal is not None else np.zeros((0, 1, 3))
    if bearing is None and normal is not None:
        b = np.zeros((M, 1, 3))
    if normal is None and bearing is not None:
        n = np.zeros((M, 1, 3))
    okb = np.zeros(0, dtype=np.bool_) if ok_b is None else np.asarray(ok_b, dtype=np.bool_)
    okn = np.zeros(0, dtype=np.bool_) if ok_n is None else np.asarray(ok_n, dtype=np.bool_)
    if b.shape[1] != n.shape[1]:  # one member count for both vision arrays
        w = max(b.shape[1], n.shape[1])
        b = np.ascontiguousarray(np.broadcast_to(b, (M, w, 3)))
        n = np.ascontiguousarray(np.broadcast_to(n, (M, w, 3)))

    def init(x: Array, tail: tuple[int, ...]) -> Array:
        return np.ascontiguousarray(np.broadcast_to(np.asarray(x, float), batch_shape + tail).reshape((nb,) + tail))

    rec_idx = np.nonzero(is_imu)[0][::record_every]
    record = np.full(K, -1, dtype=np.int64)
    record[rec_idx] = np.arange(len(rec_idx))
    Kr = len(rec_idx)
    out_R = np.empty((Kr, nb, 3, 3))
    out_xi = np.empty((Kr, nb, 3))
    out_v = np.empty((Kr, nb, 3))
    out_P = np.empty((Kr, nb, 9))
    out_C = np.empty((Kr, nb, 9, 9)) if record_cov else np.empty((1, 1, 9, 9))
    fin = (
        np.empty((nb, 3, 3)),
        np.empty((nb, 3)),
        np.empty((nb, 3)),
        np.empty((nb, 9, 9)),
        np.empty((nb, 2), np.bool_),
    )
    run_timeline(
        np.ascontiguousarray(t_all, dtype=float),
        imu,
        np.ascontiguousarray(vis, dtype=np.int64),
        okb,
        b,
        okn,
        n,
        pack_params(params),
        init(R0, (3, 3)),
        init(xi0, (3,)),
        init(v0, (3,)),
        init(P0, (9, 9)),
        bool(R_init),
        bool(xi_init),
        record,
        out_R,
        out_xi,
        out_v,
        out_P,
        out_C,
        bool(record_cov),
        *fin,
        *(_no_truth() if truth is None else tuple(np.ascontiguousarray(x) for x in truth)),
    )
    shape = (Kr,) + batch_shape

    def out(x: Array, tail: tuple[int, ...]) -> Array:
        return x.reshape(shape + tail)

    fs = tuple(f.reshape(batch_shape + f.shape[1:]) for f in fin)
    return (
        out(out_R, (3, 3)),
        out(out_xi, (3,)),
        out(out_v, (3,)),
        out(out_P, (9,)),
        out(out_C, (9, 9)) if record_cov else None,
        fs,  # type: ignore[return-value]
    )


def run_ekf_offline(
    params: Any,
    t_imu: Array,
    omega_B: Array,
    a_B: Array,
    omega_T: Array,
    a_T: Array,
    t_vis: Array | None = None,
    bearing: Array | None = None,
    normal: Array | None = None,
    *,
    R0: Array | None = None,
    xi0: Array | None = None,
    v0: Array | None = None,
    P0: Array | None = None,
    batch_shape: tuple[int, ...] = (),
    record_every: int = 1,
    record_cov: bool = False,
) -> Any:
    """:func:`relnav.baselines.ekf.run_ekf_offline` in one compiled loop: same arguments (but no ``callback``),
    same :class:`relnav.baselines.ekf.EKFHistory` (``final`` an :class:`relnav.baselines.ekf.EKFState`), the
    same numbers to rounding (tests/test_ekf_nb.py).  This is what benches that run many long draws use."""
    from ..observers.offline import present_rows
    from .ekf import EKFHistory, initial_state, timeline

    if not isinstance(record_every, int) or isinstance(record_every, bool) or record_every < 1:
        raise InputError(f"must be an integer >= 1, got {record_every!r}", where="record_every")
    t_imu = np.asarray(t_imu, dtype=float)
    if t_imu.ndim != 1 or len(t_imu) < 1:
        raise InputError("expected a non-empty 1-D array of IMU times", where="t_imu")
    init = initial_state(params, float(t_imu[0]), R0, xi0, v0, batch_shape, P0)
    arrs = [np.asarray(x, float) for x in np.broadcast_arrays(omega_B, a_B, omega_T, a_T)]
    imu = np.stack(arrs, axis=1)
    t_all, imu_all, vis, is_imu = timeline(t_imu, imu, t_vis)
    bearing_, ok_b = present_rows(bearing)
    normal_, ok_n = present_rows(normal)
    R, xi, v, Pd, C, (fR, fxi, fv, fP, flags) = run(
        params,
        t_all,
        imu_all,
        vis,
        is_imu,
        bearing_,
        ok_b,
        normal_,
        ok_n,
        init.R,
        init.xi,
        init.v,
        init.P,
        init.R_init,
        init.xi_init,
        batch_shape,
        record_every,
        record_cov,
    )
    rec_idx = np.nonzero(is_imu)[0][::record_every]
    flat = flags.reshape(-1, 2)
    final = init.replace(
        t=float(t_all[-1]),
        R=fR,
        xi=fxi,
        v=fv,
        P=fP,
        R_init=bool(flat[:, 0].all()),
        xi_init=bool(flat[:, 1].all()),
    )
    return EKFHistory(t=t_all[rec_idx], R=R, xi=xi, v=v, P_diag=Pd, final=final, P=C)


def _no_truth() -> tuple[Array, Array, Array, Array]:
    return np.zeros((1, 3, 3)), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(0, dtype=np.int64)


def posterior_crlb(params: Any, truth: Any, P0: Array, record_every: int = 1) -> tuple[Array, Array]:
    """:func:`relnav.bench.crlb.posterior_crlb` in the compiled loop: the bound covariances (K, 9, 9) at every
    ``record_every``-th IMU time of the noise-free ``truth`` (a :class:`relnav.sim.sensors.SimData`).

    The same recursion (the EKF's covariance propagated and updated at the truth with the true inputs, the
    Joseph form with the optimal gain being the information update); vision samples need not lie on the IMU
    grid: between IMU samples the linearisation point is the truth propagated by the true inputs from the
    previous IMU sample (the observers' integration, exact to ~1e-4 deg on the paper's trajectories)."""
    from ..observers.offline import present_rows
    from .ekf import timeline

    t = np.asarray(truth.t, dtype=float)
    imu = np.stack([np.asarray(x, float) for x in (truth.omega_B, truth.a_B, truth.omega_T, truth.a_T)], axis=1)
    t_all, imu_all, vis, is_imu = timeline(t, imu, truth.t_vis)
    idx = np.full(len(t_all), -1, dtype=np.int64)
    idx[is_imu] = np.searchsorted(t, t_all[is_imu])
    b, ok_b = present_rows(truth.bearing)
    n, ok_n = present_rows(truth.normal)
    _, _, _, _, C, _ = run(
        params,
        t_all,
        imu_all,
        vis,
        is_imu,
        b,
        ok_b,
        n,
        ok_n,
        truth.R[0],
        truth.xi[0],
        truth.v[0],
        np.asarray(P0, dtype=float),
        True,
        True,
        (),
        record_every,
        True,
        truth=(np.asarray(truth.R, float), np.asarray(truth.xi, float), np.asarray(truth.v, float), idx),
    )
    rec = np.nonzero(is_imu)[0][::record_every]
    return t_all[rec], C  # type: ignore[return-value]


def ensure_compiled(report: Callable[[str], None] | None = stderr_note) -> bool:
    """Compile (or load from the disk cache) :func:`run_timeline` in this process; True if it was compiled.
    Call it before starting worker processes (as :func:`relnav._jit.ensure_compiled` for the observers);
    ``report`` gets a :data:`relnav._jit.COMPILE_NOTE`-style line before a compile, never when cached."""
    cold = not is_cached(run_timeline)
    if cold and report is not None:
        report(COMPILE_NOTE.replace("observer kernel", "EKF baseline"))
    _warm()
    return cold


def _warm() -> None:
    from .ekf import EKFParams

    t = np.array([0.0, 0.01, 0.02])
    z = np.zeros((3, 3))
    g = np.tile([0.0, 0.0, 9.81], (3, 1))
    e = np.array([[0.0, 0.0, 1.0]])
    run_ekf_offline(EKFParams(), t, z, g, z, g, np.array([0.01]), e, e)


__all__ = [
    "JL_SMALL",
    "SMALL",
    "ensure_compiled",
    "pack_params",
    "posterior_crlb",
    "run",
    "run_ekf_offline",
    "run_timeline",
]

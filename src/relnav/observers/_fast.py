"""Compiled (numba) fast path of :func:`relnav.observers.offline.run_offline`.

The kernel reproduces the numpy reference of :mod:`relnav.observers.core` step by step -- same discretisation,
same order of the operations wherever it matters, same branches (small-angle series of ``exp_so3``, gating,
re-acquisition, initialisation from the first normal/bearing, ``dt_v`` rule) -- with explicit scalar loops and
work arrays allocated once per batch member, so the inner loop allocates nothing.  The reference stays the
definition: ``tests/test_fast.py`` checks that both agree to 1e-12.  Floating-point results are not bit-identical
(numpy's matrix products go through BLAS, its 2x2/3x3 solves through LAPACK), but every batch member is computed
by the same serial code whatever the number of threads, so serial and parallel runs of the kernel are
bit-identical.

Only this module imports numba; :func:`available` tells whether it can be used.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..lie import _SMALL
from .params import ObserverParams

try:  # pragma: no cover - exercised by the numba-less CI leg
    import numba
    from numba import njit, prange

    _IMPORT_ERROR: ImportError | None = None
except ImportError as exc:  # pragma: no cover
    numba = None
    _IMPORT_ERROR = exc

    def njit(*args: Any, **kwargs: Any) -> Any:  # keeps the module importable; never called
        def deco(f: Any) -> Any:
            return f
        return deco(args[0]) if args and callable(args[0]) else deco

    prange = range

Array = np.ndarray


def available() -> bool:
    """True if numba can be imported."""
    return numba is not None


#: the ObserverParams fields the kernel implements.  A field added to ObserverParams later is a behaviour the
#: kernel does not know: "auto" then falls back to the reference and "numba" refuses (see :func:`unsupported`).
KNOWN_FIELDS = frozenset({
    "coupled", "k_R", "D", "p0_xi", "p0_v", "p0_theta", "s_xi", "s_v", "s_theta", "gamma_rule", "gamma_floor",
    "init_range", "max_vision_dt", "max_imu_gap", "p_BC", "estimate_bias", "k_bias", "p0_ba", "s_ba",
    "bearing_noise", "linearize_deg", "gating", "gate_chi2", "gate_reacquire", "gate_bearing_noise",
    "normal_noise", "gyro_noise_density"})


def unsupported(params: ObserverParams, callback: Any = None) -> str | None:
    """Why the kernel cannot run this configuration (None: it can)."""
    if callback is not None:
        return "the compiled kernel does not call a callback"
    import dataclasses

    unknown = sorted({f.name for f in dataclasses.fields(params)} - KNOWN_FIELDS)
    if unknown:
        return f"the compiled kernel does not implement the option(s) {', '.join(unknown)}"
    return None


def require() -> None:
    """Raise the ImportError of numba if it is missing."""
    if numba is None:
        raise ImportError("backend 'numba' needs numba: pip install 'relnav[fast]'") from _IMPORT_ERROR


# ------------------------------------------------------------------------------------------ small algebra
# All helpers write into preallocated outputs; an output never aliases an input.  The helpers of the
# propagation are inlined at numba level (inline="always"): calls that pass arrays cost reference counting,
# and inlining halves the run time of the kernel (at twice the compile time, cached on disk).


@njit(cache=True, error_model="numpy", inline="always")
def _exp_so3(w0: float, w1: float, w2: float, small: float, out: Array) -> None:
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
def _mm3(A: Array, B: Array, out: Array) -> None:
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@njit(cache=True, error_model="numpy", inline="always")
def _mtm3(A: Array, B: Array, out: Array) -> None:
    """``A^T B``."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[0, i] * B[0, j] + A[1, i] * B[1, j] + A[2, i] * B[2, j]


@njit(cache=True, error_model="numpy", inline="always")
def _mv3(A: Array, x: Array, out: Array) -> None:
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2]


@njit(cache=True, error_model="numpy", inline="always")
def _mtv3(A: Array, x: Array, out: Array) -> None:
    """``A^T x``."""
    for i in range(3):
        out[i] = A[0, i] * x[0] + A[1, i] * x[1] + A[2, i] * x[2]


@njit(cache=True, error_model="numpy", inline="always")
def _copy3x3(src: Array, dst: Array) -> None:
    for i in range(3):
        for j in range(3):
            dst[i, j] = src[i, j]


@njit(cache=True, error_model="numpy")
def _solve(A: Array, m: int, X: Array, p: int) -> None:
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
def _magnus_exp(h: float, p: Array, q: Array, small: float, out: Array) -> None:
    """``exp_so3(magnus_rotvec(h, p, q))``: ``h (p + q)/2 + h^2/12 (p x q)``."""
    hh = 0.5 * h
    c = h * h / 12.0
    x0 = p[1] * q[2] - p[2] * q[1]
    x1 = p[2] * q[0] - p[0] * q[2]
    x2 = p[0] * q[1] - p[1] * q[0]
    _exp_so3(hh * (p[0] + q[0]) + c * x0, hh * (p[1] + q[1]) + c * x1, hh * (p[2] + q[2]) + c * x2, small, out)


@njit(cache=True, error_model="numpy", inline="always")
def _preintegrate(h: float, w0: Array, w1: Array, a0: Array, a1: Array, small: float, wm: Array, am: Array,
                  tmp: Array, tmp2: Array, Gm: Array, G: Array, dV: Array, dX: Array) -> None:
    """core.preintegrate: ``G_mid, G, dV, dX`` (Simpson's rule)."""
    for i in range(3):
        wm[i] = 0.5 * (w0[i] + w1[i])
        am[i] = 0.5 * (a0[i] + a1[i])
    _magnus_exp(0.5 * h, w0, wm, small, Gm)
    _magnus_exp(h, w0, w1, small, G)
    _mv3(Gm, am, tmp)  # Ga_mid
    _mv3(G, a1, tmp2)
    c1 = h / 6.0
    c2 = h * h / 6.0
    for i in range(3):
        dV[i] = c1 * (a0[i] + 4.0 * tmp[i] + tmp2[i])
        dX[i] = c2 * (a0[i] + 2.0 * tmp[i])


@njit(cache=True, error_model="numpy")
def _abat(A: Array, P: Array, n: int, T: Array, out: Array) -> None:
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
def _phi_p_phit(Phi: Array, P: Array, n: int, T: Array, out: Array) -> None:
    """``out = Phi P Phi^T`` for the transition matrix of :func:`core.propagate`: rows 0-2 of ``Phi`` are full,
    rows 3-5 zero in columns 0-2, rows 6.. identity rows.  The skipped terms are exact zeros and the others are
    summed in the order of the dense product, so the result is that of :func:`_abat`, bit for bit (unrolled
    fixed-length sums: twice as fast)."""
    for i in range(3):
        for j in range(n):
            s = (Phi[i, 0] * P[0, j] + Phi[i, 1] * P[1, j] + Phi[i, 2] * P[2, j] + Phi[i, 3] * P[3, j]
                 + Phi[i, 4] * P[4, j] + Phi[i, 5] * P[5, j])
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
    for i in range(n):
        for j in range(3):
            s = (T[i, 0] * Phi[j, 0] + T[i, 1] * Phi[j, 1] + T[i, 2] * Phi[j, 2] + T[i, 3] * Phi[j, 3]
                 + T[i, 4] * Phi[j, 4] + T[i, 5] * Phi[j, 5])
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


@njit(cache=True, error_model="numpy")
def _dt_since(t: float, t_last: float, t0: float, max_dt: float) -> float:
    ref = t0 if math.isnan(t_last) else t_last
    d = t - ref
    if d < 0.0:
        d = 0.0
    if d > max_dt:
        d = max_dt
    return d


@njit(cache=True, error_model="numpy")
def _tilt_nis(R: Array, e0: float, e1: float, e2: float, var: float) -> float:
    """``atan2(|(R e) x e3|, (R e)_3)^2 / var`` (the normal's gate statistic)."""
    r0 = R[0, 0] * e0 + R[0, 1] * e1 + R[0, 2] * e2
    r1 = R[1, 0] * e0 + R[1, 1] * e1 + R[1, 2] * e2
    r2 = R[2, 0] * e0 + R[2, 1] * e1 + R[2, 2] * e2
    a = math.atan2(math.sqrt(r1 * r1 + r0 * r0), r2)
    return a * a / var


# ------------------------------------------------------------------------------------------ one member

# integer options (ip) and float parameters (fp) layout, filled by _pack
I_COUPLED, I_GAMMA, I_BIAS, I_GATING, I_REACQ, I_N, I_IB, I_RINIT, I_XIINIT = range(9)
(F_KR, F_D, F_SXI, F_SV, F_STH, F_GFLOOR, F_INITR, F_MAXDT, F_PBC0, F_PBC1, F_PBC2, F_KBIAS, F_SBA, F_BNOISE,
 F_CHI2, F_NNOISE, F_GND, F_SMALL, F_T0, F_TB, F_TN, F_COSLIN, F_GBNOISE) = range(23)


@njit(cache=True, error_model="numpy")
def _member(b: int, ip: Array, fp: Array, P0d: Array, t: Array, imu: Array, vis: Array, bear: Array,
            has_b: Array, nrm: Array, has_n: Array, record: Array, R_a: Array, xi_a: Array, v_a: Array,
            P_a: Array, nerr_a: Array, bgB_a: Array, bgT_a: Array, baB_a: Array, baT_a: Array, pt_a: Array,
            gate_a: Array, ups_a: Array, meta: Array, out_R: Array, out_xi: Array, out_v: Array,
            out_P: Array) -> None:
    coupled = ip[I_COUPLED] != 0
    gamma_rule = ip[I_GAMMA] != 0
    est_bias = ip[I_BIAS] != 0
    gating = ip[I_GATING] != 0
    reacq = ip[I_REACQ]
    n = ip[I_N]
    ib = ip[I_IB]
    R_init = ip[I_RINIT] != 0
    xi_init = ip[I_XIINIT] != 0
    k_R = fp[F_KR]
    D = fp[F_D]
    s_xi = fp[F_SXI]
    s_v0 = fp[F_SV]
    st = fp[F_STH]
    gfloor = fp[F_GFLOOR]
    init_range = fp[F_INITR]
    max_dt = fp[F_MAXDT]
    pbc0 = fp[F_PBC0]
    pbc1 = fp[F_PBC1]
    pbc2 = fp[F_PBC2]
    k_bias = fp[F_KBIAS]
    s_ba = fp[F_SBA]
    bnoise = fp[F_BNOISE]
    chi2 = fp[F_CHI2]
    cos_lin = fp[F_COSLIN]
    gbnoise = fp[F_GBNOISE]
    nnoise = fp[F_NNOISE]
    gnd = fp[F_GND]
    small = fp[F_SMALL]
    t0 = fp[F_T0]
    t_b = fp[F_TB]
    t_n = fp[F_TN]

    R = R_a[b]
    xi = xi_a[b]
    v = v_a[b]
    P = P_a[b]
    bgB = bgB_a[b]
    bgT = bgT_a[b]
    baB = baB_a[b]
    baT = baT_a[b]
    gate = gate_a[b]
    ups = ups_a[b]
    nerr = nerr_a[b]
    p_tilt = pt_a[b]
    jb = b if bear.shape[1] > 1 else 0
    jn = b if nrm.shape[1] > 1 else 0

    # work arrays, allocated once
    u0 = np.empty((4, 3))
    u1 = np.empty((4, 3))
    wm = np.empty(3)
    am = np.empty(3)
    tv1 = np.empty(3)
    tv2 = np.empty(3)
    tv3 = np.empty(3)
    GBm = np.empty((3, 3))
    GB = np.empty((3, 3))
    GTm = np.empty((3, 3))
    GT = np.empty((3, 3))
    dVB = np.empty(3)
    dXB = np.empty(3)
    dVT = np.empty(3)
    dXT = np.empty(3)
    V = np.empty(3)
    X = np.empty(3)
    M1 = np.empty((3, 3))
    M2 = np.empty((3, 3))
    M3 = np.empty((3, 3))
    R1 = np.empty((3, 3))
    Phi = np.zeros((n, n))
    Tn = np.empty((n, n))
    Pn = np.empty((n, n))
    Qm = np.zeros((n, n))
    b1 = np.zeros(3)
    c0 = np.empty(3)
    cm = np.empty(3)
    c1 = np.empty(3)
    ups1 = np.empty((3, 6))
    eta = np.empty(3)
    y = np.empty(3)
    yp = np.empty(3)
    Pi = np.empty((3, 3))
    cam = np.empty(3)
    z = np.empty(3)
    S2 = np.empty((2, 2))
    z2 = np.empty((2, 1))
    Bt = np.empty((2, 3))
    Sinn = np.empty((3, 3))
    KT = np.empty((3, n))  # K^T
    dx = np.empty(n)
    IKC = np.empty((n, n))
    db = np.empty(6)
    s_inn = np.empty(3)

    # static parts of Phi (overwritten blocks are rewritten every step)
    if coupled:
        Phi[6, 6] = 1.0
    if est_bias:
        for i in range(6):
            Phi[ib + i, ib + i] = 1.0

    Kt = t.shape[0]
    tcur = t[0]
    for k in range(Kt):
        if k > 0:
            # ---------------------------------------------------------------- propagate (core.propagate)
            h = t[k] - tcur
            for i in range(3):
                u0[0, i] = imu[k - 1, 0, i] - bgB[i]
                u0[1, i] = imu[k - 1, 1, i] - baB[i]
                u0[2, i] = imu[k - 1, 2, i] - bgT[i]
                u0[3, i] = imu[k - 1, 3, i] - baT[i]
                u1[0, i] = imu[k, 0, i] - bgB[i]
                u1[1, i] = imu[k, 1, i] - baB[i]
                u1[2, i] = imu[k, 2, i] - bgT[i]
                u1[3, i] = imu[k, 3, i] - baT[i]
            _preintegrate(h, u0[0], u1[0], u0[1], u1[1], small, wm, am, tv1, tv2, GBm, GB, dVB, dXB)
            _preintegrate(h, u0[2], u1[2], u0[3], u1[3], small, wm, am, tv1, tv2, GTm, GT, dVT, dXT)
            _mtv3(R, dVT, tv1)
            _mtv3(R, dXT, tv2)
            for i in range(3):
                V[i] = v[i] + dVB[i] - tv1[i]
                X[i] = xi[i] + h * v[i] + dXB[i] - tv2[i]
            _mtm3(GT, R, M1)
            _mm3(M1, GB, R1)
            # Phi: GB^T blocks
            for i in range(3):
                for j in range(3):
                    g = GB[j, i]
                    Phi[i, j] = g
                    Phi[i, 3 + j] = h * g
                    Phi[3 + i, 3 + j] = g
            if coupled:
                aT0 = u0[3]
                aT1 = u1[3]
                # cross(a, e3) = (a1, -a0, 0)
                c0[0] = aT0[1]
                c0[1] = -aT0[0]
                c0[2] = 0.0
                m0 = 0.5 * (aT0[0] + aT1[0])
                m1 = 0.5 * (aT0[1] + aT1[1])
                cm[0] = m1
                cm[1] = -m0
                cm[2] = 0.0
                c1[0] = aT1[1]
                c1[1] = -aT1[0]
                c1[2] = 0.0
                _mv3(GTm, cm, tv1)  # Gcm
                _mv3(GT, c1, tv2)
                for i in range(3):
                    tv3[i] = (h / 6.0) * (c0[i] + 4.0 * tv1[i] + tv2[i])  # dB
                    wm[i] = (h * h / 6.0) * (c0[i] + 2.0 * tv1[i])  # dXb
                _mtv3(R, tv3, tv1)
                _mtv3(GB, tv1, tv2)
                for i in range(3):
                    Phi[3 + i, 6] = tv2[i]
                _mtv3(R, wm, tv1)
                _mtv3(GB, tv1, tv2)
                for i in range(3):
                    Phi[i, 6] = tv2[i]
                _mtv3(R1, c1, b1)
            if est_bias:
                for side in range(2):
                    G_m = GBm if side == 0 else GTm
                    G_e = GB if side == 0 else GT
                    sign = -1.0 if side == 0 else 1.0
                    col = ib if side == 0 else ib + 3
                    for i in range(3):
                        for j in range(3):
                            e = 1.0 if i == j else 0.0
                            M1[i, j] = (h / 6.0) * (e + 4.0 * G_m[i, j] + G_e[i, j])  # iG
                            M2[i, j] = (h * h / 6.0) * (e + 2.0 * G_m[i, j])  # iiG
                    if side == 1:
                        _mtm3(R, M1, M3)
                        _copy3x3(M3, M1)
                        _mtm3(R, M2, M3)
                        _copy3x3(M3, M2)
                    _mtm3(GB, M1, M3)
                    for i in range(3):
                        for j in range(3):
                            Phi[3 + i, col + j] = sign * M3[i, j]
                    _mtm3(GB, M2, M3)
                    for i in range(3):
                        for j in range(3):
                            Phi[i, col + j] = sign * M3[i, j]
            # gamma rule with the (bias-corrected) a_T at the step middle
            if gamma_rule:
                q0 = 0.5 * (u0[3, 0] + u1[3, 0])
                q1 = 0.5 * (u0[3, 1] + u1[3, 1])
                q2 = 0.5 * (u0[3, 2] + u1[3, 2])
                gam = (q0 * q0 + q1 * q1 + q2 * q2) * (nerr + gfloor)
            else:
                gam = 1.0
            sv = s_v0 * gam
            _phi_p_phit(Phi, P, n, Tn, Pn)
            # process noise (core.process_noise), built in the same order as there, then added
            h2 = h ** 2
            h3 = h ** 3
            q11 = s_xi * h + sv * h3 / 3.0
            q12 = sv * h2 / 2.0
            q22 = sv * h
            for i in range(3):
                for j in range(3):
                    e = 1.0 if i == j else 0.0
                    Qm[i, j] = q11 * e
                    Qm[i, 3 + j] = q12 * e
                    Qm[3 + i, j] = q12 * e
                    Qm[3 + i, 3 + j] = q22 * e
            if coupled:
                f11 = st * h ** 5 / 20.0
                f12 = st * h ** 4 / 8.0
                f22 = st * h3 / 3.0
                for i in range(3):
                    for j in range(3):
                        bb = b1[i] * b1[j]
                        Qm[i, j] += f11 * bb
                        Qm[i, 3 + j] += f12 * bb
                        Qm[3 + i, j] += f12 * bb
                        Qm[3 + i, 3 + j] += f22 * bb
                for i in range(3):
                    Qm[i, 6] = st * h3 / 6.0 * b1[i]
                    Qm[3 + i, 6] = st * h2 / 2.0 * b1[i]
                    Qm[6, i] = Qm[i, 6]
                    Qm[6, 3 + i] = Qm[3 + i, 6]
                Qm[6, 6] = st * h
            if est_bias:
                for i in range(6):
                    Qm[ib + i, ib + i] = s_ba * h
            for i in range(n):
                for j in range(n):
                    Pn[i, j] += Qm[i, j]
            for i in range(n):
                for j in range(n):
                    P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
            p_tilt = p_tilt + gnd ** 2 * h
            if est_bias:
                for i in range(3):
                    for j in range(6):
                        ups1[i, j] = GT[0, i] * ups[0, j] + GT[1, i] * ups[1, j] + GT[2, i] * ups[2, j]
                for i in range(3):
                    for j in range(3):
                        ups[i, j] = ups1[i, j] + h * R1[i, j]
                        ups[i, 3 + j] = ups1[i, 3 + j] + h * (-1.0 if i == j else 0.0)
            _mtv3(GB, X, xi)
            _mtv3(GB, V, v)
            _copy3x3(R1, R)
            tcur = t[k]

        jv = vis[k]
        if jv >= 0:
            # -------------------------------------------------------------------- fuse_vision
            if has_n[jv]:
                for i in range(3):
                    eta[i] = nrm[jv, jn, i]
                if not R_init:  # rotation_between(eta, e3)
                    cx0 = eta[1]
                    cx1 = -eta[0]
                    s = math.sqrt(cx0 * cx0 + cx1 * cx1)
                    cs = eta[2]
                    ang = math.atan2(s, cs)
                    safe = 1.0 if s < 1e-12 else s
                    ax0 = cx0 / safe
                    ax1 = cx1 / safe
                    ax2 = 0.0
                    if s < 1e-12 and cs < 0:
                        if abs(eta[0]) < 0.9:  # cross(a, e1) = (0, a2, -a1)
                            al0, al1, al2 = 0.0, eta[2], -eta[1]
                        else:  # cross(a, e2) = (-a2, 0, a0)
                            al0, al1, al2 = -eta[2], 0.0, eta[0]
                        nal = math.sqrt(al0 * al0 + al1 * al1 + al2 * al2)
                        ax0, ax1, ax2 = al0 / nal, al1 / nal, al2 / nal
                    _exp_so3(ax0 * ang, ax1 * ang, ax2 * ang, small, R)
                    R_init = True
                dt = _dt_since(tcur, t_n, t0, max_dt)
                # ---------------------------------------------------------------- normal_update
                _mv3(R, eta, tv1)  # r
                r0, r1, r2 = tv1[0], tv1[1], tv1[2]
                s_inn[0] = r1
                s_inn[1] = -r0
                s_inn[2] = 0.0
                sn = math.sqrt(r1 * r1 + r0 * r0)
                th0 = math.atan2(sn, r2)
                th1 = 2.0 * math.atan(math.tan(0.5 * th0) * math.exp(-2.0 * k_R * dt))
                scale = (th0 - th1) / sn if sn > 1e-300 else 0.0
                _exp_so3(scale * r1, scale * -r0, 0.0, small, M1)
                _mm3(M1, R, R1)  # flowed attitude
                nerr_new = 1.0 - r2
                f2 = math.exp(-4.0 * k_R * dt)
                var = p_tilt + nnoise ** 2
                pt_new = f2 * p_tilt + (1.0 - math.sqrt(f2)) ** 2 * nnoise ** 2
                accept = True
                if gating:
                    ok = _tilt_nis(R, eta[0], eta[1], eta[2], var) <= chi2
                    y0 = xi[0] + pbc0
                    y1 = xi[1] + pbc1
                    y2 = xi[2] + pbc2
                    ny = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
                    if ny < 1e-12:
                        ny = 1e-12
                    y0 /= ny
                    y1 /= ny
                    y2 /= ny
                    ye = 2.0 * (y0 * eta[0] + y1 * eta[1] + y2 * eta[2])
                    flipped = False
                    if not ok:
                        flipped = (_tilt_nis(R, ye * y0 - eta[0], ye * y1 - eta[1], ye * y2 - eta[2], var) <= chi2
                                   or _tilt_nis(R, -eta[0], -eta[1], -eta[2], var) <= chi2)
                    force = (not ok) and (gate[4] + 1 >= reacq)
                    accept = ok or force
                    if not accept:
                        if flipped:
                            gate[2] += 1
                        else:
                            gate[1] += 1
                        gate[4] += 1
                    else:
                        gate[4] = 0
                    if force:
                        pt_new = 0.25
                if accept:
                    _copy3x3(R1, R)
                    nerr = nerr_new
                    p_tilt = pt_new
                if est_bias:
                    fac = -(k_bias * dt) * (1.0 if accept else 0.0)
                    for j in range(6):
                        db[j] = fac * (ups[0, j] * s_inn[0] + ups[1, j] * s_inn[1] + ups[2, j] * s_inn[2])
                    for i in range(3):
                        bgB[i] += db[i]
                        bgT[i] += db[3 + i]
                    for i in range(3):
                        s = 0.0
                        for j in range(6):
                            s += ups[i, j] * db[j]
                        tv2[i] = -s
                    _exp_so3(tv2[0], tv2[1], tv2[2], small, M1)
                    _mm3(M1, R, M2)
                    _copy3x3(M2, R)
                    if accept:
                        sh = 1.0 - math.sqrt(f2)
                        for j in range(6):
                            ups[0, j] = (1.0 - sh) * ups[0, j]
                            ups[1, j] = (1.0 - sh) * ups[1, j]
                t_n = tcur
            if has_b[jv]:
                for i in range(3):
                    y[i] = bear[jv, jb, i]
                if not xi_init:
                    xi[0] = init_range * y[0] - pbc0
                    xi[1] = init_range * y[1] - pbc1
                    xi[2] = init_range * y[2] - pbc2
                    xi_init = True
                dt = _dt_since(tcur, t_b, t0, max_dt)
                if dt > 0.0:
                    # ------------------------------------------------------------ bearing_update
                    for i in range(3):
                        for j in range(3):
                            Pi[i, j] = (1.0 if i == j else 0.0) - y[i] * y[j]
                    cam[0] = xi[0] + pbc0
                    cam[1] = xi[1] + pbc1
                    cam[2] = xi[2] + pbc2
                    rng2 = cam[0] * cam[0] + cam[1] * cam[1] + cam[2] * cam[2]
                    _mv3(Pi, cam, z)
                    for i in range(3):
                        z[i] = -z[i]
                        yp[i] = y[i]  # the innovation lies in the plane orthogonal to yp
                    if bnoise > 0:
                        r_d = (rng2 if rng2 > 1e-6 else 1e-6) * bnoise ** 2
                        rr = math.sqrt(rng2 if rng2 > 1e-300 else 1e-300)
                        yh0 = cam[0] / rr
                        yh1 = cam[1] / rr
                        yh2 = cam[2] / rr
                        if y[0] * yh0 + y[1] * yh1 + y[2] * yh2 > cos_lin:  # linearise at the prediction
                            yp[0] = yh0
                            yp[1] = yh1
                            yp[2] = yh2
                            for i in range(3):
                                for j in range(3):
                                    Pi[i, j] = (1.0 if i == j else 0.0) - yp[i] * yp[j]
                            _mv3(Pi, y, tv1)
                            sr = math.sqrt(rng2)
                            for i in range(3):
                                z[i] = sr * tv1[i]
                    else:
                        r_d = 1.0 / (D * dt)
                    accept = True
                    if gating:
                        # tangent_basis(yp)
                        if abs(yp[0]) < 0.9:  # cross(yp, e1)
                            e0, e1_, e2 = 0.0, yp[2], -yp[1]
                        else:  # cross(yp, e2)
                            e0, e1_, e2 = -yp[2], 0.0, yp[0]
                        ne = math.sqrt(e0 * e0 + e1_ * e1_ + e2 * e2)
                        e0 /= ne
                        e1_ /= ne
                        e2 /= ne
                        Bt[0, 0] = e0
                        Bt[0, 1] = e1_
                        Bt[0, 2] = e2
                        Bt[1, 0] = yp[1] * e2 - yp[2] * e1_
                        Bt[1, 1] = yp[2] * e0 - yp[0] * e2
                        Bt[1, 2] = yp[0] * e1_ - yp[1] * e0
                        sig = bnoise if bnoise > 0 else gbnoise
                        r_g = rng2 * sig ** 2
                        for i in range(2):
                            z2[i, 0] = Bt[i, 0] * z[0] + Bt[i, 1] * z[1] + Bt[i, 2] * z[2]
                            for j in range(3):
                                M1[i, j] = Bt[i, 0] * P[0, j] + Bt[i, 1] * P[1, j] + Bt[i, 2] * P[2, j]
                        for i in range(2):
                            for j in range(2):
                                S2[i, j] = (M1[i, 0] * Bt[j, 0] + M1[i, 1] * Bt[j, 1] + M1[i, 2] * Bt[j, 2]
                                            + r_g * (1.0 if i == j else 0.0))
                        zz0 = z2[0, 0]
                        zz1 = z2[1, 0]
                        _solve(S2, 2, z2, 1)
                        nis = zz0 * z2[0, 0] + zz1 * z2[1, 0]
                        ok = nis <= chi2 and y[0] * cam[0] + y[1] * cam[1] + y[2] * cam[2] > 0.0
                        force = (not ok) and (gate[3] + 1 >= reacq)
                        accept = ok or force
                        if not accept:
                            gate[0] += 1
                            gate[3] += 1
                        else:
                            gate[3] = 0
                        if force:  # re-acquisition: re-open the gain
                            for i in range(n):
                                P[i, i] = P[i, i] + P0d[i]
                    if accept:
                        # Sinn = Pi P33 Pi + r_d I ; K^T = Sinn^-1 (P[:, :3] Pi)^T = Sinn^-1 Pi P[:3, :]
                        _mm3(Pi, P, M1)  # Pi P33 (reads P[0:3, 0:3])
                        _mm3(M1, Pi, Sinn)
                        for i in range(3):
                            Sinn[i, i] += r_d
                        for i in range(3):
                            for j in range(n):
                                KT[i, j] = P[j, 0] * Pi[0, i] + P[j, 1] * Pi[1, i] + P[j, 2] * Pi[2, i]
                        _solve(Sinn, 3, KT, n)
                        for i in range(n):
                            dx[i] = KT[0, i] * z[0] + KT[1, i] * z[1] + KT[2, i] * z[2]
                        # IKC = I - [K Pi, 0]
                        for i in range(n):
                            for j in range(n):
                                IKC[i, j] = 1.0 if i == j else 0.0
                            for j in range(3):
                                IKC[i, j] = IKC[i, j] - (KT[0, i] * Pi[0, j] + KT[1, i] * Pi[1, j]
                                                         + KT[2, i] * Pi[2, j])
                        _abat(IKC, P, n, Tn, Pn)
                        for i in range(n):
                            for j in range(n):
                                Pn[i, j] += r_d * (KT[0, i] * KT[0, j] + KT[1, i] * KT[1, j] + KT[2, i] * KT[2, j])
                        for i in range(n):
                            for j in range(n):
                                P[i, j] = 0.5 * (Pn[i, j] + Pn[j, i])
                        for i in range(3):
                            xi[i] += dx[i]
                            v[i] += dx[3 + i]
                        if coupled:
                            th = -dx[6]
                            _exp_so3(th * 0.0, th * 0.0, th, small, M1)
                            _mm3(M1, R, M2)
                            _copy3x3(M2, R)
                        if est_bias:
                            for i in range(3):
                                baB[i] += dx[ib + i]
                                baT[i] += dx[ib + 3 + i]
                t_b = tcur

        r = record[k]
        if r >= 0:
            for i in range(3):
                for j in range(3):
                    out_R[r, b, i, j] = R[i, j]
                out_xi[r, b, i] = xi[i]
                out_v[r, b, i] = v[i]
            for i in range(n):
                out_P[r, b, i] = P[i, i]

    nerr_a[b] = nerr
    pt_a[b] = p_tilt
    meta[b, 0] = tcur
    meta[b, 1] = t_b
    meta[b, 2] = t_n
    meta[b, 3] = 1.0 if R_init else 0.0
    meta[b, 4] = 1.0 if xi_init else 0.0


@njit(cache=True, error_model="numpy")
def _run_serial(ip, fp, P0d, t, imu, vis, bear, has_b, nrm, has_n, record, R_a, xi_a, v_a, P_a, nerr_a,
                bgB_a, bgT_a, baB_a, baT_a, pt_a, gate_a, ups_a, meta, out_R, out_xi, out_v, out_P):  # noqa: ANN
    for b in range(R_a.shape[0]):
        _member(b, ip, fp, P0d, t, imu, vis, bear, has_b, nrm, has_n, record, R_a, xi_a, v_a, P_a, nerr_a,
                bgB_a, bgT_a, baB_a, baT_a, pt_a, gate_a, ups_a, meta, out_R, out_xi, out_v, out_P)


@njit(cache=True, parallel=True, error_model="numpy")
def _run_parallel(ip, fp, P0d, t, imu, vis, bear, has_b, nrm, has_n, record, R_a, xi_a, v_a, P_a, nerr_a,
                  bgB_a, bgT_a, baB_a, baT_a, pt_a, gate_a, ups_a, meta, out_R, out_xi, out_v, out_P):  # noqa: ANN
    for b in prange(R_a.shape[0]):
        _member(np.int64(b), ip, fp, P0d, t, imu, vis, bear, has_b, nrm, has_n, record, R_a, xi_a, v_a, P_a, nerr_a,
                bgB_a, bgT_a, baB_a, baT_a, pt_a, gate_a, ups_a, meta, out_R, out_xi, out_v, out_P)


# ------------------------------------------------------------------------------------------ driver


def _pack(params: ObserverParams, t0: float, t_bearing: float, t_normal: float, R_init: bool,
          xi_init: bool) -> tuple[Array, Array, Array]:
    ip = np.array([params.coupled, params.gamma_rule, params.estimate_bias, params.gating, params.gate_reacquire,
                   params.n, params.i_bias, R_init, xi_init], dtype=np.int64)
    fp = np.array([params.k_R, params.D, params.s_xi, params.s_v, params.s_theta, params.gamma_floor,
                   params.init_range, params.max_vision_dt, *params.p_BC, params.k_bias, params.s_ba,
                   params.bearing_noise, params.gate_chi2, params.normal_noise, params.gyro_noise_density,
                   _SMALL, t0, t_bearing, t_normal, np.cos(np.deg2rad(params.linearize_deg)),
                   params.gate_bearing_noise], dtype=np.float64)
    P0d = np.array(np.diagonal(params.P0), dtype=np.float64)
    return ip, fp, P0d


def _carr(a: Any, dtype: Any) -> Array:
    """C-contiguous, writeable array of ``dtype`` (one compiled signature: numba types read-only arrays apart)."""
    return np.require(a, dtype=dtype, requirements=["C", "W"])


def _directions(x: Array | None, ok: Array | None, M: int, batch_shape: tuple[int, ...]) -> tuple[Array, Array]:
    """(M, 1 or B, 3) contiguous directions and the (M,) row mask."""
    if x is None:
        return np.zeros((max(M, 1), 1, 3)), np.zeros(max(M, 1), dtype=np.bool_)
    x = np.asarray(x, dtype=float)
    if x.ndim == 2:
        d = x[:, None, :]
    else:
        d = np.broadcast_to(x, (len(x),) + batch_shape + (3,)).reshape(len(x), -1, 3)
    return _carr(d, np.float64), _carr(ok, np.bool_)


def run_timeline(params: ObserverParams, t: Array, imu: Array, vis: Array, state: Any, bearing: Array | None,
                 ok_b: Array | None, normal: Array | None, ok_n: Array | None, record: Array, K: int,
                 parallel: bool = False) -> tuple[Array, Array, Array, Array, Any]:
    """Run the compiled kernel over a merged time line from ``state`` (an :class:`ObserverState` at ``t[0]``).

    ``record[k]`` is the output slot of event ``k`` (-1: not recorded), ``K`` the number of slots.  Returns
    ``(R, xi, v, P_diag, final_state)`` with the shapes of :func:`run_offline`'s History.

    ``parallel=True`` spreads the batch members over numba's threads (``prange``; bit-identical to the serial
    loop, tested).  It is off by default and not used by :func:`run_offline`: with numba's default OpenMP
    threading layer a process that has run a parallel kernel can no longer ``fork`` safely, which breaks the
    process pool of :mod:`relnav.montecarlo` ("fork() called from a process already using GNU OpenMP");
    the Monte Carlo engine parallelises over processes instead.
    """
    require()

    batch_shape = tuple(state.xi.shape[:-1])
    B = int(np.prod(batch_shape)) if batch_shape else 1
    n = params.n

    def flat(a: Array, tail: tuple[int, ...], dtype: Any = np.float64) -> Array:
        return np.array(np.broadcast_to(a, batch_shape + tail).reshape((B,) + tail), dtype=dtype, order="C")

    R_a = flat(state.R, (3, 3))
    xi_a = flat(state.xi, (3,))
    v_a = flat(state.v, (3,))
    P_a = flat(state.P, (n, n))
    nerr_a = flat(state.normal_err, ())
    bgB_a, bgT_a, baB_a, baT_a = (flat(x, (3,)) for x in (state.b_gB, state.b_gT, state.b_aB, state.b_aT))
    pt_a = flat(state.p_tilt, ())
    gate_a = flat(state.gate, (5,), np.int64)
    ups_a = flat(state.ups, (3, 6))
    M = 0 if bearing is None and normal is None else len(bearing if bearing is not None else normal)
    bear, hb = _directions(bearing, ok_b, M, batch_shape)
    nrm, hn = _directions(normal, ok_n, M, batch_shape)
    ip, fp, P0d = _pack(params, state.t0, state.t_bearing, state.t_normal, state.R_init, state.xi_init)
    meta = np.zeros((B, 5))
    out_R = np.empty((K, B, 3, 3))
    out_xi = np.empty((K, B, 3))
    out_v = np.empty((K, B, 3))
    out_P = np.empty((K, B, n))
    t = _carr(t, np.float64)
    imu = _carr(imu, np.float64)
    vis = _carr(vis, np.int64)
    record = _carr(record, np.int64)
    kern = _run_parallel if parallel else _run_serial
    kern(ip, fp, P0d, t, imu, vis, bear, hb, nrm, hn, record, R_a, xi_a, v_a, P_a, nerr_a, bgB_a, bgT_a, baB_a,
         baT_a, pt_a, gate_a, ups_a, meta, out_R, out_xi, out_v, out_P)

    def unflat(a: Array, tail: tuple[int, ...]) -> Array:
        return a.reshape(batch_shape + tail)

    m = meta[0]
    final = state.replace(
        t=float(m[0]), R=unflat(R_a, (3, 3)), xi=unflat(xi_a, (3,)), v=unflat(v_a, (3,)), P=unflat(P_a, (n, n)),
        normal_err=unflat(nerr_a, ()), b_gB=unflat(bgB_a, (3,)), b_gT=unflat(bgT_a, (3,)),
        b_aB=unflat(baB_a, (3,)), b_aT=unflat(baT_a, (3,)), p_tilt=unflat(pt_a, ()), gate=unflat(gate_a, (5,)),
        ups=unflat(ups_a, (3, 6)), t_bearing=float(m[1]), t_normal=float(m[2]), R_init=bool(m[3]),
        xi_init=bool(m[4]))
    return (out_R.reshape((K,) + batch_shape + (3, 3)), out_xi.reshape((K,) + batch_shape + (3,)),
            out_v.reshape((K,) + batch_shape + (3,)), out_P.reshape((K,) + batch_shape + (n,)), final)


__all__ = ["KNOWN_FIELDS", "available", "require", "run_timeline", "unsupported"]
